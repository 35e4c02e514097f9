"""The ``levels`` backend: multi-level grids, a grid per factor 2 in radius, for h spanning decades
(clusters, collapses).

For strongly varying h (a cluster: h spans a factor 10-30 from the core to the outskirts) one grid cannot suit
every particle: the ``cells`` search then scans (2w+1)^D cells of the largest occupancy for every wide
particle.  Here each particle j is binned on the grid of its own level l_j, cells of side c_l = c_0 2^l with
c_{l-1} < R_j <= c_l.  A pair with R_i >= R_j is found by the particle with the *smaller* radius, j: on the
grid of level l_i >= l_j the partner lies in the 3^D cells around j (r < R_i <= c_{l_i}).  So every particle
scans 3^D cells on its own and every coarser level, each with that level's occupancy (bounded: a level-l
cell holds particles whose radii are at least half its side), and blocks of spatially sorted particles skip
the levels that have no particle near them.  Capacities are sized on the host (scipy's k-d tree, so
allocating compiles nothing but the search) and rounded up, so that the reallocations of a run mostly reuse
compiled shapes.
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
    compact_rows,
    fold_occupancy,
    grid_shape,
    grow_capacity,
    harmonize_capacities,
    ravel,
    stencil,
    stencil_cells,
)


def level_of(radius, c0: float, levels: int):
    """Grid level of each particle: the smallest l with c0 2^l >= radius (clipped to [0, levels - 1]).
    On the host for a numpy ``radius`` (in its precision), else with jax."""
    xp = np if isinstance(radius, np.ndarray) else jnp
    lv = xp.ceil(xp.log2(xp.maximum(radius, 1e-300) / c0)).astype(xp.int32)
    return xp.clip(lv, 0, levels - 1)


def level_occupancy(pos, radius, box, c0: float, shapes: tuple) -> tuple:
    """Host-side (numpy) largest number of level-l particles in one level-l cell, per level (at least 1)."""
    levels = len(shapes)
    lv = level_of(np.asarray(radius), c0, levels)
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
        cell = cell_coords(pos, box, shapes[lv], periodic)
        cid = ravel(cell, shapes[lv])
        key = jnp.where(lev == lv, cid, int(np.prod(shapes[lv])))   # other levels sort last
        order = jnp.argsort(key)
        skey = key[order]
        own = jnp.searchsorted(skey, cid, side="right") - jnp.searchsorted(skey, cid, side="left")
        occ.append(jnp.max(jnp.where(lev == lv, own, 0)))
        grids.append((cell, skey, order, [pos[order, d] for d in range(dim)], radius[order]))
    occ = jnp.stack(occ)
    # scanners sorted by their cell on the coarsest grid, so a block of them is compact in space
    top = ravel(grids[-1][0], shapes[-1])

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
            ncid, inside = stencil_cells(cell[ic], offsets, shapes[lv], periodic)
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
                    return compact_rows(keep, j.astype(jnp.int32), row_cap, n)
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
            out, _ = compact_rows(j < n, j, row_cap, n)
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


# --- the backend ------------------------------------------------------------------------------------------------

@functools.partial(jax.tree_util.register_dataclass, data_fields=["occupancy", "sizes", "rows"],
                   meta_fields=["grid", "cell_capacity", "group_capacity", "row_capacity"])
@dataclass(frozen=True)
class LevelsData:
    """The ``levels`` backend's state: the occupancy seen at the rebuilds so far (sticky maxima; None before
    the first): ``occupancy`` (most level-l particles in a level-l cell, per level), ``sizes`` (particles
    per level), ``rows`` (most pairs kept by a level-l particle); and the static grids (``grid``: the
    shapes, finest first) and capacities of ``search_levels`` (``group_capacity`` is N per level: kept for
    the checkpoint layout)."""

    occupancy: Any = None
    sizes: Any = None
    rows: Any = None
    grid: tuple = ()
    cell_capacity: tuple = ()
    group_capacity: tuple = ()
    row_capacity: tuple = ()


def _round_up(x: int, step: int) -> int:
    return int(step * math.ceil(x / step))


class Levels(BackendObject):
    """Multi-level grids (see the module docstring).  Capacity keywords: ``min_cell_capacity``,
    ``min_row_capacity`` (per level)."""

    name = "levels"

    def allocate(self, box, periodic, pos, h, *, hmax, skin, capacity_factor, min_capacity, cutoff,
                 min_cell_capacity=(), min_row_capacity=()) -> Neighbours:
        """Size the multi-level grids on the host (scipy's k-d tree: no compilation), then fill the list with
        the device search.  Capacities are rounded up (cells and rows to multiples of 8, pairs of 1024)."""
        from scipy.spatial import cKDTree

        min_cell, min_row = min_cell_capacity, min_row_capacity
        pos_np = np.asarray(pos, np.float64)
        radius = (1.0 + skin) * np.asarray(h, np.float64)
        n = pos_np.shape[0]
        # levels from the spread of the radii: the finest cells hold the smallest radius, at most 10 levels
        levels = int(min(10, max(1, 1 + math.ceil(math.log2(cutoff / float(radius.min()))))))
        min_cell = tuple(min_cell) if isinstance(min_cell, tuple) and len(min_cell) == levels else (0,) * levels
        min_row = tuple(min_row) if len(min_row) == levels else (0,) * levels
        shapes = level_shapes(box, cutoff, levels)
        c0 = cutoff / 2.0 ** (levels - 1)
        occ = level_occupancy(pos_np, radius, box, c0, shapes)
        # pairs owned per scanner (the smaller radius, ties: the larger index) and their total, from a k-d tree
        tree = cKDTree(np.mod(pos_np, box) if periodic else pos_np, boxsize=np.asarray(box) if periodic else None)
        balls = tree.query_ball_point(np.mod(pos_np, box) if periodic else pos_np, radius)
        owner = np.repeat(np.arange(n), [len(b) for b in balls])          # i: the particle whose radius reaches j
        other = np.concatenate([np.asarray(b, np.int64) for b in balls]) if n else np.zeros(0, np.int64)
        own = (other != owner) & ((radius[owner] > radius[other])
                                  | ((radius[owner] == radius[other]) & (owner < other)))
        rows = np.bincount(other[own], minlength=n)                         # kept by scanner `other`
        lv = level_of(radius, c0, levels)
        rows_per_level = [int(rows[lv == k].max()) if (lv == k).any() else 1 for k in range(levels)]
        count = int(own.sum())
        grow = lambda x, lo=0: max(_round_up(math.ceil(int(x) * capacity_factor) + 2, 8), int(lo))
        capacity = max(_round_up(math.ceil(count * capacity_factor) + 16, 1024), int(min_capacity))
        data = LevelsData(grid=shapes, cell_capacity=tuple(grow(o, m) for o, m in zip(occ, min_cell)),
                          group_capacity=(n,) * levels,
                          row_capacity=tuple(grow(r, m) for r, m in zip(rows_per_level, min_row)))
        nb = Neighbours(
            i=jnp.full((capacity,), n, jnp.int32), j=jnp.full((capacity,), n, jnp.int32),
            n_pairs=jnp.zeros((), jnp.int32), ref_pos=pos, ref_h=h, overflow=jnp.asarray(False),
            cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), data=data,
            cutoff=float(cutoff), skin=float(skin), box=box, periodic=periodic, backend=self)
        nb = rebuild_jit(nb, pos, h)
        return dataclasses.replace(nb, rebuilds=jnp.zeros((), jnp.int32))

    def search(self, nbrs, pos, h):
        d = nbrs.data
        levels = len(d.grid)
        ci, cj, occ, sizes, rows, over = search_levels(pos, (1.0 + nbrs.skin) * h, nbrs.box, nbrs.periodic,
                                                       nbrs.cutoff / 2.0 ** (levels - 1), d.grid, d.cell_capacity,
                                                       d.row_capacity)
        i, j, count = compact_pairs(ci, cj, pos.shape[0], nbrs.capacity)
        return i, j, count, fold_occupancy(d, occ, sizes, rows), over

    def grown(self, old, failed, capacity_factor):
        occ, rows = np.asarray(failed.data.occupancy), np.asarray(failed.data.rows)
        d = old.data
        return dict(min_cell_capacity=tuple(grow_capacity(o, c, capacity_factor) for o, c in zip(occ, d.cell_capacity)),
                    min_row_capacity=tuple(grow_capacity(r, c, capacity_factor) for r, c in zip(rows, d.row_capacity)))

    def harmonize(self, lists):
        return harmonize_capacities([nb.data for nb in lists])

    def describe(self, data):
        return {"grid": list(data.grid), "cell_capacity": data.cell_capacity,
                "group_capacity": list(data.group_capacity), "row_capacity": list(data.row_capacity)}

    def restore(self, template, meta):
        return dataclasses.replace(template.data, grid=tuple(tuple(g) for g in meta["grid"]),
                                   cell_capacity=tuple(int(c) for c in meta["cell_capacity"]),
                                   group_capacity=tuple(meta["group_capacity"]),
                                   row_capacity=tuple(meta["row_capacity"]))


BACKEND = Levels()
