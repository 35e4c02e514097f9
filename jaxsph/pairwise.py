""""The loop": pair geometry over a neighbour list and reductions back onto particles.  No physics here.

A pair list holds each pair (i, j) once.  A pair function returns the contribution to i and to j; the
reductions below scatter both.  Antisymmetric terms (forces) are written once as ``+g`` for i and ``-g`` for j,
so momentum is conserved by construction.  Padding entries (index N) are dropped by the scatters.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .neighbours import Neighbours, interacting_mask
from .neighbours.grid import running_count
from .space import masked_pair_displacements


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PairGeometry:
    """Per-pair geometry: i, j (P,), dx = x_i - x_j (P, D) (minimum image), r = |dx| (P,).

    dx is held as its D components ``dxc`` (a tuple of (P,) arrays; ``dx`` stacks them): pair terms written
    on components are cheaper in reverse mode than (P, D) broadcasts, whose transposes are small strided
    reductions.  Padding pairs get dx = 0 and r = 2 x cutoff (beyond every kernel support), so kernels vanish
    there and no NaN can appear in values or gradients.  ``gather_i``, ``gather_j`` (P, 1): the indices
    clamped to a real particle, and ``scatter_i``, ``scatter_j`` (P, 1): as listed (the sentinel N is
    dropped), built once so that every gather and scatter of a step shares them (reverse mode then keeps one
    copy, not one per gather and scatter).
    """

    i: jax.Array
    j: jax.Array
    dxc: tuple
    r: jax.Array
    valid: jax.Array
    gather_i: jax.Array
    gather_j: jax.Array
    scatter_i: jax.Array
    scatter_j: jax.Array

    @property
    def dx(self):
        return jnp.stack(self.dxc, axis=-1)

    @classmethod
    def of(cls, i, j, dx, r, valid, n: int) -> PairGeometry:
        """The geometry of pairs (i, j) among ``n`` particles (index arrays built here); ``dx`` (P, D) or its
        components."""
        dxc = tuple(dx) if isinstance(dx, (tuple, list)) else tuple(dx[:, a] for a in range(dx.shape[-1]))
        return cls(i=i, j=j, dxc=dxc, r=r, valid=valid, gather_i=jnp.minimum(i, n - 1)[:, None],
                   gather_j=jnp.minimum(j, n - 1)[:, None], scatter_i=i[:, None], scatter_j=j[:, None])

    def replace(self, **kw) -> PairGeometry:
        return dataclasses.replace(self, **kw)


def geometry(nbrs: Neighbours, pos) -> PairGeometry:
    """The geometry of every pair of the list."""
    return _geometry(nbrs, pos, nbrs.i, nbrs.j)


def _geometry(nbrs: Neighbours, pos, i, j) -> PairGeometry:
    n = pos.shape[0]
    valid, _, _, dxc = masked_pair_displacements(nbrs.box, nbrs.periodic, pos, i, j)
    r2 = sum(c * c for c in dxc)
    far = (2.0 * nbrs.cutoff) ** 2
    r = jnp.sqrt(jnp.where(valid, r2, far))
    return PairGeometry.of(i, j, dxc, r, valid, n)


def interacting(nbrs: Neighbours, pos, h):
    """The geometry of the listed pairs with r < (1 + ACTIVE_MARGIN) max(h_i, h_j), copied in their order into
    ``nbrs.active_capacity`` slots (padding as in ``geometry``), and how many there are (may exceed the
    capacity: the caller flags the overflow).  See "The pairs of a step" in ``jaxsph.neighbours``; the pairs
    are those of ``neighbours.interacting_mask``.  With ``active_capacity`` 0, the geometry of the whole list.
    Built without tangents (``attach`` them after)."""
    n = pos.shape[0]
    i, j = nbrs.i, nbrs.j
    keep = interacting_mask(nbrs, pos, h)
    count = jnp.sum(keep, dtype=jnp.int32)
    q = nbrs.active_capacity
    if q == 0:
        return geometry(nbrs, pos), count
    p = i.shape[0]
    slot = jnp.where(keep, running_count(keep) - 1, q)   # (slots >= q are dropped)
    src = jnp.full((q,), p, jnp.int32).at[slot].set(jnp.arange(p, dtype=jnp.int32), mode="drop")
    ok = src < p
    idx = jnp.minimum(src, p - 1)[:, None]
    return _geometry(nbrs, pos, jnp.where(ok, _take(i, idx), n), jnp.where(ok, _take(j, idx), n)), count


def attach(geom: PairGeometry, pos) -> PairGeometry:
    """``geom``, built at stop_gradient(pos), made differentiable in ``pos`` without recomputing it.

    The geometry is computed inside the neighbour list's rebuild branch (``lax.cond``) with no tangents, so
    reverse mode stores none of that branch's intermediates; its derivative is attached here: d dx_ij =
    d x_i - d x_j (the minimum-image shift is locally constant) and d r_ij = dx_ij . d dx_ij / r_ij (zero for
    padding pairs, whose i = j = N).  The rule uses the attached values themselves, so higher derivatives are
    exact too."""
    sg = jax.lax.stop_gradient
    *dxc, r = _attached(tuple(sg(c) for c in geom.dxc), sg(geom.r), pos, geom.gather_i, geom.gather_j)
    return geom.replace(dxc=tuple(dxc), r=r)


@jax.custom_jvp
def _attached(dxc, r, pos, gather_i, gather_j):
    return (*dxc, r)


@_attached.defjvp
def _attached_jvp(primals, tangents):
    dxc0, r0, pos, gi, gj = primals
    dpos = tangents[2]
    *dxc, r = _attached(dxc0, r0, pos, gi, gj)   # (differentiable again: exact higher derivatives)
    # padding pairs: i = j = N clamp to the same particle (d dx = 0) and dx = 0 (d r = 0)
    ddx = [_take(dpos[:, a], gi) - _take(dpos[:, a], gj) for a in range(len(dxc))]
    dr = sum(c * d for c, d in zip(dxc, ddx)) / r
    return (*dxc, r), (*ddx, dr)


def _take(field, idx):
    """field[idx[:, 0]] for in-range indices (P, 1)."""
    dnums = jax.lax.GatherDimensionNumbers(offset_dims=tuple(range(1, field.ndim)), collapsed_slice_dims=(0,),
                                           start_index_map=(0,))
    return jax.lax.gather(field, idx, dnums, slice_sizes=(1,) + field.shape[1:],
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def _scatter_dnums(updates):
    return jax.lax.ScatterDimensionNumbers(update_window_dims=tuple(range(1, updates.ndim)),
                                           inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,))


def gather(geom: PairGeometry, field):
    """(field_i, field_j) over the pairs (sentinels clamp to a real particle; their values are dropped)."""
    return _take(field, geom.gather_i), _take(field, geom.gather_j)


def materialise(*terms):
    """``terms`` (pair arrays), each computed once and stored, for the scatters that follow to read.

    XLA on CPU neither fuses a scatter with the computation of its updates nor a gather into its consumers,
    so each scatter's updates are computed by a fusion of their own from the gathered (P,) arrays, and a
    pair factor shared by several scatters (the kernel gradient of the density pass, the force factor of the
    force pass) was recomputed in every one of them, re-reading all its gathered inputs.  An
    ``optimization_barrier`` makes XLA compute the shared factors once (one fusion writes them); each
    scatter's fusion then reads only them.  At 64^3, where the pair arrays stream from memory, that took the
    force pass from ~65 to ~45 ns and the density pass from ~38 to ~26 ns per pair (benchmarks/RESULTS.md,
    "pair passes by blocks").  An identity: values and derivatives (the barrier has JVP, transpose and
    batching rules) are unchanged."""
    return jax.lax.optimization_barrier(terms)


#: pair reductions over more than ``BLOCKED_ABOVE`` pairs run as a loop over blocks of ``PAIR_BLOCK`` pairs
#: (``reduce_pairs``); measured on a 2-core x86 machine (benchmarks/RESULTS.md, "pair passes by blocks"):
#: at 64^3 (7.8e6 pairs) blocks made the step 2-7 % faster, at 16^3 and 32^3 (1.2e5, 1e6 pairs, whose arrays
#: stay in cache) 8-20 % slower
PAIR_BLOCK = 32768
BLOCKED_ABOVE = 2**21


def _block(geom: PairGeometry, n: int, start, size: int, first) -> PairGeometry:
    """The ``size`` pairs of ``geom`` from ``start`` (traced), those before ``first`` (already reduced by the
    previous block, as the last block is shifted back to end at the last pair) made padding: their scatter
    indices are the sentinel n, so they drop out of every reduction."""
    def sl(x):
        return jax.lax.dynamic_slice_in_dim(x, start, size)

    dup = (start + jnp.arange(size, dtype=jnp.int32)) < first
    pad = lambda x: jnp.where(dup.reshape((size,) + (1,) * (x.ndim - 1)), n, sl(x))
    return PairGeometry(i=pad(geom.i), j=pad(geom.j), dxc=tuple(sl(c) for c in geom.dxc), r=sl(geom.r),
                        valid=sl(geom.valid) & ~dup, gather_i=sl(geom.gather_i), gather_j=sl(geom.gather_j),
                        scatter_i=pad(geom.scatter_i), scatter_j=pad(geom.scatter_j))


def reduce_pairs(geom: PairGeometry, n: int, terms, init, maxima: tuple = (), block_size: int | None = None):
    """``init[k]`` + the sum over pairs of ``terms(g)[k]`` scattered onto particles, for each k (the maximum
    instead, for the k in ``maxima``).

    ``terms(g)`` evaluates the pair terms on a pair geometry ``g`` (gathering what it needs through ``g``) and
    returns one (to_i, to_j) per entry of ``init`` (each (P, ...) for (N, ...)).  Over more than
    ``BLOCKED_ABOVE`` pairs (or ``block_size``, if given) they are taken ``PAIR_BLOCK`` (or ``block_size``)
    at a time in a ``lax.fori_loop``: a block's gathered fields and pair terms (10-40 arrays of the block's
    length) stay in cache, where over a whole list of millions of pairs (~30 MB per array at 64^3) they
    stream to memory and back.  The same sums up to round-off (the order of additions changes);
    differentiable (the loop has a static trip count, so reverse mode scans it)."""
    p = geom.r.shape[0]
    size = block_size or PAIR_BLOCK
    above = block_size or BLOCKED_ABOVE

    def add(acc, g):
        return tuple((scatter_max(g, n, ti, tj, a) if k in maxima else scatter(g, n, ti, tj, out=a))
                     for k, (a, (ti, tj)) in enumerate(zip(acc, terms(g))))

    init = tuple(init)
    if p <= max(size, above):
        return add(init, geom)

    def body(b, acc):
        start = jnp.minimum(b * size, p - size)
        return add(acc, _block(geom, n, start, size, b * size))

    return jax.lax.fori_loop(0, -(-p // size), body, init)


def scatter(geom: PairGeometry, n: int, to_i, to_j, out=None):
    """sum over pairs of ``to_i`` onto i and ``to_j`` onto j; shapes (P, ...) -> (N, ...), added to ``out``
    (default zeros)."""
    out = jnp.zeros((n,) + to_i.shape[1:], to_i.dtype) if out is None else out
    drop = jax.lax.GatherScatterMode.FILL_OR_DROP
    out = jax.lax.scatter_add(out, geom.scatter_i, to_i, _scatter_dnums(to_i), mode=drop)
    return jax.lax.scatter_add(out, geom.scatter_j, to_j, _scatter_dnums(to_j), mode=drop)


def scatter_max(geom: PairGeometry, n: int, to_i, to_j, initial):
    """max over pairs onto particles, starting from ``initial`` (N,)."""
    drop = jax.lax.GatherScatterMode.FILL_OR_DROP
    out = jax.lax.scatter_max(initial, geom.scatter_i, to_i, _scatter_dnums(to_i), mode=drop)
    return jax.lax.scatter_max(out, geom.scatter_j, to_j, _scatter_dnums(to_j), mode=drop)
