"""Velocity-gradient tensor (SS06 eq. 18), divergence (eq. 19), curl and rate of strain (eq. 20).

Reduced-dimension runs (D = 1, 2) model a 3-D fluid with planar symmetry: the D x D gradient is embedded in a
3 x 3 tensor with zero out-of-plane derivatives, and the rate of strain keeps the 2/3 of SS06 eq. 3, so it is
traceless as a 3 x 3 tensor in every dimension (in 1 D, sigma_xx = 4/3 dv_x/dx, sigma_yy = sigma_zz =
-2/3 dv_x/dx).
"""
from __future__ import annotations

import jax.numpy as jnp

from . import kernels
from .pairwise import PairGeometry, gather, materialise, reduce_pairs

#: below this det B the correction matrix is not trusted (a particle with too few or one-sided neighbours,
#: e.g. at a free surface, or alone): B^-1 = 1 there, SS06's gradient.  In the bulk det B = 1 +- a few %.
MIN_CORRECTION_DET = 0.25


def velocity_gradient(geom: PairGeometry, h, mass, vel, rho, dim: int, corrected: bool = False):
    """dv_a/dx_b |_i = (1/rho_i) sum_j m_j (v_j - v_i)_a [grad_i W_ij(h_i)]_b   (SS06 eq. 18).

    h, mass, rho: (N,); vel: (N, D).  Returns (N, D, D) [1/time], index order [a, b].  Written component by
    component on (P,) arrays: the same sums over (P, D, D) blocks cost ~2.5x more in reverse mode on CPU
    (the transposed broadcasts become small strided reductions).

    ``corrected`` (the kernel-gradient correction of Bonet & Lok 1999): also B_i, the same sum with x in
    place of v, B_cb = (1/rho_i) sum_j m_j (x_j - x_i)_c [grad_i W_ij(h_i)]_b, which is the identity only
    where the kernel sums are exact; returns (G B^-1, B^-1), whose first is the exact gradient of any linear
    velocity field on any arrangement (on a lattice at N_ngb = 50, SS06's G is off by -1.5 % on the cubic
    lattice and +1.7 % on fcc, docs/physics.md).  B is symmetric.
    """
    n = h.shape[0]

    def terms(g):   # the D x D components [a, b], row by row
        h_i, h_j = gather(g, h)
        m_i, m_j = gather(g, mass)
        # to i: m_j (v_j - v_i) f_i dx = -m_j f_i dv dx;  to j: m_i (v_i - v_j)(-f_j dx) = -m_i f_j dv dx
        w_i = -m_j * kernels.dw_dr_over_r(g.r, h_i, dim)  # grad_i W(h_i) = f_i dx_ij
        w_j = -m_i * kernels.dw_dr_over_r(g.r, h_j, dim)  # grad_j W(h_j) = -f_j dx_ij
        w_i, w_j = materialise(w_i, w_j)   # (once, not once per scatter: pairwise.materialise)
        dv = [jnp.subtract(*gather(g, vel[:, a])) for a in range(dim)]
        dx = g.dxc
        out = tuple((w_i * (dv[a] * dx[b]), w_j * (dv[a] * dx[b])) for a in range(dim) for b in range(dim))
        if corrected:   # B: x_i - x_j = dx in place of v_i - v_j (the upper triangle: B is symmetric)
            out += tuple((w_i * (dx[a] * dx[b]), w_j * (dx[a] * dx[b])) for a in range(dim)
                         for b in range(a, dim))
        return out

    n_b = dim * (dim + 1) // 2 if corrected else 0
    comps = reduce_pairs(geom, n, terms, (jnp.zeros_like(h),) * (dim * dim + n_b))
    rows = [jnp.stack(comps[a * dim:(a + 1) * dim], -1) for a in range(dim)]
    grad = jnp.stack(rows, -2) / rho[:, None, None]
    if not corrected:
        return grad
    upper = iter(comps[dim * dim:])
    b = [[None] * dim for _ in range(dim)]
    for a in range(dim):
        for c in range(a, dim):
            b[a][c] = b[c][a] = next(upper) / rho
    bmat = jnp.stack([jnp.stack(row, -1) for row in b], -2)
    det = jnp.linalg.det(bmat)
    ok = det > MIN_CORRECTION_DET
    eye = jnp.eye(dim, dtype=grad.dtype)
    binv = jnp.linalg.inv(jnp.where(ok[:, None, None], bmat, eye))
    binv = jnp.where(ok[:, None, None], binv, eye)
    return grad @ binv, binv


def divergence(grad_v):
    """div v = dv_a/dx_a (SS06 eq. 19) from the (N, D, D) gradient."""
    return jnp.trace(grad_v, axis1=-2, axis2=-1)


def curl_magnitude(grad_v):
    """|curl v| from the (N, D, D) gradient (0 in 1 D), with a NaN-free derivative at 0."""
    dim = grad_v.shape[-1]
    if dim == 1:
        return jnp.zeros(grad_v.shape[0], grad_v.dtype)
    if dim == 2:
        return jnp.abs(grad_v[:, 1, 0] - grad_v[:, 0, 1])
    w = jnp.stack([grad_v[:, 2, 1] - grad_v[:, 1, 2], grad_v[:, 0, 2] - grad_v[:, 2, 0],
                   grad_v[:, 1, 0] - grad_v[:, 0, 1]], axis=-1)
    w2 = jnp.sum(w * w, axis=-1)
    return jnp.where(w2 > 0, jnp.sqrt(jnp.where(w2 > 0, w2, 1.0)), 0.0)


def embed3(grad_v):
    """(N, D, D) -> (N, 3, 3), zero out-of-plane derivatives (planar symmetry)."""
    dim = grad_v.shape[-1]
    return jnp.pad(grad_v, ((0, 0), (0, 3 - dim), (0, 3 - dim)))


def strain_rate(grad_v):
    """Traceless rate of strain sigma_ab = dv_a/dx_b + dv_b/dx_a - 2/3 delta_ab div v (SS06 eq. 20 without
    eta), as a (N, 3, 3) tensor [1/time]."""
    g3 = embed3(grad_v)
    div = divergence(grad_v)
    return g3 + jnp.swapaxes(g3, -1, -2) - (2.0 / 3.0) * div[:, None, None] * jnp.eye(3, dtype=g3.dtype)
