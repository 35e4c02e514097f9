"""AGN bubbles (``jaxsph.feedback``, issue 23 item 3): the energy of an event goes into the gas inside its
sphere, mass-weighted, and the total energy rises by exactly that; events land at their times in runs with
global and hierarchical steps; the configuration.  float64."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
from runs import assert_same_run

from jaxsph import (
    Config,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    cli,
    diagnostics,
    feedback,
    problems,
    runner,
)
from jaxsph.config import ConfigError, load
from jaxsph.initial import initial_state_from_ic
from jaxsph.state import FeedbackConfig, TimeStepping

GAMMA = 5 / 3
BUBBLES = FeedbackConfig(energy=0.05, radius=0.15, distance=0.2, interval=0.02, first=0.01, axis=(0.0, 0.0, 1.0),
                         centre=(0.5, 0.5, 0.5))


def _setup(time_stepping="global", fb=BUBBLES, n_side=12):
    ic = problems.uniform_lattice(arrangement="cubic",
                                  dimension=3, n_side=n_side, box_side=1.0, rho=1.0, pressure=1.0, jitter=0.2,
                                  seed=3)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64, feedback=fb,
                 hydro=HydroConfig(neighbours=48, neighbour_backend=NeighbourBackend.CELLS,
                                   time_stepping=TimeStepping(time_stepping)))
    return cfg, ic


@pytest.fixture(scope="module")
def lattice():
    cfg, ic = _setup()
    with cfg.precision_scope():
        state, nbrs = initial_state_from_ic(cfg, Params(alpha=0.8), ic)
    return cfg, state, nbrs


def test_a_bubble_heats_the_gas_inside_its_sphere_by_its_energy(lattice):
    cfg, state, _ = lattice
    with cfg.precision_scope():
        e0 = diagnostics.totals(state, GAMMA)
        new, event = feedback.apply_event(cfg, state, 0)
        e1 = diagnostics.totals(new, GAMMA)
        after, second = feedback.apply_event(cfg, new, 1)
    # the total energy rises by the bubble's energy, exactly (round-off of the sum)
    assert abs((e1["E_total"] - e0["E_total"]) / BUBBLES.energy - 1) < 1e-10
    assert e1["E_injected"] == BUBBLES.energy
    # into the particles within R of the centre on the +axis side, mass-weighted (the same specific energy)
    pos = np.asarray(state.pos)
    centre = np.array([0.5, 0.5, 0.7])
    inside = np.sum((pos - centre) ** 2, axis=1) < BUBBLES.radius**2
    def u(st):
        return np.asarray(st.entropy) * np.asarray(st.rho) ** (GAMMA - 1) / (GAMMA - 1)

    u0, u1 = u(state), u(new)
    du = u1 - u0
    assert inside.sum() == event.particles > 10
    assert np.all(du[~inside] == 0)
    m = np.asarray(state.mass)
    np.testing.assert_allclose(du[inside], BUBBLES.energy / m[inside].sum(), rtol=1e-12)
    assert event.centre == pytest.approx((0.5, 0.5, 0.7))
    tag = np.asarray(new.bubble_tag)
    assert np.all(tag[inside] == 1) and np.all(tag[~inside] == 0) and int(new.events_done) == 1
    # the next event: the other side of the centre
    assert second.centre == pytest.approx((0.5, 0.5, 0.3))
    assert np.all(np.asarray(after.bubble_tag)[inside] == 1) and int(after.events_done) == 2
    assert float(after.injected) == 2 * BUBBLES.energy


def test_a_bubble_with_a_tapered_edge(lattice):
    """``edge`` = 0.4: the particles within 0.6 R get the full specific energy, those between 0.6 R and R the
    share s(x) = x^3 (10 - 15x + 6x^2), x = (R - r) / (0.4 R), those beyond R none; the total still rises by E
    exactly; and the heating is continuous in the positions (a particle moved across R gains nothing)."""
    cfg, state, _ = lattice
    fb = FeedbackConfig(**{**BUBBLES.__dict__, "edge": 0.4})
    tapered = Config(**{**cfg.__dict__, "feedback": fb})
    with cfg.precision_scope():
        new, event = feedback.apply_event(tapered, state, 0)
        e0, e1 = diagnostics.totals(state, GAMMA), diagnostics.totals(new, GAMMA)
    assert abs((e1["E_total"] - e0["E_total"]) / fb.energy - 1) < 1e-10
    pos, m = np.asarray(state.pos), np.asarray(state.mass)
    r = np.sqrt(np.sum((pos - np.array([0.5, 0.5, 0.7])) ** 2, axis=1))
    x = np.clip((fb.radius - r) / (0.4 * fb.radius), 0, 1)
    s = x**3 * (10 - 15 * x + 6 * x * x)
    du = (np.asarray(new.entropy) - np.asarray(state.entropy)) * np.asarray(state.rho) ** (GAMMA - 1) / (GAMMA - 1)
    np.testing.assert_allclose(du, s * fb.energy / np.sum(s * m), rtol=1e-10, atol=1e-14)
    core, rim = r < 0.6 * fb.radius, (r > 0.6 * fb.radius) & (r < fb.radius)
    assert core.sum() >= 4 and rim.sum() >= 15 and event.particles == int(np.sum(s > 0))
    # a rim particle's share goes to 0 as it reaches R (C2: value and slope)
    assert 0 < np.min(s[rim]) < 0.1 and np.max(s[rim]) < 1
    # differentiable in the positions: d(sum of the new entropies squared)/d(positions) against central
    # differences along a random direction (the sharp sphere's derivative misses the particles crossing R)
    import jax
    import jax.numpy as jnp

    with cfg.precision_scope():
        def heated(p):
            return jnp.sum(feedback.inject(tapered, state.replace(pos=p), jnp.asarray([0.5, 0.5, 0.7]), 0)[0]
                           .entropy ** 2)
        d = np.random.default_rng(1).normal(size=pos.shape)
        g = float(jnp.sum(jax.grad(heated)(state.pos) * d))
        eps = 1e-6
        fd = (float(heated(state.pos + eps * d)) - float(heated(state.pos - eps * d))) / (2 * eps)
    assert g != 0 and abs(fd / g - 1) < 1e-6


def test_a_bubble_across_the_periodic_boundary_and_one_without_gas(lattice):
    cfg, state, _ = lattice
    # a centre at the box corner: the minimum image gathers gas from all eight corners
    corner = Config(**{**cfg.__dict__, "feedback": FeedbackConfig(
        energy=1.0, radius=0.2, distance=0.0, interval=1.0, first=1.0, centre=(0.0, 0.0, 0.0))})
    with cfg.precision_scope():
        new, event = feedback.apply_event(corner, state, 0)
    d = np.asarray(state.pos)
    d = d - np.round(d)   # (box 1: distance to the nearest corner)
    assert event.particles == int(np.sum(np.sum(d * d, axis=1) < 0.04)) > 8
    # no gas inside (a radius below the spacing, between lattice sites far from all particles): nothing
    empty = Config(**{**cfg.__dict__, "feedback": FeedbackConfig(
        energy=1.0, radius=1e-4, distance=0.0, interval=1.0, first=1.0, centre=(0.5, 0.5, 0.5))})
    pos = np.asarray(state.pos)
    assert np.min(np.sum((pos - 0.5) ** 2, axis=1)) > 1e-8
    with cfg.precision_scope():
        new, event = feedback.apply_event(empty, state, 0)
    assert event.particles == 0 and event.energy == 0.0 and float(new.injected) == 0.0
    assert np.array_equal(np.asarray(new.entropy), np.asarray(state.entropy))


@pytest.mark.slow
@pytest.mark.parametrize("time_stepping", ["global", "hierarchical"])
def test_bubbles_land_at_their_times_in_a_run(time_stepping):
    """Events at first + k interval (t = 0.01, 0.03; the one at t_end = 0.05 is left to a continuation), each
    the stop of a chunk; E_total - E_injected conserved to the integration's error (measured 1.7e-5 and
    6.9e-5 of E_total with global steps after the two events: the blast's own time integration); with
    hierarchical steps the heated particles step on deeper bins after the event (0.90-0.95 bins deeper on
    average, measured, where their sound speed doubled: one bin)."""
    cfg, ic = _setup(time_stepping)
    seen = []
    with cfg.precision_scope():
        state, nbrs = initial_state_from_ic(cfg, Params(alpha=0.8), ic)
        e0 = diagnostics.totals(state, GAMMA)

        def on_event(st, nb, ev):
            seen.append((ev, diagnostics.totals(st, GAMMA), np.asarray(st.bubble_tag)))

        levels = []

        def on_chunk(st, stats, nb):
            if st.bin_level is not None:
                levels.append((float(st.time), np.asarray(st.bin_level), np.asarray(st.bubble_tag)))

        state, nbrs, stats = runner.run(cfg, Params(alpha=0.8), state, nbrs, [0.025, 0.05], on_event=on_event,
                                        on_chunk=on_chunk, chunk=1)
    assert [round(ev.time, 12) for ev, _, _ in seen] == [0.01, 0.03]
    assert int(state.events_done) == 2 and float(state.injected) == pytest.approx(2 * BUBBLES.energy, rel=1e-14)
    for ev, tot, _ in seen:
        assert ev.particles > 10
        assert abs(tot["E_total"] - tot["E_injected"] - e0["E_total"]) < 1e-3 * e0["E_total"]
    end = diagnostics.totals(state, GAMMA)
    assert abs(end["E_total"] - end["E_injected"] - e0["E_total"]) < 1e-3 * e0["E_total"]
    if time_stepping == "hierarchical":
        hot_after = [lv[tag == 1].mean() - lv[tag == 0].mean() for t, lv, tag in levels if 0.01 < t < 0.03]
        # (u x 3.9 inside the bubble, the sound speed doubled: one bin deeper; measured 0.90-0.95 on average)
        assert hot_after and max(hot_after) >= 0.75


def test_bubble_configuration():
    base = {"run": {"t_end": 1.0}, "initial_conditions": {"problem": "lattice"}}
    units = {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"}
    good = {"energy": "2.5e60 erg", "radius": "30 kpc/h", "distance": "50 kpc/h", "interval": "1e8 yr"}
    spec = load({**base, "units": units, "feedback": {"bubbles": good}})
    fb = spec.make_config((1000.0, 1000.0, 1000.0), False).feedback
    # 30 kpc/h with h = 0.7; 2.5e60 erg in 1e10 solMass (km/s)^2 = 1.989e53 erg; 1e8 yr in 0.9778 Gyr
    assert fb.radius == pytest.approx(30 / 0.7, rel=1e-12) and fb.distance == pytest.approx(50 / 0.7, rel=1e-12)
    assert fb.energy == pytest.approx(2.5e60 / (1.98841e43 * 1e10), rel=1e-4)
    assert fb.interval == pytest.approx(0.1 / 0.97779, rel=1e-4) and fb.first == fb.interval
    assert fb.centre == (500.0, 500.0, 500.0) and fb.axis == (0.0, 0.0, 1.0)
    tilted = load({**base, "units": units, "feedback": {"bubbles": {**good, "axis": [1, 1, 0], "h": 1.0}}})
    fb = tilted.make_config((1.0, 1.0, 1.0), True).feedback
    assert fb.axis == pytest.approx((2**-0.5, 2**-0.5, 0.0)) and fb.radius == pytest.approx(30.0)
    with pytest.raises(ConfigError, match="needs a physical unit system"):
        load({**base, "feedback": {"bubbles": good}})
    with pytest.raises(ConfigError, match="feedback.bubbles.distance is required"):
        load({**base, "units": units, "feedback": {"bubbles": {k: v for k, v in good.items() if k != "distance"}}})
    with pytest.raises(ConfigError, match="feedback.bubbles.radius: '30 erg': not a length"):
        load({**base, "units": units, "feedback": {"bubbles": {**good, "radius": "30 erg"}}})
    with pytest.raises(ConfigError, match="unknown key feedback.bubbles.energie"):
        load({**base, "units": units, "feedback": {"bubbles": {**good, "energie": 1.0}}})
    with pytest.raises(ConfigError, match="must be a non-zero vector"):
        load({**base, "units": units, "feedback": {"bubbles": {**good, "axis": [0, 0, 0]}}})
    assert fb.edge == 0.0   # SS06's sharp sphere by default
    edged = load({**base, "units": units, "feedback": {"bubbles": {**good, "edge": 0.25}}})
    assert edged.make_config((1.0, 1.0, 1.0), True).feedback.edge == 0.25
    with pytest.raises(ConfigError, match="feedback.bubbles.edge = 1.5: must be <= 1"):
        load({**base, "units": units, "feedback": {"bubbles": {**good, "edge": 1.5}}})


@pytest.mark.slow
def test_bubbles_through_the_command_line(tmp_path, capsys):
    """The log names each bubble; statistics.csv carries E_injected and E_total - E_injected stays within the
    run's integration error; snapshots carry BubbleTag; sweeps refuse bubbles with a clear error."""
    cfg = tmp_path / "bubbles.toml"
    cfg.write_text('[run]\nt_end = 0.05\nprecision = "float64"\n'
                   # (the cubic lattice it was measured on: fcc does not fit 12 spacings, so the default
                   # arrangement would relax a glass first)
                   '[initial_conditions]\nproblem = "lattice"\nparams = { n_side = 12, arrangement = "cubic" }\n'
                   '[hydro]\nneighbours = 48\nneighbour_backend = "cells"\n'
                   '[feedback]\nbubbles = { energy = 0.05, radius = 0.15, distance = 0.2, interval = 0.02, '
                   'first = 0.01 }\n[output]\ntimes = [0.02, 0.05]\nstatistics_every = 1\n')
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    log = (out / "log.txt").read_text()
    assert "bubble 1 at t = 0.01: 0.05 into" in log and "bubble 2 at t = 0.03" in log
    rows = np.genfromtxt(out / "statistics.csv", delimiter=",", names=True)
    assert rows["E_injected"][-1] == pytest.approx(0.1)
    drift = rows["E_total"] - rows["E_injected"] - rows["E_total"][0]
    assert np.max(np.abs(drift)) < 1e-3 * rows["E_total"][0]
    with h5py.File(out / "snapshot_0002.hdf5") as f:
        tag = f["PartType0/BubbleTag"][:]
    assert set(np.unique(tag)) == {0, 1, 2}
    assert cli.main(["sweep", str(cfg), "--out", str(tmp_path / "sw"), "--vary",
                     "artificial_viscosity.alpha=0.5,1.0"]) == 2
    assert "not supported in sweeps" in capsys.readouterr().err


def test_events_after_the_state_time_only():
    fb = BUBBLES
    assert feedback.event_times(fb, 0.05) == [(0, 0.01), (1, pytest.approx(0.03))]
    assert feedback.event_times(fb, 0.05, done=1) == [(1, pytest.approx(0.03))]
    assert feedback.event_times(fb, 0.01) == []
    assert np.allclose(feedback.bubble_centre(fb, 3), (0.5, 0.5, 0.3))


@pytest.mark.slow
def test_a_run_with_bubbles_and_cooling_restarts_bit_for_bit(tmp_path):
    """Stopped by run.max_steps before, between and after events and continued from its checkpoint, a run with
    cooling and bubbles is the uninterrupted run bit for bit (snapshots, tags, statistics.csv): the
    checkpoint holds events_done, the radiated and injected energies."""

    cfg = tmp_path / "b.toml"
    cfg.write_text(
        '[run]\nt_end = 0.3\nprecision = "float64"\n'
        '[units]\nlength = "1 kpc"\nmass = "1e10 solMass"\nvelocity = "1 km/s"\n'
        '[initial_conditions]\nproblem = "lattice"\n'
        'params = { n_side = 8, box_side = 100.0, rho = 3.25e-6, pressure = 0.0453, jitter = 0.2 }\n'
        '[hydro]\nneighbours = 48\nneighbour_backend = "cells"\n'
        '[cooling]\nmodel = "kwh96"\ntimestep_factor = 0.05\n'
        '[feedback]\nbubbles = { energy = 10.0, radius = 20.0, distance = 25.0, interval = 0.1, first = 0.05 }\n'
        '[output]\ntimes = [0.1, 0.3]\nstatistics_every = 3\n')
    whole = tmp_path / "whole"
    assert cli.main(["run", str(cfg), "--out", str(whole), "--quiet"]) == 0
    # (stops at steps where the whole run ends a chunk, so that statistics.csv has the same rows)
    rows = np.genfromtxt(whole / "statistics.csv", delimiter=",", names=True)["step"].astype(int)
    assert rows[-1] >= 12
    first, second = rows[len(rows) // 3], rows[2 * len(rows) // 3]
    cut = tmp_path / "cut"
    assert cli.main(["run", str(cfg), "--out", str(cut), "--quiet", "--set", f"run.max_steps={first}"]) == 3
    assert cli.main(["run", str(cfg), "--restart", str(cut), "--quiet", "--set", f"run.max_steps={second}"]) == 3
    assert cli.main(["run", str(cfg), "--restart", str(cut), "--quiet"]) == 0
    assert_same_run(whole, cut)
    rows = np.genfromtxt(whole / "statistics.csv", delimiter=",", names=True)
    assert rows["E_injected"][-1] == pytest.approx(30.0) and rows["E_radiated"][-1] > 0


@pytest.mark.slow
def test_a_differentiable_run_applies_bubbles_as_the_run_loop_does():
    """``DifferentiableRun`` with bubbles (events at its output times, global steps): the states at the output
    times are runner.run's to 1e-10 (the state at an event's time is returned before the event, as a snapshot
    is), the energy injected is counted; an event time that is not an output time is refused."""
    from jaxsph import DifferentiableRun

    fb = FeedbackConfig(energy=0.05, radius=0.2, distance=0.0, interval=0.02, first=0.01, centre=(0.5, 0.5, 0.5))
    cfg, ic = _setup(fb=fb, n_side=8)
    params = Params(alpha=0.8)
    times = (0.01, 0.03, 0.04)
    with cfg.precision_scope():
        state, nbrs = initial_state_from_ic(cfg, params, ic)
        ref = []
        runner.run(cfg, params, state, nbrs, times, on_output=lambda s, nb: ref.append(s))
        with pytest.raises(ValueError, match="not an output time"):
            DifferentiableRun(cfg, state, nbrs, (0.02, 0.04), params=params)
        run = DifferentiableRun(cfg, state, nbrs, times, params=params)
        assert run._events == (0, 1, -1)
        got = run(params)
    for a, b in zip(got, ref):
        for name in ("pos", "vel", "entropy", "rho"):
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            assert np.max(np.abs(x - y)) <= 1e-10 * np.max(np.abs(y)), name
    assert float(got[-1].injected) == pytest.approx(0.1) and float(got[0].injected) == 0.0


@pytest.mark.slow
def test_gradient_of_an_unsharp_xray_map_in_f_through_a_bubble_run():
    """Issue 24 item 4: d loss / df, the loss the sum of squares of an unsharp-masked X-ray map (SS06 Fig. 7's
    processing: the map minus itself smoothed on 15 kpc), through a run of >= 100 steps with Braginskii shear
    viscosity (f = 0.3, saturated, AV off) and a bubble (SS06's sharp sphere) of 0.1 of the thermal energy at
t = 0.2 -- reverse mode
    against central differences to 1e-4 (float64).  The box: 8^3 jittered particles of 3e7 K gas at
    n_H = 1e-2 cm^-3 in 100 kpc.  The differences converge on reverse mode as the step shrinks (measured, sharp
    sphere: 4.4e-4, 1.4e-4, 6.5e-5, 1.0e-5 at steps 1e-3 ... 1e-6; a kink of the time-step minimum gives an
    error ~ step), so the step is 1e-6, where their round-off is ~1e-9."""
    import jax
    import jax.numpy as jnp

    from jaxsph import DifferentiableRun, analysis, cooling
    from jaxsph.state import CoolingConfig, CoolingModel, ViscosityConfig, ViscosityModel
    from jaxsph.viscosity import braginskii_constants

    units = {"UnitLength_in_cm": 3.085677581e21, "UnitMass_in_g": 1.98841e43, "UnitVelocity_in_cm_per_s": 1e5}
    kpc3 = 3.085677581e21**3
    with jax.enable_x64(True):
        cool = CoolingConfig(model=CoolingModel.KWH96, **cooling.constants(units, GAMMA, 0.76))
        rho0 = 1e-2 / cool.nh_per_rho
        u0 = float(cooling.u_of_temperature(cool, np.float64(3e7), np))
        ic = problems.uniform_lattice(arrangement="cubic",
                                      dimension=3, n_side=8, box_side=100.0, rho=rho0, pressure=(2 / 3) * rho0 * u0,
                                      jitter=0.1)
        b = braginskii_constants(units, 0.59, 37.8)
        cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                     hydro=HydroConfig(neighbours=48, neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-12),
                     viscosity=ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=b["eta_per_w52"],
                                               mfp_coefficient=b["mfp_per_w2"]),
                     feedback=FeedbackConfig(energy=0.1 * float(np.sum(ic.mass)) * u0, radius=25.0, distance=0.0,
                                             interval=100.0, first=0.2, centre=(50.0, 50.0, 50.0)))
        params = Params(alpha=0.0, suppression=0.3)
        state, nbrs = initial_state_from_ic(cfg, params, ic)
        run = DifferentiableRun(cfg, state, nbrs, (0.2, 0.5), params=params)
        assert run._events == (0, -1) and run.steps[-1] >= 100

        def loss(f):
            s = run(Params(alpha=0.0, suppression=f))[-1]
            u = s.entropy * s.rho ** (GAMMA - 1) / (GAMMA - 1)
            lum = analysis.particle_xray(cool, s.mass, s.rho, u, kpc3)
            img = analysis.project(s.pos, s.h, lum, (0.0, 100.0, 0.0, 100.0), 16, 2, stencil=8, chunk=512)
            return jnp.sum(analysis.unsharp_mask(img / 1e40, 100.0 / 16, 15.0) ** 2)

        grad = float(jax.jit(jax.grad(loss))(0.3))
        value = jax.jit(loss)
        d = 1e-6
        fd = (float(value(0.3 + d)) - float(value(0.3 - d))) / (2 * d)
    assert grad != 0 and abs(fd / grad - 1) < 1e-4, (grad, fd)
