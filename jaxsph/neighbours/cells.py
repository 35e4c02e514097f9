"""The ``cells`` backend: a hand-written cell-list pair search with per-particle radii on one grid.

jax-md's neighbour list uses one global cutoff: where h varies (a shock tube: h differs by 2 in 3 D, 8 in 1 D)
every particle of the dense side lists all pairs within the *largest* radius, and a rebuild costs ~1 us per
such pair.  Here each pair (i, j) with r_ij < max(R_i, R_j) (R = (1+s) h) is found once, by its *owner*, the
particle with the larger R (ties: the smaller index):

1. particles are binned in a grid of cells of side c >= max R / W (static cell counts; W = ``levels``, chosen
   from the spread of h at allocation) and sorted by cell;
2. particle i scans the (2 w_i + 1)^D cells around its own, w_i = ceil(R_i / c) <= W (particles are grouped
   by w, each group with a static capacity), and keeps the candidates j with r < R_i that it owns -- so a dense
   particle with small R scans few candidates.  The cells are raveled last-axis-fastest, so the 2 w_i + 1
   cells of a column along the last axis are one contiguous run of the sorted order: the scan reads
   (2 w_i + 1)^(D-1) runs one after another, as one sequence of candidates (no padding per run or per
   cell: a dense particle next to a contact reads its own runs, not slots sized for the fullest run
   anywhere).  The grid has ~2 cells per largest radius (W = 2 for uniform h): the runs then cover
   (5/2)^3 ~ 16 R^3 rather than 27+ R^3;
3. the kept pairs are compacted per particle (one ``row_capacity`` for all groups), in blocks so memory stays
   bounded.  A block of width-w scanners reads its sequences K_w candidates at a time (the longest
   sequence of the group seen at allocation x capacity factor, ``cell_capacity[w]``): in one trip while
   its longest fits, in more when the flow has filled the cells beyond it.  So no occupancy of cells or
   runs ever forces a reallocation (it costs trips), the pair order is that of the sequence whatever the
   trips, and the program holds one copy of the candidate test.

Every capacity overflow is reported (never silently dropped).  Periodic sides with fewer than three cells
use every cell along that side once (so no candidate is seen twice); open boxes clamp positions to the grid,
which keeps the search exact for particles outside it (at a cost in efficiency).

The list's ``cutoff`` is the largest radius the grid serves (stencil width x cell side).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..space import min_image_r2
from .base import BackendObject, Neighbours, rebuild_jit
from .grid import (
    cell_coords,
    compact_pairs,
    fold_occupancy,
    grid_shape,
    grow_capacity,
    harmonize_capacities,
    ravel,
    row_ranks,
    stencil,
)


def stencil_widths(radius, cell_side, levels: int):
    """Half-width (in cells) of the stencil each particle needs: ceil(R_i / cell side), at least 1."""
    return jnp.clip(jnp.ceil(radius / cell_side).astype(jnp.int32), 1, levels)




def column_ids(cell, w: int, shape: tuple, periodic: bool, xp=jnp):
    """Flat ids (B, C) of the (2w+1)^(D-1) columns of cells along the last axis around cells (B, D), and
    whether each is inside the grid (open boxes clamp, periodic ones wrap).  ``xp``: ``jnp`` for the device
    search, ``numpy`` for its host statistics (one definition serves both)."""
    dim = len(shape)
    offsets = stencil(shape[:-1], periodic, w) if dim > 1 else np.zeros((1, 0), np.int32)   # (C, D-1)
    col = xp.zeros((cell.shape[0], offsets.shape[0]), cell.dtype)
    inside = xp.ones(col.shape, bool)
    for d in range(dim - 1):
        c = cell[:, d][:, None] + offsets[None, :, d]
        if periodic:
            c = xp.mod(c, shape[d])
        else:
            inside = inside & (c >= 0) & (c < shape[d])
            c = xp.clip(c, 0, shape[d] - 1)
        col = col * shape[d] + c
    return col, inside


def _runs(cell, w: int, shape: tuple, periodic: bool, starts, ends):
    """The candidate ranges of stencil width ``w`` around cells (B, D): the (2w+1)^(D-1) columns of cells along
    the last axis, each a contiguous range of the cell-sorted order (cells are raveled last-axis-fastest),
    plus, where a periodic column can wrap, a second range per column.  Returns the ranges' starts and
    lengths (B, R), R = C or 2C, in the order of a read column by column (a column's first range first)."""
    nz = shape[-1]
    base, inside = column_ids(cell, w, shape, periodic, jnp)
    base = base * nz
    z = cell[:, -1][:, None]
    if periodic and nz < 2 * w + 1:   # the whole column, once
        a1, e1 = starts[base], ends[base + nz - 1]
        return a1, jnp.where(inside, e1 - a1, 0)
    z0, z1 = z - w, z + w
    a1 = starts[base + jnp.maximum(z0, 0)]
    l1 = jnp.where(inside, ends[base + jnp.minimum(z1, nz - 1)] - a1, 0)
    if not periodic:
        return a1, l1
    low, high = z0 < 0, z1 >= nz          # (2w+1 <= nz: at most one end wraps)
    a2 = jnp.where(low, starts[base + jnp.where(low, nz + z0, 0)], starts[base])
    e2 = jnp.where(low, ends[base + nz - 1], ends[base + jnp.where(high, z1 - nz, 0)])
    l2 = jnp.where(inside & (low | high), e2 - a2, 0)
    b = a1.shape[0]
    return jnp.stack([a1, a2], axis=-1).reshape(b, -1), jnp.stack([l1, l2], axis=-1).reshape(b, -1)


@dataclass(frozen=True)
class _SortedGrid:
    """Particles binned and sorted by cell: their cells (N, D), the cell-sorted order (N,), each cell's range
    of it (starts, ends: (cells,)), the positions per axis as given and in sorted order, the cell side."""

    cell: Any
    cid: Any
    order: Any
    starts: Any
    ends: Any
    x_axes: list
    x_sorted: list
    side: float


def _sorted_grid(pos, box, periodic: bool, shape: tuple) -> _SortedGrid:
    dim = pos.shape[1]
    cell = cell_coords(pos, box, shape, periodic)
    cid = ravel(cell, shape)
    order = jnp.argsort(cid).astype(jnp.int32)
    sorted_cid = cid[order]
    n_total = int(np.prod(shape))
    ids = jnp.arange(n_total, dtype=jnp.int32)
    starts = jnp.searchsorted(sorted_cid, ids, side="left").astype(jnp.int32)
    ends = jnp.searchsorted(sorted_cid, ids, side="right").astype(jnp.int32)
    # candidates are read from cell-sorted, per-axis copies: each run is contiguous (cache-friendly gathers)
    return _SortedGrid(cell=cell, cid=cid, order=order, starts=starts, ends=ends,
                       x_axes=[pos[:, d] for d in range(dim)], x_sorted=[pos[order, d] for d in range(dim)],
                       side=min(b / g for b, g in zip(box, shape)))


def scan_capacity(cap: int) -> int:
    """The candidates read per trip for a capacity ``cap``: ``cap`` itself up to 64, else rounded up to a
    multiple of 32 (the segment of the running counts, ``row_ranks``)."""
    return int(cap) if cap <= 64 else -(-int(cap) // 32) * 32


def _arrange(ids, width, levels: int, block: int, n: int):
    """Scanners ``ids`` (K,) (padding N) laid out in blocks of one stencil width each: those of width 1 first,
    then width 2, ..., each width's in the order given, its last block padded with N.  ``width`` (K,): 1 ..
    ``levels`` (0 for padding).  Returns the members (K + levels x block,) and each block's width (0: a block
    of padding only)."""
    k = ids.shape[0]
    slots = -(-k // block) * block + levels * block
    counts = [jnp.sum(width == w, dtype=jnp.int32) for w in range(1, levels + 1)]
    padded = [-(-c // block) * block for c in counts]
    offset = jnp.cumsum(jnp.stack([jnp.zeros((), jnp.int32)] + padded[:-1]))
    place = jnp.full((k,), slots, jnp.int32)
    for w in range(1, levels + 1):
        mine = width == w
        place = jnp.where(mine, offset[w - 1] + jnp.cumsum(mine, dtype=jnp.int32) - 1, place)
    members = jnp.full((slots,), n, jnp.int32).at[place].set(ids.astype(jnp.int32), mode="drop")
    block_width = jnp.zeros((slots,), jnp.int32).at[place].set(width.astype(jnp.int32), mode="drop")
    return members, jnp.max(block_width.reshape(-1, block), axis=1)


def _scan(g: _SortedGrid, members, block_width, keep_rule, box, periodic: bool, shape: tuple, caps: tuple,
          row_cap: int, block: int):
    """The rows (M, ``row_cap``) of scanners ``members`` (M,) laid out by ``_arrange`` (blocks of one stencil
    width w each, ``block_width``; padding N): the candidates j among each scanner's (2w+1)^(D-1) runs for
    which ``keep_rule(ic, j, slot, r2)`` holds (ic the scanners (B,), j (B, K) the candidates, slot their
    places in the sorted order, r2 the squared distances), in the order of a read of the runs one after
    another.  A scanner's runs are read as one sequence, ``caps[w - 1]`` candidates at a time
    (``scan_capacity``): one trip where a block's fullest sequence fits, more where it does not -- so no
    slot is spent on a run's padding, and the order of the kept pairs is that of the sequence whatever the
    trips.  Each block is one branch of a switch on its width (blocks of padding: none), so every width's
    scanners land in one array of rows.  Returns (rows, the most kept of a row per width (W,), the longest
    sequence per width (W,))."""
    n = g.order.shape[0]
    levels = len(caps)

    def candidates(i, base, ends, k0, out, filled, cap, seg):
        """Kept pairs of scanners i (B,) among the places k0 .. k0 + cap - 1 of their sequences (ranges
        ending at ``ends`` (B, R), place k of range c at sorted slot base[c] + k), written into their rows
        ``out`` (B, row_cap) after the ``filled`` (B,) entries already there."""
        ic = jnp.minimum(i, n - 1)
        b, r = ends.shape
        # the range holding place k: the number of ranges ending at or before k (a running count of the
        # range ends that fall in this trip, plus those before it)
        m = ends - k0
        hist = jnp.zeros((b, cap), jnp.int32).at[jnp.arange(b)[:, None], jnp.where((m >= 0) & (m < cap), m, cap)].add(
            1, mode="drop")
        c = jnp.sum(m < 0, axis=1, dtype=jnp.int32)[:, None] + row_ranks(hist, seg)
        k = k0 + jnp.arange(cap, dtype=jnp.int32)[None, :]
        ok = k < ends[:, -1:]
        slot = jnp.clip(jnp.take_along_axis(base, jnp.minimum(c, r - 1), axis=1) + k, 0, n - 1)   # (B, K)
        j = g.order[slot]
        r2 = min_image_r2([x[ic][:, None] for x in g.x_axes], [x[slot] for x in g.x_sorted], box, periodic)
        keep = ok & keep_rule(ic, j, slot, r2) & (j != ic[:, None])
        rank = row_ranks(keep, seg) - 1 + filled[:, None]
        tgt = jnp.where(keep & (rank < row_cap), rank, row_cap)
        rows = jnp.broadcast_to(jnp.arange(b)[:, None], j.shape)
        out = out.at[rows, tgt].set(j, mode="drop")
        return out, filled + jnp.sum(keep, axis=1, dtype=jnp.int32)

    def empty_block(i):
        return (jnp.full((i.shape[0], row_cap), n, jnp.int32), jnp.zeros(i.shape[0], jnp.int32),
                jnp.zeros((), jnp.int32))

    def scan_block(w: int):
        cap = scan_capacity(caps[w - 1])
        seg = cap if cap <= 64 else 32

        def run(i):
            real = i < n
            start, length = _runs(g.cell[jnp.minimum(i, n - 1)], w, shape, periodic, g.starts, g.ends)   # (B, R)
            length = jnp.where(real[:, None], length, 0)
            ends = jnp.cumsum(length, axis=1, dtype=jnp.int32)
            base = start - (ends - length)
            most = jnp.max(ends[:, -1])
            # the sequences are read cap places at a time: one trip when the longest fits (as allocation
            # sized it), more when the flow has filled the cells beyond it -- one copy of the candidate test
            # in the program whatever the trips, and no sequence too long to read
            trips = jnp.maximum(1, (most + cap - 1) // cap)

            def trip(c):
                t, out, filled = c
                out, filled = candidates(i, base, ends, t * cap, out, filled, cap, seg)
                return t + 1, out, filled

            empty = jnp.full((i.shape[0], row_cap), n, jnp.int32)
            _, out, count = jax.lax.while_loop(
                lambda c: c[0] < trips, trip, (jnp.zeros((), jnp.int32), empty, jnp.zeros(i.shape[0], jnp.int32)))
            return jnp.where(real[:, None], out, n), count, most
        return run

    branches = [empty_block] + [scan_block(w) for w in range(1, levels + 1)]
    ids = members.reshape(-1, block)
    gj, rc, occ = jax.lax.map(lambda a: jax.lax.switch(a[1], branches, a[0]), (ids, block_width))
    per_width = lambda x: jnp.zeros((levels + 1,), jnp.int32).at[block_width].max(x)[1:]
    return gj.reshape(-1, row_cap), per_width(jnp.max(rc, axis=1)), per_width(occ)


def _flat(members, rows):
    """The rows (M, row_cap) of ``members`` (M,) as flat (i, j) (padding rows hold the sentinel)."""
    return jnp.broadcast_to(members[:, None], rows.shape).reshape(-1), rows.reshape(-1)


@functools.partial(jax.jit, static_argnames=("box", "periodic", "shape", "cell_capacity", "group_capacity",
                                             "row_capacity", "block"))
def search(pos, radius, box, periodic: bool, shape: tuple, cell_capacity: tuple, group_capacity: tuple,
           row_capacity: tuple, block: int = 1024):
    """Owned pairs, grouped by stencil width w = 1..len(group_capacity) (cell side = min box/shape).

    A particle of width w scans (2w+1)^(D-1) *runs*: the columns of 2w+1 cells along the last axis, each
    contiguous in the cell-sorted order, read one after another as one sequence of candidates.
    ``cell_capacity = (cell, K_1, ..., K_W)``: a block of width-w scanners reads its sequences K_w
    candidates at a time, in ceil(longest sequence / K_w) trips (one as allocation sized it; more where a
    flow fills the cells beyond it, at a contact: time, not a reallocation; the pair order is that of the
    sequence whatever the trips).  ``cell`` is kept for the statistics and checkpoints only.  Each particle
    keeps at most max(``row_capacity``) pairs.

    Returns (i, j) flat arrays (N x max(row_capacity); sentinel N), the occupancy statistics ((fullest cell,
    longest sequence per group) (1 + W,), particles per group (W,), max row count per group (W,)) and an
    overflow flag (a group over its capacity or a row over ``row_capacity``).  ``radius`` (N,) is each
    particle's search radius R_i <= W x cell side.
    """
    n = pos.shape[0]
    levels = len(group_capacity)
    g = _sorted_grid(pos, box, periodic, shape)
    max_cell = jnp.max(g.ends - g.starts)
    width = stencil_widths(radius, g.side, levels)
    radius_sorted = radius[g.order]
    # every group's rows are ``row_cap`` wide (owned pairs per particle ~ N_ngb whatever its width, so one
    # capacity serves all and a particle changing group cannot overflow an empty group's rows)
    row_cap = max(row_capacity)

    def owned(ic, j, slot, r2):
        r_i = radius[ic][:, None]
        r_j = radius_sorted[slot]
        return (r2 < r_i * r_i) & ((r_i > r_j) | ((r_i == r_j) & (ic[:, None] < j)))

    group_sizes = jnp.stack([jnp.sum(width == w, dtype=jnp.int32) for w in range(1, levels + 1)])
    block = min(block, n)
    members, block_width = _arrange(jnp.arange(n, dtype=jnp.int32), width, levels, block, n)
    rows, max_rows, max_run = _scan(g, members, block_width, owned, box, periodic, shape,
                                    tuple(int(c) for c in cell_capacity[1:]), row_cap, block)
    i_flat, j_flat = _flat(members, rows)
    occupancy = jnp.concatenate([max_cell[None], max_run]).astype(jnp.int32)
    overflow = jnp.any(group_sizes > jnp.asarray(group_capacity)) | jnp.any(max_rows > row_cap)
    return i_flat, j_flat, occupancy, group_sizes, max_rows, overflow


def _dilate_max(field, w: int, periodic: bool):
    """The maximum of ``field`` (a grid of cells) over the cube of cells within ``w`` of each cell (periodic:
    wrapped; open: the grid's own cells), one axis at a time."""
    for axis, m in enumerate(field.shape):
        if periodic and m <= 2 * w + 1:
            field = jnp.broadcast_to(jnp.max(field, axis=axis, keepdims=True), field.shape)
            continue
        pad = [(0, 0)] * field.ndim
        pad[axis] = (w, w)
        padded = jnp.pad(field, pad, mode="wrap") if periodic else jnp.pad(field, pad, constant_values=-jnp.inf)
        window = [1] * field.ndim
        window[axis] = 2 * w + 1
        field = jax.lax.reduce_window(padded, -jnp.inf, jax.lax.max, tuple(window), (1,) * field.ndim, "valid")
    return field


def scanner_rows(pos, reach, scanners, box, periodic: bool, shape: tuple, levels: int, caps: tuple, row_cap: int,
                 block: int = 128):
    """The rows of ``active_pairs`` before their compaction: flat (i, j) (K x ``row_cap``, sentinel N, in the
    order of the scanners' rows) and the flag (a row over ``row_cap`` or a reach beyond the grid)."""
    n = pos.shape[0]
    g = _sorted_grid(pos, box, periodic, shape)
    n_total = int(np.prod(shape))
    cell_reach = jax.ops.segment_max(reach, g.cid, num_segments=n_total).reshape(shape)
    near_reach = _dilate_max(cell_reach, levels, periodic).reshape(-1)
    sc = jnp.minimum(scanners, n - 1)
    real = scanners < n
    wide = jnp.maximum(reach[sc], near_reach[g.cid[sc]])
    too_wide = jnp.any(real & (wide > levels * g.side))
    width = jnp.where(real, stencil_widths(wide, g.side, levels), 0)
    scanning = jnp.zeros((n + 1,), bool).at[scanners].set(True)[:n]
    reach_sorted = reach[g.order]

    def interacting(ic, j, slot, r2):
        r = jnp.maximum(reach[ic][:, None], reach_sorted[slot])
        return (r2 < r * r) & (~scanning[j] | (ic[:, None] < j))

    block = min(block, scanners.shape[0])
    members, block_width = _arrange(scanners, width, levels, block, n)
    rows, most, _ = _scan(g, members, block_width, interacting, box, periodic, shape, caps, row_cap, block)
    i_flat, j_flat = _flat(members, rows)
    return i_flat, j_flat, too_wide | (jnp.max(most) > row_cap)


@functools.partial(jax.jit, static_argnames=("box", "periodic", "shape", "levels", "caps", "row_cap",
                                             "capacity", "block"))
def active_pairs(pos, reach, scanners, box, periodic: bool, shape: tuple, levels: int, caps: tuple, row_cap: int,
                 capacity: int, block: int = 128):
    """Every pair (a, j) of a scanner a (``scanners`` (K,), sorted, padding N last) with r_aj < max(reach_a,
    reach_j) at ``pos``, each once (a pair of two scanners by the smaller index), from a binning of ``pos``
    itself: no list, no skin.  The pairs of the active particles of a hierarchical sub-step (``timebins``):
    the cost is that of the scanners' runs plus an O(N log N) binning, not a pass over a list.

    A scanner's stencil covers its own reach and that of every particle within ``levels`` cells (the largest
    reach per cell, dilated by ``levels`` cells), so no wide partner is missed.  Returns (i, j) (``capacity``,
    sentinel N, in the order of the scanners' rows), the pairs found and a flag: a row over ``row_cap`` or a
    reach beyond the grid's ``levels`` cells (the caller then takes the pairs from its list).  ``caps``: the
    candidates read per trip by each width group (the list's ``cell_capacity[1:]``)."""
    i_flat, j_flat, flag = scanner_rows(pos, reach, scanners, box, periodic, shape, levels, caps, row_cap, block)
    i, j, count = compact_pairs(i_flat, j_flat, pos.shape[0], capacity)
    return i, j, count, flag


def host_statistics(pos, radius, box, periodic: bool, shape: tuple, levels: int, block: int = 4096):
    """The occupancy statistics of ``search`` computed on the host (numpy and scipy's k-d tree, so sizing a list
    compiles nothing): ((fullest cell, longest candidate sequence per width group (W,)), particles per width group
    (W,), most owned pairs of a particle per group (W,)) and the total number of owned pairs.  Cells and widths are
    computed in the arrays' own precision, as on the device; distances in float64, so a pair within rounding of a
    radius may be counted differently (the capacities carry headroom for that)."""
    pos = np.asarray(pos)
    radius = np.asarray(radius)
    n, dim = pos.shape
    dtype = pos.dtype
    side = np.asarray(box, dtype) / np.asarray(shape, dtype)
    cell = np.floor(pos / side).astype(np.int64)
    n_cells = np.asarray(shape, np.int64)
    cell = np.mod(cell, n_cells) if periodic else np.clip(cell, 0, n_cells - 1)
    counts = np.bincount(np.ravel_multi_index(cell.T, shape), minlength=int(np.prod(shape))).reshape(shape)
    cell_side = min(b / g for b, g in zip(box, shape))
    width = np.clip(np.ceil(radius / radius.dtype.type(cell_side)).astype(np.int64), 1, levels)
    # a scanner's sequence: per column of cells along the last axis, the counts summed over its z window, summed
    # over its columns
    nz = shape[-1]
    columns = counts.reshape(-1, nz)
    wrap = np.concatenate([columns] * 3, axis=1) if periodic else columns
    cum = np.concatenate([np.zeros((columns.shape[0], 1), np.int64), np.cumsum(wrap, axis=1)], axis=1)
    fullest = [0] * levels
    for w in range(1, levels + 1):
        members = np.nonzero(width == w)[0]
        for start in range(0, members.shape[0], block):
            c = cell[members[start:start + block]]
            col, inside = column_ids(c, w, shape, periodic, np)
            z = c[:, -1][:, None]
            if periodic and nz < 2 * w + 1:
                run = cum[col, nz] - cum[col, 0]
            elif periodic:
                run = cum[col, z + w + nz + 1] - cum[col, z - w + nz]
            else:
                run = cum[col, np.minimum(z + w, nz - 1) + 1] - cum[col, np.maximum(z - w, 0)]
            fullest[w - 1] = max(fullest[w - 1], int(np.max(np.sum(np.where(inside, run, 0), axis=1))))
    group_sizes = np.bincount(width - 1, minlength=levels)[:levels]
    # owned pairs (r < R_i, i the larger radius, ties: the smaller index) from a k-d tree, a block at a time
    x = np.asarray(pos, np.float64)
    r = np.asarray(radius, np.float64)
    if periodic:
        b = np.asarray(box, np.float64)
        x = np.mod(x, b)
        x = np.where(x >= b, x - b, x)
    rows = owned_pairs_per_particle(x, r, box if periodic else None, block)
    max_rows = np.array([int(rows[width == w].max()) if (width == w).any() else 0 for w in range(1, levels + 1)])
    occupancy = (int(counts.max()), *fullest)
    return occupancy, tuple(int(s) for s in group_sizes), tuple(int(m) for m in max_rows), int(rows.sum())


def owned_pairs_per_particle(x, r, boxsize=None, block: int = 4096):
    """For each particle i, the pairs it owns: j != i with |x_j - x_i| < r_i and r_i > r_j (ties: i < j).
    Vectorised over a k-d tree's k nearest neighbours, particles taken in buckets of their count within r_i
    (a counting query; k the bucket's power of two at or above its largest count), a block at a time: the work
    is ~ the pairs, not N x the largest count (a few wide particles at a contact see hundreds), float64
    positions, wrapped into a periodic ``boxsize``."""
    from scipy.spatial import cKDTree

    n = x.shape[0]
    rows = np.zeros(n, np.int64)
    if n == 0:
        return rows
    tree = cKDTree(x, boxsize=None if boxsize is None else np.asarray(boxsize, np.float64))
    # (query_ball_point counts |x_j - x_i| <= r_i: an upper bound on the strict count, itself included)
    counts = np.asarray(tree.query_ball_point(x, r, return_length=True, workers=-1))
    bucket = np.ceil(np.log2(np.maximum(counts, 1))).astype(np.int64)
    for b in np.unique(bucket):
        members = np.nonzero(bucket == b)[0]
        k = int(min(n, 2**b))
        for start in range(0, members.size, block):
            i = members[start:start + block]
            d, j = tree.query(x[i], k=k, distance_upper_bound=np.nextafter(float(np.max(r[i])), np.inf),
                              workers=-1)
            d, j = d.reshape(i.size, -1), j.reshape(i.size, -1)
            found = j < n
            jc = np.where(found, j, 0)
            ri, rj = r[i][:, None], r[jc]
            own = found & (d < ri) & (jc != i[:, None]) & ((ri > rj) | ((ri == rj) & (i[:, None] < jc)))
            rows[i] = own.sum(axis=1)
    return rows


# --- the backend ------------------------------------------------------------------------------------------------

@functools.partial(jax.tree_util.register_dataclass, data_fields=["occupancy", "sizes", "rows"],
                   meta_fields=["grid", "cell_capacity", "group_capacity", "row_capacity"])
@dataclass(frozen=True)
class CellsData:
    """The ``cells`` backend's state: the occupancy seen at the rebuilds so far (sticky maxima, from which a
    reallocation is sized; None before the first): ``occupancy`` (fullest cell, longest candidate sequence per width
    group), ``sizes`` (particles per width group), ``rows`` (most pairs of a particle per group); and the static
    grid and capacities of ``search``."""

    occupancy: Any = None
    sizes: Any = None
    rows: Any = None
    grid: tuple = ()
    cell_capacity: tuple = ()
    group_capacity: tuple = ()
    row_capacity: tuple = ()


class Cells(BackendObject):
    """Per-radius cell search on one grid (see the module docstring).  Capacity keywords:
    ``min_cell_capacity`` ((cell, sequence per width group)), ``min_row_capacity``, ``min_group_capacity``
    (per width group)."""

    name = "cells"

    def allocate(self, box, periodic, pos, h, *, hmax, skin, capacity_factor, min_capacity, cutoff,
                 min_cell_capacity=0, min_row_capacity=(), min_group_capacity=(), levels: int = 0) -> Neighbours:
        min_cell, min_row, min_group = min_cell_capacity, min_row_capacity, min_group_capacity
        # stencil widths from the spread of h: 2 cells per radius, x ~max/median, at most 8 (``levels``: given,
        # so that lists of different particles share a grid: jaxsph.domains)
        levels = levels or 2 * int(min(4, max(1, round(hmax / float(jnp.median(h))))))
        grid = grid_shape(box, cutoff / levels)
        cell_side = min(b / g for b, g in zip(box, grid))
        radius = (1.0 + skin) * h
        n = pos.shape[0]
        # sized on the host (no compilation: the search compiles once, for the list itself)
        occ, _, rows, count = host_statistics(pos, radius, box, periodic, grid, levels)
        grow = lambda x, lo=0: max(int(math.ceil(int(x) * capacity_factor)) + 2, int(lo))
        if len(min_row) != levels or len(min_group) != levels:
            min_row, min_group = (0,) * levels, (0,) * levels
        if not isinstance(min_cell, tuple) or len(min_cell) != 1 + levels:
            min_cell = (0,) * (1 + levels)
        # the candidates a width group reads per trip; a group nobody is in yet gets the largest of the
        # others' (a particle's sequence holds ~(2 + 1/w)^D / (4 pi / 3) x its neighbours whatever its width,
        # so that is the right size, not the +2 of an empty group, which would read in trips of 2)
        scans = [grow(o, m) for o, m in zip(occ[1:], min_cell[1:])]
        floor = max(scans)
        scans = [s if o else max(s, floor) for s, o in zip(scans, occ[1:])]
        data = CellsData(
            grid=grid, cell_capacity=(grow(occ[0], min_cell[0]), *scans),
            # every group may hold all particles: blocks of padding are skipped, so this costs nothing and a
            # particle changing group (its h crossing a cell side) can never overflow
            group_capacity=(n,) * levels,
            # one row capacity for all groups (see ``search``)
            row_capacity=(max(grow(r, m) for r, m in zip(rows, min_row)),) * levels)
        capacity = max(int(math.ceil(count * capacity_factor)) + 16, int(min_capacity))
        nb = Neighbours(
            i=jnp.full((capacity,), n, jnp.int32), j=jnp.full((capacity,), n, jnp.int32),
            n_pairs=jnp.zeros((), jnp.int32), ref_pos=pos, ref_h=h, overflow=jnp.asarray(False),
            cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), data=data,
            cutoff=float(levels * cell_side), skin=float(skin), box=box, periodic=periodic, backend=self)
        nb = rebuild_jit(nb, pos, h)
        return dataclasses.replace(nb, rebuilds=jnp.zeros((), jnp.int32))

    def search(self, nbrs, pos, h):
        d = nbrs.data
        ci, cj, occ, sizes, rows, over = search(pos, (1.0 + nbrs.skin) * h, nbrs.box, nbrs.periodic, d.grid,
                                                d.cell_capacity, d.group_capacity, d.row_capacity)
        i, j, count = compact_pairs(ci, cj, pos.shape[0], nbrs.capacity)
        return i, j, count, fold_occupancy(d, occ, sizes, rows), over

    def active_pairs(self, nbrs, pos, reach, scanners, capacity):
        """The pairs of ``scanners`` (K,) with r < max(reach_i, reach_j) at ``pos``, found afresh (module
        function ``active_pairs``; rows of twice the list's row capacity): (i, j, count, flag)."""
        d = nbrs.data
        return active_pairs(pos, reach, scanners, nbrs.box, nbrs.periodic, d.grid, len(d.group_capacity),
                            tuple(d.cell_capacity[1:]), 2 * max(d.row_capacity), capacity)

    def rescan(self, nbrs, pos, reach, scanners):
        """The pairs of ``scanners`` (K,) with r < max(reach_i, reach_j) at ``pos``, uncompacted (flat (i, j),
        sentinel N) with the flag of ``scanner_rows``: the re-search of a partial rebuild
        (``neighbours.partial_rebuild``)."""
        d = nbrs.data
        return scanner_rows(pos, reach, scanners, nbrs.box, nbrs.periodic, d.grid, len(d.group_capacity),
                            tuple(d.cell_capacity[1:]), 2 * max(d.row_capacity), block=1024)

    def grown(self, old, failed, capacity_factor):
        occ, sizes, rows = (np.asarray(x) for x in (failed.data.occupancy, failed.data.sizes, failed.data.rows))
        d = old.data
        return dict(min_cell_capacity=tuple(grow_capacity(o, c, capacity_factor) for o, c in zip(occ, d.cell_capacity)),
                    min_row_capacity=tuple(grow_capacity(r, c, capacity_factor) for r, c in zip(rows, d.row_capacity)),
                    min_group_capacity=tuple(grow_capacity(g, c, capacity_factor)
                                             for g, c in zip(sizes, d.group_capacity)))

    def harmonize(self, lists):
        return harmonize_capacities([nb.data for nb in lists])

    def loaded(self, nbrs, template):
        # a checkpoint of the (fullest cell, fullest run) layout: the fullest cell kept, the sequence lengths
        # taken from the template (allocated at the same reference state) -- they only size reallocations
        occ, new = nbrs.data.occupancy, template.data.occupancy
        if occ is None or new is None or occ.shape == new.shape:
            return nbrs
        occ = jnp.concatenate([occ[:1], new[1:]]).astype(new.dtype)
        return dataclasses.replace(nbrs, data=dataclasses.replace(nbrs.data, occupancy=occ))

    def describe(self, data):
        return {"grid": list(data.grid), "cell_capacity": data.cell_capacity,
                "group_capacity": list(data.group_capacity), "row_capacity": list(data.row_capacity)}

    def restore(self, template, meta):
        cell_cap = meta["cell_capacity"]
        # (a checkpoint written before the per-group sequence capacities existed holds one number or (cell,
        # run): the template's capacities serve instead -- they set only how many trips a read takes, never
        # which pairs are listed or their order, so the run continues bit for bit)
        fits = isinstance(cell_cap, list) and len(cell_cap) == 1 + len(meta["group_capacity"])
        return dataclasses.replace(
            template.data, grid=tuple(meta["grid"]),
            cell_capacity=tuple(int(c) for c in cell_cap) if fits else template.data.cell_capacity,
            group_capacity=tuple(meta["group_capacity"]), row_capacity=tuple(meta["row_capacity"]))


BACKEND = Cells()
