"""References for gravity tests, independent of jaxsph: Ewald sums for a periodic cube (G = 1, a unit mass,
the mean density removed), a table of the Ewald correction (Ewald minus the nearest image's Newtonian force,
smooth, interpolated as GADGET-2 tabulates it), the cubic-spline softened Newtonian force from the kernel's
enclosed mass, and direct summation with both."""
import functools

import numpy as np
from scipy.integrate import quad
from scipy.interpolate import RegularGridInterpolator
from scipy.special import erfc


def ewald_accel(r, side=1.0, nmax=3, mmax=5):
    """Acceleration at displacements r (n, 3) from a unit mass in a periodic cube of side ``side`` with the mean
    density removed (G = 1): Ewald's real-space plus reciprocal sums, alpha = 2 / side."""
    al = 2.0 / side
    a = np.zeros_like(r)
    n = np.arange(-nmax, nmax + 1)
    shifts = side * np.stack(np.meshgrid(n, n, n, indexing="ij"), -1).reshape(-1, 3)
    for s in shifts:
        rn = r + s
        d = np.linalg.norm(rn, axis=1, keepdims=True)
        a -= rn / d**3 * (erfc(al * d) + 2 * al * d / np.sqrt(np.pi) * np.exp(-(al * d) ** 2))
    m = np.arange(-mmax, mmax + 1)
    kv = 2 * np.pi / side * np.stack(np.meshgrid(m, m, m, indexing="ij"), -1).reshape(-1, 3)
    kv = kv[np.any(kv != 0, axis=1)]
    k2 = np.sum(kv**2, axis=1)
    coef = 4 * np.pi / side**3 * np.exp(-k2 / (4 * al**2)) / k2           # (K,)
    a -= np.sin(r @ kv.T) @ (coef[:, None] * kv)
    return a


@functools.cache
def ewald_correction(n: int = 33):
    """Interpolators (3) of the Ewald correction on a unit cube's minimum-image displacements [-1/2, 1/2]^3
    (n^3 points; trilinear: 0.08 % RMS of a single pair's Ewald force at random displacements, 0.4 % at the
    worst, which is where that force is smallest)."""
    x = np.linspace(-0.5, 0.5, n)
    g = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
    d = np.linalg.norm(g, axis=1, keepdims=True)
    safe = np.where(d > 0, g, 1e-9)
    corr = np.concatenate([ewald_accel(c) for c in np.array_split(safe, 20)])
    corr = corr + safe / np.linalg.norm(safe, axis=1, keepdims=True) ** 3
    corr[d[:, 0] == 0] = 0.0   # (the correction is odd: 0 at the origin)
    return tuple(RegularGridInterpolator((x, x, x), corr[:, k].reshape(n, n, n)) for k in range(3))


@functools.cache
def _spline_mass_table():
    """The fraction of a cubic-spline kernel's mass (support 1, Monaghan & Lattanzio) within u, on 2001 points."""
    def shell(s):
        w = (1 - 6 * s * s + 6 * s**3) if s < 0.5 else 2 * (1 - s) ** 3
        return 4 * np.pi * s * s * (8 / np.pi) * w
    u = np.linspace(0.0, 1.0, 2001)
    return u, np.array([quad(shell, 0.0, v, points=[0.5] if v > 0.5 else None)[0] for v in u])


def direct_accel(probes, src, msrc, support, periodic: bool, side: float = 1.0):
    """G = 1 accelerations at ``probes`` from the masses ``msrc`` at ``src``, each softened as a cubic-spline
    mass distribution of ``support`` (Newton beyond it); periodic: minimum image plus the Ewald correction of
    a unit cube (``side`` must be 1).  A source at a probe's own position adds nothing."""
    u_tab, m_tab = _spline_mass_table()
    corr = ewald_correction() if periodic else None
    out = np.zeros_like(probes)
    for c in np.array_split(np.arange(len(probes)), max(1, len(probes) // 20)):
        dx = probes[c, None, :] - src[None, :, :]
        if periodic:
            dx -= side * np.round(dx / side)
        r = np.linalg.norm(dx, axis=-1)
        frac = np.where(r < support, np.interp(r / support, u_tab, m_tab), 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(r > 0, -frac / r**3, 0.0)
        a = np.sum(msrc[None, :, None] * f[..., None] * dx, axis=1)
        if periodic:
            e = np.stack([t(dx.reshape(-1, 3)).reshape(dx.shape[:2]) for t in corr], -1)
            a += np.sum(msrc[None, :, None] * np.where((r > 0)[..., None], e, 0.0), axis=1)
        out[c] = a
    return out
