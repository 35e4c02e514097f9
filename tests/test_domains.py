"""One run decomposed over several devices (``jaxsph.domains``; ``[run] devices``).

The decomposed runs are CPU "devices" (``XLA_FLAGS=--xla_force_host_platform_device_count``), each in its own
process (``tests/domains_run.py``: the device count is fixed when JAX starts).  Float64 throughout.  The
reference is the same run on one device: the decomposition changes only the order of the sums, so the states
after 50 steps agree to round-off; 1e-10 of each field's largest value leaves four orders of magnitude for
the growth of round-off differences over 50 steps (measured: ~5e-14).
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxsph import domains, initial, problems
from jaxsph.state import Config, HydroConfig, Params, PMConfig

HERE = Path(__file__).parent
FIELDS = ("pos", "vel", "entropy", "h", "rho", "accel")


def _run(tmp_path, problem, devices, steps, *extra):
    out = tmp_path / f"{problem}-{devices}{'-'.join(('',) + extra)}.npz"
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, str(HERE / "domains_run.py"), problem, str(devices), str(steps), str(out),
                           *extra], capture_output=True, text=True, env=env, cwd=HERE.parent, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(out))


def _assert_same(ref, got, tol=1e-10):
    assert got["steps"] == ref["steps"] and abs(got["time"] - ref["time"]) < tol * ref["time"]
    for k in FIELDS:
        scale = np.abs(ref[k]).max()
        err = np.abs(got[k] - ref[k]).max() / scale
        assert err < tol, f"{k}: {err:.3g} of its largest value"


def test_a_decomposed_run_refuses_what_it_cannot_do_yet():
    ic = problems.sod(dimension=3, resolution=16, width=1.0)
    config = Config(dimension=3, box=ic.box, periodic=True, pm=PMConfig(grid=16, periodic=True))
    with pytest.raises(domains.DomainError, match="PM/TreePM gravity"):
        domains.check(config, 2, ic.pos.shape[0])
    with pytest.raises(domains.DomainError, match="xla_force_host_platform_device_count=64"):
        domains.check(Config(dimension=3, box=ic.box), 64, ic.pos.shape[0])


def test_split_and_merge_give_back_the_state_and_balance_the_counts():
    ic = problems.sod(dimension=3, resolution=16, width=1.0)
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"))
    with config.precision_scope():
        state, _ = initial.initial_state_from_ic(config, Params(), ic)
    n = state.pos.shape[0]
    blocks, gidx, centres = domains.split(state, 4, n // 4 + 10)
    owned = gidx.reshape(4, -1) >= 0
    assert owned.sum(axis=1).max() - owned.sum(axis=1).min() <= 1            # equal counts
    assert np.array_equal(np.sort(gidx[gidx >= 0]), np.arange(n))            # every particle once
    x = np.asarray(state.pos[:, 0])
    slabs = [x[gidx.reshape(4, -1)[d][owned[d]]] for d in range(4)]
    assert all(slabs[d].max() <= slabs[d + 1].min() for d in range(3))        # slabs along x, in order
    assert np.all(np.diff(centres) > 0)
    back = domains.merge(state, blocks, gidx)
    for k in FIELDS + ("mass", "ids", "boundary"):
        assert np.array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(state, k))), k
    free = np.asarray(blocks.mass)[gidx < 0]
    assert free.size and np.all(free == 0) and np.all(np.asarray(blocks.boundary)[gidx < 0])
    with pytest.raises(OverflowError):
        domains.split(state, 4, n // 4 - 1)


@pytest.mark.slow
def test_the_sod_tube_on_four_and_eight_devices_is_the_one_device_run(tmp_path):
    ref = _run(tmp_path, "sod", 1, 50)
    assert ref["steps"] == 50
    for devices in (4, 8):
        _assert_same(ref, _run(tmp_path, "sod", devices, 50))


@pytest.mark.slow
def test_a_viscous_flow_through_the_domains_and_its_overflows_recovered(tmp_path):
    ref = _run(tmp_path, "shear", 1, 50)
    box_x = 12 / 16
    # the flow carried every particle across the box (and so across every domain boundary) at least once
    assert 2.0 * ref["time"] > 1.5 * box_x
    # from too small a layout: the run enlarges it, redoes its chunks, and is still the one-device run
    tight = _run(tmp_path, "shear", 4, 50, "tight")
    assert tight["grown"] >= 2                 # buckets / ghost slots / domains enlarged, chunks redone
    _assert_same(ref, tight)


@pytest.mark.slow
def test_a_gradient_through_four_devices_is_the_one_device_gradient(tmp_path):
    got = _run(tmp_path, "grad", 4, 20)   # d (kinetic energy after 20 steps) / d (eta, zeta), both ways
    assert got["ok"] and not got["one_invalid"]
    assert abs(got["e_many"] - got["e_one"]) < 1e-12 * got["e_one"]
    assert np.all(got["g_one"] != 0)
    assert np.all(np.abs(got["g_many"] - got["g_one"]) < 1e-10 * np.abs(got["g_one"]))


def _cli(args, devices):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    return subprocess.run([sys.executable, "-m", "jaxsph", *args], capture_output=True, text=True, env=env,
                          cwd=HERE.parent, timeout=1200)


@pytest.mark.slow
def test_a_four_device_run_restarts_bit_for_bit_through_the_command_line(tmp_path):
    from runs import TUBE, assert_same_run

    cfg = tmp_path / "tube.toml"
    cfg.write_text(TUBE.replace("[run]\n", "[run]\ndevices = 4\n"))
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    proc = _cli(["run", str(cfg), "--out", str(whole), "--quiet"], 4)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = _cli(["run", str(cfg), "--out", str(cut), "--quiet", "--set", "run.max_steps=60"], 4)
    assert proc.returncode == 3, proc.stderr[-3000:]
    proc = _cli(["run", str(cfg), "--restart", str(cut), "--quiet"], 4)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_run(whole, cut)
    # and the decomposed run is the one-device run to round-off
    one = tmp_path / "one"
    proc = _cli(["run", str(cfg), "--out", str(one), "--quiet", "--set", "run.devices=1"], 1)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from runs import snapshot_arrays
    a, ta = snapshot_arrays(one / "snapshot_0002.hdf5")
    b, tb = snapshot_arrays(whole / "snapshot_0002.hdf5")
    assert ta == tb
    for k in ("Coordinates", "Velocities", "Density"):
        assert np.abs(a[k] - b[k]).max() < 1e-10 * np.abs(a[k]).max(), k
    # a configuration the decomposition cannot run yet is an input error (exit 2) that names it
    proc = _cli(["run", str(cfg), "--out", str(tmp_path / "pm"), "--set", "run.devices=2",
                 "--set", "run.precision=\"float32\"", "--set", "hydro.time_stepping=\"hierarchical\""], 2)
    assert proc.returncode == 2 and "hierarchical time steps" in proc.stderr + proc.stdout
