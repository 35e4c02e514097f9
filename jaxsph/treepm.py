"""TreePM gravity (GADGET-2; Springel 2005, sec. 3.1): the long-range force of the Gaussian-filtered mesh
(``gravity.pm_gravity`` with ``PMConfig.short_range``) plus the short-range force over close pairs, the
spline-softened interaction minus the mesh's part (beyond the softening GADGET-2's Newtonian force times
erfc(u) + 2u/sqrt(pi) exp(-u^2), u = r / (2 r_s), forcetree.c; ``short_range_pairs``), summed over a pair
list as the SPH passes are (``pairwise.reduce_pairs``).  The pair list of a run is ``Neighbours.gravity``
(``stepping.allocate_gravity_pairs``, ``update_gravity_pairs``); docs/gravity.md, "TreePM".  Units: code
units, G in them; 3-D only.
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
    """GADGET-2's spline-softened 1/r^3 and -1/r (forcetree.c; Monaghan & Lattanzio's kernel, support hs) for
    0 <= r < hs: (f, w) with acceleration -G m f dx and potential G m w (Newton's 1/r^3, -1/r from hs on).
    Each branch is evaluated at a safe argument, so neither values nor gradients meet an overflow."""
    u = jnp.clip(r / hs, 0.0, 1.0)
    inner = u < 0.5
    ui = jnp.where(inner, u, 0.0)
    uo = jnp.where(inner, 0.5, u)
    f_in = 10.666666666667 + ui * ui * (32.0 * ui - 38.4)
    f_out = 21.333333333333 - 48.0 * uo + 38.4 * uo * uo - 10.666666666667 * uo**3 - 0.066666666667 / uo**3
    w_in = -2.8 + ui * ui * (5.333333333333 + ui * ui * (6.4 * ui - 9.6))
    w_out = (-3.2 + 0.066666666667 / uo
             + uo * uo * (10.666666666667 + uo * (-16.0 + uo * (9.6 - 2.133333333333 * uo))))
    return jnp.where(inner, f_in, f_out) / hs**3, jnp.where(inner, w_in, w_out) / hs


#: below this u = r / (2 r_s) the mesh's part of a pair's force and potential is taken from its series (the
#: direct forms cancel: erf(u) - 2u exp(-u^2)/sqrt(pi) ~ u^3); the next term is ~u^6 ~ 2e-8 of it
_SERIES_BELOW = 0.05


def _pair_factors(r, r_s: float, hs: float):
    """(f, w) of a pair at 0 < r (per G m; acceleration -G m f dx, potential G m w): the spline-softened
    interaction minus the mesh's Gaussian-filtered Newtonian one, u = r / (2 r_s).

    Beyond the softening (r >= hs): f = [erfc(u) + 2u/sqrt(pi) exp(-u^2)] / r^3, w = -erfc(u) / r.  Inside it:
    the spline's (f, w) minus the mesh's [erf(u) - 2u/sqrt(pi) exp(-u^2)] / r^3 and plus erf(u) / r, with their
    series below u = ``_SERIES_BELOW`` (the direct forms cancel to ~u^3 there).  One erfc and one exp per
    pair serve both (erf = 1 - erfc: in float32 its absolute error, 6e-8, is ~6e-4 of the mesh's part at
    u = 0.05, itself ~10^-3 of the spline's there).  Every branch at safe arguments: no overflow in values or
    gradients."""
    c = 1.0 / np.sqrt(np.pi)
    u = r * (0.5 / r_s)
    e = jnp.exp(-u * u)
    cfc = jax.scipy.special.erfc(u)
    soft = r < hs
    rn = jnp.where(soft, hs, r)
    f_far = (cfc + 2.0 * c * u * e) / rn**3
    w_far = -cfc / rn
    f_spline, w_spline = _spline_force_potential(r, hs)
    small = u < _SERIES_BELOW
    rs = jnp.where(small, 2.0 * r_s * _SERIES_BELOW, r)
    u2 = u * u
    f_long = jnp.where(small, c / (4.0 * r_s**3) * (2.0 / 3.0 - 0.4 * u2 + u2 * u2 / 7.0),
                       (1.0 - cfc - 2.0 * c * u * e) / rs**3)
    w_long = jnp.where(small, c / r_s * (1.0 - u2 / 3.0 + u2 * u2 / 10.0), (1.0 - cfc) / rs)
    return jnp.where(soft, f_spline - f_long, f_far), jnp.where(soft, w_spline + w_long, w_far)


def short_range_pairs(pos, mass, i, j, box, periodic: bool, pm: PMConfig):
    """The short-range TreePM force of the pairs (i, j) (each pair once; padding holds the sentinel N):
    acceleration (N, 3) and potential (N,).

    Per pair at r < rcut r_s: what the mesh leaves out, the softened interaction minus the mesh's
    Gaussian-filtered one.  Beyond the softening (r >= 2.8 epsilon) that is GADGET-2's: Newton's force times
    erfc(u) + 2u/sqrt(pi) exp(-u^2) and potential times erfc(u), u = r / (2 r_s).  Inside it, GADGET-2
    multiplies the spline by the same factors; here the spline minus the mesh's part is taken as it is, so
    the potential is the force's (-grad W = m a exactly; the forces differ by O(u^3), but -grad of GADGET-2's
    potential is off its force by O(r / r_s) there) and mesh + pairs give the spline-softened interaction at
    every r (``_pair_factors``).  Pairs beyond the cut and the padding add exact zeros, so the list may hold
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
        f, w = _pair_factors(jnp.where(inside, g.r, reach), r_s, hs)
        f = jnp.where(inside, pm.G * f, 0.0)
        w = jnp.where(inside, pm.G * w, 0.0)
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
