"""Checks of the reference exact Riemann solver (tests/riemann.py) itself."""
import numpy as np
import pytest
from riemann import VacuumError, entropy, exact, solve_star

G = 1.4
SOD = (1.0, 0.0, 1.0, 0.125, 0.0, 0.1)
TORO3 = (1.0, 0.0, 1000.0, 1.0, 0.0, 0.01)


def rel(a, b):
    return abs(a - b) / abs(b)


def test_sod_star_state_toro_table_4_3():
    s = exact(*SOD, G)
    assert rel(s.p_star, 0.30313) < 1e-4
    assert rel(s.u_star, 0.92745) < 1e-4
    assert rel(s.rho_star_l, 0.42632) < 1e-4
    assert rel(s.rho_star_r, 0.26557) < 1e-4
    assert solve_star(*SOD, G) == pytest.approx((s.p_star, s.u_star), rel=1e-14)
    assert s.shock_speed_r is not None and s.mach_r is not None


def test_toro_test3_star_state():
    p, u = solve_star(*TORO3, G)
    assert rel(p, 460.894) < 1e-4
    assert rel(u, 19.5975) < 1e-4


@pytest.mark.parametrize("args,p_ref,u_ref", [
    ((1.0, -2.0, 0.4, 1.0, 2.0, 0.4), 0.00189, 0.0),          # Toro test 2 (123)
    ((1.0, 0.0, 0.01, 1.0, 0.0, 100.0), 46.0950, -6.19633),   # Toro test 4
    ((5.99924, 19.5975, 460.894, 5.99242, -6.19633, 46.0950), 1691.64, 8.68975),  # test 5
])
def test_other_toro_tests(args, p_ref, u_ref):
    p, u = solve_star(*args, G)
    assert rel(p, p_ref) < 3e-3
    assert abs(u - u_ref) < 1e-4 * max(1.0, abs(u_ref))


def test_sod_right_shock_speed_and_mach():
    s = exact(*SOD, G)
    c_r = np.sqrt(G * 0.1 / 0.125)
    # lab-frame shock speed of Sod is 1.7522; with u_r = 0 the Mach number
    # (S_R - u_r)/c_r is 1.7522 / 1.0583 = 1.6556
    assert s.shock_speed_r == pytest.approx(1.7522, rel=1e-4)
    assert s.mach_r == pytest.approx(s.shock_speed_r / c_r, rel=1e-12)
    assert s.mach_r == pytest.approx(1.6556, rel=1e-4)
    assert s.mach_r > 1.0


@pytest.mark.parametrize("args", [SOD, TORO3])
def test_rankine_hugoniot_right_shock(args):
    s = exact(*args, G)
    S = s.shock_speed_r
    rho_r, u_r, p_r = args[3:]

    def fluxes(rho, u, p):
        w = u - S  # velocity in shock frame
        h = G * p / ((G - 1.0) * rho)
        return np.array([rho * w, rho * w * w + p, rho * w * (h + 0.5 * w * w)])

    pre = fluxes(rho_r, u_r, p_r)
    post = fluxes(s.rho_star_r, s.u_star, s.p_star)
    assert np.all(np.abs(post - pre) <= 1e-10 * np.maximum(1.0, np.abs(pre)))
    # entropy increases across the shock
    assert entropy(s.rho_star_r, s.p_star, G) > entropy(rho_r, p_r, G)


def test_sample_sod_profile():
    s = exact(*SOD, G)
    t, x0 = 0.2, 0.5
    x = np.linspace(0.0, 1.0, 2001)
    rho, u, p = s.sample(x, t, x0)
    xl, xr = s.wave_extent(t, x0)
    assert xl == pytest.approx(x0 + (0.0 - np.sqrt(G)) * t)
    assert xr == pytest.approx(x0 + s.shock_speed_r * t)
    # undisturbed states outside the waves
    assert np.all(rho[x < xl] == 1.0) and np.all(p[x < xl] == 1.0)
    assert np.all(rho[x > xr] == 0.125) and np.all(p[x > xr] == 0.1)
    # star region
    xc = x0 + s.u_star * t
    m = (x > x0 + s.tail_l * t + 1e-9) & (x < xc)
    assert m.any() and np.allclose(rho[m], s.rho_star_l) and np.allclose(u[m], s.u_star)
    m = (x > xc) & (x < xr)
    assert m.any() and np.allclose(rho[m], s.rho_star_r) and np.allclose(p[m], s.p_star)
    # rarefaction fan is isentropic, monotone, continuous at head and tail
    fan = (x > xl) & (x < x0 + s.tail_l * t)
    assert np.allclose(entropy(rho[fan], p[fan], G), 1.0, rtol=1e-12)
    assert np.all(np.diff(p[fan]) < 0)
    r0, _, _ = s.sample(np.array([xl + 1e-12]), t, x0)
    r1, u1, _ = s.sample(np.array([x0 + s.tail_l * t - 1e-12]), t, x0)
    assert r0[0] == pytest.approx(1.0, rel=1e-9)
    assert r1[0] == pytest.approx(s.rho_star_l, rel=1e-9)
    assert u1[0] == pytest.approx(s.u_star, rel=1e-9)


def test_mirror_symmetry():
    a = exact(*TORO3, G)
    b = exact(1.0, 0.0, 0.01, 1.0, 0.0, 1000.0, G)
    assert b.p_star == pytest.approx(a.p_star, rel=1e-12)
    assert b.u_star == pytest.approx(-a.u_star, rel=1e-12)
    x = np.linspace(-1.0, 1.0, 101)
    ra, ua, pa = a.sample(x, 0.01)
    rb, ub, pb = b.sample(-x, 0.01)
    m = np.abs(x - a.u_star * 0.01) > 1e-6  # skip the contact itself
    assert np.allclose(ra[m], rb[m]) and np.allclose(ua[m], -ub[m]) and np.allclose(pa[m], pb[m])


def test_vacuum_raises():
    with pytest.raises(VacuumError):
        solve_star(1.0, -10.0, 0.4, 1.0, 10.0, 0.4, G)
