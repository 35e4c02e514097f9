"""The host side of a neighbour list's life, the same for every backend: ``allocate`` (sizing), ``reallocate``
(after an overflow), ``harmonize`` (a batch of lists with common shapes), ``to_arrays`` / ``from_arrays``
(restart checkpoints) and ``empty`` (a run without gas).  Backends are found by name in ``BACKENDS``: the
one lookup of a backend by its name (``hydro.neighbour_backend``); everything else dispatches on the
backend object a list holds.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import cells, jax_md, levels
from .base import (
    ACTIVE_HEADROOM,
    CUTOFF_HEADROOM,
    NO_PAIRS,
    Backend,
    NeighbourError,
    Neighbours,
    check_box,
    count_interacting,
    pad_with_sentinel,
)

#: the backends by name (the values of ``jaxsph.NeighbourBackend``)
BACKENDS: dict[str, Backend] = {b.name: b for b in (jax_md.BACKEND, cells.BACKEND, levels.BACKEND)}


#: ``auto`` takes ``levels`` where max h / median h exceeds this, ``cells`` elsewhere: ``cells`` sizes its
#: stencils for a spread up to 4 (``cells.Cells.allocate``); beyond, its widest particles scan so many cells
#: that a grid per factor 2 in h is faster (a 5000-particle cluster: rebuilds 1.7 s against 10-45 s)
LEVELS_SPREAD = 4.0


def choose_backend(backend, h) -> str:
    """The backend name a run uses: ``backend`` (a name or ``NeighbourBackend``), with ``auto`` resolved from
    the spread of the smoothing lengths ``h`` (see ``LEVELS_SPREAD``)."""
    name = getattr(backend, "value", backend)
    if name != "auto":
        return backend_named(name).name
    h = np.asarray(h)
    spread = float(h.max() / np.median(h)) if h.size else 1.0
    return levels.BACKEND.name if spread > LEVELS_SPREAD else cells.BACKEND.name


def backend_named(backend) -> Backend:
    """The backend object of a name or a ``NeighbourBackend`` value (not ``auto``: see ``choose_backend``)."""
    name = getattr(backend, "value", backend)
    if name not in BACKENDS:
        raise ValueError(f"unknown neighbour backend {name!r}; allowed: {', '.join(BACKENDS)}")
    return BACKENDS[name]


def empty(box, periodic: bool, dim: int, dtype=jnp.float32) -> Neighbours:
    """The list of a run without gas (dark matter only): no pairs, never rebuilt, never invalid (backend
    ``none``); it still carries the box, so ``shift`` moves particles as in any other run."""
    return Neighbours(i=jnp.zeros((1,), jnp.int32), j=jnp.zeros((1,), jnp.int32), n_pairs=jnp.zeros((), jnp.int32),
                      ref_pos=jnp.zeros((0, dim), dtype), ref_h=jnp.zeros((0,), dtype), overflow=jnp.asarray(False),
                      cutoff_exceeded=jnp.asarray(False), rebuilds=jnp.zeros((), jnp.int32), data=None,
                      box=tuple(float(b) for b in box), periodic=periodic, backend=NO_PAIRS,
                      n_active=jnp.zeros((), jnp.int32), partial_rebuilds=jnp.zeros((), jnp.int32))


def allocate(box, periodic: bool, pos, h, skin: float = 0.3, capacity_factor: float = 1.3,
             min_capacity: int = 0, cutoff: float | None = None, backend="jax_md", min_active_capacity: int = 0,
             **capacities) -> Neighbours:
    """Build a neighbour list on the host (not under jit): choose the cutoff and the capacities (the pair
    list's, ``capacity_factor`` x the pairs at (pos, h), and the per-step interacting list's, ``ACTIVE_HEADROOM``
    x the interacting pairs; at least the ``min_*`` given).  ``backend``: a name or ``NeighbourBackend``
    (``auto``: see ``choose_backend``);
    ``capacities``: that backend's own minimum capacities (``jm_extra_capacity`` for ``jax_md``;
    ``min_cell_capacity``, ``min_row_capacity`` and, for ``cells``, ``min_group_capacity``).

    Raises ``NeighbourError`` when a periodic side is shorter than twice the cutoff.
    """
    impl = backend_named(choose_backend(backend, h))
    box = tuple(float(x) for x in box)
    pos = jnp.asarray(pos)
    h = jnp.asarray(h)
    hmax = float(jnp.max(h))
    if cutoff is None:
        cutoff = CUTOFF_HEADROOM * (1.0 + skin) * hmax
    check_box(box, periodic, cutoff, hmax)
    nb = impl.allocate(box, periodic, pos, h, hmax=hmax, skin=skin, capacity_factor=capacity_factor,
                       min_capacity=min_capacity, cutoff=cutoff, **capacities)
    count = int(count_interacting(nb, pos, h))
    active = max(int(math.ceil(count * ACTIVE_HEADROOM)) + 16, int(min_active_capacity))
    return dataclasses.replace(nb, n_active=jnp.zeros((), jnp.int32), active_capacity=active,
                               partial_rebuilds=jnp.zeros((), jnp.int32))


def reallocate(old: Neighbours, failed: Neighbours, capacity_factor: float = 1.3) -> Neighbours:
    """Host-side response to an invalid list (``_reallocate`` below), for the list and its gravity list: each
    is reallocated only if it failed (the other stays ``old``'s, as it was at the start of the chunk)."""
    gas_failed = bool(failed.overflow) or bool(failed.cutoff_exceeded)
    new = _reallocate(dataclasses.replace(old, gravity=None), failed, capacity_factor) if gas_failed else old
    if old.gravity is not None:
        grav = (reallocate(old.gravity, failed.gravity, capacity_factor) if bool(failed.gravity.invalid)
                else old.gravity)
        new = dataclasses.replace(new, gravity=grav)
    return new


def _reallocate(old: Neighbours, failed: Neighbours, capacity_factor: float = 1.3) -> Neighbours:
    """Host-side response to an invalid list.

    ``old`` is the (valid) list at the start of the chunk, ``failed`` the list that overflowed later in it.
    The new list is built at ``old``'s reference positions and smoothing lengths -- so it holds the same
    pairs in the same order as ``old`` and the redone chunk rebuilds at the same steps: the result is the
    same, bit for bit, as with enough capacity from the start -- with capacities sized for capacity_factor^2
    times the pair count seen at the failure, and a cutoff grown by 1.25 if it was exceeded (the failed h
    may be garbage, since a truncated list corrupts the density, so it is not used).
    """
    # what overflowed once in a run keeps growing with the flow (a blast's rows, a collapse's pairs): the new
    # capacities hold capacity_factor^2 x what the failed list saw, so that a run reallocates (and recompiles
    # its chunk program) about half as often as with capacity_factor (Sedov at 16^3: 6 reallocations in 42
    # steps with 1.3, each ~1.5x the last)
    capacity_factor = capacity_factor**2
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
    new = allocate(old.box, old.periodic, old.ref_pos, old.ref_h, skin=old.skin, capacity_factor=capacity_factor,
                   min_capacity=min_cap, cutoff=cutoff, backend=old.backend.name, min_active_capacity=min_active,
                   **old.backend.grown(old, failed, capacity_factor))
    if int(old.partial_rebuilds) > 0 and new.capacity >= int(old.n_pairs):
        # a list merged by partial rebuilds holds the pairs a search at its refs finds, in another order: the
        # redone chunk gets that order too (old's pairs, padded), so it computes what the failed chunk did
        n = old.ref_pos.shape[0]
        count = int(old.n_pairs)
        new = dataclasses.replace(new, i=pad_with_sentinel(old.i[:count], new.capacity, n),
                                  j=pad_with_sentinel(old.j[:count], new.capacity, n), n_pairs=old.n_pairs,
                                  partial_rebuilds=old.partial_rebuilds)
    return new


def harmonize(lists: list, capacity_factor: float = 1.3) -> list:
    """Give the lists of a batch of members common shapes, so they stack into one vmapped program: the pair
    arrays are padded with the sentinel up to the largest capacity and the static capacities (the backend's:
    jax-md's ``max_occupancy`` and cell-list capacity; the grid backends' cell, row and group capacities; the
    interacting list's capacity) raised to the largest.  Padding holds no pairs, so each member's physics is
    unchanged.  Lists with different cutoffs (one member's h outgrew its cutoff) are first reallocated at the
    largest cutoff."""
    if len(lists) < 2:
        return list(lists)
    if lists[0].gravity is not None:   # (the gravity lists harmonised among themselves)
        gravity = harmonize([nb.gravity for nb in lists], capacity_factor)
        lists = harmonize([dataclasses.replace(nb, gravity=None) for nb in lists], capacity_factor)
        return [dataclasses.replace(nb, gravity=g) for nb, g in zip(lists, gravity)]

    def sig(nb):
        return (nb.backend, nb.cutoff, nb.skin, nb.box, nb.periodic, nb.grid)

    if len({sig(nb) for nb in lists}) > 1:
        cutoff = max(nb.cutoff for nb in lists)
        lists = [allocate(nb.box, nb.periodic, nb.ref_pos, nb.ref_h, skin=nb.skin, capacity_factor=capacity_factor,
                          min_capacity=nb.capacity, cutoff=cutoff, backend=nb.backend.name,
                          min_active_capacity=nb.active_capacity) for nb in lists]
        if len({sig(nb) for nb in lists}) > 1:
            raise NeighbourError("the members of a batch need different neighbour grids (their smoothing lengths "
                                 "diverged); run them separately")
    n = lists[0].ref_pos.shape[0]
    cap = max(nb.capacity for nb in lists)
    active = max(nb.active_capacity for nb in lists)
    datas = lists[0].backend.harmonize(lists)
    return [dataclasses.replace(nb, i=pad_with_sentinel(nb.i, cap, n), j=pad_with_sentinel(nb.j, cap, n), data=d,
                                active_capacity=active) for nb, d in zip(lists, datas)]


def to_arrays(nbrs: Neighbours) -> tuple[list, dict]:
    """The list as (array leaves, JSON-able static description), for restart checkpoints;
    ``from_arrays`` rebuilds exactly the same list (same capacities, same pairs, same backend statics).
    A gravity list's leaves follow the list's own (their count and description in ``meta["gravity"]``)."""
    if nbrs.gravity is not None:
        leaves, meta = to_arrays(dataclasses.replace(nbrs, gravity=None))
        g_leaves, g_meta = to_arrays(nbrs.gravity)
        meta["gravity"] = dict(g_meta, leaves=len(g_leaves))
        return leaves + g_leaves, meta
    meta = {"backend": nbrs.backend.name, "cutoff": nbrs.cutoff, "skin": nbrs.skin, "box": list(nbrs.box),
            "periodic": nbrs.periodic, "grid": [], "cell_capacity": 0, "group_capacity": [], "row_capacity": [],
            "active_capacity": nbrs.active_capacity, "partial_rebuilds": True}
    # (the backend's entries: those above keep their place, so the layout is the one checkpoints have had)
    meta.update(nbrs.backend.describe(nbrs.data))
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(nbrs)], meta


def from_arrays(leaves: list, meta: dict, capacity_factor: float = 1.3) -> Neighbours:
    """Inverse of ``to_arrays``: a template list is allocated at the saved reference positions with the saved
    cutoff, then its static capacities are set to the saved ones and its leaves replaced."""
    if meta.get("gravity"):
        k = int(meta["gravity"]["leaves"])
        gas = from_arrays(list(leaves)[:-k], {key: v for key, v in meta.items() if key != "gravity"},
                          capacity_factor)
        return dataclasses.replace(gas, gravity=from_arrays(list(leaves)[-k:], meta["gravity"], capacity_factor))
    box, periodic = tuple(float(b) for b in meta["box"]), bool(meta["periodic"])
    if "active_capacity" not in meta:   # (written before the interacting list: n_active, a later leaf, is new)
        leaves = list(leaves) + [np.zeros((), np.int32)]
    if "partial_rebuilds" not in meta:   # (written before partial rebuilds: their count, the last leaf, is new)
        leaves = list(leaves) + [np.zeros((), np.int32)]
    if meta["backend"] == NO_PAIRS.name:
        template = empty(box, periodic, np.asarray(leaves[3]).shape[1], np.asarray(leaves[3]).dtype)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), [jnp.asarray(x) for x in leaves])
    # the leaf order of Neighbours is its data_fields order: i, j, n_pairs, ref_pos, ref_h, ...
    ref_pos, ref_h = jnp.asarray(leaves[3]), jnp.asarray(leaves[4])
    template = allocate(box, periodic, ref_pos, ref_h, skin=meta["skin"], capacity_factor=capacity_factor,
                        cutoff=meta["cutoff"], backend=meta["backend"])
    template = dataclasses.replace(template, data=template.backend.restore(template, meta),
                                   cutoff=float(meta["cutoff"]),
                                   active_capacity=int(meta.get("active_capacity", template.active_capacity)))
    treedef = jax.tree_util.tree_structure(template)
    if treedef.num_leaves != len(leaves):
        raise ValueError(f"neighbour list with {len(leaves)} arrays does not match the {meta['backend']} layout "
                         f"({treedef.num_leaves} arrays)")
    return template.backend.loaded(jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves]), template)
