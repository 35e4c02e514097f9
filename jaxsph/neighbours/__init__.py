"""Neighbour lists: fixed-capacity pair lists with a Verlet skin, overflow carried as data, behind one
interface with three backends (``jax_md``, ``cells``, ``levels``; docs/neighbours.md).

The package and its modules: ``base`` (the ``Neighbours`` data, the ``Backend`` interface, the rebuild
criterion, the rebuild and the pairs of a step: what runs under jit), ``host`` (allocation, reallocation,
batches and checkpoints: what runs on the host), one module per backend (``jax_md``, ``cells``,
``levels``) and ``grid`` (cells shared by the two grid backends).  The minimum-image geometry the lists and
the pair passes share is ``jaxsph.space``.

How pairs are chosen
--------------------
SPH needs every pair with r_ij < max(h_i, h_j) (h = kernel support radius).  At a *rebuild* the backend lists
every pair (each once) with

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
order (``pairwise.interacting``, on ``interacting_mask``), and all pair passes of the step run on it: at 32^3
(s = 0.3, m = 0.02) the passes then cover 1.0 M instead of 2.2 M slots (benchmarks/RESULTS.md).  m bounds how
far a step's h may outgrow its prediction h_pred = h exp(div v dt / D): measured at most 0.1 % on a jittered
lattice, 0.5 % in a 3-D and 1.6 % in a 1-D Mach-10 shock tube.  Exactness: the step's solved h must satisfy
h <= (1 + m) hg (then max(h_i, h_j) <= (1 + m) max(hg_i, hg_j) for every pair); if some particle's h grew
more, the step copies the pairs again at the solved h (rebuilding the list too when the criterion above asks
for it) and solves h once more.  That second copy suffices: pairs missing from the first only lower each
rho_i(h), so the first (converged) root bounds the true h from above.  Copying keeps the order, and pairs
beyond the kernel add exact zeros, so the sums are those over the whole list.

Capacity and overflow
---------------------
``C = cutoff_headroom (1 + s) max(h)`` at allocation (headroom 1.1).  If a later rebuild needs
(1 + s) max(h) > C, ``cutoff_exceeded`` is set; if more pairs qualify than the list holds (capacity =
``hydro.capacity_factor`` x the pairs at allocation), or a backend's own buffer overflows (jax-md's, a cell
or row capacity), ``overflow`` is set.  The interacting list holds ``ACTIVE_HEADROOM`` (1.1) x the
interacting pairs at allocation (their number is ~N n_ngb / 2 whatever the compression, since h adapts: it
needs less room than the list) and grows by ``capacity_factor`` at a reallocation; more sets ``overflow``
too.  Both flags are data: the run loop then reallocates on the host and redoes the chunk, so no pair is
ever silently dropped.  Periodic sides must be >= 2 C (minimum image).

Backends
--------
``jax_md`` (the reference, one global cutoff), ``cells`` (per-radius cell search on one grid) and ``levels``
(a grid per factor 2 in radius, for h spanning decades).  The grid backends are sized on the host (numpy
cell counts, scipy's k-d tree), so allocating compiles the search only once.  All list the same pairs;
``empty`` is the list of a run without gas.
"""
from ..space import make_space, pair_displacement_components, pair_displacements
from .base import (
                   ACTIVE_HEADROOM,
                   ACTIVE_MARGIN,
                   CUTOFF_HEADROOM,
                   PARTIAL_MIN_PARTICLES,
                   PARTIAL_SHARE,
                   PARTIAL_STALE,
                   Backend,
                   NeighbourError,
                   Neighbours,
                   count_interacting,
                   interacting_mask,
                   member_cond,
                   needs_rebuild,
                   partial_capacity,
                   partial_rebuild,
                   rebuild,
                   refresh,
                   stale,
                   update,
)
from .host import (
                   BACKENDS,
                   LEVELS_SPREAD,
                   allocate,
                   backend_named,
                   choose_backend,
                   empty,
                   from_arrays,
                   harmonize,
                   reallocate,
                   to_arrays,
)

__all__ = ["ACTIVE_HEADROOM", "ACTIVE_MARGIN", "BACKENDS", "Backend", "CUTOFF_HEADROOM", "LEVELS_SPREAD",
           "NeighbourError", "Neighbours", "PARTIAL_MIN_PARTICLES", "PARTIAL_SHARE", "PARTIAL_STALE", "allocate",
           "backend_named", "choose_backend", "count_interacting", "empty", "from_arrays", "harmonize",
           "interacting_mask", "make_space", "member_cond", "needs_rebuild", "pair_displacement_components",
           "pair_displacements", "partial_capacity", "partial_rebuild", "reallocate", "rebuild", "refresh", "stale",
           "to_arrays", "update"]
