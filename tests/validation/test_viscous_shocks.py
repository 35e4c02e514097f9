"""SS06 section 4.3: shock tubes captured by physical viscosity instead of artificial viscosity (AV off).

gamma = 1.4, t = 3.5, Mach 1.48 (density ratio 4, P_L / P_R set for that Mach number, rho_L = P_L = 1, so
c_R = 1), shear viscosity eta = 0.04 or bulk viscosity zeta = 0.03, against the exact ideal-gas Riemann
solution of tests/riemann.py (valid outside the viscous shock layer, as the paper argues).  The viscous
shock is (4/3 eta / rho) / du ~ 0.1 thick; the runs resolve it (h_post = 0.06 in 1 D).  1-D runs (planar
symmetry, float64) check the plateaus and the stress tensor's trace and extent; a 3-D run (float32, to
t = 2 to fit the suite) checks sigma_yy = sigma_zz, negligible off-diagonal components and the plateaus.
"""
import numpy as np
import pytest
import riemann

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, io, problems
from jaxsph.runner import simulate
from jaxsph.state import ViscosityConfig, ViscosityModel

GAMMA = 1.4
T_END = 3.5
TUBE = dict(density_ratio=4.0, mach=1.48, rho_left=1.0, p_left=1.0, half_length=10.0, right_length=13.0,
            gamma=GAMMA)
#: the 1-D tubes are longer so that undisturbed gas remains between the two rarefaction heads and between
#: the two shocks beyond their viscous layers (see ``stress_outside_waves``)
LONG = dict(half_length=15.0, right_length=20.0)


def run(dim, resolution, eta=0.0, zeta=0.0, precision=Precision.FLOAT64, t_end=T_END, **kw):
    ic = problems.sod(dimension=dim, resolution=resolution, **{**TUBE, **kw})
    cfg = Config(dimension=dim, box=ic.box, periodic=True, precision=precision,
                 hydro=HydroConfig(gamma=GAMMA, neighbour_backend=NeighbourBackend.CELLS), balsara=False,
                 viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT))
    snaps, stats = simulate(cfg, Params(alpha=0.0, eta=eta, zeta=zeta), ic, [t_end])
    m = ic.meta
    sol = riemann.exact(m["rho_l"], 0.0, m["p_l"], m["rho_r"], 0.0, m["p_r"], GAMMA)
    return snaps[-1], sol, m, stats


def waves(sol, m, t=T_END):
    """Positions at t: rarefaction head, contact, shock (main tube, interface at x0)."""
    x0 = m["x0"]
    c_l = np.sqrt(GAMMA * m["p_l"] / m["rho_l"])
    return x0 - c_l * t, x0 + sol.u_star * t, x0 + sol.shock_speed_r * t


def plateau_errors(state, sol, m, t=T_END):
    """Mean density, velocity, pressure over the middle half of the post-shock plateau, relative errors."""
    _, xc, xs = waves(sol, m, t)
    x = state.pos[:, 0]
    q = 0.25 * (xs - xc)
    sel = (x > xc + q) & (x < xs - q)
    assert sel.sum() >= 10
    p = state.entropy * state.rho**GAMMA
    return np.array([state.rho[sel].mean() / sol.rho_star_r, state.vel[sel, 0].mean() / sol.u_star,
                     p[sel].mean() / sol.p_star]) - 1.0


def stress_outside_waves(state, sol, m, stress, nu):
    """max |stress| in the undisturbed gas (between the main tube's waves and the mirrored tube's) relative to
    the max over the main tube's wave region.  nu is the longitudinal kinematic viscosity (4/3 eta + zeta)
    / rho_L.  Undisturbed means more than 4 sqrt(nu t) from the rarefaction heads, where the velocity kink
    diffuses ahead of the head like a Gaussian of variance 2 nu t (exp(-4) ~ 2 %), and more than three
    thicknesses L = 8 nu_R / ((gamma + 1) u*) of a weak viscous (Taylor) shock, tanh(2 x / L), from the
    shocks (nu_R = nu rho_L / rho_R upstream)."""
    head, _, shock = waves(sol, m)
    wide = 4.0 * np.sqrt(nu * T_END)
    layer = 3.0 * 8.0 * nu * m["rho_l"] / m["rho_r"] / ((GAMMA + 1.0) * sol.u_star)
    x = state.pos[:, 0]
    x0 = m["x0"]
    c_l = np.sqrt(GAMMA * m["p_l"] / m["rho_l"])
    mirror_head = c_l * T_END                   # the mirrored rarefaction runs right from x = 0
    mirror_shock = x0 + m["right_length"] - sol.shock_speed_r * T_END  # runs left from x = L
    mag = np.abs(stress).max(axis=(1, 2))
    quiet = (((x > mirror_head + wide) & (x < head - wide))
             | ((x > shock + layer) & (x < mirror_shock - layer)))
    active = (x > head) & (x < shock)
    assert quiet.sum() >= 10
    return mag[quiet].max() / mag[active].max()


@pytest.fixture(scope="module")
def shear_1d():
    return run(1, 60, eta=0.04, **LONG)


@pytest.fixture(scope="module")
def bulk_1d():
    return run(1, 60, zeta=0.03, **LONG)


@pytest.mark.parametrize("which", ["shear", "bulk"])
def test_1d_plateaus_without_av(which, shear_1d, bulk_1d):
    state, sol, m, stats = shear_1d if which == "shear" else bulk_1d
    err = plateau_errors(state, sol, m)
    print(f"1-D {which} viscosity, Mach 1.48, t = 3.5 ({stats.steps} steps): plateau rho/v/P errors "
          f"{err[0]:+.2%} / {err[1]:+.2%} / {err[2]:+.2%}")
    assert np.all(np.abs(err) <= 0.05)
    assert np.all(np.isfinite(state.vel)) and np.all(state.entropy > 0)


def test_1d_stress_traceless_and_confined(shear_1d, bulk_1d):
    """Shear stress: sigma_xx + sigma_yy + sigma_zz = 0 (|trace| <= 1e-8 |sigma|) with sigma_yy = sigma_zz =
    -sigma_xx / 2 (planar symmetry); shear and bulk stress vanish (<= 2 % of their peak) outside the region
    between the rarefaction head and the shock (SS06 Fig. 4)."""
    state, sol, m, _ = shear_1d
    s = io.viscous_fields(state)["ViscousStress"]
    mag = np.abs(s).max(axis=(1, 2))
    assert np.all(np.abs(np.trace(s, axis1=1, axis2=2)) <= 1e-8 * mag + 1e-300)
    np.testing.assert_allclose(s[:, 1, 1], s[:, 2, 2], rtol=0, atol=1e-14 * mag.max())
    np.testing.assert_allclose(s[:, 1, 1], -0.5 * s[:, 0, 0], rtol=0, atol=1e-14 * mag.max())
    ratio_shear = stress_outside_waves(state, sol, m, s, nu=4 / 3 * 0.04 / m["rho_l"])
    bstate, bsol, bm, _ = bulk_1d
    b = io.viscous_fields(bstate)["ViscousStress"]
    ratio_bulk = stress_outside_waves(bstate, bsol, bm, b, nu=0.03 / bm["rho_l"])
    print(f"stress outside the waves / peak: shear {ratio_shear:.2e}, bulk {ratio_bulk:.2e}")
    assert ratio_shear <= 0.02 and ratio_bulk <= 0.02
    # the bulk stress is isotropic, zeta div v on the diagonal
    np.testing.assert_allclose(b[:, 0, 0], b[:, 1, 1], rtol=0, atol=1e-14 * np.abs(b).max())


def test_3d_shear_viscous_tube():
    """3-D, float32, 11 x 10^3 particles: plateaus within 5 %; in transverse slabs (the means SS06 Fig. 4
    plots) sigma_yy = sigma_zz and the off-diagonal components vanish, to 10 % of the peak sigma_xx, between
    rarefaction head and shock.  Per-particle scatter is reported (no AV: noisier, as SS06 note).  To fit the
    suite it stops at t = 2 (not 3.5) in a tube shortened to match: the waves of the mirrored tube stay
    apart (rarefaction heads 1.3 apart, shocks 1.6), and the plateau is still 12 post-shock spacings wide."""
    t = 2.0
    state, sol, m, stats = run(3, 10, eta=0.04, precision=Precision.FLOAT32, width=1.2, t_end=t,
                               half_length=6.0, right_length=7.5)
    err = plateau_errors(state, sol, m, t)
    s = io.viscous_fields(state)["ViscousStress"]
    head, _, shock = waves(sol, m, t)
    x = state.pos[:, 0]
    edges = np.arange(head, shock, 0.25)
    idx = np.digitize(x, edges) - 1
    slabs = np.array([s[idx == k].mean(axis=0) for k in range(len(edges) - 1)])  # (n_slab, 3, 3)
    peak = np.abs(slabs[:, 0, 0]).max()
    yy_zz = np.abs(slabs[:, 1, 1] - slabs[:, 2, 2]).max()
    off = max(np.abs(slabs[:, a, b]).max() for a, b in ((0, 1), (0, 2), (1, 2)))
    act = (x > head) & (x < shock)
    scatter = np.sqrt(np.mean((s[act, 1, 1] - s[act, 2, 2]) ** 2))
    print(f"3-D shear tube ({state.pos.shape[0]} particles, {stats.steps} steps): plateau errors "
          f"{err[0]:+.2%} / {err[1]:+.2%} / {err[2]:+.2%}; slab means: max sigma_xx {peak:.2e}, "
          f"max |sigma_yy - sigma_zz| {yy_zz:.2e}, max |off-diagonal| {off:.2e}; per-particle rms "
          f"(sigma_yy - sigma_zz) {scatter:.2e}")
    assert np.all(np.abs(err) <= 0.05)
    assert yy_zz <= 0.1 * peak
    assert off <= 0.1 * peak
    trace = np.abs(np.trace(s, axis1=1, axis2=2))
    assert np.all(trace <= 1e-5 * np.abs(s).max())  # float32 round-off
