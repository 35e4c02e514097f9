"""Grids of cells shared by the ``cells`` and ``levels`` backends: binning, stencils, and compaction of kept
candidates into rows and into a flat pair list.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np


def grid_shape(box, cell_min: float) -> tuple:
    return tuple(max(1, int(math.floor(b / cell_min))) for b in box)


def stencil(shape: tuple, periodic: bool, width: int = 1) -> np.ndarray:
    """Neighbour-cell offsets -width..width per axis, or every cell once along periodic axes too short for
    that (so no candidate is seen twice)."""
    axes = []
    for n in shape:
        axes.append(list(range(n)) if (periodic and n < 2 * width + 1) else list(range(-width, width + 1)))
    return np.array(list(itertools.product(*axes)), dtype=np.int32)


def cell_coords(pos, box, shape, periodic):
    """Integer cell coordinates (N, D) of positions on a grid of ``shape`` cells (periodic: wrapped; open:
    clamped to the grid)."""
    box = jnp.asarray(box, pos.dtype)
    n_cells = jnp.asarray(shape, jnp.int32)
    c = jnp.floor(pos / (box / n_cells)).astype(jnp.int32)
    c = jnp.mod(c, n_cells) if periodic else jnp.clip(c, 0, n_cells - 1)
    return c


def ravel(c, shape):
    """Flat cell ids of cell coordinates (..., D), last axis fastest."""
    idx = jnp.zeros(c.shape[:-1], jnp.int32)
    for d, n in enumerate(shape):
        idx = idx * n + c[..., d]
    return idx


def stencil_cells(cell, offsets, shape: tuple, periodic: bool):
    """Flat ids (B, S) of the stencil cells around cells (B, D) and whether each is inside the grid (open
    boxes clamp; periodic ones wrap)."""
    n_cells = jnp.asarray(shape, jnp.int32)
    nc = cell[:, None, :] + offsets[None, :, :]
    if periodic:
        return ravel(jnp.mod(nc, n_cells), shape), jnp.ones(nc.shape[:2], bool)
    inside = jnp.all((nc >= 0) & (nc < n_cells), axis=-1)
    return ravel(jnp.clip(nc, 0, n_cells - 1), shape), inside


def compact_pairs(i, j, n: int, capacity: int):
    """Flat candidate (i, j) with sentinels (j = n) -> compact arrays of ``capacity`` (in order) and the total
    count (``running_count`` for the slots)."""
    keep = j < n
    rank = running_count(keep)
    count = rank[-1] if keep.shape[0] else jnp.zeros((), jnp.int32)
    tgt = jnp.where(keep, rank - 1, capacity)
    out_i = jnp.full((capacity,), n, jnp.int32).at[tgt].set(i, mode="drop")
    out_j = jnp.full((capacity,), n, jnp.int32).at[tgt].set(j, mode="drop")
    return out_i, out_j, count


def running_count(keep):
    """Inclusive running count of a (P,) boolean mask, as int32.  The mask is packed into 32-bit words; an
    entry's count is the population count of its word up to it plus a cumsum of the words' counts: on CPU
    ~2x faster than triangular matmuls over blocks of entries and ~2.5x faster than XLA's cumsum over the
    whole axis (an associative scan), as it moves 1/32 of the data through the scan."""
    p = keep.shape[0]
    w = -(-p // 32)
    bit = jnp.arange(32, dtype=jnp.uint32)
    word = jnp.sum(jnp.pad(keep, (0, w * 32 - p)).reshape(w, 32).astype(jnp.uint32) << bit, axis=1,
                   dtype=jnp.uint32)
    per_word = jax.lax.population_count(word).astype(jnp.int32)
    before = jnp.cumsum(per_word) - per_word
    upto = jnp.uint32(0xFFFFFFFF) >> (jnp.uint32(31) - bit)            # bits 0..b of the word
    within = jax.lax.population_count(word[:, None] & upto[None, :]).astype(jnp.int32)
    return (within + before[:, None]).reshape(-1)[:p]


def row_ranks(keep, segment: int):
    """Inclusive running count of ``keep`` (rows, M) along each row, M a multiple of ``segment``.  Computed as
    two small triangular matmuls (within segments of ``segment``, then over the segment totals): exact (float32
    holds integers to 2^24) and on CPU several times faster than XLA's cumsum (an associative scan) over a
    long axis."""
    rows, m = keep.shape
    k = keep.reshape(rows, m // segment, segment).astype(jnp.float32)
    within = k @ jnp.triu(jnp.ones((segment, segment), jnp.float32))
    total = within[..., -1]
    before = total @ jnp.triu(jnp.ones((m // segment,) * 2, jnp.float32), 1)
    return (within + before[..., None]).reshape(rows, m).astype(jnp.int32)


def compact_rows(keep, j, row_cap: int, n: int, segment: int = 0):
    """Per row, the kept j moved to the front of a (rows, row_cap) array (sentinel n), and the kept counts.
    ``segment``: a divisor of the row length for the running count (see ``row_ranks``); 0 = cumsum."""
    if segment:
        rs = row_ranks(keep, segment) - 1
    else:
        rs = jnp.cumsum(keep.astype(jnp.int32), axis=1) - 1
    tgt = jnp.where(keep & (rs < row_cap), rs, row_cap)
    rows = jnp.broadcast_to(jnp.arange(j.shape[0])[:, None], j.shape)
    out = jnp.full((j.shape[0], row_cap), n, jnp.int32).at[rows, tgt].set(j, mode="drop")
    return out, jnp.sum(keep.astype(jnp.int32), axis=1).astype(jnp.int32)


# --- capacities of the grid backends (host) ---------------------------------------------------------------------

def grow_capacity(seen, have, capacity_factor):
    """A capacity for ``seen`` entries with ``capacity_factor`` headroom (+2), at least ``have``."""
    return max(int(math.ceil(int(seen) * capacity_factor)) + 2, have)


def fold_occupancy(data, occ, sizes, rows):
    """``data`` with the occupancy of this search folded into the maxima seen so far."""
    if data.occupancy is None:
        return dataclasses.replace(data, occupancy=occ, sizes=sizes, rows=rows)
    return dataclasses.replace(data, occupancy=jnp.maximum(data.occupancy, occ), sizes=jnp.maximum(data.sizes, sizes),
                               rows=jnp.maximum(data.rows, rows))


def harmonize_capacities(datas: list) -> list:
    """The grid backends' data with every static capacity raised to the largest of the batch."""
    cell = [d.cell_capacity for d in datas]
    statics = dict(cell_capacity=tuple(max(x) for x in zip(*cell)),
                   row_capacity=tuple(max(x) for x in zip(*(d.row_capacity for d in datas))),
                   group_capacity=tuple(max(x) for x in zip(*(d.group_capacity for d in datas))))
    return [dataclasses.replace(d, **statics) for d in datas]
