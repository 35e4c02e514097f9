"""Built-in initial-condition generators and their presets.

Each generator returns an ``InitialConditions`` (numpy arrays in code units, the box, periodicity) and a
``meta`` dict with the exact parameters realised (for analytic comparison).  ``PROBLEMS`` is the registry used
by the command line (``python -m jaxsph problems``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import kernels


@dataclass
class InitialConditions:
    """Particle data in code units; vectors are (N, D).  ``u`` is internal energy per unit mass."""

    pos: np.ndarray
    vel: np.ndarray
    mass: np.ndarray
    u: np.ndarray
    h: np.ndarray
    box: tuple
    periodic: bool
    boundary: np.ndarray | None = None
    ids: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def dimension(self) -> int:
        return self.pos.shape[1]


def lattice_h(spacing_volume: float, dim: int, neighbours_3d: float) -> float:
    """h of a particle occupying ``spacing_volume`` (= m / rho) for the configured neighbour number."""
    n_ngb = kernels.equivalent_neighbours(neighbours_3d, dim)
    return (n_ngb * spacing_volume / kernels.UNIT_BALL_VOLUME[dim]) ** (1.0 / dim)


def pressure_ratio_for_mach(mach: float, density_ratio: float, gamma: float) -> float:
    """P_L / P_R that drives a right-moving shock of Mach number ``mach`` into gas at rest, for rho_L/rho_R
    = ``density_ratio`` (left rarefaction + right shock; Rankine-Hugoniot and the isentropic fan relation)."""
    if mach <= 1.0:
        raise ValueError(f"mach must be > 1, got {mach}")
    p_r, rho_r = 1.0, 1.0
    rho_l = density_ratio * rho_r
    c_r = math.sqrt(gamma * p_r / rho_r)
    p_star = p_r * (2 * gamma * mach**2 - (gamma - 1)) / (gamma + 1)
    u_star = 2 * c_r / (gamma + 1) * (mach - 1 / mach)
    z = (gamma - 1) / (2 * gamma)

    def excess(log_pl):
        p_l = math.exp(log_pl)
        c_l = math.sqrt(gamma * p_l / rho_l)
        return 2 * c_l / (gamma - 1) * (1 - (p_star / p_l) ** z) - u_star

    lo, hi = math.log(p_star), math.log(p_star) + 60.0
    if excess(hi) < 0:
        raise ValueError(f"no rarefaction can drive a Mach {mach} shock at density ratio {density_ratio}")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) < 0 else (lo, mid)
    return math.exp(0.5 * (lo + hi)) / p_r


def _lattice(counts, spacings, origin):
    axes = [origin[k] + (np.arange(c) + 0.5) * s for k, (c, s) in enumerate(zip(counts, spacings))]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)


def sod(dimension: int = 3, resolution: int = 32, density_ratio: float = 8.0, pressure_ratio: float = 10.0,
        mach: float | None = None, rho_left: float = 1.0, p_left: float = 1.0, half_length: float = 1.0,
        width: float | None = None, gamma: float = 1.4, neighbours: float = 50.0,
        right_length: float | None = None) -> InitialConditions:
    """Shock tube in a periodic box elongated in x (SS06 sec. 4.3): equal-mass particles on lattices, gas at
    rest, the high-pressure state on [0, half_length), the low one on [half_length, half_length + right_length)
    (right_length defaults to half_length).  The low-density side holds two shocks (this tube's and the
    mirrored one's) and the high-density side two rarefactions: for Sod up to time t they stay apart while
    right_length > 3.5 t and half_length > 2.4 t.

    resolution: particles per unit length on the high-density (left) side; the right lattice is coarser by
    density_ratio^(1/D) (cross-section counts rounded, x spacing set for the exact density).  ``mach``, if
    given, overrides ``pressure_ratio`` with the ratio that drives a shock of that Mach number.  Because the
    box is periodic, a second (mirrored) tube starts at x = 0; ``meta['x0']`` is the main interface.
    ``width``: side of the cross-section in 2/3 D (default: 24 left spacings, enough for a cell list).
    """
    if dimension not in (1, 2, 3):
        raise ValueError(f"dimension must be 1, 2 or 3, got {dimension}")
    if mach is not None:
        pressure_ratio = pressure_ratio_for_mach(mach, density_ratio, gamma)
    dx_l = 1.0 / resolution
    rho_r = rho_left / density_ratio
    p_r = p_left / pressure_ratio
    if width is None:
        width = 24 * dx_l
    nperp_l = max(1, int(round(width / dx_l)))
    width = nperp_l * dx_l
    mass = rho_left * dx_l**dimension
    # right lattice: cross-section count from the nominal spacing, x spacing for the exact density
    dx_r_nominal = dx_l * density_ratio ** (1.0 / dimension)
    nperp_r = max(1, int(round(width / dx_r_nominal)))
    dy_r = width / nperp_r
    dx_r = mass / (rho_r * dy_r ** (dimension - 1))
    nx_l = int(round(half_length / dx_l))
    right_length = half_length if right_length is None else right_length
    nx_r = int(round(right_length / dx_r))
    dx_r = right_length / nx_r
    rho_r = mass / (dx_r * dy_r ** (dimension - 1))  # realised density
    left = _lattice([nx_l] + [nperp_l] * (dimension - 1), [dx_l] + [dx_l] * (dimension - 1),
                    [0.0] * dimension)
    right = _lattice([nx_r] + [nperp_r] * (dimension - 1), [dx_r] + [dy_r] * (dimension - 1),
                     [half_length] + [0.0] * (dimension - 1))
    pos = np.concatenate([left, right])
    n_l = left.shape[0]
    n = pos.shape[0]
    is_left = np.arange(n) < n_l
    rho = np.where(is_left, rho_left, rho_r)
    p = np.where(is_left, p_left, p_r)
    u = p / ((gamma - 1.0) * rho)
    h = np.where(is_left, lattice_h(mass / rho_left, dimension, neighbours),
                 lattice_h(mass / rho_r, dimension, neighbours))
    box = (half_length + right_length,) + (width,) * (dimension - 1)
    meta = dict(problem="sod", rho_l=rho_left, p_l=p_left, rho_r=rho_r, p_r=p_r, gamma=gamma,
                x0=half_length, half_length=half_length, resolution=resolution, mass=mass)
    return InitialConditions(pos=pos, vel=np.zeros_like(pos), mass=np.full(n, mass), u=u, h=h, box=box,
                             periodic=True, ids=np.arange(n, dtype=np.int64), meta=meta)


def uniform_lattice(dimension: int = 3, n_side: int = 16, box_side: float = 1.0, rho: float = 1.0,
                    pressure: float = 1.0, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
                    jitter: float = 0.0, seed: int = 0, velocity_amplitude: float = 0.0) -> InitialConditions:
    """Uniform periodic cubic lattice (optionally jittered by ``jitter`` spacings and given random velocities
    of rms ``velocity_amplitude``): the gas-at-rest test and the throughput benchmark."""
    dx = box_side / n_side
    pos = _lattice([n_side] * dimension, [dx] * dimension, [0.0] * dimension)
    rng = np.random.default_rng(seed)
    if jitter:
        pos = np.mod(pos + rng.uniform(-0.5, 0.5, pos.shape) * jitter * dx, box_side)
    n = pos.shape[0]
    mass = rho * dx**dimension
    vel = rng.normal(size=pos.shape) * velocity_amplitude
    u = np.full(n, pressure / ((gamma - 1.0) * rho))
    h = np.full(n, lattice_h(dx**dimension, dimension, neighbours))
    return InitialConditions(pos=pos, vel=vel, mass=np.full(n, mass), u=u, h=h, box=(box_side,) * dimension,
                             periodic=True, ids=np.arange(n, dtype=np.int64),
                             meta=dict(problem="lattice", rho=rho, pressure=pressure))


@dataclass(frozen=True)
class Problem:
    """A built-in problem: generator, the paper section it reproduces, and its default configuration."""

    name: str
    section: str
    description: str
    generator: Callable[..., InitialConditions]
    defaults: dict


PROBLEMS = {
    "sod": Problem(
        "sod", "SS06 sec. 4.3 (Fig. 3, left)",
        "Sod shock tube, 3D periodic box elongated in x, artificial viscosity (Mach set by pressure ratio or mach)",
        sod,
        {"run": {"dimension": 3, "t_end": 0.6, "precision": "float32"},
         # h differs by 2 across the tube (8 in 1 D): jax-md's single cutoff would list ~20x the pairs on
         # the dense side, so the tube uses the per-particle-radius backend (same pair set, tested).
         "hydro": {"gamma": 1.4, "neighbour_backend": "cells"},
         "artificial_viscosity": {"alpha": 0.8, "balsara": False},
         # long enough in x that the mirrored tube's waves stay apart until t = 0.6 (see ``sod``)
         "initial_conditions": {"params": {"resolution": 24, "half_length": 1.6, "right_length": 2.2,
                                           "width": 0.625}},
         "output": {"times": [0.2, 0.4, 0.6]}},
    ),
    "lattice": Problem(
        "lattice", "-", "uniform gas at rest on a periodic lattice (a stability check)", uniform_lattice,
        {"run": {"dimension": 3, "t_end": 0.1}, "output": {"times": [0.1]},
         "initial_conditions": {"params": {"n_side": 16}}},
    ),
}
