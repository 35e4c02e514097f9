"""A hand-written cell-list pair search with per-particle radii (the ``cells`` neighbour backend).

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
   (2 w_i + 1)^(D-1) runs, each padded to the largest run (``cell_capacity``), rather than (2 w_i + 1)^D cells
   each padded to the fullest cell.  The grid has ~2 cells per largest radius (W = 2 for uniform h): the runs
   then cover (5/2)^3 ~ 16 R^3 rather than 27+ R^3, and a candidate test costs ~10-30 ns against jax-md's
   ~1 us per listed pair;
3. the kept pairs are compacted per particle (one ``row_capacity`` for all groups), in blocks so memory stays
   bounded.  A block reads as many slots per run as the fullest run seen at allocation (x capacity factor)
   holds; a block with a fuller run (wide particles next to dense gas, at a contact) takes a slower path that
   reads (2 w + 1) x the fullest-cell capacity, so only a cell over its capacity forces a reallocation.

Every capacity overflow is reported (never silently dropped).  Periodic sides with fewer than three cells
use every cell along that side once (so no candidate is seen twice); open boxes clamp positions to the grid,
which keeps the search exact for particles outside it (at a cost in efficiency).
"""
from __future__ import annotations

import functools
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


def _cells(pos, box, shape, periodic):
    box = jnp.asarray(box, pos.dtype)
    n_cells = jnp.asarray(shape, jnp.int32)
    c = jnp.floor(pos / (box / n_cells)).astype(jnp.int32)
    c = jnp.mod(c, n_cells) if periodic else jnp.clip(c, 0, n_cells - 1)
    return c


def _ravel(c, shape):
    idx = jnp.zeros(c.shape[:-1], jnp.int32)
    for d, n in enumerate(shape):
        idx = idx * n + c[..., d]
    return idx


def _stencil_cells(cell, offsets, shape: tuple, periodic: bool):
    """Flat ids (B, S) of the stencil cells around cells (B, D) and whether each is inside the grid (open
    boxes clamp; periodic ones wrap)."""
    n_cells = jnp.asarray(shape, jnp.int32)
    nc = cell[:, None, :] + offsets[None, :, :]
    if periodic:
        return _ravel(jnp.mod(nc, n_cells), shape), jnp.ones(nc.shape[:2], bool)
    inside = jnp.all((nc >= 0) & (nc < n_cells), axis=-1)
    return _ravel(jnp.clip(nc, 0, n_cells - 1), shape), inside


def stencil_widths(radius, cell_side, levels: int):
    """Half-width (in cells) of the stencil each particle needs: ceil(R_i / cell side), at least 1."""
    return jnp.clip(jnp.ceil(radius / cell_side).astype(jnp.int32), 1, levels)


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


def _runs(cell, w: int, shape: tuple, periodic: bool, starts, ends):
    """The candidate runs of stencil width ``w`` around cells (B, D): the (2w+1)^(D-1) columns of cells along
    the last axis, each a contiguous range of the cell-sorted order (cells are raveled last-axis-fastest),
    plus a second range where a periodic column wraps.  Returns (a1, l1, a2, l2), each (B, C)."""
    dim = len(shape)
    nz = shape[-1]
    offsets = stencil(shape[:-1], periodic, w) if dim > 1 else np.zeros((1, 0), np.int32)   # (C, D-1)
    base = jnp.zeros((cell.shape[0], offsets.shape[0]), jnp.int32)
    inside = jnp.ones(base.shape, bool)
    for d in range(dim - 1):
        c = cell[:, d][:, None] + offsets[None, :, d]
        if periodic:
            c = jnp.mod(c, shape[d])
        else:
            inside = inside & (c >= 0) & (c < shape[d])
            c = jnp.clip(c, 0, shape[d] - 1)
        base = base * shape[d] + c
    base = base * nz
    z = cell[:, -1][:, None]
    if periodic and nz < 2 * w + 1:   # the whole column, once
        a1, e1 = starts[base], ends[base + nz - 1]
        zero = jnp.zeros_like(a1)
        return a1, jnp.where(inside, e1 - a1, 0), zero, zero
    z0, z1 = z - w, z + w
    a1 = starts[base + jnp.maximum(z0, 0)]
    l1 = jnp.where(inside, ends[base + jnp.minimum(z1, nz - 1)] - a1, 0)
    if not periodic:
        zero = jnp.zeros_like(a1)
        return a1, l1, zero, zero
    low, high = z0 < 0, z1 >= nz          # (2w+1 <= nz: at most one end wraps)
    a2 = jnp.where(low, starts[base + jnp.where(low, nz + z0, 0)], starts[base])
    e2 = jnp.where(low, ends[base + nz - 1], ends[base + jnp.where(high, z1 - nz, 0)])
    l2 = jnp.where(inside & (low | high), e2 - a2, 0)
    return a1, l1, a2, l2


@functools.partial(jax.jit, static_argnames=("box", "periodic", "shape", "cell_capacity", "group_capacity",
                                             "row_capacity", "block"))
def search(pos, radius, box, periodic: bool, shape: tuple, cell_capacity: tuple, group_capacity: tuple,
           row_capacity: tuple, block: int = 1024):
    """Owned pairs, grouped by stencil width w = 1..len(group_capacity) (cell side = min box/shape).

    A particle of width w scans (2w+1)^(D-1) *runs*: the columns of 2w+1 cells along the last axis, each
    contiguous in the cell-sorted order.  ``cell_capacity = (cell, run)``: a block of scanners whose fullest
    run holds at most ``run`` particles reads ``run`` slots per run (the fast path, sized from the runs seen);
    any other block reads (2w+1) x ``cell`` slots, which holds every run as long as no cell holds more than
    ``cell`` particles -- so a flow that mixes wide and dense particles (a contact) costs time, not a
    reallocation.  Each particle keeps at most max(``row_capacity``) pairs.

    Returns (i, j) flat arrays (N x max(row_capacity); sentinel N), the occupancy statistics ((fullest cell,
    fullest run) (2,), particles per group (W,), max row count per group (W,)) and an overflow flag (a cell
    over ``cell``, a group over its capacity or a row over ``row_capacity``).  ``radius`` (N,) is each
    particle's search radius R_i <= W x cell side.
    """
    n, dim = pos.shape
    levels = len(group_capacity)
    cap_cell, cap_run = (int(c) for c in cell_capacity)
    cell_side = min(b / g for b, g in zip(box, shape))
    cell = _cells(pos, box, shape, periodic)
    cid = _ravel(cell, shape)
    order = jnp.argsort(cid).astype(jnp.int32)
    sorted_cid = cid[order]
    # candidates are read from cell-sorted, per-axis copies: each run is contiguous (cache-friendly gathers)
    x_sorted = [pos[order, d] for d in range(dim)]
    x_axes = [pos[:, d] for d in range(dim)]
    radius_sorted = radius[order]
    n_total = int(np.prod(shape))
    starts = jnp.searchsorted(sorted_cid, jnp.arange(n_total, dtype=jnp.int32), side="left").astype(jnp.int32)
    ends = jnp.searchsorted(sorted_cid, jnp.arange(n_total, dtype=jnp.int32), side="right").astype(jnp.int32)
    max_cell = jnp.max(ends - starts)
    width = stencil_widths(radius, cell_side, levels)
    # every group's rows are ``row_cap`` wide (owned pairs per particle ~ N_ngb whatever its width, so one
    # capacity serves all and a particle changing group cannot overflow an empty group's rows)
    row_cap = max(row_capacity)

    def candidates(i, runs, k_cap):
        """Kept pairs of scanners i (B,) over their runs read ``k_cap`` slots each: (B, row_cap), counts."""
        ic = jnp.minimum(i, n - 1)
        a1, l1, a2, run = runs
        k = jnp.arange(k_cap, dtype=jnp.int32)[None, None, :]
        slot = jnp.where(k < l1[..., None], a1[..., None] + k, a2[..., None] + (k - l1[..., None]))
        ok = (k < run[..., None]).reshape(slot.shape[0], -1)
        slot = jnp.clip(slot, 0, n - 1).reshape(slot.shape[0], -1)   # (B, C*K) into the sorted arrays
        j = order[slot]
        r2 = min_image_r2([x[ic][:, None] for x in x_axes], [x[slot] for x in x_sorted], box, periodic)
        r_i = radius[ic][:, None]
        r_j = radius_sorted[slot]
        own = (r_i > r_j) | ((r_i == r_j) & (ic[:, None] < j))
        keep = ok & (r2 < r_i * r_i) & own & (j != ic[:, None])
        return _compact_rows(keep, j, row_cap, n, segment=k_cap)

    def scan_group(members, w):
        n_blocks = -(-members.shape[0] // block)
        pad = n_blocks * block - members.shape[0]
        ids = jnp.concatenate([members, jnp.full((pad,), n, jnp.int32)]).reshape(n_blocks, block)
        cap_wide = max(cap_run, (2 * w + 1) * cap_cell)

        def one_block(i):
            # members are sorted with the padding last: blocks of padding only are skipped
            return jax.lax.cond(i[0] < n, scan_block, empty_block, i)

        def empty_block(i):
            return (jnp.full((i.shape[0], row_cap), n, jnp.int32), jnp.zeros(i.shape[0], jnp.int32),
                    jnp.zeros((), jnp.int32))

        def scan_block(i):
            real = i < n
            a1, l1, a2, l2 = _runs(cell[jnp.minimum(i, n - 1)], w, shape, periodic, starts, ends)   # (B, C)
            run = jnp.where(real[:, None], l1 + l2, 0)
            runs = (a1, l1, a2, run)
            most = jnp.max(run)
            out, count = jax.lax.cond(most <= cap_run, lambda r: candidates(i, r, cap_run),
                                      lambda r: candidates(i, r, cap_wide), runs)
            return jnp.where(real[:, None], out, n), count, most

        gj, rc, occ = jax.lax.map(one_block, ids)
        return gj.reshape(-1, row_cap)[: members.shape[0]], jnp.max(rc), jnp.max(occ)

    # each group's real rows come first, so the groups are stacked with each written over the padding tail of
    # the previous: the first N rows then hold every particle's row, at no more cost than one group
    rows_i = jnp.full((n + max(group_capacity),), n, jnp.int32)
    rows_j = jnp.full((n + max(group_capacity), row_cap), n, jnp.int32)
    offset = jnp.zeros((), jnp.int32)
    group_sizes, max_rows, max_run = [], [], []
    for w in range(1, levels + 1):
        in_group = width == w
        size = jnp.sum(in_group.astype(jnp.int32))
        members = jnp.nonzero(in_group, size=group_capacity[w - 1], fill_value=n)[0].astype(jnp.int32)
        gj, mr, occ = scan_group(members, w)
        rows_i = jax.lax.dynamic_update_slice(rows_i, members, (offset,))
        rows_j = jax.lax.dynamic_update_slice(rows_j, gj, (offset, jnp.zeros((), jnp.int32)))
        offset = (offset + jnp.minimum(size, group_capacity[w - 1])).astype(jnp.int32)
        group_sizes.append(size)
        max_rows.append(mr)
        max_run.append(occ)
    group_sizes = jnp.stack(group_sizes)
    max_rows = jnp.stack(max_rows)
    occupancy = jnp.stack([max_cell, jnp.max(jnp.stack(max_run))]).astype(jnp.int32)
    overflow = ((max_cell > cap_cell) | jnp.any(group_sizes > jnp.asarray(group_capacity))
                | jnp.any(max_rows > row_cap))
    i_flat = jnp.broadcast_to(rows_i[:n, None], (n, row_cap)).reshape(-1)
    return i_flat, rows_j[:n].reshape(-1), occupancy, group_sizes, max_rows, overflow


def host_statistics(pos, radius, box, periodic: bool, shape: tuple, levels: int, block: int = 4096):
    """The occupancy statistics of ``search`` computed on the host (numpy and scipy's k-d tree, so sizing a
    list compiles nothing): ((fullest cell, fullest run), particles per width group (W,), most owned pairs
    of a particle per group (W,)) and the total number of owned pairs.  Cells and widths are computed in
    the arrays' own precision, as on the device; distances in float64, so a pair within rounding of a
    radius may be counted differently (the capacities carry headroom for that)."""
    from scipy.spatial import cKDTree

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
    # fullest run: per column of cells along the last axis, counts summed over each scanner's z window
    nz = shape[-1]
    columns = counts.reshape(-1, nz)
    wrap = np.concatenate([columns] * 3, axis=1) if periodic else columns
    cum = np.concatenate([np.zeros((columns.shape[0], 1), np.int64), np.cumsum(wrap, axis=1)], axis=1)
    fullest_run = 0
    for w in range(1, levels + 1):
        members = np.nonzero(width == w)[0]
        offsets = stencil(shape[:-1], periodic, w) if dim > 1 else np.zeros((1, 0), np.int32)
        for start in range(0, members.shape[0], block):
            c = cell[members[start:start + block]]
            col = np.zeros((c.shape[0], offsets.shape[0]), np.int64)
            inside = np.ones(col.shape, bool)
            for d in range(dim - 1):
                x = c[:, d][:, None] + offsets[None, :, d]
                if periodic:
                    x = np.mod(x, shape[d])
                else:
                    inside &= (x >= 0) & (x < shape[d])
                    x = np.clip(x, 0, shape[d] - 1)
                col = col * shape[d] + x
            z = c[:, -1][:, None]
            if periodic and nz < 2 * w + 1:
                run = cum[col, nz] - cum[col, 0]
            elif periodic:
                run = cum[col, z + w + nz + 1] - cum[col, z - w + nz]
            else:
                run = cum[col, np.minimum(z + w, nz - 1) + 1] - cum[col, np.maximum(z - w, 0)]
            fullest_run = max(fullest_run, int(np.max(np.where(inside, run, 0))))
    group_sizes = np.bincount(width - 1, minlength=levels)[:levels]
    # owned pairs (r < R_i, i the larger radius, ties: the smaller index) from a k-d tree, a block at a time
    x = np.asarray(pos, np.float64)
    r = np.asarray(radius, np.float64)
    if periodic:
        b = np.asarray(box, np.float64)
        x = np.mod(x, b)
        x = np.where(x >= b, x - b, x)
    tree = cKDTree(x, boxsize=np.asarray(box, np.float64) if periodic else None)
    rows = np.zeros(n, np.int64)
    for start in range(0, n, block):
        i = np.arange(start, min(n, start + block))
        balls = tree.query_ball_point(x[i], np.nextafter(r[i], 0), return_sorted=False)
        owner = np.repeat(i, [len(ball) for ball in balls])
        other = np.concatenate([np.asarray(ball, np.int64) for ball in balls]) if i.size else owner
        own = (other != owner) & ((r[owner] > r[other]) | ((r[owner] == r[other]) & (owner < other)))
        rows[i] = np.bincount(owner[own] - start, minlength=i.size)
    max_rows = np.array([int(rows[width == w].max()) if (width == w).any() else 0 for w in range(1, levels + 1)])
    occupancy = (int(counts.max()), fullest_run)
    return occupancy, tuple(int(s) for s in group_sizes), tuple(int(m) for m in max_rows), int(rows.sum())


def compact_pairs(i, j, n: int, capacity: int):
    """Flat candidate (i, j) with sentinels -> compact arrays of ``capacity`` and the total count."""
    keep = j < n
    slot = jnp.cumsum(keep.astype(jnp.int32)) - 1
    count = jnp.sum(keep.astype(jnp.int32))
    tgt = jnp.where(keep, slot, capacity)
    out_i = jnp.full((capacity,), n, jnp.int32).at[tgt].set(i, mode="drop")
    out_j = jnp.full((capacity,), n, jnp.int32).at[tgt].set(j, mode="drop")
    return out_i, out_j, count


# --- multi-level grids (the ``levels`` backend) ----------------------------------------------------------------
#
# For strongly varying h (a cluster: h spans a factor 10-30 from the core to the outskirts) one grid cannot suit
# every particle: the ``search`` above then scans (2w+1)^D cells of the largest occupancy for every wide
# particle.  Here each particle j is binned on the grid of its own level l_j, cells of side c_l = c_0 2^l with
# c_{l-1} < R_j <= c_l.  A pair with R_i >= R_j is found by the particle with the *smaller* radius, j: on the
# grid of level l_i >= l_j the partner lies in the 3^D cells around j (r < R_i <= c_{l_i}).  So every particle
# scans 3^D cells on its own and every coarser level, each with that level's occupancy (bounded: a level-l
# cell holds particles whose radii are at least half its side), and blocks of spatially sorted particles skip
# the levels that have no particle near them.


def _row_ranks(keep, segment: int):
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


def _compact_rows(keep, j, row_cap: int, n: int, segment: int = 0):
    """Per row, the kept j moved to the front of a (rows, row_cap) array (sentinel n), and the kept counts.
    ``segment``: a divisor of the row length for the running count (see ``_row_ranks``); 0 = cumsum."""
    if segment:
        rs = _row_ranks(keep, segment) - 1
    else:
        rs = jnp.cumsum(keep.astype(jnp.int32), axis=1) - 1
    tgt = jnp.where(keep & (rs < row_cap), rs, row_cap)
    rows = jnp.broadcast_to(jnp.arange(j.shape[0])[:, None], j.shape)
    out = jnp.full((j.shape[0], row_cap), n, jnp.int32).at[rows, tgt].set(j, mode="drop")
    return out, jnp.sum(keep.astype(jnp.int32), axis=1).astype(jnp.int32)


def level_of(radius, c0: float, levels: int):
    """Grid level of each particle: the smallest l with c0 2^l >= radius (clipped to [0, levels - 1])."""
    lv = jnp.ceil(jnp.log2(jnp.maximum(radius, 1e-300) / c0)).astype(jnp.int32)
    return jnp.clip(lv, 0, levels - 1)


def level_occupancy(pos, radius, box, c0: float, shapes: tuple) -> tuple:
    """Host-side (numpy) largest number of level-l particles in one level-l cell, per level (at least 1)."""
    levels = len(shapes)
    lv = np.clip(np.ceil(np.log2(np.maximum(radius, 1e-300) / c0)).astype(np.int64), 0, levels - 1)
    out = []
    for k, shape in enumerate(shapes):
        sel = pos[lv == k]
        if not sel.shape[0]:
            out.append(1)
            continue
        n_cells = np.asarray(shape)
        c = np.clip(np.floor(sel / (np.asarray(box) / n_cells)).astype(np.int64), 0, n_cells - 1)
        _, counts = np.unique(np.ravel_multi_index(c.T, shape), return_counts=True)
        out.append(int(counts.max()))
    return tuple(out)


def level_shapes(box, c_top: float, levels: int) -> tuple:
    """Grid shapes of the levels, finest first: cells of side >= c_top / 2^(levels - 1 - l)."""
    return tuple(grid_shape(box, c_top / 2.0 ** (levels - 1 - lv)) for lv in range(levels))


@functools.partial(jax.jit, static_argnames=("box", "periodic", "c0", "shapes", "cell_capacity", "row_capacity",
                                             "block"))
def search_levels(pos, radius, box, periodic: bool, c0: float, shapes: tuple, cell_capacity: tuple,
                  row_capacity: tuple, block: int = 256):
    """Owned pairs on multi-level grids (see above): each pair (i, j) with r_ij < max(R_i, R_j) once.

    Returns (i, j) flat arrays (levels x N x row_capacity[l]; sentinel N), the occupancy statistics (max
    level-l particles in a level-l cell (L,), particles per level (L,), max pairs kept by a level-l particle
    (L,)) and an overflow flag.  ``c0``: the finest cell side; radii must not exceed c0 2^(L-1).
    """
    n, dim = pos.shape
    levels = len(shapes)
    lev = level_of(radius, c0, levels)
    grids = []
    occ = []
    for lv in range(levels):
        cell = _cells(pos, box, shapes[lv], periodic)
        cid = _ravel(cell, shapes[lv])
        key = jnp.where(lev == lv, cid, int(np.prod(shapes[lv])))   # other levels sort last
        order = jnp.argsort(key)
        skey = key[order]
        own = jnp.searchsorted(skey, cid, side="right") - jnp.searchsorted(skey, cid, side="left")
        occ.append(jnp.max(jnp.where(lev == lv, own, 0)))
        grids.append((cell, skey, order, [pos[order, d] for d in range(dim)], radius[order]))
    occ = jnp.stack(occ)
    # scanners sorted by their cell on the coarsest grid, so a block of them is compact in space
    top = _ravel(grids[-1][0], shapes[-1])

    def scan_group(g):
        members = jnp.argsort(jnp.where(lev == g, top, np.iinfo(np.int32).max)).astype(jnp.int32)
        members = jnp.where(lev[members] == g, members, n)
        n_blocks = -(-n // block)
        ids = jnp.concatenate([members, jnp.full((n_blocks * block - n,), n, jnp.int32)]).reshape(n_blocks, block)
        row_cap = row_capacity[g]

        def scan_level(lv, i):
            cell, skey, order, pos_s, rad_s = grids[lv]
            real = i < n
            ic = jnp.minimum(i, n - 1)
            offsets = jnp.asarray(stencil(shapes[lv], periodic, 1))
            ncid, inside = _stencil_cells(cell[ic], offsets, shapes[lv], periodic)
            start = jnp.searchsorted(skey, ncid, side="left")
            cnt = jnp.where(inside & real[:, None], jnp.searchsorted(skey, ncid, side="right") - start, 0)
            n_rows = i.shape[0]

            def gather(k):
                # candidates in the first k slots of each stencil cell (k >= the block's largest count), kept
                # pairs compacted into (B, row_cap)
                def run(_):
                    k_range = jnp.arange(k, dtype=jnp.int32)
                    shape = (n_rows, offsets.shape[0] * k)
                    slot = jnp.clip((start[..., None] + k_range).reshape(shape), 0, n - 1)
                    ok = (k_range < cnt[..., None]).reshape(shape)
                    j = order[slot]
                    r2 = min_image_r2([pos[ic, d][:, None] for d in range(dim)], [x[slot] for x in pos_s], box,
                                      periodic)
                    r_i = radius[ic][:, None]
                    r_j = rad_s[slot]
                    # j has the larger radius (ties: the smaller index), so this scanner owns the pair
                    keep = (ok & (r2 < r_j * r_j) & ((r_j > r_i) | ((r_j == r_i) & (j < ic[:, None])))
                            & (j != ic[:, None]))
                    return _compact_rows(keep, j.astype(jnp.int32), row_cap, n)
                return run

            def skip(_):
                return jnp.full((n_rows, row_cap), n, jnp.int32), jnp.zeros(n_rows, jnp.int32)

            # capacity tiers: a block whose stencil cells hold few particles of this level (the common case
            # for coarse levels seen from the dense parts) gathers only as many slots as it needs
            cap = cell_capacity[lv]
            tiers = sorted({min(16, cap), cap})
            most = jnp.max(cnt)
            branch = jnp.where(most == 0, 0, 1 + jnp.minimum(jnp.searchsorted(jnp.asarray(tiers), most),
                                                            len(tiers) - 1))
            return jax.lax.switch(branch, [skip] + [gather(k) for k in tiers], None)

        def scan_block(i):
            parts = [scan_level(lv, i) for lv in range(g, levels)]
            j = jnp.concatenate([p[0] for p in parts], axis=1)
            row_count = sum(p[1] for p in parts)
            out, _ = _compact_rows(j < n, j, row_cap, n)
            return jnp.broadcast_to(i[:, None], out.shape), out, row_count.astype(jnp.int32)

        def empty_block(i):
            return (jnp.broadcast_to(i[:, None], (i.shape[0], row_cap)), jnp.full((i.shape[0], row_cap), n, jnp.int32),
                    jnp.zeros(i.shape[0], jnp.int32))

        gi, gj, rc = jax.lax.map(lambda i: jax.lax.cond(i[0] < n, scan_block, empty_block, i), ids)
        return gi.reshape(-1)[: n * row_cap], gj.reshape(-1)[: n * row_cap], jnp.max(rc)

    all_i, all_j, max_rows = [], [], []
    for g in range(levels):
        gi, gj, mr = scan_group(g)
        all_i.append(gi)
        all_j.append(gj)
        max_rows.append(mr)
    sizes = jnp.stack([jnp.sum((lev == g).astype(jnp.int32)) for g in range(levels)])
    max_rows = jnp.stack(max_rows)
    # (radii beyond the coarsest cells, c0 2^(L-1) = the list's cutoff, are flagged by the caller's cutoff check)
    overflow = jnp.any(occ > jnp.asarray(cell_capacity)) | jnp.any(max_rows > jnp.asarray(row_capacity))
    return jnp.concatenate(all_i), jnp.concatenate(all_j), occ, sizes, max_rows, overflow
