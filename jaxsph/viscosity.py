"""Viscosity: artificial (Monaghan 1997 form of SS06 eqs. 28-30 with the Balsara switch) and physical
(Navier-Stokes shear and bulk viscosity, SS06 eqs. 20-27) with its coefficient models.

Physical viscosity, per particle i (sigma the traceless 3 x 3 rate of strain of ``gradients.strain_rate``,
sigma^2 = sigma_ab sigma_ab, w = P/rho the specific "temperature" A rho^(gamma-1)):

* stress        T_i = eta_i sigma_i + zeta_i delta (div v)_i                                   (SS06 eq. 20)
* acceleration  dv_i/dt = sum_j m_j [T_i / rho_i^2 grad_i W_ij(h_i) + T_j / rho_j^2 grad_i W_ij(h_j)]
                                                                                     (SS06 eqs. 21-23)
* entropy       dA_i/dt = (gamma-1)/rho_i^(gamma-1) [eta_i sigma_i^2 / (2 rho_i) + zeta_i (div v)_i^2 / rho_i]
                                                                                     (SS06 eqs. 25-26)
* coefficients  constant: eta_i = eta, zeta_i = zeta.
                braginskii: eta_i = f 0.406 m_i^(1/2) (k_B T_i)^(5/2) / ((Z e)^4 ln Lambda)    (SS06 eq. 12)
                with k_B T = mu m_p w, and zeta_i = zeta; with saturation (SS06 secs. 2.3.2, 3)
                    eta_i  <- eta_i  / sqrt(1 + (lambda_i |sigma_i| / c_i)^2),   |sigma| = sqrt(sigma^2 / 2)
                    zeta_i <- zeta_i / sqrt(1 + (lambda_i |div v_i| / c_i)^2)
                where lambda_i = (k_B T)^2 / (4 pi (Z e)^4 n_i ln Lambda), n_i = rho / m_i (SS06 eq. 10,
                coefficient 1/(4 pi) as printed there) and c_i = sqrt(gamma w) the sound speed.  Writing
                l_v = c / |sigma| (eq. 13), the factor is 1 - O((lambda/l_v)^2) where l_v >> lambda and the
                stress tends to eta c / lambda (the saturated rate of strain c_s/lambda_i) where l_v << lambda;
                it is smooth in all its inputs.
* time step     dt <= alpha A / |dA/dt|_visc                                                    (SS06 eq. 27)
                and dt <= C rho h^2 / (4/3 eta + zeta), the explicit-diffusion bound: on a lattice the SPH
                viscous operator's largest rate is ~4.7 (4/3 eta + zeta) / (rho h^2) (h the support
                radius), so C = 0.1 keeps dt x rate <= 0.5.  Eq. 27 limits the heating, not this stability.

The discrete scheme conserves momentum exactly (antisymmetric pair terms) and energy exactly in the time-
continuous limit: sum_i m_i v_i . dv_i/dt = -sum_i m_i/rho_i T_i : grad v_i = -sum_i m_i du_i/dt.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from .state import Params, ViscosityConfig, ViscosityModel

#: numerical coefficient of the Braginskii (1958) shear viscosity, SS06 eq. 12
BRAGINSKII_COEFFICIENT = 0.406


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


def braginskii_constants(units: dict, mean_molecular_weight: float, coulomb_log: float, ion_charge: float = 1.0,
                         ion_mass: float = 1.0) -> dict:
    """Code-unit constants of SS06 eqs. 10 and 12 for a unit system (host side, astropy constants, once).

    units: UnitLength_in_cm, UnitMass_in_g, UnitVelocity_in_cm_per_s (``io.units_cgs``); ion_mass in m_p.
    Returns eta_per_w52 (eta = f eta_per_w52 w^(5/2)), mfp_per_w2 (lambda_i = mfp_per_w2 w^2 / rho) and
    kelvin_per_w (T = kelvin_per_w w), with w = P / rho in code units (velocity^2).
    """
    from astropy import constants as c

    ul, um, uv = units["UnitLength_in_cm"], units["UnitMass_in_g"], units["UnitVelocity_in_cm_per_s"]
    m_p = c.m_p.cgs.value
    e4 = (ion_charge * c.e.esu.value) ** 4
    m_i = ion_mass * m_p
    kt_per_w = mean_molecular_weight * m_p * uv**2  # erg per code w
    # eta [g/(cm s)] = 0.406 m_i^1/2 (kT)^5/2 / ((Ze)^4 lnL); code viscosity unit = UM UV / UL^2
    eta = BRAGINSKII_COEFFICIENT * math.sqrt(m_i) * kt_per_w**2.5 / (e4 * coulomb_log) / (um * uv / ul**2)
    # lambda [cm] = (kT)^2 m_i / (4 pi (Ze)^4 rho lnL), rho = rho_code UM / UL^3, lambda_code = lambda / UL
    mfp = kt_per_w**2 * m_i / (4.0 * math.pi * e4 * coulomb_log) * ul**3 / um / ul
    return dict(eta_per_w52=eta, mfp_per_w2=mfp, kelvin_per_w=kt_per_w / c.k_B.cgs.value)


def coefficients(vcfg: ViscosityConfig, params: Params, entropy, rho, gamma: float, sigma, divv):
    """(eta_i, zeta_i), (N,) each [mass / (length time)], for the configured model (module docstring)."""
    if vcfg.model is ViscosityModel.CONSTANT:
        eta = jnp.broadcast_to(jnp.asarray(params.eta, rho.dtype), rho.shape)
        zeta = jnp.broadcast_to(jnp.asarray(params.zeta, rho.dtype), rho.shape)
        return eta, zeta
    if vcfg.model is not ViscosityModel.BRAGINSKII:
        raise ValueError(f"no viscosity coefficients for model {vcfg.model}")
    w = entropy * rho ** (gamma - 1.0)  # P / rho
    eta = params.suppression * vcfg.braginskii_eta * w**2.5
    zeta = jnp.broadcast_to(jnp.asarray(params.zeta, rho.dtype), rho.shape)
    if vcfg.saturation:
        mfp = vcfg.mfp_coefficient * w * w / rho
        c2 = gamma * w
        s2 = 0.5 * jnp.sum(sigma * sigma, axis=(-2, -1))  # |sigma|^2
        eta = eta / jnp.sqrt(1.0 + mfp * mfp * s2 / c2)
        zeta = zeta / jnp.sqrt(1.0 + mfp * mfp * divv * divv / c2)
    return eta, zeta


def stress(sigma, divv, eta, zeta):
    """Viscous stress T = eta sigma + zeta delta div v (SS06 eq. 20), (N, 3, 3)."""
    eye = jnp.eye(3, dtype=sigma.dtype)
    return eta[:, None, None] * sigma + (zeta * divv)[:, None, None] * eye


def entropy_rate(sigma, divv, eta, zeta, rho, gamma: float):
    """dA/dt from shear (SS06 eq. 25) and bulk (eq. 26) viscosity, (N,) >= 0."""
    s2 = jnp.sum(sigma * sigma, axis=(-2, -1))
    return (gamma - 1.0) / rho ** (gamma - 1.0) * (0.5 * eta * s2 + zeta * divv * divv) / rho


def timestep(vcfg: ViscosityConfig, entropy, entropy_rate_visc, rho, h, eta, zeta, diffusion_scale: float = 1.0):
    """Per-particle viscous time step: min(alpha A / |dA/dt|_visc (SS06 eq. 27), C rho h^2 / (4/3 eta + zeta))
    (the diffusion bound of the module docstring, times ``diffusion_scale``: extrapolated walls make the
    operator stiffer, ``walls.DIFFUSION_SCALE``); inf where viscosity does not act."""
    rate = jnp.abs(entropy_rate_visc)
    heating = rate > 0
    dt27 = jnp.where(heating, vcfg.timestep_alpha * entropy / jnp.where(heating, rate, 1.0), jnp.inf)
    nu = 4.0 / 3.0 * eta + zeta
    diffusing = nu > 0
    c = diffusion_scale * vcfg.diffusion_courant
    dt_diff = jnp.where(diffusing, c * rho * h * h / jnp.where(diffusing, nu, 1.0), jnp.inf)
    return jnp.minimum(dt27, dt_diff)
