"""The ``jax_md`` backend (the reference): jax-md's cell list (``partition.neighbor_list``, each pair once,
``OrderedSparse``) within one global cutoff C, compacted to the pairs with r < (1 + s) max(h_i, h_j).

Its state (``Neighbours.data``) is jax-md's ``NeighborList`` itself.  Where h varies strongly it lists (and
spends ~1 us per pair on) every pair within the largest radius.  Periodic sides < 3 C disable jax-md's cell
list (O(N^2) search), and 1 D always uses the O(N^2) search, since jax-md's cell list is 2/3 D only.
(``from jax_md import partition`` below is an absolute import: it is the jax-md package, not this module.)
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..space import make_space, pair_displacements
from .base import BackendObject, Neighbours, pad_with_sentinel


def _neighbor_fn(box: tuple, periodic: bool, cutoff: float, capacity_multiplier: float):
    return _neighbor_fn_cached(box, periodic, cutoff, capacity_multiplier, bool(jax.config.read("jax_enable_x64")))


@functools.cache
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


class JaxMd(BackendObject):
    """jax-md's search (see the module docstring).  Capacity keyword: ``jm_extra_capacity`` (extra slots per
    particle in jax-md's own buffer, after it overflowed)."""

    name = "jax_md"

    def allocate(self, box, periodic, pos, h, *, hmax, skin, capacity_factor, min_capacity, cutoff,
                 jm_extra_capacity: int = 0) -> Neighbours:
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
            rebuilds=jnp.zeros((), jnp.int32), data=jm, cutoff=float(cutoff), skin=float(skin), box=box,
            periodic=periodic, backend=self)

    def search(self, nbrs, pos, h):
        jm = nbrs.data.update(pos)
        i, j, count = _compact(jm, pos, h, nbrs.skin, nbrs.capacity, nbrs.box, nbrs.periodic)
        return i, j, count, jm, jm.did_buffer_overflow != 0

    def grown(self, old, failed, capacity_factor):
        if bool(failed.data.did_buffer_overflow):
            return {"jm_extra_capacity": int(math.ceil(failed.data.idx.shape[1] / old.ref_pos.shape[0] * 0.5)) + 1}
        return {"jm_extra_capacity": 0}

    def harmonize(self, lists):
        n = lists[0].ref_pos.shape[0]
        occ = max(int(nb.data.max_occupancy) for nb in lists)
        caps = [nb.data.cell_list_capacity for nb in lists]
        clc = None if caps[0] is None else max(caps)
        return [dataclasses.replace(nb.data, idx=pad_with_sentinel(nb.data.idx, occ, n), max_occupancy=occ,
                                    cell_list_capacity=clc) for nb in lists]

    def describe(self, data):
        return {"jm": {"cell_list_capacity": data.cell_list_capacity, "max_occupancy": int(data.max_occupancy)}}

    def restore(self, template, meta):
        return dataclasses.replace(template.data, **meta["jm"])


BACKEND = JaxMd()
