"""TreePM gravity (GADGET-2; Springel 2005, sec. 3.1): the long-range force of the Gaussian-filtered mesh
(``gravity.pm_gravity`` with ``PMConfig.short_range``) plus the short-range force over close pairs, the
spline-softened Newtonian force times erfc(u) + 2u/sqrt(pi) exp(-u^2), u = r / (2 r_s) (GADGET-2's
forcetree.c), summed over a pair list as the SPH passes are (``pairwise.reduce_pairs``).  The pair list of a
run is ``Neighbours.gravity`` (``stepping.allocate_gravity_pairs``, ``update_gravity_pairs``); docs/gravity.md,
"TreePM".  Units: code units, G in them; 3-D only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import pairwise
from .gravity import PMConfig, pm_gravity
from .space import masked_pair_displacements

#: support of GADGET-2's spline softening kernel in units of the Plummer-equivalent epsilon
SPLINE_SUPPORT = 2.8


def _spline_force_potential(r, hs):
    """GADGET-2's spline-softened 1/r^3 and -1/r (forcetree.c; Monaghan & Lattanzio's kernel, support hs):
    (f, w) with acceleration -G m f dx and potential G m w; Newton's 1/r^3, -1/r at r >= hs."""
    u = r / hs
    inv_h = 1.0 / hs
    inv_h3 = inv_h**3
    us = jnp.maximum(u, 1e-30)
    inner = u < 0.5
    f_in = jnp.where(inner, 10.666666666667 + u * u * (32.0 * u - 38.4),
                     21.333333333333 - 48.0 * u + 38.4 * u * u - 10.666666666667 * u**3 - 0.066666666667 / us**3)
    w_in = jnp.where(inner, -2.8 + u * u * (5.333333333333 + u * u * (6.4 * u - 9.6)),
                     -3.2 + 0.066666666667 / us
                     + u * u * (10.666666666667 + u * (-16.0 + u * (9.6 - 2.133333333333 * u))))
    rs = jnp.maximum(r, 1e-30)
    soft = u < 1.0
    f = jnp.where(soft, f_in * inv_h3, 1.0 / rs**3)
    w = jnp.where(soft, w_in * inv_h, -1.0 / rs)
    return f, w


def short_range_pairs(pos, mass, i, j, box, periodic: bool, pm: PMConfig):
    """The short-range TreePM force of the pairs (i, j) (each pair once; padding holds the sentinel N):
    acceleration (N, 3) and potential (N,).

    Per pair at r < rcut r_s: the spline-softened Newtonian force and potential (GADGET-2's kernel of support
    2.8 epsilon) times erfc(u) + 2u/sqrt(pi) exp(-u^2) and erfc(u), u = r / (2 r_s) -- what the mesh's
    exp(-k^2 r_s^2) leaves out.  Pairs beyond the cut and the padding add exact zeros, so the list may hold
    more pairs than interact (a Verlet skin); each pair's force enters i and j with opposite signs, so the
    pairs conserve momentum to round-off.  The sums run through ``pairwise.reduce_pairs`` (blocks of pairs
    over long lists, as the SPH passes)."""
    n = pos.shape[0]
    box = tuple(float(b) for b in box)
    valid, _, _, dxc = masked_pair_displacements(box, periodic, pos, i, j)
    r2 = dxc[0] * dxc[0] + dxc[1] * dxc[1] + dxc[2] * dxc[2]
    r_s = pm.split_scale(box)
    reach = pm.short_range_cutoff(box)
    geom = pairwise.PairGeometry.of(i, j, dxc, jnp.sqrt(jnp.where(valid, r2, 4.0 * reach * reach)), valid, n)
    hs = SPLINE_SUPPORT * pm.softening

    def terms(g):
        inside = g.valid & (g.r < reach) & (g.r > 0)
        r = jnp.where(inside, g.r, reach)
        f, w = _spline_force_potential(r, hs)
        u = r * (0.5 / r_s)
        erfc_u = jax.scipy.special.erfc(u)
        f = jnp.where(inside, pm.G * f * (erfc_u + (2.0 / np.sqrt(np.pi)) * u * jnp.exp(-u * u)), 0.0)
        w = jnp.where(inside, pm.G * w * erfc_u, 0.0)
        mi, mj = pairwise.gather(g, mass)
        fdx = jnp.stack([f * c for c in g.dxc], axis=-1)
        fdx, w = pairwise.materialise(fdx, w)
        return ((-mj[:, None] * fdx, mi[:, None] * fdx), (mj * w, mi * w))

    init = (jnp.zeros((n, 3), pos.dtype), jnp.zeros((n,), pos.dtype))
    acc, phi = pairwise.reduce_pairs(geom, n, terms, init)
    return acc, phi


def treepm_gravity(pos, mass, box, pm: PMConfig, i, j):
    """PM long-range plus the short-range force of the pairs (i, j) (every pair closer than
    ``pm.short_range_cutoff(box)`` must be among them, each once): acceleration (N, 3) and potential (N,)."""
    box = tuple(float(b) for b in box)
    g, phi = pm_gravity(pos, mass, box, pm)
    gs, ps = short_range_pairs(pos, mass, i, j, box, pm.periodic, pm)
    return g + gs, phi + ps


treepm_gravity_jit = jax.jit(treepm_gravity, static_argnames=("box", "pm"))
