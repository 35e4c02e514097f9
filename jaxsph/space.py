"""The box's geometry: minimum-image displacements between particles, shared by the neighbour search and the
pair passes (``neighbours`` and ``pairwise`` both import this module, so neither imports the other for it).

``make_space`` gives the (displacement, shift) pair of functions in jax-md's convention and with its
arithmetic (so the ``jax_md`` backend takes them as they are), without importing jax-md (the import costs
3 s, paid before only by runs of the other backends for these two functions); the pair displacements
below are built axis by axis from gathered coordinates, which on CPU
runs ~3x faster than jax-md's displacement vmapped over gathered (P, D) rows, with the same values
(|dx| < L/2) and the same derivative (the identity).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


def make_space(box: tuple, periodic: bool):
    """(displacement, shift) for a periodic box of sides ``box`` or for open (free) space, as jax-md's
    ``space.periodic`` / ``space.free``: displacement(Ra, Rb) = Ra - Rb wrapped into [-L/2, L/2) per side,
    shift(R, dR) = R + dR wrapped into [0, L).  The box is a numpy constant, so one pair of functions serves
    float32 and float64 runs alike in our code; cached per precision mode all the same, as jax-md's cell-list
    search traces a displacement function once and keeps the element type it saw."""
    return _make_space(tuple(float(b) for b in box), bool(periodic), bool(jax.config.read("jax_enable_x64")))


@functools.cache
def _make_space(box: tuple, periodic: bool, x64: bool):
    side = np.asarray(box)
    half = 0.5 * side

    if periodic:
        def displacement(ra, rb, **unused):
            return jnp.mod(ra - rb + half, side) - half

        def shift(r, dr, **unused):
            return jnp.mod(r + dr, side)
    else:
        def displacement(ra, rb, **unused):
            return ra - rb

        def shift(r, dr, **unused):
            return r + dr
    return displacement, shift


def pair_displacements(box: tuple, periodic: bool, pos, i, j):
    """dx_ij = x_i - x_j (minimum image in a periodic box of sides ``box``) for index arrays i, j; sentinel
    indices give garbage, mask them (or use ``masked_pair_displacements``).  (P, D);
    ``pair_displacement_components``: the D columns."""
    return jnp.stack(pair_displacement_components(box, periodic, pos, i, j), axis=-1)


def pair_displacement_components(box: tuple, periodic: bool, pos, i, j) -> list:
    """The D components (P,) of ``pair_displacements``."""
    comps = []
    for d in range(pos.shape[-1]):
        x = pos[:, d]
        dd = x[i] - x[j]
        if periodic:
            dd = dd - box[d] * jnp.round(dd / box[d])
        comps.append(dd)
    return comps


def masked_pair_displacements(box: tuple, periodic: bool, pos, i, j):
    """(valid, clamped i, clamped j, displacement components zeroed on padding) of pairs (i, j) whose padding
    entries hold the sentinel N = len(pos)."""
    n = pos.shape[0]
    valid = i < n
    ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    comps = pair_displacement_components(box, periodic, pos, ic, jc)
    return valid, ic, jc, tuple(jnp.where(valid, c, 0.0) for c in comps)


def min_image_r2(xi, xj, box, periodic: bool):
    """Squared minimum-image distance from per-axis coordinate arrays ``xi``, ``xj`` (sequences of D arrays
    that broadcast together).  Component-wise on purpose: XLA on CPU runs this ~3x faster than a vmapped
    (..., D) displacement over gathered rows."""
    r2 = 0.0
    for d, (a, b) in enumerate(zip(xi, xj)):
        dd = a - b
        if periodic:
            dd = dd - box[d] * jnp.round(dd / box[d])
        r2 = r2 + dd * dd
    return r2
