"""Artificial viscosity: Monaghan (1997) signal-velocity form of SS06 eqs. 28-30 with the Balsara switch.

Physical (Navier-Stokes) viscosity, eqs. 21-27, joins this module with the physical-viscosity issue.
"""
from __future__ import annotations

import jax.numpy as jnp


def balsara(divv, curl, cs, h):
    """Balsara (1995) factor f_i = |div v| / (|div v| + |curl v| + 1e-4 c_i / h_i), in [0, 1]
    (the 1e-4 c/h floor as in GADGET-2; h here is the support radius)."""
    adiv = jnp.abs(divv)
    return adiv / (adiv + curl + 1e-4 * cs / h)


def monaghan_pi(w, c_i, c_j, rho_i, rho_j, alpha, f_ij):
    """Pi_ij of SS06 eq. 30 for approaching pairs (w_ij = v_ij . r_ij / |r_ij| < 0), else 0.

    Pi_ij = -alpha (c_i + c_j - 3 w_ij) w_ij / (2 rho_ij) x f_ij, rho_ij = (rho_i + rho_j)/2, f_ij the mean
    Balsara factor (1 when the switch is off).  Units: velocity^2 / density.  Returns (Pi_ij, v_sig_ij) with
    the signal velocity v_sig_ij = c_i + c_j - 3 min(w_ij, 0) (Monaghan 1997) used by the Courant criterion.
    """
    mu = jnp.minimum(w, 0.0)
    vsig = c_i + c_j - 3.0 * mu
    rho_ij = 0.5 * (rho_i + rho_j)
    pi = -alpha * vsig * mu / (2.0 * rho_ij) * f_ij
    return pi, vsig
