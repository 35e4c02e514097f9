"""Analytic viscous flows used as calibration targets (differentiable, jnp; code units).

Each is the exact solution of the incompressible, uniform-density momentum equation
dv_x/dt = nu d^2 v_x / dy^2 (+ g), nu = eta / rho, for a fluid that starts at rest (channel flows) or in a
sine profile (shear wave):

- ``couette_startup``: walls at y_b and y_t suddenly moving at u_1 and u_2 (SS06 sec. 4.1).  With s = y - y_b,
  H = y_t - y_b, the stationary profile of SS06 eq. 32 plus the decaying Fourier series
  v = u_1 + (u_2 - u_1) s / H - sum_n (2 / (n pi)) (u_1 - (-1)^n u_2) sin(n pi s / H) exp(-n^2 pi^2 nu t / H^2).
- ``poiseuille_startup``: walls at rest, constant acceleration g along x from t = 0 (SS06 sec. 4.2); the
  stationary parabola g s (H - s) / (2 nu) (SS06 eq. 34) minus
  sum_{n odd} (4 g H^2 / (nu n^3 pi^3)) sin(n pi s / H) exp(-n^2 pi^2 nu t / H^2).
- ``shear_wave``: v_x = U sin(k y) exp(-nu k^2 t).

Velocities in [length / time], y in [length], t in [time], nu in [length^2 / time].  The series are summed to
``n_terms`` terms; at t > 0 the truncation error is below exp(-n_terms^2 pi^2 nu t / H^2) / n_terms.
"""
from __future__ import annotations

import jax.numpy as jnp


def _modes(n_terms: int, dtype):
    return jnp.arange(1, n_terms + 1, dtype=dtype)


def couette_startup(y, t, nu, y_bottom, y_top, u1, u2, n_terms: int = 256):
    """v_x(y, t) of impulsively started Couette flow between y_bottom (speed u1) and y_top (speed u2)."""
    y = jnp.asarray(y)
    n = _modes(n_terms, y.dtype)
    height = y_top - y_bottom
    s = jnp.clip(y - y_bottom, 0.0, height)[..., None]
    sign = jnp.where(n % 2 == 0, 1.0, -1.0)
    coef = 2.0 / (n * jnp.pi) * (u1 - sign * u2)
    decay = jnp.exp(-(n * jnp.pi / height) ** 2 * nu * t)
    series = jnp.sum(coef * jnp.sin(n * jnp.pi * s / height) * decay, axis=-1)
    return u1 + (u2 - u1) * s[..., 0] / height - series


def poiseuille_startup(y, t, nu, g, y_bottom, y_top, n_terms: int = 256):
    """v_x(y, t) of channel flow between walls at rest at y_bottom and y_top driven by acceleration g from
    rest at t = 0."""
    y = jnp.asarray(y)
    n = _modes(n_terms, y.dtype)
    height = y_top - y_bottom
    s = jnp.clip(y - y_bottom, 0.0, height)[..., None]
    odd = (n % 2 == 1).astype(y.dtype)
    coef = odd * 4.0 * g * height**2 / (nu * (n * jnp.pi) ** 3)
    decay = jnp.exp(-(n * jnp.pi / height) ** 2 * nu * t)
    series = jnp.sum(coef * jnp.sin(n * jnp.pi * s / height) * decay, axis=-1)
    steady = g * s[..., 0] * (height - s[..., 0]) / (2.0 * nu)
    return steady - series


def shear_wave(y, t, nu, k, amplitude):
    """v_x(y, t) = U sin(k y) exp(-nu k^2 t)."""
    return amplitude * jnp.sin(k * jnp.asarray(y)) * jnp.exp(-nu * k**2 * t)
