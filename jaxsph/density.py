"""Density summation, the smoothing-length solve and the grad-h factors (Springel 2005, sec. 2.1).

h_i (kernel support radius) is fixed by requiring the kernel volume to hold a fixed number of particle masses,

    V_D h_i^D rho_i(h_i) = N_D m_i                       (Springel 2005 eq. 6, generalised to D dimensions)

with N_3 = ``hydro.neighbours`` and N_1, N_2 the counts of the same h/spacing (``kernels.equivalent_neighbours``).
The root is found per particle by Newton iterations with a bracketing fallback (bisection once a bracket is
known, factor-1.26 steps before), iterated until every particle satisfies |V_D h^D rho/(N_D m) - 1| < tol.
The solve is wrapped in ``lax.custom_root``: gradients are exact implicit derivatives of the converged root
(the Jacobian d residual_i / d h_k is diagonal), so reverse mode does not differentiate the iterations.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import gradients, kernels
from .pairwise import PairGeometry, gather, materialise, reduce_pairs


def density_sums(geom: PairGeometry, h, mass, dim: int):
    """rho_i = sum_j m_j W(r_ij, h_i) (SS06 eq. 16 with Q = rho, self term included) and d rho_i / d h_i.

    Units: mass / length^D and mass / length^(D+1).
    """
    def terms(g):
        h_i, h_j = gather(g, h)
        m_i, m_j = gather(g, mass)
        return ((m_j * kernels.w(g.r, h_i, dim), m_i * kernels.w(g.r, h_j, dim)),
                (m_j * kernels.dw_dh(g.r, h_i, dim), m_i * kernels.dw_dh(g.r, h_j, dim)))

    zero = jnp.zeros_like(h)
    self_terms = (mass * kernels.w(zero, h, dim), mass * kernels.dw_dh(zero, h, dim))
    rho, drho = reduce_pairs(geom, h.shape[0], terms, self_terms)
    return rho, drho


def kernel_mass_residual(h, rho, mass, dim: int, n_ngb: float):
    """V_D h^D rho / (N_D m) - 1: zero at the solution (dimensionless); 0 for particles of mass 0 (gas turned
    wholly into stars, whose h is not solved: ``star_formation``)."""
    live = mass > 0
    r = kernels.UNIT_BALL_VOLUME[dim] * h**dim * rho / (n_ngb * jnp.where(live, mass, 1.0)) - 1.0
    return jnp.where(live, r, 0.0)


def newton_h(geom: PairGeometry, mass, h0, dim: int, n_ngb: float, tol: float, max_iter: int,
             with_sums: bool = False, active=None):
    """Newton iterations for the kernel-mass condition from ``h0`` (module docstring): at most ``max_iter``
    updates of h; not differentiable (``solve_h`` wraps them).  The last evaluation of the sums is at the
    returned h (the loop stops when every particle has converged, or evaluates once more after the last
    update), so ``with_sums`` also returns (rho, d rho / d h) there, for ``density_pass``'s ``sums``.
    ``active`` (N,) bool: solve for these particles only (the others keep ``h0``; their sums over ``geom``
    may be incomplete: a hierarchical sub-step's short list)."""
    vol = kernels.UNIT_BALL_VOLUME[dim]

    def body(carry):
        h, lo, hi, it, _, _ = carry
        rho, drho = density_sums(geom, h, mass, dim)
        f = kernel_mass_residual(h, rho, mass, dim, n_ngb)
        df = vol * (dim * h ** (dim - 1) * rho + h**dim * drho) / (n_ngb * mass)
        conv = jnp.abs(f) < tol
        if active is not None:
            conv = conv | ~active
        lo = jnp.where(f < 0, jnp.maximum(lo, h), lo)
        hi = jnp.where(f > 0, jnp.minimum(hi, h), hi)
        h_newton = h - f / jnp.where(df > 0, df, 1.0)
        ok = (df > 0) & (h_newton > lo) & (h_newton < hi) & (h_newton < 2 * h) & (h_newton > 0.5 * h)
        bracketed = (lo > 0) & jnp.isfinite(hi)
        h_bis = jnp.where(bracketed, 0.5 * (lo + hi), jnp.where(f < 0, 1.26 * h, h / 1.26))
        last = it >= max_iter   # (the evaluation after the last update: h stays)
        h_new = jnp.where(conv | last, h, jnp.where(ok, h_newton, h_bis))
        return h_new, lo, hi, it + 1, jnp.all(conv) | last, (rho, drho)

    def cond(carry):
        return ~carry[4]

    zero = jnp.zeros_like(h0)
    init = (h0, zero, jnp.full_like(h0, jnp.inf), jnp.zeros((), jnp.int32), jnp.zeros((), bool), (zero, zero))
    out = jax.lax.while_loop(cond, body, init)
    return (out[0], out[5]) if with_sums else out[0]


def solve_h(geom: PairGeometry, mass, h_guess, dim: int, n_ngb: float, tol: float, max_iter: int,
            iterate=None, remat: bool = True):
    """Smoothing lengths h_i solving the kernel-mass condition (module docstring), differentiable.

    ``iterate``: the forward solver h0 -> h (default: ``newton_h`` on ``geom``); a caller that has already
    found the root on this geometry passes one that returns it as it is, and only the implicit derivative
    is formed.  ``remat``: reverse mode keeps (geom, h, mass), not the pair intermediates of the sums."""

    def residual(h):
        rho, _ = density_sums(geom, h, mass, dim)
        return kernel_mass_residual(h, rho, mass, dim, n_ngb)

    if remat:
        residual = jax.checkpoint(residual)

    def solver(_, h0):
        if iterate is None:
            return newton_h(geom, mass, h0, dim, n_ngb, tol, max_iter)
        return iterate(h0)

    def diagonal_solve(g, y):   # (0 where the residual does not depend on h: particles of mass 0)
        d = g(jnp.ones_like(y))
        return jnp.where(d != 0, y / jnp.where(d != 0, d, 1.0), 0.0)

    return jax.lax.custom_root(residual, h_guess, solver, diagonal_solve)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class DensityResult:
    """rho, omega (grad-h factor), residual of the h condition, divv, curl (|curl v|): all (N,); grad_v
    (N, D, D) the velocity-gradient tensor when requested (physical viscosity), else None; grad_correction
    (N, D, D) the B^-1 of the corrected gradient (``gradients.velocity_gradient``), else None."""

    rho: jax.Array
    omega: jax.Array
    residual: jax.Array
    divv: jax.Array
    curl: jax.Array
    grad_v: jax.Array | None = None
    grad_correction: jax.Array | None = None


def reuse_sums(sums, geom: PairGeometry, h, mass, dim: int):
    """``sums`` = (rho, d rho / d h) already evaluated at h (``newton_h(..., with_sums=True)``, no tangents),
    with the derivative of ``density_sums`` at (geom, h, mass) attached: a forward run does not sum them
    again, and derivatives are those of the sums themselves."""
    return _reuse(sums, geom, h, mass, dim)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _reuse(sums, geom, h, mass, dim):
    return sums


@_reuse.defjvp
def _reuse_jvp(dim, primals, tangents):
    _, geom, h, mass = primals
    _, dgeom, dh, dmass = tangents
    # (the recomputed sums are differentiable again: higher derivatives are those of density_sums too)
    return jax.jvp(lambda g, x, m: density_sums(g, x, m, dim), (geom, h, mass), (dgeom, dh, dmass))


def density_pass(geom: PairGeometry, h, mass, vel, dim: int, n_ngb: float,
                 velocity_gradient: bool = False, sums=None) -> DensityResult:
    """Everything that needs the final h: density, grad-h factor, velocity divergence and curl (and, with
    ``velocity_gradient``, the full tensor of SS06 eq. 18, from which div and curl are then taken; with
    ``velocity_gradient = "corrected"`` its kernel-gradient-corrected form and B^-1).
    ``sums``: (rho, d rho / d h) at h if already known (``reuse_sums``), else summed here.

    omega_i = [1 + h_i / (D rho_i) d rho_i / d h_i]^(-1)             (Springel 2005 eq. 8 in D dimensions)
    rho_i div v_i  = -sum_j m_j (v_i - v_j) . grad_i W_ij(h_i)       (SS06 eq. 19)
    rho_i curl v_i =  sum_j m_j (v_i - v_j) x grad_i W_ij(h_i)
    Units: divv and curl in 1/time.
    """
    n = h.shape[0]
    rho, drho = density_sums(geom, h, mass, dim) if sums is None else reuse_sums(sums, geom, h, mass, dim)
    # (a particle of mass 0 -- gas turned wholly into stars -- with no neighbour left has rho = 0: 1 there,
    # so that its terms, which every neighbour weighs by its mass 0, stay finite)
    rho = jnp.where((mass > 0) | (rho > 0), rho, 1.0)
    # (a particle alone in its kernel -- an inactive particle of a hierarchical sub-step's short list, whose
    # result is discarded -- has d rho / d h = -D rho / h exactly: 1 / 0; omega = 1 there, so that reverse
    # mode meets no 0 x inf)
    x = 1.0 + h * drho / (dim * rho)
    omega = 1.0 / jnp.where(x != 0, x, 1.0)
    residual = kernel_mass_residual(h, rho, mass, dim, n_ngb)
    if velocity_gradient:
        if velocity_gradient == "corrected":
            g, binv = gradients.velocity_gradient(geom, h, mass, vel, rho, dim, corrected=True)
        else:
            g, binv = gradients.velocity_gradient(geom, h, mass, vel, rho, dim), None
        return DensityResult(rho=rho, omega=omega, residual=residual, divv=gradients.divergence(g),
                             curl=gradients.curl_magnitude(g), grad_v=g, grad_correction=binv)
    rot = () if dim == 1 else ((0, 1),) if dim == 2 else ((1, 2), (2, 0), (0, 1))

    def terms(g):   # (div, then the curl's components) of rho v, onto i and onto j
        h_i, h_j = gather(g, h)
        m_i, m_j = gather(g, mass)
        dv = [jnp.subtract(*gather(g, vel[:, a])) for a in range(dim)]   # components (P,): see PairGeometry
        dx = g.dxc
        w_i = m_j * kernels.dw_dr_over_r(g.r, h_i, dim)  # grad_i W(h_i) = f_i dx
        w_j = m_i * kernels.dw_dr_over_r(g.r, h_j, dim)  # grad_j W(h_j) = -f_j dx
        w_i, w_j = materialise(w_i, w_j)   # (once, not once per scatter: pairwise.materialise)
        s = sum(dv[a] * dx[a] for a in range(dim))
        out = [(-w_i * s, -w_j * s)]
        for a, b in rot:
            c = dv[a] * dx[b] - dv[b] * dx[a]
            out.append((w_i * c, w_j * c))
        return tuple(out)

    sums = reduce_pairs(geom, n, terms, (jnp.zeros_like(rho),) * (1 + len(rot)))
    divv = sums[0] / rho
    if dim == 1:
        curl = jnp.zeros_like(rho)
    elif dim == 2:
        curl = jnp.abs(sums[1] / rho)
    else:
        c2 = sum((ca / rho) ** 2 for ca in sums[1:])
        curl = jnp.where(c2 > 0, jnp.sqrt(jnp.where(c2 > 0, c2, 1.0)), 0.0)  # NaN-free gradient at 0
    return DensityResult(rho=rho, omega=omega, residual=residual, divv=divv, curl=curl)


def host_smoothing_lengths(pos, mass, box, periodic: bool, dim: int, n_ngb: float, k: int | None = None,
                           iterations: int = 50, rtol: float = 1e-3):
    """The kernel-mass condition V_D h^D rho_i = N_ngb m_i solved on the host (numpy, scipy's k-d tree; no
    compilation): Newton iterations over the k nearest neighbours (default 2 N_ngb), kept inside a bracket
    of the root (a bisection step wherever Newton would leave it), until each particle's last step is below
    ``rtol`` / 10 relative (at most ``iterations``); a particle whose root lies beyond its k-th neighbour
    (next to a dense clump, whose particles fill its k nearest) is solved again over 4k neighbours, and so
    on.  A starting h for the device solve, close enough for the first neighbour list to serve the solved h
    (the rebuild criterion allows 7.5 % at the default skin), so the list is allocated and compiled once,
    also for strongly clustered initial conditions (h spanning decades).  Each iteration evaluates the
    kernel over the unconverged particles only and their neighbours inside h.  (It was a bisection to 1e-3:
    12 halvings over wider columns; on the peers' 3-D Sod, N = 10^5, 5.1 s, and 2e-4 from the root where
    Newton is 1e-7.)"""
    from scipy.spatial import cKDTree

    pos = np.asarray(pos, np.float64)
    mass = np.asarray(mass, np.float64)
    n = pos.shape[0]
    k = min(n, k or int(2 * n_ngb) + 1)
    pts = np.mod(pos, box) if periodic else pos
    tree = cKDTree(pts, boxsize=np.asarray(box, np.float64) if periodic else None)
    h = np.zeros(n)
    rows = np.arange(n)
    while rows.size:
        r, idx = tree.query(pts[rows], k=k, workers=-1)
        r = r.reshape(rows.size, k)
        h[rows], beyond = _host_newton(r, mass[idx.reshape(rows.size, k)], mass[rows], dim, n_ngb, iterations,
                                       rtol, last=k >= n)
        rows, k = rows[beyond], min(n, 4 * k)
    return h


def _host_newton(r, m_j, m_i, dim: int, n_ngb: float, iterations: int, rtol: float, last: bool):
    """``host_smoothing_lengths`` over the neighbour distances ``r`` (M, k) (sorted; the particle itself
    first) and masses ``m_j``: (h, True where the root lies beyond the k-th neighbour -- unless ``last``, when
    the k neighbours are all there are and h is the upper end)."""
    m, k = r.shape
    scale = kernels.UNIT_BALL_VOLUME[dim] * kernels.CUBIC_NORM[dim]

    def excess(rows, h, cols):
        """V_D h^D rho(h) - N_ngb m of particles ``rows`` (increasing in h) and its derivative in h, over their
        first ``cols`` neighbours (float32 on the host: the root needs 1e-3, and numpy's float32 runs twice as
        fast)."""
        q = (r[rows, :cols] / h[:, None]).astype(np.float32)
        w = kernels.spline(q, np)
        t = 1.0 - q
        # -q w'(q) (w' = -12 q + 18 q^2 inside, -6 (1 - q)^2 outside): d w(r/h) / dh = -q w'(q) / h
        slope = np.where(q <= 0.5, q * q * (12.0 - 18.0 * q), np.where(q <= 1.0, 6.0 * q * (t * t), 0.0))
        mj = m_j[rows, :cols]
        return scale * np.sum(mj * w, axis=1) - n_ngb * m_i[rows], scale * np.sum(mj * slope, axis=1) / h

    # bracket: half the nearest-neighbour distance (only the particle itself inside: too little mass for
    # N_ngb > V_D sigma_D) and the k-th neighbour distance, which holds the root where the mass there
    # suffices (checked after: else the solve ends at that end, and the particle needs more neighbours);
    # the start: the N_ngb-th neighbour's distance (the root at uniform density), from which Newton takes
    # 2-4 steps
    lo, hi = 0.5 * r[:, 1], r[:, -1] * (1.0 + 1e-12)
    top = hi.copy()
    h = np.clip(r[:, min(k - 1, max(1, int(round(n_ngb))))], lo, hi)
    todo = np.arange(m)
    for _ in range(iterations):
        if todo.size == 0:
            break
        ht, lt, tt = h[todo], lo[todo], hi[todo]
        # (neighbours beyond h add nothing: the columns are sorted by distance)
        f, fp = excess(todo, ht, max(2, int(np.max(np.sum(r[todo] < ht[:, None], axis=1)))))
        lt, tt = np.where(f < 0, ht, lt), np.where(f < 0, tt, ht)
        step = np.where(fp > 0, f / np.where(fp > 0, fp, 1.0), np.inf)
        hn = ht - step
        hn = np.where((hn > lt) & (hn < tt), hn, 0.5 * (lt + tt))
        lo[todo], hi[todo], h[todo] = lt, tt, hn
        done = (np.abs(hn - ht) <= 0.1 * rtol * ht) | (tt - lt <= 0.1 * rtol * lt)
        todo = todo[~done]
    beyond = np.zeros(m, bool)
    if not last:
        end = np.nonzero(h >= (1.0 - rtol) * top)[0]
        beyond[end] = excess(end, top[end], k)[0] < 0
    return h, beyond
