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
    """int W dV = 1 (radial quadrature with the D-sphere surface 2, 2 pi r, 4 pi r^2)."""
    h = 0.7
    r = np.linspace(0.0, h, 200001)
    wv = np.asarray(kernels.w(jnp.asarray(r), h, dim))
    surface = {1: 2.0 * np.ones_like(r), 2: 2 * math.pi * r, 3: 4 * math.pi * r**2}[dim]
    assert np.trapezoid(wv * surface, r) == pytest.approx(1.0, abs=1e-8)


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
    assert kernels.equivalent_neighbours(50, 3) == pytest.approx(50)
    ratio = (50 / (4 * math.pi / 3)) ** (1 / 3)
    assert kernels.equivalent_neighbours(50, 1) == pytest.approx(2 * ratio)
    assert kernels.equivalent_neighbours(50, 2) == pytest.approx(math.pi * ratio**2)
