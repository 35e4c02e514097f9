"""Sod shock tubes against the exact Riemann solution (tests/riemann.py, independent of jaxsph).

1 D runs in float64; the 3 D tube in float32 (to fit the suite's time budget)."""
import numpy as np
import pytest
import riemann

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, problems
from jaxsph.runner import simulate

GAMMA = 1.4
T_END = 0.2


def run_tube(dim, resolution, t_end=T_END, n_out=1, alpha=0.8, precision=Precision.FLOAT64, **kw):
    kw.setdefault("half_length", 1.0)
    ic = problems.sod(dimension=dim, resolution=resolution, gamma=GAMMA, **kw)
    cfg = Config(dimension=dim, box=ic.box, periodic=True, precision=precision,
                 hydro=HydroConfig(gamma=GAMMA, neighbour_backend=NeighbourBackend.CELLS), balsara=False)
    times = list(np.linspace(t_end / n_out, t_end, n_out))
    snaps, stats = simulate(cfg, Params(alpha=alpha), ic, times)
    m = ic.meta
    sol = riemann.exact(m["rho_l"], 0.0, m["p_l"], m["rho_r"], 0.0, m["p_r"], GAMMA)
    return snaps, sol, m


def profile(state):
    x = state.pos[:, 0]
    return x, state.rho, state.vel[:, 0], state.entropy * state.rho**GAMMA


def plateau_errors(state, sol, x0, t, margin=None):
    """Relative errors of the mean density, velocity and pressure on the post-shock plateau (between contact
    and shock): its middle half, or, with ``margin``, the part more than ``margin`` from either end."""
    x, rho, v, p = profile(state)
    xc, xs = x0 + sol.u_star * t, x0 + sol.shock_speed_r * t
    margin = 0.25 * (xs - xc) if margin is None else margin
    sel = (x > xc + margin) & (x < xs - margin)
    assert sel.sum() >= 5
    return (rho[sel].mean() / sol.rho_star_r - 1, v[sel].mean() / sol.u_star - 1, p[sel].mean() / sol.p_star - 1)


def l1_density(state, sol, x0, t):
    x, rho, _, _ = profile(state)
    lo, hi = sol.wave_extent(t, x0)
    sel = (x > lo) & (x < hi)
    exact_rho, _, _ = sol.sample(x[sel], t, x0)
    return np.mean(np.abs(rho[sel] - exact_rho))


@pytest.fixture(scope="module")
def tube_1d():
    return run_tube(1, 400, n_out=8)


def test_1d_l1_and_plateaus(tube_1d):
    snaps, sol, m = tube_1d
    final = snaps[-1]
    assert float(final.time) == pytest.approx(T_END, abs=1e-12)
    l1 = l1_density(final, sol, m["x0"], T_END)
    print(f"1D Sod, 400/unit: L1(rho) = {l1:.4g} rho_L")
    assert l1 <= 0.01 * m["rho_l"]
    for err in plateau_errors(final, sol, m["x0"], T_END):
        assert abs(err) <= 0.02


def test_1d_shock_position(tube_1d):
    snaps, sol, m = tube_1d
    final = snaps[-1]
    x, rho, _, _ = profile(final)
    # shock: where rho crosses the midpoint of rho*_R and rho_R, right of the contact
    xs_exact = m["x0"] + sol.shock_speed_r * T_END
    xc = m["x0"] + sol.u_star * T_END
    sel = (x > xc) & (x < m["x0"] + 0.7 * m["half_length"])
    order = np.argsort(x[sel])
    xx, rr = x[sel][order], rho[sel][order]
    mid = 0.5 * (sol.rho_star_r + m["rho_r"])
    k = np.nonzero((rr[:-1] >= mid) & (rr[1:] < mid))[0][-1]
    xs = xx[k] + (mid - rr[k]) * (xx[k + 1] - xx[k]) / (rr[k + 1] - rr[k])
    h_post = np.median(final.h[sel][order][max(k - 5, 0):k])
    print(f"shock at {xs:.4f}, exact {xs_exact:.4f}, h = {h_post:.4f}")
    assert abs(xs - xs_exact) <= 2 * h_post


def test_1d_conservation_and_entropy(tube_1d):
    snaps, sol, m = tube_1d
    first = snaps[0]
    p_scale = np.sum(first.mass * np.sqrt(GAMMA * first.entropy * first.rho ** (GAMMA - 1)))
    def energy(s):
        return np.sum(0.5 * s.mass * s.vel[:, 0] ** 2 + s.mass * s.entropy * s.rho ** (GAMMA - 1) / (GAMMA - 1))
    e0 = energy(first)
    prev = first.entropy
    for s in snaps[1:]:
        momentum = np.sum(s.mass * s.vel[:, 0])
        assert abs(momentum) <= 1e-12 * p_scale
        assert abs(energy(s) - e0) <= 1e-3 * e0
        assert np.all(s.entropy >= prev)  # A only grows (AV heating is >= 0)
        prev = s.entropy
    print(f"energy error {abs(energy(snaps[-1]) - e0) / e0:.2e}")


def test_1d_convergence(tube_1d):
    """L1 error at 200, 400, 800 particles per unit length: it must fall at each doubling."""
    errors = []
    for res in (200, 400, 800):
        snaps, sol, m = tube_1d if res == 400 else run_tube(1, res)
        errors.append(l1_density(snaps[-1], sol, m["x0"], T_END))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(f"L1 errors {errors}, orders {orders}")
    assert errors[1] < errors[0] and errors[2] < errors[1]
    assert np.all(orders > 0.5)  # first order is expected at discontinuities


def test_mach10_1d():
    snaps, sol, m = run_tube(1, 400, mach=10.0)
    assert sol.mach_r == pytest.approx(10.0, rel=1e-6)
    final = snaps[-1]
    t = float(final.time)
    for s in snaps:
        assert np.all(np.isfinite(s.pos)) and np.all(s.entropy > 0)
    errs = plateau_errors(final, sol, m["x0"], t)
    print(f"Mach 10 plateau errors {errs}")
    for err in errs:
        assert abs(err) <= 0.05


def test_3d_tube_plateaus():
    """3-D periodic tube (float32), 24 particles per unit length on the dense side, t = 0.8 (the box is long
    enough that the mirrored tube's waves stay apart).  The plateau is only ~4.5 post-shock smoothing lengths
    wide here, and the contact and the shock are each smeared over ~2 h, so the plateau is sampled more than
    1.5 h (post-shock h) away from both ends."""
    t = 0.8
    snaps, sol, m = run_tube(3, 24, t_end=t, precision=Precision.FLOAT32, half_length=2.0, right_length=2.9,
                             width=0.625)
    final = snaps[-1]
    x = final.pos[:, 0]
    xc, xs = m["x0"] + sol.u_star * t, m["x0"] + sol.shock_speed_r * t
    h_post = float(np.median(final.h[(x > xc) & (x < xs)]))
    errs = plateau_errors(final, sol, m["x0"], t, margin=1.5 * h_post)
    print(f"3D plateau errors {errs} (h_post = {h_post:.3f}); middle half: {plateau_errors(final, sol, m['x0'], t)}")
    for err in errs:
        assert abs(err) <= 0.03
