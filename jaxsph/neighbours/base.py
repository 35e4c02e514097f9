"""The neighbour list's data (``Neighbours``), the interface of a pair-search backend (``Backend``) and the
operations that are the same for every backend: the rebuild criterion, the rebuild under jit and the pairs of
a step.  Nothing here knows a backend by name: a list carries its backend object (a static field), and
``rebuild`` calls that object's ``search``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from ..space import make_space, masked_pair_displacements
from .grid import compact_pairs

CUTOFF_HEADROOM = 1.1
#: the per-step list keeps pairs with r < (1 + ACTIVE_MARGIN) max(h_i, h_j) at the predicted h (package
#: docstring, "The pairs of a step")
ACTIVE_MARGIN = 0.02
#: slots of the per-step list at allocation, per interacting pair then (package docstring, "Capacity and overflow")
ACTIVE_HEADROOM = 1.1


class NeighbourError(ValueError):
    """Geometry that no neighbour list can serve (box too small for the smoothing lengths)."""


class Backend(Protocol):
    """A pair search: one object per backend (``jaxsph.neighbours.BACKENDS``), held by every list it makes
    (``Neighbours.backend``, a static field), so the generic operations dispatch on it without a branch.

    A backend keeps its own state in ``Neighbours.data``, a pytree of its own type (a jax-md
    ``NeighborList``, ``CellsData``, ``LevelsData``), whose static fields are its capacities.  It provides:

    - ``allocate``: on the host, size the capacities for (pos, h) and return a filled list (``rebuilds`` 0;
      the generic ``allocate`` then sizes the per-step list).  ``capacities``: the backend's own minimum
      capacities, the keywords that ``grown`` returns;
    - ``search``: under jit, all pairs with r < (1 + skin) max(h_i, h_j), each once, compacted into the
      list's ``capacity`` slots: (i, j, count, data, overflow), with ``count`` every qualifying pair (it may
      exceed the capacity), ``data`` the backend state after this search and ``overflow`` the backend's own
      overflow (a buffer or cell capacity exceeded).  The pair order it produces is part of the results
      (pair passes sum in that order): a change to it changes the numbers of every run;
    - ``grown``: on the host, after an overflow of ``failed`` (a list derived from ``old``), the keywords
      of ``allocate`` that give room for what ``failed`` saw (capacities x ``capacity_factor``);
    - ``harmonize``: the ``data`` of lists of one batch with common static capacities (so they stack);
    - ``describe`` / ``restore``: the static part of ``data`` as JSON-able checkpoint entries, and back
      onto a freshly allocated template's ``data``;
    - ``loaded`` (``BackendObject`` has the identity): a list just read from checkpoint arrays, with any
      array of an earlier layout of ``data`` brought to the template's.
    """

    name: str

    def allocate(self, box: tuple, periodic: bool, pos, h, *, hmax: float, skin: float, capacity_factor: float,
                 min_capacity: int, cutoff: float, **capacities) -> Neighbours: ...

    def search(self, nbrs: Neighbours, pos, h) -> tuple: ...

    def grown(self, old: Neighbours, failed: Neighbours, capacity_factor: float) -> dict: ...

    def harmonize(self, lists: list) -> list: ...

    def describe(self, data) -> dict: ...

    def restore(self, template: Neighbours, meta: dict) -> Any: ...


class BackendObject:
    """What the backends share: equal by type (a list's backend is a static field of its pytree, so copies
    of a backend object must compare, and hash, alike), and named in reprs."""

    def __eq__(self, other):
        return type(other) is type(self)

    def __hash__(self):
        return hash(type(self).__name__)

    def __repr__(self):
        return f"{type(self).__name__}()"

    def loaded(self, nbrs, template):
        """``nbrs`` as read from checkpoint arrays (``from_arrays``), its ``data`` in the layout of
        ``template``'s: the identity unless a backend changed the layout of its arrays."""
        return nbrs


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["i", "j", "n_pairs", "ref_pos", "ref_h", "overflow", "cutoff_exceeded", "rebuilds", "data",
                 "n_active", "partial_rebuilds", "gravity"],
    meta_fields=["cutoff", "skin", "box", "periodic", "backend", "active_capacity"],
)
@dataclass(frozen=True)
class Neighbours:
    """A pair list (each pair once, i < j not guaranteed).  Padding entries hold the sentinel N.

    i, j: (P,) int32; n_pairs: pairs found at the last rebuild (may exceed P when ``overflow``);
    ref_pos, ref_h: positions and smoothing lengths at the last rebuild; rebuilds: count since allocation;
    data: the backend's own state (see ``Backend``; None for the list of a run without gas); cutoff: the
    largest search radius (1 + s) h the list serves (beyond it ``cutoff_exceeded``); backend: the
    ``Backend`` object that made the list.
    active_capacity: slots of the per-step list of interacting pairs (``pairwise.interacting``; 0: the steps
    use this list as it is); n_active: the most interacting pairs a step has found since allocation (may
    exceed ``active_capacity``, which then sets ``overflow``).
    partial_rebuilds: how many of the ``rebuilds`` were partial (``partial_rebuild``): re-searched the stale
    particles only, so each particle's ref_pos / ref_h is its own last re-search's and the pair order is
    that of the merges, not of a search.
    gravity: the pair list of the short-range (TreePM) gravity, over the gas and then the dark-matter
    particles at one radius (``jaxsph.stepping.update_gravity_pairs``), or None; it rides along so that the run
    loop's overflow handling, reallocation, batching and checkpoints serve it as they serve this list.
    (The leaf order, that of ``data_fields``, is the layout of restart checkpoints: keep it.)
    """

    i: jax.Array
    j: jax.Array
    n_pairs: jax.Array
    ref_pos: jax.Array
    ref_h: jax.Array
    overflow: jax.Array
    cutoff_exceeded: jax.Array
    rebuilds: jax.Array
    data: Any
    cutoff: float = 0.0
    skin: float = 0.3
    box: tuple = ()
    periodic: bool = True
    backend: Any = None
    n_active: Any = 0
    active_capacity: int = 0
    partial_rebuilds: Any = 0
    gravity: Any = None

    @property
    def capacity(self) -> int:
        return self.i.shape[0]

    @property
    def valid(self):
        """(P,) True for the slots that hold a pair (the others hold the sentinel N)."""
        return self.i < self.ref_pos.shape[0]

    @property
    def grid(self) -> tuple:
        """The backend's static grid (the ``cells`` grid shape, the ``levels`` shapes; () for ``jax_md``):
        lists with different grids cannot share a compiled program."""
        return getattr(self.data, "grid", ())

    @property
    def displacement(self) -> Callable:
        return make_space(self.box, self.periodic)[0]

    @property
    def shift(self) -> Callable:
        return make_space(self.box, self.periodic)[1]

    @property
    def invalid(self):
        """True when the list (or its gravity list) cannot be trusted (the run loop must reallocate and redo)."""
        bad = self.overflow | self.cutoff_exceeded
        return bad if self.gravity is None else bad | self.gravity.invalid


def check_box(box, periodic, cutoff, hmax):
    """Raise ``NeighbourError`` when a periodic side is shorter than twice the cutoff (minimum image)."""
    if periodic:
        for axis, side in enumerate(box):
            if side < 2.0 * cutoff:
                raise NeighbourError(
                    f"periodic box side {axis} = {side:g} is shorter than twice the neighbour cutoff "
                    f"{cutoff:g} (= {CUTOFF_HEADROOM} (1 + skin) max h, max h = {hmax:g}); "
                    "use a larger box or more particles across it")


def needs_rebuild(nbrs: Neighbours, pos, h):
    """The exactness criterion of the package docstring, evaluated for every particle."""
    d = jax.vmap(nbrs.displacement)(pos, nbrs.ref_pos)
    d2 = jnp.sum(d * d, axis=-1)
    s = nbrs.skin
    moved = jnp.any(d2 > (0.375 * s * nbrs.ref_h) ** 2)
    grew = jnp.any(h > (1.0 + 0.25 * s) * nbrs.ref_h)
    return moved | grew


#: a partial rebuild re-searches the particles beyond this fraction of either bound of the criterion (so that
#: the particles just short of it do not trigger the next rebuild a step later)
PARTIAL_STALE = 0.5
#: ... when they are at most this share of the particles (the static number of scanners); more: a full rebuild
PARTIAL_SHARE = 0.25
#: ... in lists of at least this many particles: below, a full rebuild is cheap and compiling the partial
#: path into every step program costs more than it saves (it is a second search: with it, the suite's
#: mostly small runs took 47 min of test time against 36)
PARTIAL_MIN_PARTICLES = 16384


def stale(nbrs: Neighbours, pos, h, fraction: float = PARTIAL_STALE):
    """(N,) True for the particles past ``fraction`` of either bound of ``needs_rebuild``."""
    d = jax.vmap(nbrs.displacement)(pos, nbrs.ref_pos)
    d2 = jnp.sum(d * d, axis=-1)
    s = nbrs.skin
    return (d2 > (fraction * 0.375 * s * nbrs.ref_h) ** 2) | (h > (1.0 + fraction * 0.25 * s) * nbrs.ref_h)


def partial_capacity(n: int) -> int:
    """The scanners of a partial rebuild of N particles (static): ``PARTIAL_SHARE`` N."""
    return max(1, int(math.ceil(PARTIAL_SHARE * n)))


def partial_rebuild(nbrs: Neighbours, pos, h, stale_mask):
    """Re-search the ``stale_mask`` particles only (jit-able; the backend's ``rescan``), keeping every other
    listed pair.  Returns (list, flag); with the flag set the list is not usable (the caller rebuilds in
    full).

    The list's invariant is per particle: it holds every pair with |x_i^ref - x_j^ref| < (1 + s) max(h_i^ref,
    h_j^ref), each particle's ref its own, so the exactness argument of the package docstring holds as it is.
    The stale particles take (pos, h) as their new refs; a pair of two others is unchanged, so it stays as
    listed; every pair with a stale member is found again by the rescan, at the refs (the others' old ones):
    the stale particles are the scanners, and a scanner lists each pair within the larger reach once.  The
    kept pairs keep their order and the new ones follow them (the order a full search would give is not
    reproduced: results differ from a full rebuild at round-off)."""
    n = pos.shape[0]
    k = partial_capacity(n)
    ref_pos = jnp.where(stale_mask[:, None], pos, nbrs.ref_pos)
    ref_h = jnp.where(stale_mask, h, nbrs.ref_h)
    scanners = jnp.nonzero(stale_mask, size=k, fill_value=n)[0].astype(jnp.int32)
    ni, nj, flag = nbrs.backend.rescan(nbrs, ref_pos, (1.0 + nbrs.skin) * ref_h, scanners)
    gone = jnp.concatenate([stale_mask, jnp.ones((1,), bool)])   # (the sentinel N: padding)
    keep = ~(gone[nbrs.i] | gone[nbrs.j])
    i = jnp.concatenate([nbrs.i, ni])
    j = jnp.concatenate([jnp.where(keep, nbrs.j, n), nj])
    i, j, count = compact_pairs(i, j, n, nbrs.capacity)
    flag = flag | (count > nbrs.capacity) | ((1.0 + nbrs.skin) * jnp.max(ref_h) > nbrs.cutoff)
    return dataclasses.replace(
        nbrs, i=i, j=j, n_pairs=count.astype(jnp.int32), ref_pos=ref_pos, ref_h=ref_h, rebuilds=nbrs.rebuilds + 1,
        partial_rebuilds=nbrs.partial_rebuilds + 1), flag


def refresh(nbrs: Neighbours, pos, h, axis_name=None) -> Neighbours:
    """A rebuild at (pos, h): partial (``partial_rebuild``) where the backend can re-search a subset, the list
    has at least ``PARTIAL_MIN_PARTICLES`` particles and at most ``partial_capacity`` are stale; full
    otherwise (and where the partial one flags)."""
    if not hasattr(nbrs.backend, "rescan") or pos.shape[0] < PARTIAL_MIN_PARTICLES:
        return rebuild(nbrs, pos, h)
    mask = stale(nbrs, pos, h)
    few = jnp.sum(mask, dtype=jnp.int32) <= partial_capacity(pos.shape[0])

    def partial(a):
        nb, flag = partial_rebuild(*a, mask)
        return member_cond(flag, lambda b: rebuild(*b), lambda b: nb, a, axis_name)

    return member_cond(few, partial, lambda a: rebuild(*a), (nbrs, pos, h), axis_name)


def rebuild(nbrs: Neighbours, pos, h) -> Neighbours:
    """Rebuild from scratch at (pos, h) (jit-able); sets the overflow flags instead of dropping pairs."""
    i, j, count, data, over = nbrs.backend.search(nbrs, pos, h)
    overflow = nbrs.overflow | (count > nbrs.capacity) | over
    exceeded = nbrs.cutoff_exceeded | ((1.0 + nbrs.skin) * jnp.max(h) > nbrs.cutoff)
    return dataclasses.replace(
        nbrs, i=i, j=j, n_pairs=count.astype(jnp.int32), ref_pos=pos, ref_h=h, overflow=overflow,
        cutoff_exceeded=exceeded, rebuilds=nbrs.rebuilds + 1, data=data)


def pad_with_sentinel(a, size: int, n: int):
    """``a`` padded along its last axis to ``size`` with the sentinel ``n``."""
    extra = size - a.shape[-1]
    if extra == 0:
        return a
    return jnp.concatenate([a, jnp.full(a.shape[:-1] + (extra,), n, a.dtype)], axis=-1)


#: ``rebuild`` compiled (the backends fill a new list with it at allocation)
rebuild_jit = jax.jit(lambda nb, pos, h: rebuild(nb, pos, h))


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
    return member_cond(needs_rebuild(nbrs, pos, h), lambda a: refresh(*a, axis_name), lambda a: a[0],
                       (nbrs, pos, h), axis_name)


# --- the pairs of a step ---------------------------------------------------------------------------------------
# Backend-independent selections of a list's pairs, in the list's order.  ``pairwise.interacting`` copies the
# pairs ``interacting_mask`` keeps into ``active_capacity`` slots; a subset for hierarchical time steps (pairs
# with an active i or j, at a capacity of its own with an overflow flag) is a mask of the same kind and goes
# here (docs/neighbours.md, "Room for what comes next").

def interacting_mask(nbrs: Neighbours, pos, h):
    """(P,) True for the listed pairs with r < (1 + ACTIVE_MARGIN) max(h_i, h_j) (False on padding)."""
    valid, ic, jc, dxc = masked_pair_displacements(nbrs.box, nbrs.periodic, pos, nbrs.i, nbrs.j)
    r2 = sum(c * c for c in dxc)
    reach = (1.0 + ACTIVE_MARGIN) * jnp.maximum(h[ic], h[jc])
    return valid & (r2 < reach * reach)


@jax.jit
def count_interacting(nbrs: Neighbours, pos, h):
    """How many listed pairs ``interacting_mask`` keeps at (pos, h) (host sizing of ``active_capacity``)."""
    return jnp.sum(interacting_mask(nbrs, pos, h), dtype=jnp.int32)


class NoPairs(BackendObject):
    """The backend of a run without gas (``empty``): no pairs, never rebuilt, never invalid."""

    name = "none"

    def search(self, nbrs, pos, h):
        return nbrs.i, nbrs.j, nbrs.n_pairs, nbrs.data, jnp.asarray(False)

    def grown(self, old, failed, capacity_factor):
        return {}

    def harmonize(self, lists):
        return [nb.data for nb in lists]

    def describe(self, data):
        return {}

    def restore(self, template, meta):
        return template.data


NO_PAIRS = NoPairs()
