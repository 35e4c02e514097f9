"""Initial conditions as host data: the ``InitialConditions`` that the problem generators (``problems``) and
the IC-file reader (``io.read_initial_conditions``) return and ``integrate.initial_state_from_ic`` turns into a
``State``.  numpy only: importing this module imports no jax.

A ``RunSpec`` (``config.load``) builds the initial conditions it names with ``RunSpec.initial_conditions()``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class InitialConditions:
    """Particle data in code units; vectors are (N, D).  ``u`` is internal energy per unit mass.  Optional
    collisionless dark matter: dm_pos, dm_vel (M, D), dm_mass, dm_ids (M,); N may then be 0.

    ``entropy`` (optional, (N,)): the entropic function A = P / rho^gamma of each particle, taken as it is by
    ``initial.initial_state_from_ic`` (``u`` is then only what a file writer records).  Without it A is made
    from ``u`` and the first SPH density, A = (gamma - 1) u / rho^(gamma - 1): on a glass, whose SPH density
    scatters by a few tenths of a per cent, a uniform ``u`` becomes a pressure that scatters as the density
    and pushes the particles; a uniform ``entropy`` is what a glass is relaxed at (``jaxsph.glass``)."""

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
    dm_pos: np.ndarray | None = None
    dm_vel: np.ndarray | None = None
    dm_mass: np.ndarray | None = None
    dm_ids: np.ndarray | None = None
    entropy: np.ndarray | None = None

    @property
    def dimension(self) -> int:
        return self.pos.shape[1]

    @property
    def n_total(self) -> int:
        return self.pos.shape[0] + (0 if self.dm_pos is None else self.dm_pos.shape[0])
