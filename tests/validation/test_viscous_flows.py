"""SS06 section 4.1-4.2 and a decaying shear wave: physical (Navier-Stokes) viscosity against analytic
solutions written here.  3-D, float64, AV off (alpha = 0), constant eta.

Two properties of the discrete scheme (SS06 eqs. 18 and 21 on particle lattices) set the set-ups; both are
documented in the README:

* With N_ngb = 50 on a cubic lattice the SPH gradient of a linear field is 1.5 % low (the lattice sum of
  the kernel gradient is not its integral; independent of resolution, oscillating with N_ngb), so a second
  derivative built from two gradients is 3 % low.  The shear wave uses N_ngb = 80 (1.2 % high).
* Eq. 18 has an exact null mode on a lattice: rows moving alternately +-delta give no velocity gradient, so
  viscosity never damps that grid-scale zigzag once the impulsive start of a channel flow has excited it.
  Couette profiles are therefore binned in pairs of rows (the zigzag cancels); the Poiseuille fluid starts
  from a lattice jittered by 0.3 spacings, which breaks the null mode.

Effective gap.  The walls are lattices of boundary particles; the stationary fluid profile extrapolates to
the wall speed one particle spacing inside each wall face (half a spacing beyond the first wall row),
measured as d_fit - gap = 2.0 dx at dx = 0.04 and 0.02: a slip length of the discretisation that vanishes
with resolution.  So h_fluid = gap + 2 dx throughout.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import (
    Config,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    diagnostics,
    initial_state,
    integrate,
    problems,
)
from jaxsph.runner import run
from jaxsph.state import ViscosityConfig, ViscosityModel


def config_for(ic, neighbours=50.0, courant=0.15, diffusion_courant=0.1, viscous=True, gravity=False):
    visc = ViscosityConfig(model=ViscosityModel.CONSTANT, diffusion_courant=diffusion_courant) if viscous \
        else ViscosityConfig()
    return Config(dimension=ic.dimension, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                  hydro=HydroConfig(neighbours=neighbours, courant=courant,
                                    neighbour_backend=NeighbourBackend.CELLS),
                  balsara=False, viscosity=visc, constant_gravity=gravity)


def evolve(cfg, params, ic, times, on_output=None):
    with cfg.precision_scope():
        state, nb = initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h,
                                            boundary=ic.boundary)
        first = jax.tree_util.tree_map(np.asarray, state)
        state, nb, stats = run(cfg, params, state, nb, times, on_output=on_output)
        return first, jax.tree_util.tree_map(np.asarray, state), stats


# ---- shear wave: amplitude ~ exp(-nu k^2 t) ----------------------------------------------------------------
WAVE = dict(amplitude=0.01, sound_speed=0.3, neighbours=80.0)


def wave_amplitude(state, k):
    return 2.0 * np.mean(np.asarray(state.vel)[:, 0] * np.sin(k * np.asarray(state.pos)[:, 1]))


def decay(resolution, eta, viscous=True):
    ic = problems.shear_wave(dimension=3, resolution=resolution, **WAVE)
    k, rho = ic.meta["k"], ic.meta["rho"]
    nu = eta / rho
    t_end = 1.0 / (nu * k * k) if viscous else 1.0 / (0.2 * k * k)
    times = list(np.linspace(0, t_end, 11)[1:])
    ts, amps = [], []

    def record(state, nb):
        ts.append(float(state.time))
        amps.append(wave_amplitude(state, k))

    cfg = config_for(ic, neighbours=WAVE["neighbours"], viscous=viscous)
    first, last, _ = evolve(cfg, Params(alpha=0.0, eta=eta), ic, times, record)
    ts, amps = np.array([0.0] + ts), np.array([wave_amplitude(first, k)] + amps)
    return ts, amps, nu * k * k


@pytest.mark.parametrize("resolution,eta", [(24, 0.2), (48, 0.2), (24, 0.1)])
def test_shear_wave_decays_at_nu_k2(resolution, eta):
    ts, amps, rate = decay(resolution, eta)
    measured = -np.polyfit(ts, np.log(amps), 1)[0]
    print(f"shear wave res {resolution}, eta {eta}: rate {measured:.4f} vs nu k^2 {rate:.4f} "
          f"({measured / rate - 1:+.2%})")
    assert measured == pytest.approx(rate, rel=0.03)
    # and it is an exponential: the residuals of the log fit are small
    fit = np.polyfit(ts, np.log(amps), 1)
    assert np.max(np.abs(np.log(amps) - np.polyval(fit, ts))) < 0.01


def test_shear_wave_without_viscosity_keeps_its_amplitude():
    ts, amps, _ = decay(24, 0.2, viscous=False)
    print(f"inviscid shear wave: amplitude ratio {amps[-1] / amps[0]:.5f} after t = {ts[-1]:.3f}")
    assert np.all(np.abs(amps / amps[0] - 1.0) <= 0.01)


def test_energy_momentum_entropy_with_shear_and_bulk_viscosity():
    """Periodic box, shear wave plus a standing sound wave (so bulk viscosity acts), eta = zeta = 0.05, AV
    off: total energy conserved to <= 1e-4 and the error falls (~dt^2) when the time step is halved;
    momentum conserved to round-off; every particle's entropy non-decreasing."""
    ic = problems.shear_wave(dimension=3, resolution=24, amplitude=0.1, compressive_amplitude=0.05,
                             sound_speed=0.3)
    params = Params(alpha=0.0, eta=0.05, zeta=0.05)
    errors = []
    for courant, dc in ((0.15, 0.1), (0.075, 0.05)):
        entropies = []
        cfg = config_for(ic, courant=courant, diffusion_courant=dc)
        first, last, stats = evolve(cfg, params, ic, [0.25, 0.5, 0.75, 1.0],
                                    lambda s, nb: entropies.append(np.asarray(s.entropy)))
        e0 = diagnostics.totals(first, cfg.hydro.gamma)
        e1 = diagnostics.totals(last, cfg.hydro.gamma)
        assert e1["E_kin"] < 0.1 * e0["E_kin"]  # the waves have decayed
        err = abs(e1["E_total"] - e0["E_total"]) / e0["E_total"]
        errors.append(err)
        p_scale = np.sum(first.mass * np.abs(first.vel).sum(axis=1))
        for key in ("px", "py", "pz"):
            assert abs(e1[key] - e0[key]) <= 1e-12 * p_scale
        a = [np.asarray(first.entropy)] + entropies
        assert all(np.all(b >= a_ * (1 - 1e-14)) for a_, b in zip(a, a[1:]))
        print(f"courant {courant}: {stats.steps} steps, |dE|/E = {err:.2e}, "
              f"|dE|/(dissipated E_kin) = {err * e0['E_total'] / (e0['E_kin'] - e1['E_kin']):.2e}")
    assert errors[0] <= 1e-4
    assert errors[1] < 0.5 * errors[0]


# ---- Couette flow (SS06 sec. 4.1, eqs. 32-33) ---------------------------------------------------------------
# wall Mach number 0.5: lattice pressure forces on sliding rows (SS06 sec. 4.2: the scatter "depends on the
# strength of the adopted gas pressure relative to the viscous forces") stay below the 2 % profile tolerance
COUETTE = dict(dimension=3, resolution=25, length=0.32, depth=0.32, gap=0.6, wall=0.2, sound_speed=2.0)
ETAS = [0.1, 0.32, 1.0]


@pytest.fixture(scope="module")
def couette_runs():
    """Stationary Couette flows for each eta (one compiled program: eta is a Param), after six e-folding
    times of the slowest transient, d^2 / (pi^2 nu)."""
    ic = problems.couette(**COUETTE)
    cfg = config_for(ic)
    out = {}
    for eta in ETAS:
        nu = eta / ic.meta["rho"]
        t_end = 6.0 * ic.meta["gap"] ** 2 / (np.pi**2 * nu)
        first, last, stats = evolve(cfg, Params(alpha=0.0, eta=eta), ic, [t_end])
        out[eta] = (first, last, stats)
    return ic, out


def _row_pairs(y, spacing):
    rows = np.round((y - 0.5 * spacing) / spacing).astype(int)
    return rows // 2


def test_couette_profile_is_linear(couette_runs):
    ic, runs = couette_runs
    m = ic.meta
    dx, h = m["spacing"], m["h"]
    yb, yt = m["y_bottom"], m["y_top"]
    d_eff = m["gap"] + 2 * dx
    u1, u2 = m["u1"], m["u2"]
    for eta, (first, last, _) in runs.items():
        fluid = ~last.boundary
        np.testing.assert_array_equal(last.vel[~fluid], first.vel[~fluid])  # walls keep their velocity
        y, vx = last.pos[fluid, 1], last.vel[fluid, 0]
        pair = _row_pairs(y, dx)
        devs = []
        for p in np.unique(pair):
            sel = pair == p
            yc = y[sel].mean()
            if yb + h < yc < yt - h:  # one smoothing length clear of each wall face
                exact = u1 + (u2 - u1) * (yc - (yb - dx)) / d_eff   # eq. 32 across the effective gap
                devs.append(vx[sel].mean() - exact)
        devs = np.abs(devs)
        print(f"Couette eta {eta}: max |binned v_x - eq. 32| = {devs.max():.4f} (wall speed 1)")
        assert len(devs) >= 4
        assert devs.max() <= 0.02 * max(abs(u1), abs(u2))


def test_couette_stress_follows_eta(couette_runs):
    """Mean sigma_xy = eta dv_x/dy over the fluid (eq. 33) against eta (u2 - u1) / h_fluid, each eta
    (SS06 Fig. 1, right)."""
    ic, runs = couette_runs
    m = ic.meta
    d_eff = m["gap"] + 2 * m["spacing"]
    ratios = []
    for eta, (_, last, _) in runs.items():
        y = last.pos[:, 1]
        fluid = ~last.boundary & (y > m["y_bottom"] + m["h"]) & (y < m["y_top"] - m["h"])  # as for the profile
        gv = last.grad_v[fluid]
        sxy = (last.eta[fluid] * (gv[:, 0, 1] + gv[:, 1, 0])).mean()
        expect = eta * (m["u2"] - m["u1"]) / d_eff
        ratios.append(sxy / expect)
        print(f"Couette eta {eta}: <sigma_xy> = {sxy:.5f}, eta (u2-u1)/h_fluid = {expect:.5f} "
              f"({sxy / expect - 1:+.2%})")
    assert max(ETAS) / min(ETAS) >= 10
    np.testing.assert_allclose(ratios, 1.0, atol=0.03)


def test_couette_momentum_budget(couette_runs):
    """At the stationary state: walls kept their prescribed velocity exactly; the net force on the fluid is
    minus the force the fluid exerts on the walls, to round-off (boundary particles change the fluid's
    momentum only through the wall stress), and by the symmetry of the set-up it is negligible against the
    drag of one wall, eta (u2 - u1) / h_fluid per unit area."""
    ic, runs = couette_runs
    m = ic.meta
    eta = ETAS[-1]
    first, last, _ = runs[eta]
    np.testing.assert_array_equal(last.vel[last.boundary], first.vel[first.boundary])
    cfg = config_for(ic)
    with cfg.precision_scope():
        state, nb = initial_state(cfg, Params(alpha=0.0, eta=eta), last.pos, last.mass, None,
                                            vel=last.vel, h=last.h, boundary=last.boundary, entropy=last.entropy)
        _, _, _, frc = integrate.evaluate_jit(cfg, nb, state.pos, state.vel, state.mass, state.entropy,
                                               state.h, state.boundary, Params(alpha=0.0, eta=eta).astype(jnp.float64))
    fluid = ~last.boundary
    ma = np.asarray(state.mass)[:, None] * np.asarray(frc.accel)
    net = ma[fluid].sum(axis=0)
    np.testing.assert_allclose(net, -np.asarray(frc.wall_force), atol=1e-12 * np.abs(ma).sum())
    drag = eta * (m["u2"] - m["u1"]) / (m["gap"] + 2 * m["spacing"]) * ic.box[0] * ic.box[2]
    print(f"Couette: net force on the fluid {net[0]:.2e}, one wall's drag {drag:.3f}")
    assert abs(net[0]) <= 1e-3 * drag


# ---- Poiseuille flow (SS06 sec. 4.2, eq. 34) ----------------------------------------------------------------
def test_poiseuille_profile_is_quadratic():
    # sound speed 1.5 (peak Mach 0.3): the lattice pressure forces between the fluid and the wall lattice it
    # slides past add a drag that scales with P (at dx = 0.02: -4 % of the peak with c = 3, +0.2 % with 1.5)
    ic = problems.poiseuille(dimension=3, resolution=25, length=0.32, depth=0.32, gap=0.6, wall=0.2,
                             sound_speed=1.5, jitter=0.3)
    m = ic.meta
    eta, g = 0.5, 4.0
    dx = m["spacing"]
    d_eff = m["gap"] + 2 * dx
    y0, y1 = m["y_bottom"] - dx, m["y_top"] + dx   # the effective no-slip planes
    t_end = 6.0 * d_eff**2 / (np.pi**2 * eta / m["rho"])
    cfg = config_for(ic, gravity=True)
    first, last, stats = evolve(cfg, Params(alpha=0.0, eta=eta, gravity=(g, 0.0, 0.0)), ic, [t_end])
    fluid = ~last.boundary
    np.testing.assert_array_equal(last.pos[~fluid], first.pos[~fluid])   # fixed walls stay put
    rho = last.rho[fluid].mean()
    peak = rho * g * d_eff**2 / (8 * eta)
    y, vx = last.pos[fluid, 1], last.vel[fluid, 0]
    edges = np.linspace(m["y_bottom"], m["y_top"], 9)
    idx = np.digitize(y, edges) - 1
    binned = np.array([vx[idx == k].mean() for k in range(8)])
    fine = [np.linspace(edges[k], edges[k + 1], 201) for k in range(8)]
    exact = np.array([np.mean(rho * g / (2 * eta) * (f - y0) * (y1 - f)) for f in fine])  # eq. 34, bin means
    centre = binned[3:5].mean() / exact[3:5].mean()
    measured_peak = centre * peak
    rms = np.sqrt(np.mean((binned - exact) ** 2)) / peak
    print(f"Poiseuille: {stats.steps} steps, peak {measured_peak:.4f} vs rho g d^2/(8 eta) = {peak:.4f} "
          f"({measured_peak / peak - 1:+.2%}), binned rms deviation {rms:.2%} of the peak")
    assert measured_peak == pytest.approx(peak, rel=0.03)
    assert rms <= 0.03


# ---- extrapolated walls: the same flows at the nominal gap (jaxsph.walls, docs/physics.md) ------------------
def _extrapolated(ic, gravity=False):
    from jaxsph.state import BoundaryConfig, WallTreatment
    from jaxsph.walls import infer_faces

    cfg = config_for(ic, gravity=gravity)
    faces = infer_faces(ic.pos, ic.boundary, ic.box, True, ic.dimension)
    return dataclasses.replace(cfg, boundaries=BoundaryConfig(treatment=WallTreatment.EXTRAPOLATED, faces=faces),
                               viscosity=dataclasses.replace(cfg.viscosity, gradient_correction=True))


def _late_states(ic, cfg, params, eta, samples=5):
    """States from 5 to 6 e-folding times of the slowest transient (the stationary flow's means: its particles
    carry velocity noise of ~1 % of the wall speed)."""
    tau = ic.meta["gap"] ** 2 / (np.pi**2 * eta / ic.meta["rho"])
    out = []
    evolve(cfg, params, ic, list(np.linspace(5 * tau, 6 * tau, samples)),
           on_output=lambda st, _: out.append(jax.tree_util.tree_map(np.asarray, st)))
    return out


def test_couette_with_extrapolated_walls_follows_eq32_across_the_nominal_gap():
    """3-D, 16 spacings across the gap between the wall faces, eta = 0.32: every pair of rows within 1 % of
    eq. 32 with the nominal gap (u2 - u1 = 2), <sigma_xy> within 1 % of eta (u2 - u1) / gap (measured 0.24 % /
    -0.01 %, docs/figures/walls_numbers.md; prescribed walls: 4.9 % / -7.8 %).  Other viscosities (0.1 to 1:
    within 1.2 %) are docs/walls_validation.py's, recorded there, not suite runs (the Poiseuille test below
    runs eta = 0.5)."""
    eta = 0.32
    ic = problems.couette(dimension=3, resolution=25, length=0.32, depth=0.32, gap=0.64, wall=0.2, sound_speed=2.0)
    m = ic.meta
    dx, yb, gap, u1, u2 = m["spacing"], m["y_bottom"], m["gap"], m["u1"], m["u2"]
    states = _late_states(ic, _extrapolated(ic), Params(alpha=0.0, eta=eta), eta)
    rows = int(round(gap / dx))
    devs, ratios = [], []
    for st in states:
        fl = ~st.boundary
        y, vx = st.pos[fl, 1], st.vel[fl, 0]
        pair = np.clip(np.floor((y - yb) / dx), 0, rows - 1).astype(int) // 2
        devs.append([vx[pair == p].mean() - (u1 + (u2 - u1) * (y[pair == p].mean() - yb) / gap)
                     for p in range(rows // 2)])
        gv = st.grad_v[fl]
        ratios.append((st.eta[fl] * (gv[:, 0, 1] + gv[:, 1, 0])).mean() / (eta * (u2 - u1) / gap))
    dev = np.abs(np.mean(devs, axis=0)) / (u2 - u1)
    ratio = np.mean(ratios)
    print(f"Couette, extrapolated walls, eta {eta}: max |row pair - eq. 32| = {dev.max():.4f} (u2 - u1), "
          f"<sigma_xy> / (eta du / gap) - 1 = {ratio - 1:+.4f}")
    assert dev.max() <= 0.01
    assert ratio == pytest.approx(1.0, abs=0.01)


def test_poiseuille_with_extrapolated_walls_peaks_at_eq34_across_the_nominal_gap():
    """3-D, 16 spacings across the gap, jittered fluid, sound speed 1.5: the peak within 1 % of
    rho g gap^2 / (8 eta) with the gap between the wall faces (docs/figures/walls_numbers.md; prescribed walls
    reach it only on the effective gap gap + 2 dx, test_poiseuille_profile_is_quadratic)."""
    ic = problems.poiseuille(dimension=3, resolution=25, length=0.32, depth=0.32, gap=0.64, wall=0.2,
                             sound_speed=1.5, jitter=0.3)
    m = ic.meta
    eta, g = 0.5, 4.0
    y0, y1 = m["y_bottom"], m["y_top"]
    states = _late_states(ic, _extrapolated(ic, gravity=True), Params(alpha=0.0, eta=eta, gravity=(g, 0.0, 0.0)),
                          eta)
    ratios = []
    for st in states:
        fl = ~st.boundary
        y, vx = st.pos[fl, 1], st.vel[fl, 0]
        centre = np.abs(y - 0.5 * (y0 + y1)) < m["gap"] / 8
        exact = st.rho[fl].mean() * g / (2 * eta) * (y[centre] - y0) * (y1 - y[centre])
        ratios.append(vx[centre].mean() / exact.mean())
    print(f"Poiseuille, extrapolated walls: peak / eq. 34 - 1 = {np.mean(ratios) - 1:+.4f}")
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.01)
