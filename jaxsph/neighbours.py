"""Neighbour lists: jax-md cell lists (``space`` + ``partition``), compacted to per-pair cutoffs.

The only module that imports jax-md (lazily: the import costs seconds).

How pairs are chosen
--------------------
SPH needs every pair with r_ij < max(h_i, h_j) (h = kernel support radius).  At a *rebuild* we ask jax-md for
all pairs (each once, ``OrderedSparse``) within a global cutoff ``C``, then keep those with

    r_ij < (1 + s) max(h_i, h_j)                                    (s = ``hydro.neighbour_skin``)

compacted into a fixed-capacity list.  The list stays exact (contains every interacting pair) while every
particle k satisfies  |x_k - x_k^ref| <= (3 s / 8) h_k^ref  and  h_k <= (1 + s / 4) h_k^ref: an unlisted pair had
r^ref >= (1+s) M with M = max(h^ref); it can approach by at most (3s/4) M, and max(h) grew to at most
(1 + s/4) M, so r >= (1 + s/4) M >= max(h_i, h_j).  ``update`` checks this every step and rebuilds under
``lax.cond`` only when it fails, so most steps skip the (expensive) rebuild.

The pairs of a step
-------------------
Only ~1/(1 + s)^D of the listed pairs interact (r < max(h_i, h_j)); the rest are the skin.  Every step
therefore first copies the listed pairs with  r_ij < (1 + m) max(hg_i, hg_j)  (m = ``ACTIVE_MARGIN``, hg the
predicted h the step starts its solve from) into a shorter list of ``active_capacity`` slots, in their listed
order (``pairwise.interacting``), and all pair passes of the step run on it: at 32^3 (s = 0.3, m = 0.02) the
passes then cover 1.0 M instead of 2.2 M slots (benchmarks/RESULTS.md).  m bounds how far a step's h may
outgrow its prediction h_pred = h exp(div v dt / D): measured at most 0.1 % on a jittered lattice, 0.5 % in a
3-D and 1.6 % in a 1-D Mach-10 shock tube.  Exactness: the step's solved h must satisfy
h <= (1 + m) hg (then max(h_i, h_j) <= (1 + m) max(hg_i, hg_j) for every pair); if some particle's h grew
more, the step copies the pairs again at the solved h (rebuilding the list too when the criterion above asks
for it) and solves h once more.  That second copy suffices: pairs missing from the first only lower each
rho_i(h), so the first (converged) root bounds the true h from above.  Copying keeps the order, and pairs
beyond the kernel add exact zeros, so the sums are those over the whole list.

Capacity and overflow
---------------------
``C = cutoff_headroom (1 + s) max(h)`` at allocation (headroom 1.1).  If a later rebuild needs
(1 + s) max(h) > C, ``cutoff_exceeded`` is set; if more pairs qualify than the list holds (capacity =
``hydro.capacity_factor`` x the pairs at allocation), or jax-md's own buffer overflows, ``overflow`` is set.
The interacting list holds ``ACTIVE_HEADROOM`` (1.1) x the interacting pairs at allocation (their number
is ~N n_ngb / 2 whatever the compression, since h adapts: it needs less room than the list) and grows by
``capacity_factor`` at a reallocation; more sets ``overflow`` too.  Both flags are data: the run loop
(``simulate``) then reallocates on the host and redoes the chunk, so no pair is ever silently dropped.  Periodic sides must be >= 2 C (minimum image); sides < 3 C disable jax-md's
cell list (O(N^2) search) -- and 1 D always uses the O(N^2) search, since jax-md's cell list is 2/3 D only.

Backends
--------
``jax_md`` (the reference, one global cutoff), ``cells`` (our per-radius cell search on one grid) and
``levels`` (a grid per factor 2 in radius, for h spanning decades): see ``jaxsph.cells``.  Both of ours are
sized on the host (numpy cell counts, scipy's k-d tree), so allocating compiles the search only once.  All list the same pairs; ``empty`` is the list of a run without gas.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

CUTOFF_HEADROOM = 1.1
#: the per-step list keeps pairs with r < (1 + ACTIVE_MARGIN) max(h_i, h_j) at the predicted h (docstring)
ACTIVE_MARGIN = 0.02
#: slots of the per-step list at allocation, per interacting pair then (docstring, "Capacity and overflow")
ACTIVE_HEADROOM = 1.1


class NeighbourError(ValueError):
    """Geometry that no neighbour list can serve (box too small for the smoothing lengths)."""


def _x64() -> bool:
    return bool(jax.config.read("jax_enable_x64"))


def make_space(box: tuple, periodic: bool):
    """(displacement, shift) of jax-md for a periodic box of sides ``box`` or for open (free) space.

    Cached per precision mode: jax-md's closures hold the box as an array of the dtype current when made."""
    return _make_space(box, periodic, _x64())


@functools.lru_cache(maxsize=None)
def _make_space(box: tuple, periodic: bool, x64: bool):
    from jax_md import space

    if periodic:
        return space.periodic(np.asarray(box))
    return space.free()


def _neighbor_fn(box: tuple, periodic: bool, cutoff: float, capacity_multiplier: float):
    return _neighbor_fn_cached(box, periodic, cutoff, capacity_multiplier, _x64())


@functools.lru_cache(maxsize=None)
def _neighbor_fn_cached(box: tuple, periodic: bool, cutoff: float, capacity_multiplier: float, x64: bool):
    from jax_md import partition

    disp, _ = make_space(box, periodic)
    dim = len(box)
    use_cells = dim > 1 and all(cutoff < b / 3.0 for b in box)
    return partition.neighbor_list(
        disp,
        np.asarray(box),
        cutoff,
        dr_threshold=0.0,
        capacity_multiplier=capacity_multiplier,
        disable_cell_list=not use_cells,
        format=partition.OrderedSparse,
    )


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["i", "j", "n_pairs", "ref_pos", "ref_h", "overflow", "cutoff_exceeded", "rebuilds", "jm",
                 "n_active"],
    meta_fields=["cutoff", "skin", "box", "periodic", "backend", "grid", "cell_capacity", "group_capacity",
                 "row_capacity", "active_capacity"],
)
@dataclass(frozen=True)
class Neighbours:
    """A pair list (each pair once, i < j not guaranteed).  Padding entries hold the sentinel N.

    i, j: (P,) int32; n_pairs: pairs found at the last rebuild (may exceed P when ``overflow``);
    ref_pos, ref_h: positions and smoothing lengths at the last rebuild; rebuilds: count since allocation;
    jm: the jax-md ``NeighborList`` within ``cutoff``; for the ``cells`` backend (which keeps its grid and
    capacities ``grid``, ``cell_capacity``, ``group_capacity``, ``row_capacity`` as static fields, and whose
    ``cutoff`` is the largest radius the grid serves) the occupancy seen at rebuilds so far ((fullest cell,
    fullest run), group sizes, max row counts), from which a reallocation is sized.
    active_capacity: slots of the per-step list of interacting pairs (``pairwise.interacting``; 0: the steps
    use this list as it is); n_active: the most interacting pairs a step has found since allocation (may
    exceed ``active_capacity``, which then sets ``overflow``).
    """

    i: jax.Array
    j: jax.Array
    n_pairs: jax.Array
    ref_pos: jax.Array
    ref_h: jax.Array
    overflow: jax.Array
    cutoff_exceeded: jax.Array
    rebuilds: jax.Array
    jm: Any
    cutoff: float = 0.0
    skin: float = 0.3
    box: tuple = ()
    periodic: bool = True
    backend: str = "jax_md"
    grid: tuple = ()
    cell_capacity: Any = 0
    group_capacity: tuple = ()
    row_capacity: tuple = ()
    n_active: Any = 0
    active_capacity: int = 0

    @property
    def capacity(self) -> int:
        return self.i.shape[0]

    @property
    def displacement(self) -> Callable:
        return make_space(self.box, self.periodic)[0]

    @property
    def shift(self) -> Callable:
        return make_space(self.box, self.periodic)[1]

    @property
    def invalid(self):
        """True when the list cannot be trusted (the run loop must reallocate and redo)."""
        return self.overflow | self.cutoff_exceeded


def pair_displacements(box: tuple, periodic: bool, pos, i, j):
    """dx_ij = x_i - x_j (minimum image in a periodic box of sides ``box``) for index arrays i, j; sentinel
    indices give garbage, mask them.  Built axis by axis from gathered coordinates: on CPU that runs ~3x
    faster than jax-md's displacement vmapped over gathered (P, D) rows, with the same values (|dx| < L/2)
    and the same derivative (the identity).  (P, D); ``pair_displacement_components``: the D columns."""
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


def _compact(jm, pos, h, skin, capacity, box, periodic):
    """Keep the jax-md pairs with r < (1+s) max(h_i, h_j), packed into ``capacity`` slots."""
    n = pos.shape[0]
    a, b = jm.idx[0], jm.idx[1]
    valid = (a < n) & (b < n)
    dx = pair_displacements(box, periodic, pos, jnp.minimum(a, n - 1), jnp.minimum(b, n - 1))
    r2 = jnp.sum(dx * dx, axis=-1)
    hmax = jnp.maximum(h[jnp.minimum(a, n - 1)], h[jnp.minimum(b, n - 1)])
    keep = valid & (r2 < ((1.0 + skin) * hmax) ** 2)
    slot = jnp.cumsum(keep.astype(jnp.int32)) - 1
    count = jnp.sum(keep.astype(jnp.int32))
    target = jnp.where(keep, slot, capacity)  # out of range -> dropped
    i = jnp.full((capacity,), n, jnp.int32).at[target].set(a.astype(jnp.int32), mode="drop")
    j = jnp.full((capacity,), n, jnp.int32).at[target].set(b.astype(jnp.int32), mode="drop")
    return i, j, count


BACKENDS = ("jax_md", "cells", "levels")


def empty(box, periodic: bool, dim: int, dtype=jnp.float32) -> Neighbours:
    """The list of a run without gas (dark matter only): no pairs, never rebuilt, never invalid (backend
    ``none``); it still carries the box, so ``shift`` moves particles as in any other run."""
    return Neighbours(i=jnp.zeros((1,), jnp.int32), j=jnp.zeros((1,), jnp.int32), n_pairs=jnp.zeros((), jnp.int32),
                      ref_pos=jnp.zeros((0, dim), dtype), ref_h=jnp.zeros((0,), dtype), overflow=jnp.asarray(False),
                      cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), jm=None,
                      box=tuple(float(b) for b in box), periodic=periodic, backend="none",
                      n_active=jnp.zeros((), jnp.int32))


def allocate(box, periodic: bool, pos, h, skin: float = 0.3, capacity_factor: float = 1.3,
             min_capacity: int = 0, cutoff: float | None = None, jm_extra_capacity: int = 0,
             backend: str = "jax_md", min_cell_capacity: int = 0, min_row_capacity: tuple = (),
             min_group_capacity: tuple = (), min_active_capacity: int = 0) -> Neighbours:
    """Build a neighbour list on the host (not under jit): choose the cutoff and the capacities (the pair
    list's, ``capacity_factor`` x the pairs at (pos, h), and the per-step interacting list's, ``ACTIVE_HEADROOM``
    x the interacting pairs; at least the ``min_*`` given).

    Raises ``NeighbourError`` when a periodic side is shorter than twice the cutoff.
    """
    nb = _allocate_list(box, periodic, pos, h, skin, capacity_factor, min_capacity, cutoff, jm_extra_capacity,
                        backend, min_cell_capacity, min_row_capacity, min_group_capacity)
    from .pairwise import count_interacting

    count = int(count_interacting(nb, jnp.asarray(pos), jnp.asarray(h)))
    active = max(int(math.ceil(count * ACTIVE_HEADROOM)) + 16, int(min_active_capacity))
    return dataclasses.replace(nb, n_active=jnp.zeros((), jnp.int32), active_capacity=active)


def _allocate_list(box, periodic, pos, h, skin, capacity_factor, min_capacity, cutoff, jm_extra_capacity,
                   backend, min_cell_capacity, min_row_capacity, min_group_capacity) -> Neighbours:
    if backend not in BACKENDS:
        raise ValueError(f"unknown neighbour backend {backend!r}; allowed: {', '.join(BACKENDS)}")
    box = tuple(float(x) for x in box)
    pos = jnp.asarray(pos)
    h = jnp.asarray(h)
    hmax = float(jnp.max(h))
    if cutoff is None:
        cutoff = CUTOFF_HEADROOM * (1.0 + skin) * hmax
    _check_box(box, periodic, cutoff, hmax)
    if backend == "levels":
        return _allocate_levels(box, periodic, pos, h, skin, capacity_factor, min_capacity, cutoff,
                                min_cell_capacity, min_row_capacity)
    if backend == "cells":
        return _allocate_cells(box, periodic, pos, h, hmax, skin, capacity_factor, min_capacity, cutoff,
                               min_cell_capacity, min_row_capacity, min_group_capacity)
    nf = _neighbor_fn(box, periodic, float(cutoff), float(capacity_factor))
    jm = nf.allocate(pos, extra_capacity=jm_extra_capacity)
    # count the qualifying pairs (compacting into one slot still counts them all), then size the list
    _, _, count = _compact(jm, pos, h, skin, 1, box, periodic)
    count = int(count)
    capacity = max(int(math.ceil(count * capacity_factor)) + 16, int(min_capacity))
    i, j, count2 = _compact(jm, pos, h, skin, capacity, box, periodic)
    return Neighbours(
        i=i, j=j, n_pairs=jnp.asarray(count2, jnp.int32), ref_pos=pos, ref_h=h,
        overflow=jnp.asarray(bool(jm.did_buffer_overflow)),
        cutoff_exceeded=jnp.asarray((1.0 + skin) * hmax > cutoff),
        rebuilds=jnp.zeros((), jnp.int32), jm=jm, cutoff=float(cutoff), skin=float(skin), box=box,
        periodic=periodic)


def _allocate_cells(box, periodic, pos, h, hmax, skin, capacity_factor, min_capacity, cutoff, min_cell,
                    min_row, min_group, levels=None):
    from . import cells

    if levels is None:  # stencil widths from the spread of h: 2 cells per radius, x ~max/median, at most 8
        levels = 2 * int(min(4, max(1, round(hmax / float(jnp.median(h))))))
    grid = cells.grid_shape(box, cutoff / levels)
    cell_side = min(b / g for b, g in zip(box, grid))
    radius = (1.0 + skin) * h
    n = pos.shape[0]
    # sized on the host (no compilation: the search compiles once, for the list itself)
    occ, _, rows, count = cells.host_statistics(pos, radius, box, periodic, grid, levels)
    grow = lambda x, lo=0: max(int(math.ceil(int(x) * capacity_factor)) + 2, int(lo))
    if len(min_row) != levels or len(min_group) != levels:
        min_row, min_group = (0,) * levels, (0,) * levels
    if not isinstance(min_cell, tuple) or len(min_cell) != 2:
        min_cell = (0, 0)
    nb = Neighbours(
        i=jnp.zeros((0,), jnp.int32), j=jnp.zeros((0,), jnp.int32),
        n_pairs=jnp.zeros((), jnp.int32), ref_pos=pos, ref_h=h, overflow=jnp.asarray(False),
        cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), jm=None,
        cutoff=float(levels * cell_side), skin=float(skin), box=box, periodic=periodic, backend="cells",
        grid=grid, cell_capacity=tuple(grow(o, m) for o, m in zip(occ, min_cell)),
        # every group may hold all particles: blocks of padding are skipped, so this costs nothing and a
        # particle changing group (its h crossing a cell side) can never overflow
        group_capacity=(n,) * levels,
        # one row capacity for all groups (see cells.search)
        row_capacity=(max(grow(r, m) for r, m in zip(rows, min_row)),) * levels)
    capacity = max(int(math.ceil(count * capacity_factor)) + 16, int(min_capacity))
    nb = dataclasses.replace(nb, i=jnp.full((capacity,), n, jnp.int32), j=jnp.full((capacity,), n, jnp.int32))
    nb = _rebuild_jit(nb, pos, h)
    return dataclasses.replace(nb, rebuilds=jnp.zeros((), jnp.int32))


def _round_up(x: int, step: int) -> int:
    return int(step * math.ceil(x / step))


def _allocate_levels(box, periodic, pos, h, skin, capacity_factor, min_capacity, cutoff, min_cell, min_row):
    """Size the multi-level grids on the host (scipy's k-d tree: no compilation), then fill the list with the
    device search.  Capacities are rounded up (cells and rows to multiples of 8, pairs of 1024) so that the
    reallocations of a run mostly reuse compiled shapes."""
    from scipy.spatial import cKDTree

    from . import cells

    pos_np = np.asarray(pos, np.float64)
    radius = (1.0 + skin) * np.asarray(h, np.float64)
    n = pos_np.shape[0]
    # levels from the spread of the radii: the finest cells hold the smallest radius, at most 10 levels
    levels = int(min(10, max(1, 1 + math.ceil(math.log2(cutoff / float(radius.min()))))))
    min_cell = tuple(min_cell) if isinstance(min_cell, tuple) and len(min_cell) == levels else (0,) * levels
    min_row = tuple(min_row) if len(min_row) == levels else (0,) * levels
    shapes = cells.level_shapes(box, cutoff, levels)
    c0 = cutoff / 2.0 ** (levels - 1)
    occ = cells.level_occupancy(pos_np, radius, box, c0, shapes)
    # pairs owned per scanner (the smaller radius, ties: the larger index) and their total, from a k-d tree
    tree = cKDTree(np.mod(pos_np, box) if periodic else pos_np, boxsize=np.asarray(box) if periodic else None)
    balls = tree.query_ball_point(np.mod(pos_np, box) if periodic else pos_np, radius)
    owner = np.repeat(np.arange(n), [len(b) for b in balls])          # i: the particle whose radius reaches j
    other = np.concatenate([np.asarray(b, np.int64) for b in balls]) if n else np.zeros(0, np.int64)
    own = (other != owner) & ((radius[owner] > radius[other])
                              | ((radius[owner] == radius[other]) & (owner < other)))
    rows = np.bincount(other[own], minlength=n)                         # kept by scanner `other`
    lv = np.clip(np.ceil(np.log2(np.maximum(radius, 1e-300) / c0)).astype(np.int64), 0, levels - 1)
    rows_per_level = [int(rows[lv == k].max()) if (lv == k).any() else 1 for k in range(levels)]
    count = int(own.sum())
    grow = lambda x, lo=0: max(_round_up(math.ceil(int(x) * capacity_factor) + 2, 8), int(lo))
    capacity = max(_round_up(math.ceil(count * capacity_factor) + 16, 1024), int(min_capacity))
    nb = Neighbours(
        i=jnp.full((capacity,), n, jnp.int32), j=jnp.full((capacity,), n, jnp.int32),
        n_pairs=jnp.zeros((), jnp.int32), ref_pos=pos, ref_h=h, overflow=jnp.asarray(False),
        cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), jm=None,
        cutoff=float(cutoff), skin=float(skin), box=box, periodic=periodic, backend="levels",
        grid=shapes, cell_capacity=tuple(grow(o, m) for o, m in zip(occ, min_cell)),
        group_capacity=(n,) * levels, row_capacity=tuple(grow(r, m) for r, m in zip(rows_per_level, min_row)))
    nb = _rebuild_jit(nb, pos, h)
    return dataclasses.replace(nb, rebuilds=jnp.zeros((), jnp.int32))


def _levels_search(nbrs, pos, h):
    from . import cells

    levels = len(nbrs.grid)
    return cells.search_levels(pos, (1.0 + nbrs.skin) * h, nbrs.box, nbrs.periodic,
                               nbrs.cutoff / 2.0 ** (levels - 1), nbrs.grid, nbrs.cell_capacity, nbrs.row_capacity)


def _cells_search(nbrs, pos, h):
    from . import cells

    return cells.search(pos, (1.0 + nbrs.skin) * h, nbrs.box, nbrs.periodic, nbrs.grid,
                        nbrs.cell_capacity, nbrs.group_capacity, nbrs.row_capacity)


def _check_box(box, periodic, cutoff, hmax):
    if periodic:
        for axis, side in enumerate(box):
            if side < 2.0 * cutoff:
                raise NeighbourError(
                    f"periodic box side {axis} = {side:g} is shorter than twice the neighbour cutoff "
                    f"{cutoff:g} (= {CUTOFF_HEADROOM} (1 + skin) max h, max h = {hmax:g}); "
                    "use a larger box or more particles across it")


def needs_rebuild(nbrs: Neighbours, pos, h):
    """The exactness criterion of the module docstring, evaluated for every particle."""
    d = jax.vmap(nbrs.displacement)(pos, nbrs.ref_pos)
    d2 = jnp.sum(d * d, axis=-1)
    s = nbrs.skin
    moved = jnp.any(d2 > (0.375 * s * nbrs.ref_h) ** 2)
    grew = jnp.any(h > (1.0 + 0.25 * s) * nbrs.ref_h)
    return moved | grew


def rebuild(nbrs: Neighbours, pos, h) -> Neighbours:
    """Rebuild from scratch at (pos, h) (jit-able); sets the overflow flags instead of dropping pairs."""
    if nbrs.backend in ("cells", "levels"):
        from . import cells

        search = _cells_search if nbrs.backend == "cells" else _levels_search
        ci, cj, occ, sizes, rows, over = search(nbrs, pos, h)
        i, j, count = cells.compact_pairs(ci, cj, pos.shape[0], nbrs.capacity)
        # the occupancy seen so far (sticky maxima): what a reallocation must provide
        jm = (occ, sizes, rows) if nbrs.jm is None else tuple(jnp.maximum(a, b) for a, b in zip(nbrs.jm, (occ, sizes, rows)))
        overflow = nbrs.overflow | (count > nbrs.capacity) | over
    else:
        jm = nbrs.jm.update(pos)
        i, j, count = _compact(jm, pos, h, nbrs.skin, nbrs.capacity, nbrs.box, nbrs.periodic)
        overflow = nbrs.overflow | (count > nbrs.capacity) | (jm.did_buffer_overflow != 0)
    exceeded = nbrs.cutoff_exceeded | ((1.0 + nbrs.skin) * jnp.max(h) > nbrs.cutoff)
    return dataclasses.replace(
        nbrs, i=i, j=j, n_pairs=count.astype(jnp.int32), ref_pos=pos, ref_h=h, overflow=overflow,
        cutoff_exceeded=exceeded, rebuilds=nbrs.rebuilds + 1, jm=jm)


_rebuild_jit = jax.jit(lambda nb, pos, h: rebuild(nb, pos, h))


def member_cond(pred, true_fn, false_fn, operand, axis_name=None):
    """``lax.cond(pred, true_fn, false_fn, operand)`` that stays a branch inside ``vmap(..., axis_name=...)``.

    Under vmap a cond with a per-member predicate becomes a select that runs both branches for every member
    (here: a neighbour rebuild and a second h solve at every step).  With the vmapped axis' name, the branch
    is taken when any member needs it (one collective ``psum``), and each member then keeps the branch its
    own predicate picks: every member computes exactly what its single run computes."""
    if axis_name is None:
        return jax.lax.cond(pred, true_fn, false_fn, operand)
    any_pred = jax.lax.psum(pred.astype(jnp.int32), axis_name) > 0

    def both(x):
        t, f = true_fn(x), false_fn(x)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), t, f)

    return jax.lax.cond(any_pred, both, false_fn, operand)


def update(nbrs: Neighbours, pos, h, axis_name=None) -> Neighbours:
    """Rebuild if (and only if) the list may have become inexact for (pos, h).  ``axis_name``: the member
    axis when vmapped over a batch of runs (see ``member_cond``)."""
    return member_cond(needs_rebuild(nbrs, pos, h), lambda a: rebuild(*a), lambda a: a[0], (nbrs, pos, h),
                       axis_name)


def reallocate(old: Neighbours, failed: Neighbours, capacity_factor: float = 1.3) -> Neighbours:
    """Host-side response to an invalid list.

    ``old`` is the (valid) list at the start of the chunk, ``failed`` the list that overflowed later in it.
    The new list is built at ``old``'s reference positions and smoothing lengths -- so it holds the same
    pairs in the same order as ``old`` and the redone chunk rebuilds at the same steps: the result is the
    same, bit for bit, as with enough capacity from the start -- with capacities sized for the pair count
    seen at the failure, and a cutoff grown by 1.25 if it was exceeded (the failed h may be garbage, since a
    truncated list corrupts the density, so it is not used).
    """
    cutoff = old.cutoff
    if bool(failed.cutoff_exceeded) and not bool(failed.overflow):
        # (with an overflow the flag may be an artefact of the corrupted h; if real it recurs alone)
        cutoff = 1.25 * cutoff
        if old.periodic:
            if old.cutoff >= 0.5 * min(old.box):
                raise NeighbourError(
                    f"the smoothing lengths outgrew the periodic box: the neighbour cutoff would have to exceed "
                    f"half the shortest side ({0.5 * min(old.box):g}); use more particles or a larger box")
            cutoff = min(cutoff, 0.5 * min(old.box))
    min_cap = max(int(math.ceil(int(failed.n_pairs) * capacity_factor)) + 16, old.capacity)
    min_active = max(int(math.ceil(int(failed.n_active) * capacity_factor)) + 16, old.active_capacity)
    if old.backend == "cells":
        occ, sizes, rows = (np.asarray(x) for x in failed.jm)
        grow = lambda seen, have: max(int(math.ceil(int(seen) * capacity_factor)) + 2, have)
        return allocate(old.box, old.periodic, old.ref_pos, old.ref_h, skin=old.skin,
                        capacity_factor=capacity_factor, min_capacity=min_cap, cutoff=cutoff, backend="cells",
                        min_active_capacity=min_active,
                        min_cell_capacity=tuple(grow(o, c) for o, c in zip(occ, old.cell_capacity)),
                        min_row_capacity=tuple(grow(r, c) for r, c in zip(rows, old.row_capacity)),
                        min_group_capacity=tuple(grow(g, c) for g, c in zip(sizes, old.group_capacity)))
    if old.backend == "levels":
        occ, sizes, rows = (np.asarray(x) for x in failed.jm)
        grow = lambda seen, have: max(int(math.ceil(int(seen) * capacity_factor)) + 2, have)
        return allocate(old.box, old.periodic, old.ref_pos, old.ref_h, skin=old.skin,
                        capacity_factor=capacity_factor, min_capacity=min_cap, cutoff=cutoff, backend="levels",
                        min_active_capacity=min_active,
                        min_cell_capacity=tuple(grow(o, c) for o, c in zip(occ, old.cell_capacity)),
                        min_row_capacity=tuple(grow(r, c) for r, c in zip(rows, old.row_capacity)))
    jm_extra = 0
    if bool(failed.jm.did_buffer_overflow):
        jm_extra = int(math.ceil(failed.jm.idx.shape[1] / old.ref_pos.shape[0] * 0.5)) + 1
    return allocate(old.box, old.periodic, old.ref_pos, old.ref_h, skin=old.skin,
                    capacity_factor=capacity_factor, min_capacity=min_cap, cutoff=cutoff,
                    jm_extra_capacity=jm_extra, min_active_capacity=min_active)


def to_arrays(nbrs: Neighbours) -> tuple[list, dict]:
    """The list as (array leaves, JSON-able static description), for restart checkpoints;
    ``from_arrays`` rebuilds exactly the same list (same capacities, same pairs, same jax-md statics)."""
    meta = {"backend": nbrs.backend, "cutoff": nbrs.cutoff, "skin": nbrs.skin, "box": list(nbrs.box),
            "periodic": nbrs.periodic, "grid": list(nbrs.grid), "cell_capacity": nbrs.cell_capacity,
            "group_capacity": list(nbrs.group_capacity), "row_capacity": list(nbrs.row_capacity),
            "active_capacity": nbrs.active_capacity}
    if nbrs.backend == "jax_md":
        meta["jm"] = {"cell_list_capacity": nbrs.jm.cell_list_capacity, "max_occupancy": int(nbrs.jm.max_occupancy)}
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(nbrs)], meta


def from_arrays(leaves: list, meta: dict, capacity_factor: float = 1.3) -> Neighbours:
    """Inverse of ``to_arrays``: a template list is allocated at the saved reference positions with the saved
    cutoff, then its static capacities are set to the saved ones and its leaves replaced."""
    box, periodic = tuple(float(b) for b in meta["box"]), bool(meta["periodic"])
    if "active_capacity" not in meta:   # (written before the interacting list: n_active, the last leaf, is new)
        leaves = list(leaves) + [np.zeros((), np.int32)]
    if meta["backend"] == "none":
        template = empty(box, periodic, np.asarray(leaves[3]).shape[1], np.asarray(leaves[3]).dtype)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), [jnp.asarray(x) for x in leaves])
    # the leaf order of Neighbours is its data_fields order: i, j, n_pairs, ref_pos, ref_h, ...
    ref_pos, ref_h = jnp.asarray(leaves[3]), jnp.asarray(leaves[4])
    template = allocate(box, periodic, ref_pos, ref_h, skin=meta["skin"], capacity_factor=capacity_factor,
                        cutoff=meta["cutoff"], backend=meta["backend"])
    jm = template.jm
    if meta["backend"] == "jax_md":
        jm = dataclasses.replace(jm, **meta["jm"])
    levels = meta["backend"] == "levels"   # (per-level grid shapes)
    cell_cap = meta["cell_capacity"]
    template = dataclasses.replace(template, jm=jm, cutoff=float(meta["cutoff"]),
                                   grid=tuple(tuple(g) for g in meta["grid"]) if levels else tuple(meta["grid"]),
                                   # (a ``cells`` checkpoint written before the run capacity existed holds
                                   # one number: the template's capacities serve instead; if they are short,
                                   # the overflow flag reallocates, as in any run, and the pairs are the same)
                                   cell_capacity=tuple(int(c) for c in cell_cap) if isinstance(cell_cap, list)
                                   else template.cell_capacity if meta["backend"] == "cells" else int(cell_cap),
                                   group_capacity=tuple(meta["group_capacity"]),
                                   row_capacity=tuple(meta["row_capacity"]),
                                   active_capacity=int(meta.get("active_capacity", template.active_capacity)))
    treedef = jax.tree_util.tree_structure(template)
    if treedef.num_leaves != len(leaves):
        raise ValueError(f"neighbour list with {len(leaves)} arrays does not match the {meta['backend']} layout "
                         f"({treedef.num_leaves} arrays)")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])


def harmonize(lists: list, capacity_factor: float = 1.3) -> list:
    """Give the lists of a batch of members common shapes, so they stack into one vmapped program: the pair
    arrays are padded with the sentinel up to the largest capacity and the static capacities (jax-md's
    ``max_occupancy`` and cell-list capacity; the ``cells`` backend's cell, row and group capacities; the
    interacting list's capacity) raised to the largest.  Padding holds no pairs, so each member's physics is unchanged.  Lists with different
    cutoffs (one member's h outgrew its cutoff) are first reallocated at the largest cutoff."""
    if len(lists) < 2:
        return list(lists)

    def sig(nb):
        return (nb.backend, nb.cutoff, nb.skin, nb.box, nb.periodic, nb.grid)

    if len({sig(nb) for nb in lists}) > 1:
        cutoff = max(nb.cutoff for nb in lists)
        lists = [allocate(nb.box, nb.periodic, nb.ref_pos, nb.ref_h, skin=nb.skin, capacity_factor=capacity_factor,
                          min_capacity=nb.capacity, cutoff=cutoff, backend=nb.backend,
                          min_active_capacity=nb.active_capacity) for nb in lists]
        if len({sig(nb) for nb in lists}) > 1:
            raise NeighbourError("the members of a batch need different neighbour grids (their smoothing lengths "
                                 "diverged); run them separately")
    n = lists[0].ref_pos.shape[0]
    cap = max(nb.capacity for nb in lists)

    def pad(a, size):
        extra = size - a.shape[-1]
        if extra == 0:
            return a
        return jnp.concatenate([a, jnp.full(a.shape[:-1] + (extra,), n, a.dtype)], axis=-1)

    statics = {}
    if lists[0].backend == "jax_md":
        occ = max(int(nb.jm.max_occupancy) for nb in lists)
        caps = [nb.jm.cell_list_capacity for nb in lists]
        clc = None if caps[0] is None else max(caps)
    else:
        cell = [nb.cell_capacity for nb in lists]
        statics = dict(cell_capacity=tuple(max(x) for x in zip(*cell)) if isinstance(cell[0], tuple) else max(cell),
                       row_capacity=tuple(max(x) for x in zip(*(nb.row_capacity for nb in lists))),
                       group_capacity=tuple(max(x) for x in zip(*(nb.group_capacity for nb in lists))))
    statics["active_capacity"] = max(nb.active_capacity for nb in lists)
    out = []
    for nb in lists:
        jm = nb.jm
        if nb.backend == "jax_md":
            jm = dataclasses.replace(jm, idx=pad(jm.idx, occ), max_occupancy=occ, cell_list_capacity=clc)
        out.append(dataclasses.replace(nb, i=pad(nb.i, cap), j=pad(nb.j, cap), jm=jm, **statics))
    return out
