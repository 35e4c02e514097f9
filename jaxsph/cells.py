"""A hand-written cell-list pair search with per-particle radii (the ``cells`` neighbour backend).

jax-md's neighbour list uses one global cutoff: where h varies (a shock tube: h differs by 2 in 3 D, 8 in 1 D)
every particle of the dense side lists all pairs within the *largest* radius, and a rebuild costs ~1 us per
such pair.  Here each pair (i, j) with r_ij < max(R_i, R_j) (R = (1+s) h) is found once, by its *owner*, the
particle with the larger R (ties: the smaller index):

1. particles are binned in a grid of cells of side c >= max R / W (static cell counts; W = ``levels``, chosen
   from the spread of h at allocation) and sorted by cell;
2. particle i scans the (2 w_i + 1)^D cells around its own, w_i = ceil(R_i / c) <= W (particles are grouped
   by w, each group with a static capacity), and keeps the candidates j with r < R_i that it owns -- so a dense
   particle with small R scans few candidates, and a candidate test costs ~10 ns against jax-md's ~1 us per
   listed pair;
3. the kept pairs are compacted per particle (``row_capacity`` per group), in blocks so memory stays bounded.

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


@functools.partial(jax.jit, static_argnames=("box", "periodic", "displacement", "shape", "cell_capacity",
                                             "group_capacity", "row_capacity", "block"))
def search(pos, radius, box, periodic: bool, displacement, shape: tuple, cell_capacity: int,
           group_capacity: tuple, row_capacity: tuple, block: int = 1024):
    """Owned pairs, grouped by stencil width w = 1..len(group_capacity) (cell side = min box/shape).

    Returns (i, j) flat arrays (sum_w group_capacity[w] x row_capacity[w]; sentinel N), the occupancy
    statistics (max cell occupancy, particles per group (W,), max row count per group (W,)) and an overflow
    flag.  ``radius`` (N,) is each particle's search radius R_i <= W x cell side.
    """
    n, dim = pos.shape
    levels = len(group_capacity)
    cell_side = min(b / g for b, g in zip(box, shape))
    cell = _cells(pos, box, shape, periodic)
    cid = _ravel(cell, shape)
    order = jnp.argsort(cid)
    sorted_cid = cid[order]
    # candidates are read from the cell-sorted copies: each cell is a contiguous run (cache-friendly gathers)
    pos_sorted = pos[order]
    radius_sorted = radius[order]
    n_total = int(np.prod(shape))
    starts = jnp.searchsorted(sorted_cid, jnp.arange(n_total, dtype=jnp.int32), side="left")
    ends = jnp.searchsorted(sorted_cid, jnp.arange(n_total, dtype=jnp.int32), side="right")
    counts = (ends - starts).astype(jnp.int32)
    max_occ = jnp.max(counts)
    k_range = jnp.arange(cell_capacity, dtype=jnp.int32)
    width = stencil_widths(radius, cell_side, levels)

    def scan_group(members, offsets, row_cap):
        n_blocks = -(-members.shape[0] // block)
        pad = n_blocks * block - members.shape[0]
        ids = jnp.concatenate([members, jnp.full((pad,), n, jnp.int32)]).reshape(n_blocks, block)

        def one_block(i):
            # members are sorted with the padding last: blocks of padding only are skipped
            return jax.lax.cond(i[0] < n, scan_block, empty_block, i)

        def empty_block(i):
            return (jnp.broadcast_to(i[:, None], (i.shape[0], row_cap)), jnp.full((i.shape[0], row_cap), n, jnp.int32),
                    jnp.zeros(i.shape[0], jnp.int32))

        def scan_block(i):
            real = i < n
            ic = jnp.minimum(i, n - 1)
            ncid, inside = _stencil_cells(cell[ic], offsets, shape, periodic)  # (B, S)
            cnt = jnp.where(inside, counts[ncid], 0)
            slot = starts[ncid][..., None] + k_range  # (B, S, K)
            ok = (k_range < cnt[..., None]).reshape(slot.shape[0], -1) & real[:, None]
            slot = jnp.clip(slot, 0, n - 1).reshape(slot.shape[0], -1)  # (B, S*K) into the sorted arrays
            j = order[slot]
            dx = jax.vmap(jax.vmap(displacement, (None, 0)), (0, 0))(pos[ic], pos_sorted[slot])
            r2 = jnp.sum(dx * dx, axis=-1)
            r_i = radius[ic][:, None]
            r_j = radius_sorted[slot]
            own = (r_i > r_j) | ((r_i == r_j) & (ic[:, None] < j))
            keep = ok & (r2 < r_i * r_i) & own & (j != ic[:, None])
            rs = jnp.cumsum(keep.astype(jnp.int32), axis=1) - 1
            row_count = jnp.sum(keep.astype(jnp.int32), axis=1)
            tgt = jnp.where(keep & (rs < row_cap), rs, row_cap)
            rows = jnp.broadcast_to(jnp.arange(j.shape[0])[:, None], j.shape)
            out = jnp.full((j.shape[0], row_cap), n, jnp.int32).at[rows, tgt].set(j.astype(jnp.int32), mode="drop")
            out = jnp.where(real[:, None], out, n)
            return jnp.broadcast_to(i[:, None], out.shape), out, row_count.astype(jnp.int32)

        gi, gj, rc = jax.lax.map(one_block, ids)
        return gi.reshape(-1)[: members.shape[0] * row_cap], gj.reshape(-1)[: members.shape[0] * row_cap], \
            jnp.max(rc)

    all_i, all_j, group_sizes, max_rows = [], [], [], []
    for w in range(1, levels + 1):
        in_group = width == w
        group_sizes.append(jnp.sum(in_group.astype(jnp.int32)))
        members = jnp.nonzero(in_group, size=group_capacity[w - 1], fill_value=n)[0].astype(jnp.int32)
        offsets = jnp.asarray(stencil(shape, periodic, w))
        gi, gj, mr = scan_group(members, offsets, row_capacity[w - 1])
        all_i.append(gi)
        all_j.append(gj)
        max_rows.append(mr)
    group_sizes = jnp.stack(group_sizes)
    max_rows = jnp.stack(max_rows)
    overflow = ((max_occ > cell_capacity) | jnp.any(group_sizes > jnp.asarray(group_capacity))
                | jnp.any(max_rows > jnp.asarray(row_capacity)))
    return jnp.concatenate(all_i), jnp.concatenate(all_j), max_occ, group_sizes, max_rows, overflow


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


def _compact_rows(keep, j, row_cap: int, n: int):
    """Per row, the kept j moved to the front of a (rows, row_cap) array (sentinel n), and the kept counts."""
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


@functools.partial(jax.jit, static_argnames=("box", "periodic", "displacement", "c0", "shapes", "cell_capacity",
                                             "row_capacity", "block"))
def search_levels(pos, radius, box, periodic: bool, displacement, c0: float, shapes: tuple, cell_capacity: tuple,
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
        grids.append((cell, skey, order, pos[order], radius[order]))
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
                    dx = jax.vmap(jax.vmap(displacement, (None, 0)), (0, 0))(pos[ic], pos_s[slot])
                    r2 = jnp.sum(dx * dx, axis=-1)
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
