"""SPH kernels.  The cubic spline of SS06 eq. 15 with h the *support radius* (W = 0 for r > h).

All functions are vectorised element-wise over ``r`` and ``h`` and are NaN-safe at r = 0.  Units: r and h
in code length units, W in 1/length^D, dW/dr in 1/length^(D+1).
"""
from __future__ import annotations

import enum
import functools
import math

import jax
import jax.numpy as jnp


class Kernel(enum.Enum):
    CUBIC_SPLINE = "cubic_spline"


#: Normalisation sigma_D of the cubic spline W = sigma_D / h^D w(r/h), h = support radius (SS06 eq. 15 for D=3;
#: the 1 and 2 D constants follow from int W dV = 1, Monaghan & Lattanzio 1985 rescaled to h = 2 h_ML).
CUBIC_NORM = {1: 4.0 / 3.0, 2: 40.0 / (7.0 * math.pi), 3: 8.0 / math.pi}

#: Volume of the unit ball in D dimensions (the "kernel volume" factor V_D h^D).
UNIT_BALL_VOLUME = {1: 2.0, 2: math.pi, 3: 4.0 * math.pi / 3.0}


# The kernel functions below have hand-written derivatives (``jax.custom_jvp``): differentiated automatically,
# the piecewise polynomials keep every intermediate product and branch mask as a reverse-mode residual (~10
# pair-sized arrays per kernel call, ~1/3 of the residuals of a whole step); with the analytic partials only
# the two partial derivatives are kept.  tests/test_kernels.py checks them against finite differences and
# against automatic differentiation of the plain polynomials (``spline``, ``_dw_over_q``).

def spline(q, xp=jnp):
    """Dimensionless spline w(q) of eq. 15 (W = sigma_D / h^D w(r / h)).  ``xp``: the array module, ``numpy``
    for host code (``density.host_smoothing_lengths``): the one polynomial serves both.  (Powers as products:
    what ``jnp``'s integer powers compile to, x^3 = x (x x), and ~5x faster than numpy's ``**``.)"""
    q2 = q * q
    inner = 1.0 - 6.0 * q2 + 6.0 * (q2 * q)
    t = 1.0 - q
    outer = 2.0 * (t * (t * t))
    return xp.where(q <= 0.5, inner, xp.where(q <= 1.0, outer, 0.0))


def _dw_over_q(q):
    """g(q) = w'(q)/q, finite at q = 0 (w'(q) = -12 q + 18 q^2 inside, -6 (1-q)^2 outside)."""
    q_safe = jnp.where(q > 0.5, q, 1.0)
    inner = -12.0 + 18.0 * q
    outer = -6.0 * (1.0 - q) ** 2 / q_safe
    return jnp.where(q <= 0.5, inner, jnp.where(q <= 1.0, outer, 0.0))


def _d_dw_over_q(q):
    """g'(q): 18 inside, 6 (1 - q^2) / q^2 outside."""
    q_safe = jnp.where(q > 0.5, q, 1.0)
    outer = 6.0 * (1.0 - q * q) / (q_safe * q_safe)
    return jnp.where(q <= 0.5, 18.0, jnp.where(q <= 1.0, outer, 0.0))


def _d2w(q):
    """w''(q): -12 + 36 q inside, 12 (1 - q) outside."""
    return jnp.where(q <= 0.5, -12.0 + 36.0 * q, jnp.where(q <= 1.0, 12.0 * (1.0 - q), 0.0))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def w(r, h, dim: int):
    """Kernel value W(r, h) (SS06 eq. 15 generalised to D dimensions)."""
    q = r / h
    return CUBIC_NORM[dim] / h**dim * spline(q)


@w.defjvp
def _w_jvp(dim, primals, tangents):
    r, h = primals
    dr, dh = tangents
    return w(r, h, dim), dw_dr(r, h, dim) * dr + dw_dh(r, h, dim) * dh


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def dw_dr_over_r(r, h, dim: int):
    """F(r, h) = (1/r) dW/dr, so that grad_i W(|x_i - x_j|, h) = F * (x_i - x_j).  F <= 0; finite at r = 0."""
    q = r / h
    return CUBIC_NORM[dim] / h ** (dim + 2) * _dw_over_q(q)


@dw_dr_over_r.defjvp
def _dw_dr_over_r_jvp(dim, primals, tangents):
    # F = sigma g(q) / h^(D+2):  dF/dr = sigma g'(q) / h^(D+3),  dF/dh = -sigma [(D+2) g + q g'] / h^(D+3)
    r, h = primals
    dr, dh = tangents
    q = r / h
    g, dg = _dw_over_q(q), _d_dw_over_q(q)
    c = CUBIC_NORM[dim] / h ** (dim + 3)
    return c * h * g, c * dg * dr - c * ((dim + 2) * g + q * dg) * dh


def dw_dr(r, h, dim: int):
    """dW/dr (<= 0)."""
    return r * dw_dr_over_r(r, h, dim)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def dw_dh(r, h, dim: int):
    """Partial derivative of W(r, h) with respect to h at fixed r: -(D W + r dW/dr) / h."""
    q = r / h
    wq = spline(q)
    qdw = q**2 * _dw_over_q(q)  # q w'(q)
    return -CUBIC_NORM[dim] / h ** (dim + 1) * (dim * wq + qdw)


@dw_dh.defjvp
def _dw_dh_jvp(dim, primals, tangents):
    # dW/dh = -sigma s(q) / h^(D+1), s = D w + q w', s' = (D+1) w' + q w'':
    # d/dr = -sigma s' / h^(D+2),  d/dh = sigma [(D+1) s + q s'] / h^(D+2)
    r, h = primals
    dr, dh = tangents
    q = r / h
    dw = q * _dw_over_q(q)
    s = dim * spline(q) + q * dw
    ds = (dim + 1) * dw + q * _d2w(q)
    c = CUBIC_NORM[dim] / h ** (dim + 2)
    return -c * h * s, -c * ds * dr + c * ((dim + 1) * s + q * ds) * dh


def equivalent_neighbours(neighbours_3d: float, dim: int) -> float:
    """Neighbour count in ``dim`` dimensions that gives the same h/particle-spacing as ``neighbours_3d`` in 3 D.

    N_3 = (4 pi / 3) (h/dx)^3 fixes h/dx; N_D = V_D (h/dx)^D.  For N_3 = 50: h = 2.285 dx, N_1 = 4.57, N_2 = 16.4.
    """
    ratio = (neighbours_3d / UNIT_BALL_VOLUME[3]) ** (1.0 / 3.0)
    return UNIT_BALL_VOLUME[dim] * ratio**dim
