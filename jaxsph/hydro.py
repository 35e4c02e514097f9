"""Composition of the hydrodynamical accelerations and entropy sources (one pair pass).

    dv_i/dt = -sum_j m_j [ f_i P_i/rho_i^2 grad_i W_ij(h_i) + f_j P_j/rho_j^2 grad_i W_ij(h_j)
                           + Pi_ij grad_i Wbar_ij ]                 (Springel 2005 eq. 7 + SS06 eq. 28)
    dA_i/dt = (gamma-1)/(2 rho_i^(gamma-1)) sum_j m_j Pi_ij v_ij . grad_i Wbar_ij           (SS06 eq. 29)

f_i is the grad-h factor ``omega`` (Springel 2005 eq. 8), Wbar_ij the mean of W_ij(h_i) and W_ij(h_j).
Each pair contributes -m_j G dx_ij to i and +m_i G dx_ij to j, so total momentum is conserved exactly.
Boundary particles (``State.boundary``) feel no force and gain no entropy; they still exert forces.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import eos, kernels, viscosity
from .density import DensityResult
from .pairwise import PairGeometry, gather, scatter, scatter_max
from .state import Config, Params


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Forces:
    """accel (N, D) [length/time^2], entropy_rate (N,) [A/time], vsig (N,) max signal velocity [length/time]."""

    accel: jax.Array
    entropy_rate: jax.Array
    vsig: jax.Array


def forces(config: Config, geom: PairGeometry, vel, mass, entropy, h, dens: DensityResult, params: Params,
           boundary) -> Forces:
    dim = config.dimension
    gamma = config.hydro.gamma
    n = h.shape[0]
    rho = dens.rho
    pressure = eos.pressure(entropy, rho, gamma)
    cs = eos.sound_speed(entropy, rho, gamma)
    q = dens.omega * pressure / rho**2

    with jax.named_scope("pressure"):
        h_i, h_j = gather(geom, h)
        f_i = kernels.dw_dr_over_r(geom.r, h_i, dim)
        f_j = kernels.dw_dr_over_r(geom.r, h_j, dim)
        f_bar = 0.5 * (f_i + f_j)
        q_i, q_j = gather(geom, q)
        g = q_i * f_i + q_j * f_j

    with jax.named_scope("artificial_viscosity"):
        v_i, v_j = gather(geom, vel)
        s = jnp.sum((v_i - v_j) * geom.dx, axis=-1)  # v_ij . dx_ij
        w = s / geom.r
        c_i, c_j = gather(geom, cs)
        rho_i, rho_j = gather(geom, rho)
        if config.balsara:
            fb = viscosity.balsara(dens.divv, dens.curl, cs, h)
            fb_i, fb_j = gather(geom, fb)
            f_ij = 0.5 * (fb_i + fb_j)
        else:
            f_ij = 1.0
        pi, vsig_ij = viscosity.monaghan_pi(w, c_i, c_j, rho_i, rho_j, params.alpha, f_ij)
        g = g + pi * f_bar

    m_i, m_j = gather(geom, mass)
    accel = scatter(geom, n, -(m_j * g)[:, None] * geom.dx, (m_i * g)[:, None] * geom.dx)
    e = pi * f_bar * s  # >= 0
    entropy_rate = 0.5 * (gamma - 1.0) / rho ** (gamma - 1.0) * scatter(geom, n, m_j * e, m_i * e)
    vsig = scatter_max(geom, n, vsig_ij, vsig_ij, 2.0 * cs)
    fluid = ~boundary
    accel = jnp.where(fluid[:, None], accel, 0.0)
    entropy_rate = jnp.where(fluid, entropy_rate, 0.0)
    return Forces(accel=accel, entropy_rate=entropy_rate, vsig=vsig)
