"""Analysis of cluster snapshots (SS06 secs. 5-6; docs/analysis.md): radial profiles, SPH-kernel projections
onto a pixel grid, X-ray emissivity, unsharp masking, the sound-wave energy of SS06 eq. 35, and bubble
tracking.  In JAX, so that a loss on a map is differentiable in the particle fields (and, through a
differentiable run, in the physical parameters); every function takes plain arrays in code units.

**Projection.**  A particle of support radius h contributes w_i F(R / h_i) / h_i^2 to the column of a pixel
centre at projected distance R, with F(q) = int W(sqrt(q^2 + z^2), 1) dz the line-of-sight integral of the
cubic spline of unit support (SS06 eq. 15; tabulated on 1025 points, int F 2 pi q dq = 1).  This is yt's
``pixelize_sph_kernel_projection`` (the column integral at the pixel centre), with one difference: each
particle's contributions are normalised to sum to w_i exactly over the pixels (a particle smaller than a
pixel goes wholly into the pixel that holds it), so that a surface-density map holds the particles' mass to
round-off at any resolution.  Where h spans two pixels or more the normalisation differs from 1 by less
than ~1 %.  Each particle reaches at most ``stencil`` pixels either way of its own: pass one that covers
the largest h / pixel of the map (``stencil_for``); the particles are processed in chunks.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import cooling, gradients, kernels
from .state import CoolingConfig

#: points of the projected-kernel table over q = R / h in [0, 1]
TABLE_POINTS = 1025


@functools.lru_cache(maxsize=1)
def _projected_table() -> np.ndarray:
    """F(q) = int W(sqrt(q^2 + z^2), 1) dz of the 3-D cubic spline with unit support, at TABLE_POINTS values of
    q in [0, 1] (Gauss-Legendre in z over the chord, 64 points on each of the spline's two pieces)."""
    q = np.linspace(0.0, 1.0, TABLE_POINTS)
    x, wt = np.polynomial.legendre.leggauss(64)
    out = np.zeros_like(q)
    norm = kernels.CUBIC_NORM[3]
    for k, qk in enumerate(q):
        zmax = math.sqrt(max(1.0 - qk * qk, 0.0))
        zmid = math.sqrt(max(0.25 - qk * qk, 0.0))   # (the kink of the spline at r = 1/2)
        total = 0.0
        for a, b in ((0.0, zmid), (zmid, zmax)):
            if b > a:
                z = 0.5 * (b - a) * x + 0.5 * (b + a)
                total += 0.5 * (b - a) * np.sum(wt * kernels.spline(np.sqrt(qk * qk + z * z), np))
        out[k] = 2.0 * norm * total
    return out


def projected_kernel(q):
    """F(q) (1/length^2 for unit support; 0 for q >= 1), by linear interpolation in the table."""
    table = jnp.asarray(_projected_table(), jnp.result_type(q, jnp.float32))
    return jnp.interp(q, jnp.linspace(0.0, 1.0, TABLE_POINTS, dtype=table.dtype), table, right=0.0)


def stencil_for(h, pixel: float, cap: int = 64) -> int:
    """The stencil half-width (in pixels) that holds every particle's support: ceil(max h / pixel), at most
    ``cap`` (host side)."""
    return int(min(cap, max(1, math.ceil(float(np.max(np.asarray(h))) / pixel))))


def project(pos, h, weight, extent, npix: int, axis: int = 2, stencil: int = 8, chunk: int = 4096):
    """The SPH-kernel projection along ``axis`` of ``weight`` (N,) (module docstring): a (npix, npix) map of
    sum_i weight_i F(R_i / h_i) / h_i^2, normalised per particle, over the square ``extent`` = (x0, x1, y0, y1)
    of the two other axes (in their order; pixel [i, j] is at x0 + (i + 1/2) dx, y0 + (j + 1/2) dy).  A map of
    masses is a surface density [mass / length^2]; of m_i q_i, a column of q.  Particles outside the extent
    contribute where their kernels reach into it.  ``stencil``: pixels either way of a particle's own
    (``stencil_for``)."""
    dims = [d for d in range(3) if d != axis]
    x0, x1, y0, y1 = (float(e) for e in extent)
    dx, dy = (x1 - x0) / npix, (y1 - y0) / npix
    dtype = jnp.result_type(pos, weight)
    xy = jnp.stack([pos[:, dims[0]], pos[:, dims[1]]], axis=1)
    off = jnp.arange(-stencil, stencil + 1)
    oi, oj = [a.reshape(-1) for a in jnp.meshgrid(off, off, indexing="ij")]

    def one_chunk(args):
        p, hh, w = args
        ci = jnp.floor((p[:, 0] - x0) / dx).astype(jnp.int32)
        cj = jnp.floor((p[:, 1] - y0) / dy).astype(jnp.int32)
        ii = ci[:, None] + oi[None, :]
        jj = cj[:, None] + oj[None, :]
        cx = x0 + (ii.astype(dtype) + 0.5) * dx
        cy = y0 + (jj.astype(dtype) + 0.5) * dy
        r2 = (cx - p[:, :1]) ** 2 + (cy - p[:, 1:]) ** 2
        r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)) * (r2 > 0)
        f = projected_kernel(r / hh[:, None]) / (hh * hh)[:, None]
        total = jnp.sum(f, axis=1, keepdims=True) * (dx * dy)
        own = (oi == 0) & (oj == 0)
        # normalised per particle; one whose kernel misses every pixel centre goes wholly into its own pixel
        f = jnp.where(total > 0, f / jnp.where(total > 0, total, 1.0), jnp.where(own[None, :], 1.0 / (dx * dy), 0.0))
        val = w[:, None] * f
        inside = (ii >= 0) & (ii < npix) & (jj >= 0) & (jj < npix)
        flat = jnp.where(inside, ii * npix + jj, npix * npix)
        return jnp.zeros(npix * npix + 1, dtype).at[flat.reshape(-1)].add(val.reshape(-1).astype(dtype))[:-1]

    n = pos.shape[0]
    chunk = max(1, min(chunk, n))   # (a snapshot smaller than a chunk is not padded up to one)
    pad = (-n) % chunk
    p = jnp.concatenate([xy, jnp.full((pad, 2), x0 - 1e30 * (x1 - x0), xy.dtype)]) if pad else xy
    hh = jnp.concatenate([h, jnp.ones(pad, h.dtype)]) if pad else h
    w = jnp.concatenate([weight, jnp.zeros(pad, weight.dtype)]) if pad else weight
    k = p.shape[0] // chunk
    maps = jax.lax.map(one_chunk, (p.reshape(k, chunk, 2), hh.reshape(k, chunk), w.reshape(k, chunk)))
    return jnp.sum(maps, axis=0).reshape(npix, npix)


def weighted_map(pos, h, mass, quantity, extent, npix: int, axis: int = 2, stencil: int = 8):
    """The mass-weighted projection of ``quantity`` (N,): sum m q F / sum m F per pixel (NaN where no gas)."""
    num = project(pos, h, mass * quantity, extent, npix, axis, stencil)
    den = project(pos, h, mass, extent, npix, axis, stencil)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), jnp.nan)


def xray_luminosity(mass, rho, lam, nh_per_rho: float, unit_volume_cm3: float):
    """Each particle's X-ray (bolometric cooling) luminosity [erg/s]: n_H^2 Lambda m / rho, with Lambda / n_H^2
    [erg cm^3 / s] the cooling function at its temperature (``cooling.cooling_function``), n_H = nh_per_rho rho
    [cm^-3] and its volume m / rho in code units times ``unit_volume_cm3``."""
    n_h = nh_per_rho * rho
    return n_h * n_h * lam * (mass / rho) * unit_volume_cm3


def particle_xray(cool: CoolingConfig, mass, rho, u, unit_volume_cm3: float):
    """``xray_luminosity`` with the run's cooling function (``[cooling]``, KWH96 in equilibrium; Compton with
    its redshift): each particle's temperature from u, Lambda / n_H^2 there.  [erg/s] per particle."""
    t = cooling.temperature(cool, u)
    lam = cooling.cooling_function(t, cooling.helium_ratio(cool.hydrogen_fraction), cool.nh_per_rho * rho,
                                   cool.redshift) * cooling.LAMBDA_UNIT
    return xray_luminosity(mass, rho, lam, cool.nh_per_rho, unit_volume_cm3)


def gaussian_smooth(image, pixel: float, sigma: float, normalise: bool = False):
    """``image`` convolved with a normalised 2-D Gaussian of standard deviation ``sigma`` (same length units as
    ``pixel``), by FFT on a zero-padded grid (no wrap-around; flux near the edges leaks out as it would
    beyond a finite map).  ``normalise``: divided by the same smoothing of a map of ones, so that it is the
    local mean of the map's own pixels up to its edges (a uniform map stays uniform)."""
    n0, n1 = image.shape
    pad0, pad1 = 2 * n0, 2 * n1
    k0 = jnp.fft.fftfreq(pad0, d=pixel) * 2 * jnp.pi
    k1 = jnp.fft.rfftfreq(pad1, d=pixel) * 2 * jnp.pi
    g = jnp.exp(-0.5 * sigma**2 * (k0[:, None] ** 2 + k1[None, :] ** 2))

    def smooth(a):
        big = jnp.zeros((pad0, pad1), image.dtype).at[:n0, :n1].set(a)
        return jnp.fft.irfft2(jnp.fft.rfft2(big) * g, s=(pad0, pad1))[:n0, :n1].astype(image.dtype)

    out = smooth(image)
    return out / smooth(jnp.ones_like(image)) if normalise else out


def unsharp_mask(image, pixel: float, sigma: float, normalise: bool = False):
    """The unsharp-masked image: ``image`` minus its Gaussian smoothing on ``sigma`` (SS06 Fig. 7 subtracts a
    map smoothed on 50 h^-1 kpc); ``normalise`` as for ``gaussian_smooth`` (no rim at the map's edges)."""
    return image - gaussian_smooth(image, pixel, sigma, normalise)


def sound_wave_energy(rho_column, cs2_column, pixel: float, sigma: float):
    """SS06 eq. 35 on projected maps: E_s = rho'^2 / rho_0 c_s^2 per unit area, with rho_0 the Gaussian-smoothed
    column density (``sigma``), rho' = column - rho_0 and c_s^2 the mass-weighted squared sound speed of the
    column.  Returns (the map of E_s per unit area [energy / length^2], its total [energy] = sum E_s pixel^2).
    Projected, as SS06's maps (their total ~5e59 erg); with ``rho_column`` a surface density, rho'^2 / rho_0
    has the units of a surface density.  rho_0 is the *normalised* smoothing G * rho / G * 1 (the map's own
    pixels only), so that it is the local mean up to the map's edges: with the plain zero-padded smoothing
    rho_0 falls to half the column at an edge and rho'^2 / rho_0 there would dominate the total."""
    rho0 = gaussian_smooth(rho_column, pixel, sigma, normalise=True)
    d = rho_column - rho0
    es = jnp.where(rho0 > 0, d * d / jnp.where(rho0 > 0, rho0, 1.0) * cs2_column, 0.0)
    return es, jnp.sum(es) * pixel * pixel


def radial_profile(pos, values, weights, centre, edges):
    """Per spherical shell of ``edges`` (K + 1,) about ``centre``: (sum of ``weights``, the weighted mean of
    ``values``) over the particles whose distance r lies in [edges[k], edges[k + 1]); NaN mean in an empty
    shell.  ``values`` may be None (the sums only)."""
    r = jnp.sqrt(jnp.sum((pos - jnp.asarray(centre, pos.dtype)) ** 2, axis=1))
    k = jnp.searchsorted(jnp.asarray(edges, r.dtype), r, side="right") - 1
    nk = len(edges) - 1
    k = jnp.where((k >= 0) & (k < nk), k, nk)
    sw = jnp.zeros(nk + 1, weights.dtype).at[k].add(weights)[:nk]
    if values is None:
        return sw, None
    sv = jnp.zeros(nk + 1, weights.dtype).at[k].add(weights * values)[:nk]
    return sw, jnp.where(sw > 0, sv / jnp.where(sw > 0, sw, 1.0), jnp.nan)


def shell_volumes(edges):
    """4 pi / 3 (r_{k+1}^3 - r_k^3) of each shell."""
    e = jnp.asarray(edges)
    return 4.0 * jnp.pi / 3.0 * (e[1:] ** 3 - e[:-1] ** 3)


def cluster_profiles(pos, mass, rho, u, centre, edges, temperature=None, electron_fraction=None,
                     kelvin_per_u: float | None = None, hydrogen_fraction: float = 0.76):
    """The radial profiles of SS06 Figs. 5, 9, 10 of a gas (arrays in code units): density (shell mass /
    volume), mass-weighted temperature [K] (``temperature`` per particle, or u times ``kelvin_per_u`` times the
    fully ionised mu), and the mass-weighted entropy k_B T / n_e^(2/3) in K cm^2 (with n_e per particle
    from ``electron_fraction`` n_e / n_H, default fully ionised, and n_H = X rho / m_p: pass rho in g/cm^3 for
    cgs entropy) -- a dict of (K,) arrays and the shell centres."""
    if temperature is None:
        mu = 4.0 / (3.0 + 5.0 * hydrogen_fraction)
        temperature = u * kelvin_per_u * mu
    m_sum, t_mw = radial_profile(pos, temperature, mass, centre, edges)
    y = (1.0 - hydrogen_fraction) / (4.0 * hydrogen_fraction)
    xe = (1.0 + 2.0 * y) if electron_fraction is None else electron_fraction
    m_p = 1.67262192595e-24
    n_e = xe * hydrogen_fraction * rho / m_p
    _, s_mw = radial_profile(pos, temperature / n_e ** (2.0 / 3.0), mass, centre, edges)
    e = jnp.asarray(edges)
    return dict(r=0.5 * (e[1:] + e[:-1]), density=m_sum / shell_volumes(edges), temperature=t_mw, entropy=s_mw,
                mass=m_sum)


def viscosity_profiles(pos, mass, rho, eta, grad_v, centre, edges):
    """The mass-weighted radial profiles of SS06 Fig. 11 (code units): the shear viscosity eta, sigma^2 =
    sigma_ab sigma_ab of the traceless rate of strain (SS06 eq. 20, from ``State.grad_v``) and the kinematic
    viscosity nu = eta / rho; a dict of (K,) arrays."""
    sig = gradients.strain_rate(grad_v)
    sigma2 = jnp.sum(sig * sig, axis=(1, 2))
    return dict(eta=radial_profile(pos, eta, mass, centre, edges)[1],
                sigma2=radial_profile(pos, sigma2, mass, centre, edges)[1],
                nu=radial_profile(pos, eta / rho, mass, centre, edges)[1])


def bubble_extent(pos, tag, k: int, centre):
    """The largest distance from ``centre`` of the particles tagged by bubble ``k`` (``State.bubble_tag`` = k +
    1), and their number (0: none left with that tag; distance 0 then)."""
    mine = tag == k + 1
    r = jnp.sqrt(jnp.sum((pos - jnp.asarray(centre, pos.dtype)) ** 2, axis=1))
    return jnp.max(jnp.where(mine, r, 0.0), initial=0.0), jnp.sum(mine)


def bubble_survives(entropy, tag, k: int, background_entropy, contrast: float = 3.0, fraction: float = 0.5):
    """Whether bubble ``k`` still exists by this criterion: at least ``fraction`` of its tagged particles have an
    entropy above ``contrast`` times the ``background_entropy`` at their place (an array (N,), e.g. the
    initial profile's), i.e. the hot gas has not mixed into its surroundings."""
    mine = tag == k + 1
    hot = mine & (entropy > contrast * background_entropy)
    n = jnp.sum(mine)
    return (n > 0) & (jnp.sum(hot) >= fraction * n)
