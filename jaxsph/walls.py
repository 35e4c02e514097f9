"""Wall treatments: what boundary particles show their fluid neighbours (``[boundaries] treatment``).

``prescribed`` (SS06 sec. 4.1): boundary particles enter the sums with their own, prescribed velocity and
their own entropy.  Their velocity is then constant across the wall, so a fluid particle within a kernel of
the wall sees a velocity field with a kink at the wall face: its velocity gradient (SS06 eq. 18) is too small
and the stationary channel profiles reach the wall speed about one spacing inside each wall face (an
effective gap of gap + 2 dx, docs/physics.md).

``extrapolated`` (this module): in the gradient and force passes each boundary particle takes the values of
the fluid's flow continued smoothly into the wall,

    v_w = u_w + S z_w + C z_w^2,      P_w = P_0 + P_1 z_w,

with z the height above the wall face along its normal (z_w = -d_w < 0 at the wall particle's depth d_w), u_w
its prescribed velocity (so v = u_w at the face: no slip there). The coefficients (S, C) and (P_0, P_1) belong
to the face: the first wall row (depth below one spacing) fits them by weighted least squares to its fluid
neighbours (weights (1 - r^2/h^2)^2 m_j / rho_j, ``_fit_weight``), and each deeper row takes the mean of the
coefficients of the known wall particles nearer the face within its kernel, a support deeper per sweep
(``BoundaryConfig.sweeps``, default 2: what the fluid's neighbours' gradients reach at any N_ngb). A linear or
quadratic velocity profile and a linear pressure profile (hydrostatic) are then continued exactly, and the
fluid near the wall has the velocity gradient and the stress divergence of the bulk (with the kernel-gradient
correction, exact for a linear profile on any arrangement). This is the ghost-particle idea of Morris, Fox &
Zhu (1997, J. Comput. Phys. 136, 214: the wall particles' velocity extrapolated so that no-slip holds at the
wall surface) and Adami, Hu & Adams (2012, J. Comput. Phys. 231, 7057: velocity and pressure of the wall
particles from their fluid neighbours, with v_w = 2 u_w - <v>_fluid), made second order: Adami's mean fluid
velocity is the fluid's at the fluid neighbours' centroid, not at the mirror point, and the odd mirror v_w = 2
u_w - v(mirror) of Marrone et al. (2011) continues a curved profile with the wrong curvature (a Poiseuille
residual of 9 % of g at 16 spacings per gap, measured here, docs/physics.md). The cost: a stiffer viscous
operator next to the walls (``DIFFUSION_SCALE``) and, per evaluation, one pair pass for the fits and one per
sweep.

The walls' own accelerations are still discarded (they move as prescribed) and their entropy does not change:
the extrapolated values exist inside one evaluation only.  Momentum bookkeeping is as before (each pair's
force is +-one vector: ``Forces.wall_force`` is minus the wall force on the fluid).

The faces are planes normal to a coordinate axis, ``BoundaryConfig.faces``; each boundary particle belongs to
the nearest face it lies behind (periodic images included).  ``infer_faces`` finds them in initial conditions
whose walls are slabs of lattice rows (the face half a row spacing outside the last boundary row).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import eos
from .pairwise import PairGeometry, gather, reduce_pairs

#: the curvature of the velocity fit (and the slope of the pressure fit) is used in full where
#: det / (M2 M4) >= 2 QUADRATIC_MIN (1 - the squared correlation of z and z^2 over the fit's neighbours), blended
#: linearly to none at QUADRATIC_MIN (a fit whose heights do not determine it); on a lattice at N_ngb = 50 the
#: first wall row sees two fluid rows, det / (M2 M4) ~ 0.1-0.3
QUADRATIC_MIN = 1e-3
#: the explicit-diffusion time step (``viscosity.timestep``) is scaled by this with extrapolated walls: the
#: viscous operator's largest rate, ~4.7 (4/3 eta + zeta) / (rho h^2) in the bulk and next to prescribed walls,
#: is 13.5 next to extrapolated ones (their values are extrapolations of the first fluid rows'; measured by
#: power iteration on lattice channels, 2-D and 3-D, N_ngb = 50)
DIFFUSION_SCALE = 0.35
#: ``infer_faces``: a gap between two rows of boundary particles wider than this many row spacings is fluid
GAP_ROWS = 2.5
#: the extrapolated wall pressure is kept within these factors of its neighbours' mean (a shock at the wall)
PRESSURE_CLAMP = (0.5, 2.0)


def face_geometry(config, pos):
    """(normal (N, D) into the fluid, depth (N,) behind it) of each particle's nearest face that it lies
    behind (``config.boundaries.faces``; periodic images included; depth inf behind none)."""
    dim = config.dimension
    faces = config.boundaries.faces
    depths, normals = [], []
    for axis, position, side in faces:
        d = side * (position - pos[:, axis])
        if config.periodic:
            d = jnp.mod(d, config.box[axis])
        depths.append(jnp.where(d >= 0, d, jnp.inf))
        normals.append(np.eye(dim)[axis] * side)
    depths = jnp.stack(depths, -1)
    k = jnp.argmin(depths, axis=-1)
    return jnp.asarray(np.array(normals), pos.dtype)[k], jnp.min(depths, axis=-1)


def _safe(x, ok):
    return jnp.where(ok, x, 1.0)


def _fit_weight(r, h):
    """The fits' weight of a neighbour at distance r: (1 - (r/h)^2)^2 inside the support h (smooth at its edge,
    so the fits change continuously as particles come and go; flatter than the kernel, whose weight of the
    second fluid row seen from the first wall row, ~0.2 %, would leave the curvature ill-determined)."""
    q2 = jnp.minimum((r / h) ** 2, 1.0)
    return (1.0 - q2) ** 2


def ghosts(config, geom: PairGeometry, h, mass, rho, vel, entropy, boundary, pos):
    """The walls' values in the continued flow (module docstring): (vel, entropy) with each wall particle's
    velocity v_w = u_w + S z_w + C z_w^2 and the entropy of P_w = P_0 + P_1 z_w at its own density, where the
    coefficients are known (the first wall row, and the rows it reached in ``BoundaryConfig.sweeps`` sweeps;
    elsewhere the wall's own values).  Fluid particles' values are returned as they are.

    The face coefficients are fitted by the first wall row (depth below one spacing (m / rho)^(1/D)) to its
    fluid neighbours at heights z > 0.1 spacing (weights ``_fit_weight`` m_j / rho_j): (S, C) by least
    squares through u_w at the face, C blended out where the heights do not determine it
    (det / (M2 M4) < ``QUADRATIC_MIN``), (P_0, P_1) by a linear fit.  Each deeper wall particle takes the
    weighted mean of the coefficients of the known ones nearer the face within its kernel, those the previous
    sweep reached."""
    dim = config.dimension
    gamma = config.hydro.gamma
    n = h.shape[0]
    normal, depth = face_geometry(config, pos)
    wall = boundary & (mass > 0) & jnp.isfinite(depth)
    fluid = ~boundary & (mass > 0)
    depth = jnp.where(wall, depth, 0.0)
    vol = jnp.where(mass > 0, mass / rho, 0.0)
    spacing = jnp.where(mass > 0, vol, 1.0) ** (1.0 / dim)
    first = wall & (depth < spacing)
    own_p = eos.pressure(entropy, rho, gamma)
    nc = [normal[:, a] for a in range(dim)]
    zero = jnp.zeros_like(h)

    def heights(g):   # z_j above i's face and z_i above j's face, the fit weights onto i and j, same face
        h_i, h_j = gather(g, h)
        d_i, d_j = gather(g, depth)
        n_i = [gather(g, c)[0] for c in nc]
        n_j = [gather(g, c)[1] for c in nc]
        dx = g.dxc
        z_j = -sum(dx[a] * n_i[a] for a in range(dim)) - d_i
        z_i = sum(dx[a] * n_j[a] for a in range(dim)) - d_j
        same = sum(a * b for a, b in zip(n_i, n_j)) > 0.5
        return z_j, z_i, _fit_weight(g.r, h_i), _fit_weight(g.r, h_j), same, d_i, d_j, h_i, h_j

    def fluid_terms(g):   # onto the first wall row from its fluid neighbours
        z_j, z_i, w_i, w_j, *_ = heights(g)
        first_i, first_j = gather(g, first)
        fl_i, fl_j = gather(g, fluid)
        vol_i, vol_j = gather(g, vol)
        sp_i, sp_j = gather(g, spacing)
        # (a fluid particle on or behind the face is no datum: the fit through u_w there would turn its
        # velocity into a steep slope)
        om_i = jnp.where(first_i & fl_j & (z_j > 0.1 * sp_i), w_i * vol_j, 0.0)
        om_j = jnp.where(first_j & fl_i & (z_i > 0.1 * sp_j), w_j * vol_i, 0.0)
        u_i, u_j = gather(g, vel)
        p_i, p_j = gather(g, own_p)
        out = [(om_i * z_j**k, om_j * z_i**k) for k in range(5)]
        for a in range(dim):
            dv_i, dv_j = u_j[:, a] - u_i[:, a], u_i[:, a] - u_j[:, a]
            out.append((om_i * z_j * dv_i, om_j * z_i * dv_j))
            out.append((om_i * z_j**2 * dv_i, om_j * z_i**2 * dv_j))
        out += [(om_i * p_j, om_j * p_i), (om_i * z_j * p_j, om_j * z_i * p_i)]
        return tuple(out)

    m0, m1, m2, m3, m4, *rest = reduce_pairs(geom, n, fluid_terms, (zero,) * (7 + 2 * dim))
    r, (q0, q1) = rest[:2 * dim], rest[2 * dim:]
    own = first & (m0 > 0) & (m2 > 0)
    # the curvature's weight: 1 where the heights determine it, blended to 0 (a linear fit) where not
    det = m2 * m4 - m3 * m3
    rel = det / _safe(m2 * m4, own)
    blend = jnp.clip(rel / QUADRATIC_MIN - 1.0, 0.0, 1.0)
    c = [jnp.where(own, blend * (m2 * r[2 * a + 1] - m3 * r[2 * a]) / _safe(det, own & (rel > 0)), 0.0)
         for a in range(dim)]
    s = [jnp.where(own, (r[2 * a] - c[a] * m3) / _safe(m2, own), 0.0) for a in range(dim)]
    det_p = m0 * m2 - m1 * m1
    rel_p = det_p / _safe(m0 * m2, own)
    blend_p = jnp.clip(rel_p / QUADRATIC_MIN - 1.0, 0.0, 1.0)
    p1 = jnp.where(own, blend_p * (m0 * q1 - m1 * q0) / _safe(det_p, own & (rel_p > 0)), 0.0)
    p0 = jnp.where(own, (q0 - p1 * m1) / _safe(m0, own), 0.0)
    mean_p = jnp.where(own, q0 / _safe(m0, own), 0.0)

    # the particles nearer the face pass their coefficients on to the deeper ones, a kernel deeper per sweep
    def inherit(_, carry):
        known, *fields = carry

        def terms(g):
            _, _, w_i, w_j, same, d_i, d_j, h_i, h_j = heights(g)
            wall_i, wall_j = gather(g, wall)
            k_i, k_j = gather(g, known)
            om_i = jnp.where(wall_i & wall_j & same & k_j & (d_j < d_i - 0.01 * h_i), w_i, 0.0)
            om_j = jnp.where(wall_i & wall_j & same & k_i & (d_i < d_j - 0.01 * h_j), w_j, 0.0)
            out = [(om_i, om_j)]
            for f in fields:
                f_i, f_j = gather(g, f)
                out.append((om_i * f_j, om_j * f_i))
            return tuple(out)

        got, *means = reduce_pairs(geom, n, terms, (zero,) * (1 + len(fields)))
        fresh = wall & ~known & (got > 0)
        fields = [jnp.where(fresh, mf / _safe(got, got > 0), f) for mf, f in zip(means, fields)]
        return (known | fresh, *fields)

    known, *fields = jax.lax.fori_loop(0, config.boundaries.sweeps, inherit, (own, *c, *s, p0, p1, mean_p))
    c, s, (p0, p1, mean_p) = fields[:dim], fields[dim:2 * dim], fields[2 * dim:]
    ok = known
    z = -depth
    v = jnp.stack([jnp.where(ok, vel[:, a] + s[a] * z + c[a] * z * z, vel[:, a]) for a in range(dim)], -1)
    p = jnp.clip(p0 + p1 * z, PRESSURE_CLAMP[0] * mean_p, PRESSURE_CLAMP[1] * mean_p)
    ent = jnp.where(ok, p / rho**gamma, entropy)
    return v, ent


def infer_faces(pos, boundary, box, periodic: bool, dim: int, tol: float = 1e-6):
    """The wall faces of particles whose boundary particles form slabs of rows normal to a coordinate axis:
    ((axis, position, side), ...).  Along each axis the boundary particles' coordinates fall in rows; where
    two consecutive rows (periodically, in a periodic box) are more than ``GAP_ROWS`` row spacings apart, the
    gap between them is fluid, and its faces lie half a row spacing (of the two outermost rows of each slab)
    outside the rows that bound it.  The walls alone decide (a restart finds the same faces; walls move
    along their faces only).  Raises ValueError, saying what it found, where the boundary particles are not
    such slabs."""
    pos = np.asarray(pos, np.float64)
    wall = np.asarray(boundary, bool)
    if not wall.any():
        return ()
    scale = float(np.max(box))
    found, single = [], None
    for axis in range(dim):
        y = pos[wall, axis]
        if periodic:
            y = np.mod(y, box[axis])
        # the rows: coordinates equal to tol of the box, each row at its members' mean
        _, inv = np.unique(np.round(y / (tol * scale)), return_inverse=True)
        rows = np.bincount(inv, weights=y) / np.bincount(inv)
        if periodic and rows.size > 1 and rows[0] + box[axis] - rows[-1] < tol * scale:
            rows = rows[:-1]   # (one row on both sides of the periodic seam)
        if rows.size == 1 and y.size > 1:
            single = axis
        if rows.size < 2 or rows.size > 0.5 * y.size:   # (not rows: mostly one particle per coordinate)
            continue
        gaps = np.diff(rows)
        ends = [(k, k + 1) for k in range(rows.size - 1)]
        if periodic:
            gaps = np.append(gaps, rows[0] + box[axis] - rows[-1])
            ends.append((rows.size - 1, 0))
        spacing = np.median(gaps)
        wide = np.nonzero(gaps > GAP_ROWS * spacing)[0]
        for k in wide:
            lo, hi = ends[k]
            if rows.size < 4 or (not periodic and (lo == 0 or hi == rows.size - 1)):
                raise ValueError(f"a wall normal to axis {axis} has one row of boundary particles ({rows.size} "
                                 "rows in all): a face is half a row spacing outside a slab of at least two rows; "
                                 "give boundaries.faces")
            below = rows[lo] - rows[lo - 1] if lo >= 1 else rows[lo] - (rows[-1] - box[axis])
            above = rows[hi + 1] - rows[hi] if hi + 1 < rows.size else rows[0] + box[axis] - rows[hi]
            top = rows[hi] - 0.5 * above
            found.append((axis, float(rows[lo] + 0.5 * below), 1))
            found.append((axis, float(top % box[axis] if periodic else top), -1))
    if not found and single is not None:
        raise ValueError(f"the boundary particles form one row normal to axis {single}: a face is half a row "
                         "spacing outside a slab of at least two rows; give boundaries.faces")
    if not found:
        raise ValueError("the boundary particles are not slabs of rows normal to a coordinate axis with fluid "
                         "between them (no gap between their rows along any axis): give boundaries.faces")
    return tuple(found)
