"""Particle arrangements for uniform gas in a periodic box (issue 27): lattices and relaxed glasses.

A simple cubic lattice is not a stable SPH configuration: perturbed, it melts into a glass-like state with
velocity noise of a few per cent of the sound speed (docs/validation.md, "Particle arrangements").  The
close-packed lattices are stable (GADGET-2 and SWIFT users also start from glasses):

- ``"cubic"``: the simple cubic lattice (every dimension; the problems' historical default);
- ``"fcc"``: face-centred cubic (3-D), 4 particles per cubic cell of side (4 V)^(1/3);
- ``"hcp"``: hexagonal close packed (3-D), 4 particles per orthorhombic cell a x sqrt(3) a x sqrt(8/3) a,
  a = (sqrt(2) V)^(1/3) the nearest-neighbour distance (the same as fcc's at the same density);
- ``"hexagonal"``: the triangular lattice (2-D; the close packing of the plane), 2 particles per cell
  a x sqrt(3) a;
- ``"glass"``: a relaxed glass (every dimension; ``jaxsph.glass``), as many particles as the cubic lattice,
  an equilibrium of this code's forces at the run's ``neighbours`` and ``gamma`` *and uniform entropy* (the
  problems then give ``InitialConditions.entropy``); made once per shape and seed and cached on disk.

``V`` is the volume per particle, ``spacing^D``: every arrangement has the number density of the cubic lattice
of that spacing.  A lattice whose cell does not divide the box is stretched by the least factor that fits a
whole number of cells along each side (``positions`` refuses a stretch above 2 %), so its particle count may
differ slightly from the cubic lattice's; callers take the masses from the count (rho * volume / N).
"""
from __future__ import annotations

import math

import numpy as np

from . import glass
from .glass import cubic_counts

KINDS = {1: ("cubic", "glass"), 2: ("cubic", "hexagonal", "glass"), 3: ("cubic", "fcc", "hcp", "glass")}

#: the largest stretch of a lattice cell to fit the box.  (Measured on the sound wave of the tests: an hcp
#: lattice stretched by 3 % or 9 % along one axis carries velocity noise of 2.5e-3 and 7e-3 of the sound
#: speed within a period, against 2.5e-4 unstretched; fcc stretched by 0.8 % stays at 1e-5.)
MAX_STRETCH = 0.02

_BASIS = {
    "fcc": (np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]]),
            lambda v: np.full(3, (4.0 * v) ** (1 / 3))),
    "hcp": (np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 1 / 6, 0.5], [0.0, 2 / 3, 0.5]]),
            lambda v: (math.sqrt(2.0) * v) ** (1 / 3) * np.array([1.0, math.sqrt(3.0), math.sqrt(8 / 3)])),
    "hexagonal": (np.array([[0.0, 0.0], [0.5, 0.5]]),
                  lambda v: math.sqrt(2.0 * v / math.sqrt(3.0)) * np.array([1.0, math.sqrt(3.0)])),
}


def check_kind(kind: str, dimension: int) -> str:
    """``kind`` if it is an arrangement of ``dimension``, else a ValueError that lists the ones there are."""
    allowed = KINDS.get(dimension, ())
    if kind not in allowed:
        hint = ""
        if kind in ("fcc", "hcp") and dimension == 2:
            hint = " (the close packing of the plane is \"hexagonal\")"
        elif kind == "hexagonal" and dimension == 3:
            hint = " (the close packings of space are \"fcc\" and \"hcp\")"
        raise ValueError(f"arrangement = {kind!r} does not exist in {dimension}-D{hint}: expected one of "
                         f"{', '.join(repr(k) for k in allowed)}")
    return kind


def stable(box, spacing: float) -> str:
    """The stable arrangement the problems default to: fcc in 3-D and the triangular lattice in 2-D where it
    fits ``box`` (within ``MAX_STRETCH``), else a glass; the cubic lattice in 1-D (the only one there, and
    stable)."""
    dim = len(box)
    if dim == 1:
        return "cubic"
    try:
        lattice_cells("fcc" if dim == 3 else "hexagonal", box, spacing)
    except ValueError:
        return "glass"
    return "fcc" if dim == 3 else "hexagonal"


def lattice_cells(kind: str, box, spacing: float):
    """(cells per side, cell sides) of an fcc/hcp/hexagonal lattice of volume ``spacing^D`` per particle
    fitted to ``box`` (each side a whole number of cells, the cell stretched by at most ``MAX_STRETCH``)."""
    dim = len(box)
    basis, cell = _BASIS[kind]
    ideal = cell(spacing**dim)
    counts = [max(1, int(round(side / a))) for side, a in zip(box, ideal)]
    sides = np.array([side / c for side, c in zip(box, counts)])
    stretch = np.abs(sides / ideal - 1.0)
    k = int(np.argmax(stretch))
    if stretch[k] > MAX_STRETCH:
        raise ValueError(f"a {kind} lattice of spacing {spacing:g} (cell side {ideal[k]:.4g} along axis {k}) "
                         f"does not fit the box side {box[k]:g}: {box[k] / ideal[k]:.3g} cells would need a "
                         f"stretch of {100 * stretch[k]:.1f} % (at most {100 * MAX_STRETCH:.0f} %): make the box "
                         f"sides near multiples of the cell sides {np.round(ideal, 6).tolist()}, change the "
                         "resolution, or use another arrangement")
    return counts, sides


def positions(kind: str, box, spacing: float, seed: int = 0, neighbours: float = 50.0,
              gamma: float = 5.0 / 3.0) -> np.ndarray:
    """(N, D) positions in [0, box) of the arrangement ``kind`` at volume ``spacing^D`` per particle.
    ``seed``, ``neighbours``, ``gamma``: the glass's (``jaxsph.glass.periodic``; ignored by the lattices)."""
    dim = len(box)
    check_kind(kind, dim)
    if kind == "glass":
        return glass.periodic(box, spacing, seed=seed, neighbours=neighbours, gamma=gamma).pos
    if kind == "cubic":
        counts = cubic_counts(box, spacing)
        return _grid(counts, [spacing] * dim, 0.5)
    counts, sides = lattice_cells(kind, box, spacing)
    basis = _BASIS[kind][0]
    corners = _grid(counts, sides, 0.0)
    # (offset by a quarter cell, so that no particle sits on the box's faces)
    pts = (corners[:, None, :] + (basis[None, :, :] + 0.25) * sides).reshape(-1, dim)
    return np.mod(pts, np.asarray(box, np.float64))


def _grid(counts, spacings, offset):
    axes = [(np.arange(c) + offset) * s for c, s in zip(counts, spacings)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)
