"""Cubic spline of SS06 eq. 15 (h = support radius), float64."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import kernels


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_normalisation(dim):
    """int W dV = 1: radial quadrature (scipy's adaptive quad, split at the branch point q = 1/2) with the
    D-sphere surface 2, 2 pi r, 4 pi r^2."""
    from scipy.integrate import quad

    h = 0.7
    surface = {1: lambda r: 2.0, 2: lambda r: 2 * math.pi * r, 3: lambda r: 4 * math.pi * r**2}[dim]
    total, err = quad(lambda r: float(kernels.w(r, h, dim)) * surface(r), 0.0, h, points=[0.5 * h],
                      epsabs=1e-13, epsrel=1e-13)
    assert total == pytest.approx(1.0, abs=1e-12)


def test_normalisation_constants_are_monaghans():
    """sigma_D = 4/3, 40/(7 pi), 8/pi (h = support radius; SS06 eq. 15 for D = 3) are Monaghan's M4 constants
    2/3, 10/(7 pi), 1/pi for h_M = h/2 (Monaghan & Lattanzio 1985; Monaghan 1992 eq. 2.6), times 2^D."""
    assert kernels.CUBIC_NORM[1] == pytest.approx(1.3333333333333333, rel=1e-15)
    assert kernels.CUBIC_NORM[2] == pytest.approx(1.8189136353359467, rel=1e-15)
    assert kernels.CUBIC_NORM[3] == pytest.approx(2.5464790894703255, rel=1e-15)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_equals_monaghans_m4_kernel(dim):
    """W(r, h) is Monaghan's M4 spline in its own parametrisation (smoothing length h_M = h/2, support 2 h_M):
    sigma_M / h_M^D (1 - 3/2 q^2 + 3/4 q^3) for q = r/h_M <= 1, sigma_M / h_M^D (2 - q)^3 / 4 for 1 <= q <= 2."""
    sigma_m = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[dim]
    h = 1.3
    h_m = 0.5 * h
    r = np.linspace(0.0, 1.1 * h, 301)
    q = r / h_m
    m4 = sigma_m / h_m**dim * np.where(q <= 1.0, 1 - 1.5 * q**2 + 0.75 * q**3,
                                       np.where(q <= 2.0, 0.25 * (2.0 - q) ** 3, 0.0))
    np.testing.assert_allclose(np.asarray(kernels.w(jnp.asarray(r), h, dim)), m4, rtol=1e-13, atol=1e-15)


def test_values_by_hand():
    """3-D, h = 1: W(1/4) = 8/pi (1 - 6/16 + 6/64) = 23/(4 pi), W(3/4) = 8/pi 2 (1/4)^3 = 1/(4 pi);
    dW/dr(1/4) = 8/pi (-12/4 + 18/16) = -15/pi, dW/dr(3/4) = 8/pi (-6/16) = -3/pi;
    dW/dh(1/4) = -(3 W + r dW/dr) = -(69/(4 pi) - 15/(4 pi)) = -27/(2 pi)."""
    assert float(kernels.w(0.25, 1.0, 3)) == pytest.approx(1.8302818455567964, rel=1e-14)
    assert float(kernels.w(0.75, 1.0, 3)) == pytest.approx(0.07957747154594767, rel=1e-14)
    assert float(kernels.dw_dr(0.25, 1.0, 3)) == pytest.approx(-4.7746482927568605, rel=1e-14)
    assert float(kernels.dw_dr(0.75, 1.0, 3)) == pytest.approx(-0.954929658551372, rel=1e-14)
    assert float(kernels.dw_dh(0.25, 1.0, 3)) == pytest.approx(-4.297183463481174, rel=1e-14)


def test_eq15_values():
    """W(0) = 8/(pi h^3), continuity at q = 1/2 (both branches give 1/2 * 8/(pi h^3) ... = 2(1/2)^3), zero at h."""
    h = 2.0
    assert float(kernels.w(0.0, h, 3)) == pytest.approx(8 / (math.pi * h**3))
    assert float(kernels.w(0.5 * h, h, 3)) == pytest.approx(8 / (math.pi * h**3) * 0.25)
    assert float(kernels.w(h, h, 3)) == 0.0 and float(kernels.w(1.5 * h, h, 3)) == 0.0


def _w_reference(r, h, dim):
    """SS06 eq. 15 written out again here (plain jnp, differentiated automatically)."""
    q = r / h
    w = jnp.where(q <= 0.5, 1 - 6 * q**2 + 6 * q**3, jnp.where(q <= 1.0, 2 * (1 - q) ** 3, 0.0))
    return kernels.CUBIC_NORM[dim] / h**dim * w


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_gradients_match_autodiff(dim):
    """The kernel's derivatives (dW/dr, dW/dh, F = dW/dr / r) and the hand-written derivatives of those
    (``jax.custom_jvp``: d/dr and d/dh of W, F and dW/dh) against automatic differentiation of eq. 15 written
    out independently, away from r = 0 and the branch points q = 1/2, 1."""
    h = 0.9
    r = jnp.linspace(0.01, 1.2 * h, 97)
    r = r[(jnp.abs(r / h - 0.5) > 1e-6) & (jnp.abs(r / h - 1.0) > 1e-6)]
    ref_dr = jax.grad(_w_reference, 0)
    ref_dh = jax.grad(_w_reference, 1)
    ref = {"w": _w_reference, "F": lambda rr, hh, d: ref_dr(rr, hh, d) / rr, "dw_dh": ref_dh}
    ours = {"w": kernels.w, "F": kernels.dw_dr_over_r, "dw_dh": kernels.dw_dh}
    per = lambda f, argnum: jax.vmap(jax.grad(f, argnum), (0, None, None))(r, h, dim)
    np.testing.assert_allclose(kernels.dw_dr(r, h, dim), per(_w_reference, 0), rtol=1e-10, atol=1e-12)
    for name in ours:
        np.testing.assert_allclose(jax.vmap(ours[name], (0, None, None))(r, h, dim),
                                   jax.vmap(ref[name], (0, None, None))(r, h, dim), rtol=1e-10, atol=1e-12)
        for argnum in (0, 1):
            np.testing.assert_allclose(per(ours[name], argnum), per(ref[name], argnum), rtol=1e-9, atol=1e-9,
                                       err_msg=f"d {name} / d {'rh'[argnum]}")
    # gradient vector F dx agrees with autodiff of W(|x|) in D dimensions
    x = jnp.array([0.3, -0.2, 0.1][:dim])
    g = jax.grad(lambda xx: _w_reference(jnp.sqrt(jnp.sum(xx**2)), h, dim))(x)
    np.testing.assert_allclose(kernels.dw_dr_over_r(jnp.linalg.norm(x), h, dim) * x, g, rtol=1e-10)


def test_nan_safe_at_zero():
    f = kernels.dw_dr_over_r(jnp.zeros(3), 1.0, 3)
    assert np.all(np.isfinite(f))
    g = jax.grad(lambda r: kernels.dw_dr_over_r(r, 1.0, 3))(0.0)
    assert np.isfinite(g)


def test_equivalent_neighbours():
    """N_3 = 50 fixes h / dx = (3 * 50 / (4 pi))^(1/3) = 2.2853907; the same h / dx holds N_1 = 2 (h/dx) =
    4.5707815 and N_2 = pi (h/dx)^2 = 16.408573 neighbours (the numbers of the function's docstring)."""
    assert kernels.equivalent_neighbours(50, 3) == pytest.approx(50.0, rel=1e-14)
    assert kernels.equivalent_neighbours(50, 1) == pytest.approx(4.570781497340832, rel=1e-12)
    assert kernels.equivalent_neighbours(50, 2) == pytest.approx(16.408572591718315, rel=1e-12)
