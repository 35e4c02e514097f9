"""Ideal gas in entropy form (Springel & Hernquist 2002): P = A rho^gamma.

Units: code units throughout; u is energy per unit mass, A has units of P / rho^gamma.
"""
from __future__ import annotations

import jax.numpy as jnp


def pressure(entropy, rho, gamma):
    """P = A rho^gamma."""
    return entropy * rho**gamma


def sound_speed(entropy, rho, gamma):
    """c = sqrt(gamma P / rho) = sqrt(gamma A rho^(gamma-1))."""
    return jnp.sqrt(gamma * entropy * rho ** (gamma - 1.0))


def entropy_from_u(u, rho, gamma):
    """A = (gamma - 1) u / rho^(gamma-1)."""
    return (gamma - 1.0) * u / rho ** (gamma - 1.0)


def u_from_entropy(entropy, rho, gamma):
    """u = A rho^(gamma-1) / (gamma - 1)."""
    return entropy * rho ** (gamma - 1.0) / (gamma - 1.0)
