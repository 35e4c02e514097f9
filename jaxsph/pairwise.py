""""The loop": pair geometry over a neighbour list and reductions back onto particles.  No physics here.

A pair list holds each pair (i, j) once.  A pair function returns the contribution to i and to j; the
reductions below scatter both.  Antisymmetric terms (forces) are written once as ``+g`` for i and ``-g`` for j,
so momentum is conserved by construction.  Padding entries (index N) are dropped by the scatters.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .neighbours import Neighbours, pair_displacements


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PairGeometry:
    """Per-pair geometry: i, j (P,), dx = x_i - x_j (P, D) (minimum image), r = |dx| (P,).

    Padding pairs get dx = 0 and r = 2 x cutoff (beyond every kernel support), so kernels vanish there and no
    NaN can appear in values or gradients.
    """

    i: jax.Array
    j: jax.Array
    dx: jax.Array
    r: jax.Array
    valid: jax.Array


def geometry(nbrs: Neighbours, pos) -> PairGeometry:
    n = pos.shape[0]
    i, j = nbrs.i, nbrs.j
    valid = i < n
    dx = pair_displacements(nbrs.box, nbrs.periodic, pos, jnp.minimum(i, n - 1), jnp.minimum(j, n - 1))
    dx = jnp.where(valid[:, None], dx, 0.0)
    r2 = jnp.sum(dx * dx, axis=-1)
    far = (2.0 * nbrs.cutoff) ** 2
    r = jnp.sqrt(jnp.where(valid, r2, far))
    return PairGeometry(i=i, j=j, dx=dx, r=r, valid=valid)


def gather(geom: PairGeometry, field):
    """(field_i, field_j) over the pairs (sentinels clamp to a real particle; their values are dropped)."""
    n = field.shape[0]
    return field[jnp.minimum(geom.i, n - 1)], field[jnp.minimum(geom.j, n - 1)]


def scatter(geom: PairGeometry, n: int, to_i, to_j):
    """sum over pairs of ``to_i`` onto i and ``to_j`` onto j; shapes (P, ...) -> (N, ...)."""
    out = jnp.zeros((n,) + to_i.shape[1:], to_i.dtype)
    return out.at[geom.i].add(to_i, mode="drop").at[geom.j].add(to_j, mode="drop")


def scatter_max(geom: PairGeometry, n: int, to_i, to_j, initial):
    """max over pairs onto particles, starting from ``initial`` (N,)."""
    return initial.at[geom.i].max(to_i, mode="drop").at[geom.j].max(to_j, mode="drop")
