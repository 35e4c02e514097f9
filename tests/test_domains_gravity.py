"""One run decomposed over several devices with gravity, dark matter, cooling and open boxes
(``jaxsph.domains``, ``jaxsph.slab_pm``), and the pairs the domains find.

As ``tests/test_domains.py``: CPU "devices", each decomposed run in its own process (``tests/domains_run.py``),
float64, the reference the same run on one device to 1e-10 of each field's largest value -- except where the
problem itself amplifies round-off beyond that (the isolated cluster: there the floor is the one-device
run's own sensitivity, measured in the test).
"""
import os
import subprocess
import sys

import numpy as np
import pytest
from domains_problems import FIELDS, HERE, assert_same, run_domains

from jaxsph import domains, initial
from jaxsph.state import Config, HydroConfig, Params, PMConfig


def test_split_and_merge_carry_the_dark_matter_by_index():
    from domains_problems import gravity_problem

    ic = gravity_problem()
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"),
                    pm=PMConfig(grid=16, periodic=True, softening=0.02))
    with config.precision_scope():
        state, _ = initial.initial_state_from_ic(config, Params(), ic)
    n, m = state.n, state.n_dm
    blocks, gidx, dm_gidx, _ = domains.split(state, 4, n // 4 + 10, m // 4 + 3)
    assert np.asarray(blocks.dm_pos).shape == (4 * (m // 4 + 3), 3)
    owned = dm_gidx.reshape(4, -1) >= 0
    assert owned.sum(axis=1).max() - owned.sum(axis=1).min() <= 1
    assert np.array_equal(np.sort(dm_gidx[dm_gidx >= 0]), np.arange(m))
    assert np.all(np.asarray(blocks.dm_mass)[dm_gidx < 0] == 0)            # free slots: massless
    back = domains.merge(state, blocks, gidx, dm_gidx)
    for k in ("dm_pos", "dm_vel", "dm_mass", "dm_accel", "dm_ids", "dm_potential", "pos", "potential"):
        assert np.array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(state, k))), k


def _slab_pm(tmp_path, devices):
    out = tmp_path / f"slab-{devices}.npz"
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, str(HERE / "slab_pm_run.py"), str(devices), str(out)],
                          capture_output=True, text=True, env=env, cwd=HERE.parent, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(out))


def _assert_slab_pm(res):
    assert len(res) == 10
    for key, (err_g, err_phi, count, bucket, free_g, free_phi, host_count) in res.items():
        # the same sums in another order (the FFT's, the halo's): round-off of the largest values
        assert count == host_count and (count > bucket) == key.endswith("-small"), key
        if not key.endswith("-small"):
            assert err_g < 1e-13 and err_phi < 1e-13, (key, err_g, err_phi)
            assert free_g == 0 and free_phi == 0, key    # massless slots are not routed


def test_the_slab_pm_on_four_devices_is_the_one_device_pm(tmp_path):
    _assert_slab_pm(_slab_pm(tmp_path, 4))


@pytest.mark.slow
def test_the_slab_pm_on_eight_devices_is_the_one_device_pm(tmp_path):
    _assert_slab_pm(_slab_pm(tmp_path, 8))


@pytest.mark.slow
@pytest.mark.parametrize("problem, devices", [("sod", 8), ("gravity", 4), ("cluster", 4)])
def test_the_domains_find_the_one_device_pairs(tmp_path, problem, devices):
    # every pair that interacts at the initial state, as particle ids: on one device, and the union over the
    # domains of their local lists' pairs with an owned end (ghosts included, periodic images, an open box)
    got = run_domains(tmp_path, problem, devices, 0, "pairs")
    assert got["one"].shape[0] > 50 * 3000 / 2 * 0.5       # (~50 neighbours a particle)
    assert np.array_equal(got["one"], got["many"])


@pytest.mark.slow
def test_gas_and_dark_matter_under_pm_gravity_on_four_and_eight_devices_are_the_one_device_run(tmp_path):
    ref = run_domains(tmp_path, "gravity", 1, 50)
    assert ref["steps"] == 50
    # the flow (1 along x) carried the particles across several of the 8 domains (0.19 wide), and gravity
    # did something: the density wave and the halo have pulled the gas to 5x its mean density
    assert ref["time"] > 2 * 1.5 / 8 and ref["rho"].max() > 5.0
    for devices in (4, 8):
        got = run_domains(tmp_path, "gravity", devices, 50)
        assert_same(ref, got)
        for k in ("dm_pos", "dm_vel", "dm_accel", "potential", "dm_potential", "potential_ext"):
            assert np.abs(got[k] - ref[k]).max() < 1e-10 * np.abs(ref[k]).max(), k


@pytest.mark.slow
def test_radiative_cooling_on_four_devices_is_the_one_device_run(tmp_path):
    ref = run_domains(tmp_path, "cooling", 1, 50)
    # the gas radiated a good part of its initial thermal energy (u = 0.225 in 0.84 of mass: 0.19)
    assert ref["radiated"] > 0.1 * 0.225 * 0.84
    got = run_domains(tmp_path, "cooling", 4, 50)
    assert_same(ref, got)
    # each domain's radiated energy summed over the domains: the one-device total
    assert abs(got["radiated"] - ref["radiated"]) < 1e-10 * ref["radiated"]


def _errors(ref, got):
    return {k: np.abs(got[k] - ref[k]).max() / np.abs(ref[k]).max() for k in FIELDS}


@pytest.mark.slow
def test_the_isolated_cluster_with_pm_and_a_halo_in_an_open_box_on_four_devices(tmp_path):
    # 10 steps: the one-device run to 1e-10 (measured ~1e-13)
    assert_same(run_domains(tmp_path, "cluster", 1, 10), run_domains(tmp_path, "cluster", 4, 10))
    # 50 steps: this cluster is chaotic at the particle level -- the one-device run itself, from initial
    # positions perturbed by 1e-15 (relative), ends 2e-7 away in the accelerations (measured; ~1e-10 without
    # self-gravity, spin or artificial viscosity too) -- so 1e-10 after 50 steps is out of reach of any order
    # of the sums; the decomposed run must stay within that floor (measured: 3.6e-9 against 2.2e-7)
    ref = run_domains(tmp_path, "cluster", 1, 50)
    floor = _errors(ref, run_domains(tmp_path, "cluster", 1, 50, "perturb"))
    got = run_domains(tmp_path, "cluster", 4, 50)
    assert got["steps"] == ref["steps"] == 50
    for k, err in _errors(ref, got).items():
        assert err < floor[k], (k, err, floor[k])


@pytest.mark.slow
def test_a_gradient_through_a_four_device_run_with_pm_gravity_is_the_one_device_gradient(tmp_path):
    got = run_domains(tmp_path, "gradgrav", 4, 20)   # d (kinetic energy after 20 steps) / d (M200, c) of the halo
    assert got["ok"] and not got["one_invalid"]
    assert abs(got["e_many"] - got["e_one"]) < 1e-12 * got["e_one"]
    assert np.all(got["g_one"] != 0)
    assert np.all(np.abs(got["g_many"] - got["g_one"]) < 1e-10 * np.abs(got["g_one"]))
