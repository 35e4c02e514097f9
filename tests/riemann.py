"""Exact Riemann solver for the 1D Euler equations of an ideal gas.

Independent reference implementation following E. F. Toro, "Riemann Solvers
and Numerical Methods for Fluid Dynamics", 3rd ed., chapter 4.  Plain numpy,
no dependence on the code under test.

Usage
-----
>>> sol = exact(1.0, 0.0, 1.0, 0.125, 0.0, 0.1, 1.4)     # Sod
>>> rho, u, p = sol.sample(x, t=0.2, x0=0.5)
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["solve_star", "RiemannSolution", "exact", "entropy", "VacuumError"]

_TOL = 1e-12
_MAX_ITER = 100


class VacuumError(ValueError):
    """Raised when the initial data generate a vacuum (pressure positivity
    condition (Toro eq. 4.82) violated)."""


def entropy(rho, p, gamma):
    """Entropic function A = p / rho**gamma."""
    return p / np.asarray(rho, dtype=float) ** gamma


def _sound_speed(rho, p, gamma):
    return math.sqrt(gamma * p / rho)


def _check_state(rho, p, side):
    if not (np.isfinite(rho) and np.isfinite(p)) or rho <= 0.0 or p <= 0.0:
        raise ValueError(f"{side} state must have rho > 0 and p > 0 (got rho={rho}, p={p})")


def _f_and_df(p, rho_k, p_k, c_k, gamma):
    """Toro eqs. (4.6)-(4.7) and their derivatives (4.37)."""
    if p > p_k:  # shock
        a_k = 2.0 / ((gamma + 1.0) * rho_k)
        b_k = (gamma - 1.0) / (gamma + 1.0) * p_k
        q = math.sqrt(a_k / (p + b_k))
        f = (p - p_k) * q
        df = q * (1.0 - 0.5 * (p - p_k) / (b_k + p))
    else:  # rarefaction
        pr = p / p_k
        f = 2.0 * c_k / (gamma - 1.0) * (pr ** ((gamma - 1.0) / (2.0 * gamma)) - 1.0)
        df = 1.0 / (rho_k * c_k) * pr ** (-(gamma + 1.0) / (2.0 * gamma))
    return f, df


def _guess_pressure(rho_l, u_l, p_l, c_l, rho_r, u_r, p_r, c_r, gamma):
    """Adaptive initial guess (Toro sec. 9.5.1 / subroutine GUESSP):
    PVRS when it is safe, two-rarefaction (TRRS) when p_pv is below both
    data pressures, two-shock (TSRS) otherwise."""
    q_user = 2.0
    du = u_r - u_l
    cup = 0.25 * (rho_l + rho_r) * (c_l + c_r)
    ppv = max(0.0, 0.5 * (p_l + p_r) - 0.5 * du * cup)
    pmin, pmax = min(p_l, p_r), max(p_l, p_r)
    if pmax / pmin <= q_user and pmin <= ppv <= pmax:
        pm = ppv
    elif ppv < pmin:
        z = (gamma - 1.0) / (2.0 * gamma)
        ptl = (c_l + c_r - 0.5 * (gamma - 1.0) * du) / (c_l / p_l ** z + c_r / p_r ** z)
        pm = ptl ** (1.0 / z)
    else:
        g_l = math.sqrt((2.0 / ((gamma + 1.0) * rho_l))
                        / ((gamma - 1.0) / (gamma + 1.0) * p_l + ppv))
        g_r = math.sqrt((2.0 / ((gamma + 1.0) * rho_r))
                        / ((gamma - 1.0) / (gamma + 1.0) * p_r + ppv))
        pm = (g_l * p_l + g_r * p_r - du) / (g_l + g_r)
    return max(pm, _TOL * pmin)


def solve_star(rho_l, u_l, p_l, rho_r, u_r, p_r, gamma) -> tuple[float, float]:
    """Return (p_star, u_star) of the star region (Newton iteration, Toro 4.3).

    Raises VacuumError if the data generate vacuum.
    """
    rho_l, u_l, p_l, rho_r, u_r, p_r, gamma = map(
        float, (rho_l, u_l, p_l, rho_r, u_r, p_r, gamma))
    _check_state(rho_l, p_l, "left")
    _check_state(rho_r, p_r, "right")
    if not gamma > 1.0:
        raise ValueError(f"gamma must be > 1 (got {gamma})")
    c_l = _sound_speed(rho_l, p_l, gamma)
    c_r = _sound_speed(rho_r, p_r, gamma)
    du = u_r - u_l
    # pressure positivity condition (Toro eq. 4.82)
    if 2.0 * (c_l + c_r) / (gamma - 1.0) <= du:
        raise VacuumError(
            "vacuum generated: (du)_crit = 2(c_L+c_R)/(gamma-1) = "
            f"{2.0 * (c_l + c_r) / (gamma - 1.0)} <= u_R - u_L = {du}")

    p = _guess_pressure(rho_l, u_l, p_l, c_l, rho_r, u_r, p_r, c_r, gamma)
    converged = False
    for _ in range(_MAX_ITER):
        f_l, df_l = _f_and_df(p, rho_l, p_l, c_l, gamma)
        f_r, df_r = _f_and_df(p, rho_r, p_r, c_r, gamma)
        p_new = p - (f_l + f_r + du) / (df_l + df_r)
        if p_new <= 0.0:
            # f is monotone and concave; a negative Newton step cannot happen
            # for non-vacuum data in exact arithmetic -- guard anyway.
            p_new = 0.5 * p
        change = 2.0 * abs(p_new - p) / (p_new + p)
        p = p_new
        if change < _TOL:
            converged = True
            break
    if not converged:
        raise RuntimeError(f"Newton iteration for p* did not converge (last p={p})")
    f_l, _ = _f_and_df(p, rho_l, p_l, c_l, gamma)
    f_r, _ = _f_and_df(p, rho_r, p_r, c_r, gamma)
    u = 0.5 * (u_l + u_r) + 0.5 * (f_r - f_l)
    return p, u


class RiemannSolution:
    """Complete wave structure of the exact solution.

    Attributes
    ----------
    p_star, u_star, rho_star_l, rho_star_r : float
    left_is_shock, right_is_shock : bool
    shock_speed_l, shock_speed_r : float or None
        Shock speeds (None if the corresponding wave is a rarefaction).
    head_l, tail_l : float
        Left rarefaction head/tail speeds; both equal the left shock speed if
        the left wave is a shock.
    head_r, tail_r : float
        Same for the right wave.
    mach_r : float or None
        (S_R - u_r)/c_r, Mach number of the right shock relative to the
        unshocked right state; None if the right wave is a rarefaction.
    mach_l : float or None
        (u_l - S_L)/c_l, analogous for the left shock.
    """

    def __init__(self, rho_l, u_l, p_l, rho_r, u_r, p_r, gamma):
        self.rho_l, self.u_l, self.p_l = float(rho_l), float(u_l), float(p_l)
        self.rho_r, self.u_r, self.p_r = float(rho_r), float(u_r), float(p_r)
        self.gamma = g = float(gamma)
        self.p_star, self.u_star = solve_star(rho_l, u_l, p_l, rho_r, u_r, p_r, g)
        ps, us = self.p_star, self.u_star
        self.c_l = c_l = _sound_speed(self.rho_l, self.p_l, g)
        self.c_r = c_r = _sound_speed(self.rho_r, self.p_r, g)
        gm = (g - 1.0) / (g + 1.0)

        # left wave
        pr = ps / self.p_l
        self.left_is_shock = ps > self.p_l
        if self.left_is_shock:
            self.rho_star_l = self.rho_l * (pr + gm) / (gm * pr + 1.0)
            s = self.u_l - c_l * math.sqrt((g + 1.0) / (2.0 * g) * pr + (g - 1.0) / (2.0 * g))
            self.shock_speed_l = s
            self.head_l = self.tail_l = s
            self.mach_l = (self.u_l - s) / c_l
        else:
            self.rho_star_l = self.rho_l * pr ** (1.0 / g)
            self.shock_speed_l = None
            self.mach_l = None
            cs = c_l * pr ** ((g - 1.0) / (2.0 * g))
            self.head_l = self.u_l - c_l
            self.tail_l = us - cs

        # right wave
        pr = ps / self.p_r
        self.right_is_shock = ps > self.p_r
        if self.right_is_shock:
            self.rho_star_r = self.rho_r * (pr + gm) / (gm * pr + 1.0)
            s = self.u_r + c_r * math.sqrt((g + 1.0) / (2.0 * g) * pr + (g - 1.0) / (2.0 * g))
            self.shock_speed_r = s
            self.head_r = self.tail_r = s
            self.mach_r = (s - self.u_r) / c_r
        else:
            self.rho_star_r = self.rho_r * pr ** (1.0 / g)
            self.shock_speed_r = None
            self.mach_r = None
            cs = c_r * pr ** ((g - 1.0) / (2.0 * g))
            self.head_r = self.u_r + c_r
            self.tail_r = us + cs

    def __repr__(self):
        return (f"RiemannSolution(p_star={self.p_star!r}, u_star={self.u_star!r}, "
                f"rho_star_l={self.rho_star_l!r}, rho_star_r={self.rho_star_r!r}, "
                f"left={'shock' if self.left_is_shock else 'rarefaction'}, "
                f"right={'shock' if self.right_is_shock else 'rarefaction'})")

    def sample(self, x, t, x0=0.0):
        """Return (rho, u, p) arrays at positions x at time t > 0 (interface at x0)."""
        if not t > 0.0:
            raise ValueError(f"t must be > 0 (got {t})")
        x = np.asarray(x, dtype=float)
        s = (x - x0) / t
        g = self.gamma
        shape = s.shape
        rho = np.empty(shape)
        u = np.empty(shape)
        p = np.empty(shape)

        left = s <= self.u_star  # left of the contact
        right = ~left

        # ---- left of contact
        if self.left_is_shock:
            m_l = left & (s <= self.shock_speed_l)
            m_sl = left & ~m_l
            m_fan = np.zeros(shape, dtype=bool)
        else:
            m_l = left & (s <= self.head_l)
            m_sl = left & (s > self.tail_l)
            m_fan = left & ~m_l & ~m_sl
        rho[m_l], u[m_l], p[m_l] = self.rho_l, self.u_l, self.p_l
        rho[m_sl], u[m_sl], p[m_sl] = self.rho_star_l, self.u_star, self.p_star
        if m_fan.any():
            sf = s[m_fan]
            base = 2.0 / (g + 1.0) + (g - 1.0) / ((g + 1.0) * self.c_l) * (self.u_l - sf)
            rho[m_fan] = self.rho_l * base ** (2.0 / (g - 1.0))
            u[m_fan] = 2.0 / (g + 1.0) * (self.c_l + 0.5 * (g - 1.0) * self.u_l + sf)
            p[m_fan] = self.p_l * base ** (2.0 * g / (g - 1.0))

        # ---- right of contact
        if self.right_is_shock:
            m_r = right & (s >= self.shock_speed_r)
            m_sr = right & ~m_r
            m_fan = np.zeros(shape, dtype=bool)
        else:
            m_r = right & (s >= self.head_r)
            m_sr = right & (s < self.tail_r)
            m_fan = right & ~m_r & ~m_sr
        rho[m_r], u[m_r], p[m_r] = self.rho_r, self.u_r, self.p_r
        rho[m_sr], u[m_sr], p[m_sr] = self.rho_star_r, self.u_star, self.p_star
        if m_fan.any():
            sf = s[m_fan]
            base = 2.0 / (g + 1.0) - (g - 1.0) / ((g + 1.0) * self.c_r) * (self.u_r - sf)
            rho[m_fan] = self.rho_r * base ** (2.0 / (g - 1.0))
            u[m_fan] = 2.0 / (g + 1.0) * (-self.c_r + 0.5 * (g - 1.0) * self.u_r + sf)
            p[m_fan] = self.p_r * base ** (2.0 * g / (g - 1.0))

        return rho, u, p

    def wave_extent(self, t, x0=0.0):
        """Positions (x_left, x_right) of the outermost left-going wave (left
        rarefaction head or left shock) and right-going wave (right shock or
        right rarefaction head) at time t."""
        return x0 + self.head_l * t, x0 + self.head_r * t


def exact(rho_l, u_l, p_l, rho_r, u_r, p_r, gamma) -> RiemannSolution:
    """Solve the Riemann problem exactly and return its RiemannSolution."""
    return RiemannSolution(rho_l, u_l, p_l, rho_r, u_r, p_r, gamma)
