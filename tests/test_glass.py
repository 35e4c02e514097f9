"""Relaxed glasses (``jaxsph.glass``, issue 27 item 3): 2-D, float64 (the relaxation is float64 always; the runs
here too), N_ngb = 50, gamma = 5/3, AV off.

A glass is an equilibrium of this code's forces: relaxed to a largest acceleration of 1e-8 c^2 / spacing and
released, it stays put.  The reference is the state it was made in (at rest); the measure is the velocity
noise in units of the sound speed, against the 1e-3 - 1e-2 c that a melting cubic lattice and the damped or
quenched glasses tried before show (docs/validation.md).
"""
import dataclasses
import math

import h5py
import numpy as np
import pytest

from jaxsph import (
    BoundaryConfig,
    Config,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    WallTreatment,
    arrangements,
    glass,
    io,
    problems,
    simulate,
)
from jaxsph import walls as walls_mod
from jaxsph.cli import main

N_SIDE = 16      # 2-D, 256 particles: relaxed in ~700 FIRE steps
# (the tests that relax or run glasses are in the slow tier; the fast one keeps the force's gradient and the
# files)


@pytest.fixture(scope="module")
def lattice_glass():
    return problems.uniform_lattice(dimension=2, n_side=N_SIDE, arrangement="glass")


def _run(ic, t_end, every=None, boundaries=None):
    config = Config(dimension=ic.dimension, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS),
                    boundaries=boundaries or BoundaryConfig())
    times = [t_end] if every is None else list(np.arange(every, t_end + 1e-9, every))
    snaps, _ = simulate(config, Params(alpha=0.0), ic, times)
    return snaps


@pytest.mark.slow
def test_a_glass_is_an_equilibrium_of_the_code_and_stays_put_when_released(lattice_glass):
    ic = lattice_glass
    assert ic.meta["arrangement"] == "glass" and ic.pos.shape == (N_SIDE**2, 2)
    g = glass.periodic((1.0, 1.0), 1.0 / N_SIDE)             # (the cached relaxation behind ic)
    assert g.cached and np.array_equal(g.pos, ic.pos)
    assert g.max_accel < glass.TOLERANCE
    # disordered, and as uniform as SPH makes it: SPH density scatter measured 0.36 %
    assert 1e-3 < g.density_scatter < 1e-2
    spacing = 1.0 / N_SIDE
    d = ic.pos[:, None, :] - ic.pos[None, :, :]
    d -= np.round(d)
    r = np.sqrt((d**2).sum(-1)) + np.eye(len(d)) * 10
    nearest = r.min(axis=1) / spacing
    assert nearest.min() > 0.5                             # no close pairs (measured 0.92)
    assert nearest.std() > 0.02                            # not a lattice (a lattice: 0; measured 0.035)
    c = math.sqrt(5.0 / 3.0)                               # (P = rho = 1)
    snaps = _run(ic, 2.0, every=1.0)                       # 2.6 sound-crossing times of the box
    noise = [float(np.sqrt(np.mean(np.sum(np.asarray(s.vel) ** 2, axis=1)))) / c for s in snaps]
    # measured: 1.2e-8 c at t = 1, 2.7e-8 c at t = 2 (moved 2.5e-7 spacings); a 1e-3 wave is 4e4 times more
    assert max(noise) < 1e-6
    moved = np.mod(np.asarray(snaps[-1].pos) - ic.pos + 0.5, 1.0) - 0.5   # (periodic box of side 1)
    assert np.abs(moved).max() < 1e-4 * spacing


@pytest.mark.slow
def test_the_glass_needs_the_uniform_entropy_it_was_relaxed_at(lattice_glass):
    # the same positions with a uniform u: P = (gamma - 1) rho u scatters as the SPH density (0.36 %) and
    # pushes the particles
    ic = dataclasses.replace(lattice_glass, entropy=None)
    snaps = _run(ic, 1.0)
    noise = float(np.sqrt(np.mean(np.sum(np.asarray(snaps[-1].vel) ** 2, axis=1)))) / math.sqrt(5.0 / 3.0)
    assert noise > 1e-4          # measured 6.1e-4 c at t = 1: 5e4 times the noise with the uniform entropy


@pytest.mark.slow
def test_glasses_are_cached_by_shape_seed_neighbours_and_gamma(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXSPH_GLASS_CACHE", str(tmp_path))
    box, dx = (0.5, 0.5), 1.0 / 16                          # 64 particles
    first = glass.periodic(box, dx)
    assert not first.cached and first.max_accel < glass.TOLERANCE and first.iterations > 0
    again = glass.periodic(box, dx)
    assert again.cached and np.array_equal(again.pos, first.pos)
    assert len(list(tmp_path.glob("glass-2d-64-*.npz"))) == 1
    other = glass.periodic(box, dx, seed=1)
    assert not other.cached and not np.allclose(other.pos, first.pos)
    assert len(list(tmp_path.glob("glass-2d-64-*.npz"))) == 2
    # the key holds everything the equilibrium depends on
    start, fixed = glass.stratified_start((8, 8)), np.zeros(64, bool)
    keys = {glass._key(start, (8.0, 8.0), fixed, ngb, gamma, tol)
            for ngb, gamma, tol in ((50.0, 5 / 3, 1e-8), (40.0, 5 / 3, 1e-8), (50.0, 1.4, 1e-8), (50.0, 5 / 3, 1e-9))}
    keys.add(glass._key(start, (8.0, 8.0), np.r_[True, fixed[1:]], 50.0, 5 / 3, 1e-8))
    assert len(keys) == 5
    # positions are in the box, one glass serves every box scale (units of the spacing)
    big = glass.periodic((5.0, 5.0), 10 * dx)
    assert big.cached and np.allclose(big.pos, 10 * first.pos, atol=1e-12)
    assert (first.pos >= 0).all() and (first.pos < 0.5).all()


@pytest.mark.slow
def test_a_relaxation_that_does_not_converge_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXSPH_GLASS_CACHE", str(tmp_path))
    with pytest.raises(glass.GlassError, match="did not relax within 100 FIRE steps"):
        glass.periodic((0.5, 0.5), 1.0 / 16, seed=5, max_iterations=100)
    assert not list(tmp_path.iterdir())                    # nothing cached
    with pytest.raises(ValueError, match="every particle is fixed"):
        glass.relax(np.ones((4, 2)), (2.0, 2.0), fixed=np.ones(4, bool))
    with pytest.raises(ValueError, match="multiple of the spacing"):
        arrangements.positions("glass", (0.5, 0.53), 1.0 / 16)
    with pytest.raises(ValueError, match="no glass of 64 particles in a periodic box of 4 x 4 x 4 spacings"):
        problems.uniform_lattice(n_side=4)     # (fcc does not fit 4 spacings either: the default is a glass)


@pytest.mark.slow
def test_a_channel_glass_relaxes_the_fluid_between_fixed_wall_lattices():
    kw = dict(dimension=2, resolution=40, length=0.25, wall=0.15, sound_speed=3.0)
    ic = problems.couette(arrangement="glass", **kw)
    ref = problems.couette(**kw)
    walls = ic.boundary
    assert np.array_equal(walls, ref.boundary)
    assert np.array_equal(ic.pos[walls], ref.pos[walls])   # the wall lattices are untouched
    y = ic.pos[~walls, 1]
    dx = ic.meta["spacing"]
    assert y.min() > ic.meta["y_bottom"] and y.max() < ic.meta["y_top"]
    assert y.min() < ic.meta["y_bottom"] + dx and y.max() > ic.meta["y_top"] - dx   # (it fills the gap)
    assert ic.entropy is not None and np.allclose(ic.entropy, ic.meta["pressure"] / ic.meta["rho"] ** (5 / 3))
    with pytest.raises(ValueError, match="no jitter and uniform temperature"):
        problems.couette(arrangement="glass", temperature_ratio=2.0, **kw)
    # at rest (walls at rest too) it stays put: the walls' pressure is balanced as well
    still = dataclasses.replace(ic, vel=np.zeros_like(ic.vel))
    snaps = _run(still, 0.5)
    v = np.asarray(snaps[-1].vel)[~walls]
    assert np.sqrt(np.mean(np.sum(v**2, axis=1))) / 3.0 < 1e-6   # measured 1.6e-7 c at t = 0.5
    # ... under the wall treatment it was relaxed with: with extrapolated walls the walls' pressure is the
    # fluid's continued, another balance (this glass there: 8.7e-4 c at t = 0.5); relaxed under them, still
    treatment = BoundaryConfig(treatment=WallTreatment.EXTRAPOLATED,
                               faces=walls_mod.infer_faces(ic.pos, walls, ic.box, True, 2))
    moved = np.sqrt(np.mean(np.sum(np.asarray(_run(still, 0.5, boundaries=treatment)[-1].vel)[~walls] ** 2, 1)))
    assert moved / 3.0 > 1e-4
    ext = problems.couette(arrangement="glass", wall_treatment="extrapolated", **kw)
    assert np.array_equal(ext.pos[walls], ref.pos[walls]) and not np.allclose(ext.pos, ic.pos)
    snaps = _run(dataclasses.replace(ext, vel=np.zeros_like(ext.vel)), 0.5, boundaries=treatment)
    v = np.asarray(snaps[-1].vel)[~walls]
    assert np.sqrt(np.mean(np.sum(v**2, axis=1))) / 3.0 < 1e-6   # measured 8.5e-8 c at t = 0.5


def test_initial_conditions_files_keep_a_glass_s_entropy(tmp_path):
    small = problems.uniform_lattice(dimension=2, n_side=8, box_side=0.5, arrangement="glass", pressure=2.0)
    path = io.write_initial_conditions(tmp_path / "glass.hdf5", small)
    with h5py.File(path) as f:
        assert f["Header"].attrs["Flag_Entropy_ICs"] == 1
    back = io.read_initial_conditions(path, 2)
    assert np.array_equal(back.entropy, small.entropy) and np.allclose(back.entropy, 2.0)   # (P / rho^gamma)
    assert np.array_equal(back.pos, small.pos) and np.array_equal(back.mass, small.mass)
    # (without an entropy, the file holds u and reads back without one)
    plain = io.read_initial_conditions(io.write_initial_conditions(tmp_path / "u.hdf5",
                                                                   problems.uniform_lattice(arrangement="cubic",
                                                                                            dimension=2,
                                                                                            n_side=8)), 2)
    assert plain.entropy is None and np.allclose(plain.u, 1.0 / (2.0 / 3.0))


@pytest.mark.slow
def test_the_glass_verb_writes_a_file_that_runs_still(tmp_path, capsys):
    out = tmp_path / "g.hdf5"
    assert main(["glass", "--box", "1", "1", "--spacing", str(1.0 / N_SIDE), "--out", str(out), "--quiet",
                 "--pressure", "2", "--rho", "3"]) == 0
    assert "a 2-D glass of 256 particles" in capsys.readouterr().out
    ic = io.read_initial_conditions(out, 2)
    assert np.allclose(ic.entropy, 2.0 / 3.0 ** (5 / 3)) and math.isclose(ic.mass.sum(), 3.0)
    snaps = _run(ic, 0.5)
    c = math.sqrt(5 / 3 * 2 / 3)
    assert np.abs(np.asarray(snaps[-1].vel)).max() / c < 1e-6
    # bad input: exit 2, a message naming the argument, nothing written
    for argv, culprit in ((["--box", "1", "1.03"], "not a multiple of the spacing"),
                          (["--box", "1", "1", "--gamma", "1"], "--gamma must be > 1"),
                          (["--box", "1", "1", "1", "1"], "--box takes 1 to 3 sides"),
                          (["--box", "0.25", "0.25"], "no glass of 16 particles")):
        bad = tmp_path / "bad.hdf5"
        assert main(["glass", "--spacing", str(1.0 / N_SIDE), "--out", str(bad), *argv]) == 2
        assert culprit in capsys.readouterr().err
        assert not bad.exists()


def test_the_relaxing_force_is_minus_the_gradient_of_the_thermal_energy():
    # what makes FIRE converge: at uniform entropy the SPH force (grad-h terms included) is -grad E / m of
    # E = sum m A rho^(gamma - 1) / (gamma - 1), so the relaxation descends E and stops at a minimum
    import jax

    from jaxsph import initial_state

    gamma, a0 = 5.0 / 3.0, 0.6
    pos = glass.stratified_start((8, 8), seed=4)
    config = Config(dimension=2, box=(8.0, 8.0), periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-13))
    params = Params(alpha=0.0)
    with jax.enable_x64(True):
        state, nbrs = initial_state(config, params, pos, np.ones(64), np.ones(64), entropy=np.full(64, a0))
        _check_gradient(config, params, state, nbrs, pos, gamma, a0)


def _check_gradient(config, params, state, nbrs, pos, gamma, a0):
    import jax.numpy as jnp

    from jaxsph import integrate

    def energy_and_accel(x):
        _, _, dens, frc = integrate.evaluate(config, nbrs, x, jnp.zeros_like(x), state.mass, state.entropy,
                                             state.h, state.boundary, params)
        return float(jnp.sum(state.mass * a0 * dens.rho ** (gamma - 1)) / (gamma - 1)), np.asarray(frc.accel)

    _, accel = energy_and_accel(state.pos)
    d = np.random.default_rng(0).standard_normal(pos.shape)
    eps = 1e-5
    e_plus, _ = energy_and_accel(state.pos + eps * d)
    e_minus, _ = energy_and_accel(state.pos - eps * d)
    slope = (e_plus - e_minus) / (2 * eps)
    # (central differences: O(eps^2) ~ 1e-10 relative, and the h solve's 1e-13)
    assert slope == pytest.approx(-np.sum(accel * d), rel=1e-6)
