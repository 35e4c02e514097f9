"""Self-gravity by the particle-mesh (PM) method: mass assignment, FFT Poisson solve, forces, interpolation.

Hockney & Eastwood (1988), "Computer simulation using particles", chs. 5-8; GADGET-2's PM part (Springel 2005,
sec. 3).  Units: code units throughout, ``G`` the gravitational constant in them; positions in [0, L_a) per
axis, masses [mass], accelerations [length / time^2], potential [velocity^2].

- **Assignment** of the particle masses to a mesh of ``grid`` cells per axis (cell centres at (i + 1/2) Delta)
  with the CIC (cloud in cell, 2 cells per axis) or TSC (triangular shaped cloud, 3 cells) window; the same
  window **interpolates** the mesh forces and potential back to the particles.  With the same window both ways
  and a force kernel odd under reflection, a particle exerts no force on itself and pair forces are
  antisymmetric: total momentum is conserved to round-off.
- **Periodic** boxes (any dimension; the Poisson equation of that dimension): phi_k = -4 pi G rho_k / k^2,
  times the Fourier transform of the Plummer softening (k eps) K_1(k eps), optionally divided by the square
  of the window's transform W(k) = prod_a [sin(k_a Delta_a / 2) / (k_a Delta_a / 2)]^p (p = 2 CIC, 3 TSC;
  ``deconvolve``, off by default: see ``PMConfig``); forces by the 4-point finite difference of phi on the
  mesh (default) or by spectral differentiation g_k = -i k phi_k (Nyquist components zeroed, so the kernel
  stays odd), which without an anti-aliasing filter is several times less accurate at 3-12 cells (7-10 %
  against <= 1.2 %, TSC on 32^3 against Ewald sums).
- **Isolated** 3-D boxes (zero-padded, Hockney & Eastwood sec. 6-5-2): the mass mesh is padded to 2 x grid
  cells per axis and convolved by FFT with the real-space Plummer kernels phi(r) = -G / sqrt(r^2 + eps^2) and
  g(r) = -G r / (r^2 + eps^2)^(3/2) (images at least a box length away: no periodic copies).  Masses spilling
  one cell beyond the box faces land in the padding; pairs whose cell separation exceeds ``grid`` there are
  aliased, so keep particles more than a cell inside the box.

Everything inside ``pm_gravity`` is jnp (jit-compiled, differentiable in positions and masses); the Green's
functions are host constants, computed once per (grid, box, softening, scheme).
"""
from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


class Assignment(enum.Enum):
    """Mass-assignment window: CIC (order 2) or TSC (order 3)."""

    CIC = "cic"
    TSC = "tsc"

    @property
    def order(self) -> int:
        return 2 if self is Assignment.CIC else 3


class Differencing(enum.Enum):
    """Periodic forces from phi_k: spectral (-i k) or the 4-point finite difference on the mesh."""

    SPECTRAL = "spectral"
    FD4 = "fd4"


@dataclass(frozen=True)
class PMConfig:
    """Static PM choices (``[gravity] pm = { grid, periodic, softening }`` in the TOML)."""

    grid: int = 64
    periodic: bool = True
    #: Plummer softening length eps [length]; 0 = unsoftened (the mesh still smooths below ~2 cells)
    softening: float = 0.0
    assignment: Assignment = Assignment.TSC
    differencing: Differencing = Differencing.FD4
    #: periodic: divide phi_k by the window's transform squared.  Off by default: without a smoothing filter
    #: it amplifies the aliased high-k power of point masses (measured, 3-12 cells, TSC, 32^3: force errors
    #: 1-17 % with it against <= 1.2 % without)
    deconvolve: bool = False
    #: gravitational constant in code units
    G: float = 1.0
    #: TreePM (GADGET-2): the mesh carries only the long-range force, phi_k exp(-k^2 r_s^2) (deconvolved by
    #: the window), and the pairs closer than ``rcut`` r_s add the short-range rest, the spline-softened
    #: interaction minus the mesh's part (``jaxsph.treepm``); ``softening`` is then GADGET-2's
    #: Plummer-equivalent epsilon of the spline kernel (support 2.8 epsilon), and must be > 0
    short_range: bool = False
    #: the split scale r_s in mesh cells (GADGET-2's ASMTH)
    asmth: float = 1.25
    #: the short-range cut in r_s (GADGET-2's RCUT): the force neglected beyond it is 2e-5 of Newton's
    rcut: float = 4.5

    def __post_init__(self):
        if self.grid < 4:
            raise ValueError(f"PM grid = {self.grid}: need at least 4 cells per axis")
        if not self.softening >= 0:
            raise ValueError(f"PM softening = {self.softening}: must be >= 0")
        if self.short_range:
            if not self.softening > 0:
                raise ValueError("PM short_range needs softening > 0 (GADGET-2's spline softening of the close "
                                 "pairs; a typical choice is 1/20-1/40 of the mean particle spacing)")
            if not (self.asmth > 0 and self.rcut > 0):
                raise ValueError(f"PM asmth = {self.asmth}, rcut = {self.rcut}: both must be > 0")

    def split_scale(self, box) -> float:
        """r_s = asmth x the (largest) mesh cell [length]."""
        return self.asmth * max(float(b) for b in box) / self.grid

    def short_range_cutoff(self, box) -> float:
        """The reach of the short-range force, rcut r_s [length]."""
        return self.rcut * self.split_scale(box)

    def short_range_search(self, box) -> float:
        """The largest search radius of the short-range pairs' list: 1.1 (1 + ``GRAVITY_SKIN``) rcut r_s (the
        list's cutoff, with the neighbour lists' usual headroom of 1.1; a periodic side must be twice it)."""
        return 1.1 * (1.0 + GRAVITY_SKIN) * self.short_range_cutoff(box)


#: Verlet skin of the short-range gravity's pair list: pairs within (1 + s) rcut r_s are listed, and the list
#: is rebuilt when a particle has moved (3 s / 8) rcut r_s (0.34 r_s, 0.42 mesh cells): a smaller skin than the
#: SPH list's 0.3 because the gravity list is long (~100-200 pairs per particle at the mean density)
GRAVITY_SKIN = 0.2


def _window(pos, box, grid: int, order: int):
    """Per-axis cell indices (N, D, order) and weights (N, D, order) of the CIC/TSC window."""
    delta = jnp.asarray(box) / grid
    s = pos / delta - 0.5                       # position in cell units, cell centres at integers
    if order == 2:
        i0 = jnp.floor(s)
        d = s - i0
        w = jnp.stack([1.0 - d, d], axis=-1)
        offs = jnp.arange(2)
    else:
        i0 = jnp.round(s)
        d = s - i0                              # in [-1/2, 1/2]
        w = jnp.stack([0.5 * (0.5 - d) ** 2, 0.75 - d**2, 0.5 * (0.5 + d) ** 2], axis=-1)
        offs = jnp.arange(-1, 2)
    idx = i0.astype(jnp.int32)[..., None] + offs
    return idx, w


def _flat_weights(idx, w, mesh_shape):
    """All order^D cells of each particle's window: flat mesh indices (N, K) and weights (N, K)."""
    n, dim, order = idx.shape
    flat = jnp.zeros((n,) + (1,) * dim, jnp.int32)
    weight = jnp.ones((n,) + (1,) * dim, w.dtype)
    stride = 1
    for a in reversed(range(dim)):
        shape = [n] + [1] * dim
        shape[a + 1] = order
        ia = jnp.mod(idx[:, a], mesh_shape[a]).reshape(shape)
        flat = flat + ia * stride
        weight = weight * w[:, a].reshape(shape)
        stride *= mesh_shape[a]
    return flat.reshape(n, -1), weight.reshape(n, -1)


def assign(pos, mass, box, grid: int, assignment: Assignment, mesh_shape=None):
    """Mass per cell on a mesh of ``mesh_shape`` (default grid^D; indices wrap modulo the mesh)."""
    dim = pos.shape[1]
    mesh_shape = tuple(mesh_shape or (grid,) * dim)
    idx, w = _window(pos, box, grid, assignment.order)
    flat, weight = _flat_weights(idx, w, mesh_shape)
    m = (weight * mass[:, None]).reshape(-1)
    mesh = jnp.zeros(int(np.prod(mesh_shape)), pos.dtype).at[flat.reshape(-1)].add(m)
    return mesh.reshape(mesh_shape), (flat, weight)


def _interpolate(field, flat, weight):
    """Window-weighted mesh values at the particles: field (...mesh) -> (N,)."""
    return jnp.sum(field.reshape(-1)[flat] * weight, axis=1)


def _kvectors(mesh_shape, box):
    """Wavenumbers per axis for an rfftn of the mesh (last axis halved)."""
    ks = []
    for a, (n, length) in enumerate(zip(mesh_shape, box)):
        k = 2 * np.pi * (np.fft.rfftfreq(n, d=length / n) if a == len(mesh_shape) - 1 else
                         np.fft.fftfreq(n, d=length / n))
        shape = [1] * len(mesh_shape)
        shape[a] = k.size
        ks.append(k.reshape(shape))
    return ks


@functools.lru_cache(maxsize=16)
def _periodic_green(grid: int, box: tuple, softening: float, order: int, G: float, x64: bool, r_s: float = 0.0):
    """phi_k / rho_k on the rfftn mesh (host constant); ``order`` > 0 divides by the window squared; ``r_s`` > 0
    keeps the long-range part only, times exp(-k^2 r_s^2) (TreePM: then ``softening`` is the short-range
    pairs' business and is not applied here)."""
    from scipy.special import kn

    dim = len(box)
    ks = _kvectors((grid,) * dim, box)
    k2 = sum(k**2 for k in ks)
    window = np.ones_like(k2)
    for a, k in enumerate(ks):
        x = 0.5 * k * box[a] / grid
        window = window * np.sinc(x / np.pi) ** max(order, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        green = -4.0 * np.pi * G / k2 / window**2
        if r_s > 0:
            green = green * np.exp(-k2 * r_s**2)
        elif softening > 0:
            ke = np.sqrt(k2) * softening
            green = green * np.where(ke > 0, ke * kn(1, np.maximum(ke, 1e-300)), 1.0)
    green = np.where(k2 > 0, green, 0.0)   # the mean density does not source the periodic potential
    dtype = np.float64 if x64 else np.float32
    return green.astype(dtype)


def _odd_k(ks, mesh_shape):
    """Wavenumbers with the Nyquist component zeroed (an even-n Nyquist mode has no odd derivative)."""
    out = []
    for k, n in zip(ks, mesh_shape):
        k = k.copy()
        if n % 2 == 0:
            flat = k.reshape(-1)
            flat[n // 2] = 0.0
        out.append(k)
    return out


def _fd4(phi, delta, axis):
    """-d phi / dx_axis by the 4-point centred difference on a periodic mesh."""
    d1 = jnp.roll(phi, -1, axis) - jnp.roll(phi, 1, axis)
    d2 = jnp.roll(phi, -2, axis) - jnp.roll(phi, 2, axis)
    return -(8.0 * d1 - d2) / (12.0 * delta)


def _periodic(pos, mass, box, pm: PMConfig):
    dim = pos.shape[1]
    mesh_shape = (pm.grid,) * dim
    cell_volume = float(np.prod(np.asarray(box) / pm.grid))
    mesh, (flat, weight) = assign(pos, mass, box, pm.grid, pm.assignment)
    rho_k = jnp.fft.rfftn(mesh / cell_volume)
    green = jnp.asarray(_periodic_green(pm.grid, tuple(box), pm.softening,
                                        pm.assignment.order if (pm.deconvolve or pm.short_range) else 0, pm.G,
                                        pos.dtype == jnp.float64, pm.split_scale(box) if pm.short_range else 0.0))
    phi_k = green * rho_k
    phi = jnp.fft.irfftn(phi_k, s=mesh_shape)
    acc = []
    if pm.differencing is Differencing.SPECTRAL:
        ks = _odd_k(_kvectors(mesh_shape, box), mesh_shape)
        for a in range(dim):
            g = jnp.fft.irfftn(-1j * jnp.asarray(ks[a]) * phi_k, s=mesh_shape)
            acc.append(_interpolate(g, flat, weight))
    else:
        for a in range(dim):
            acc.append(_interpolate(_fd4(phi, box[a] / pm.grid, a), flat, weight))
    return jnp.stack(acc, axis=1), _interpolate(phi, flat, weight)


#: mean of 1/r over a unit cube about its centre (the unsoftened self-cell value of the isolated kernel)
_CUBE_MEAN_INV_R = 2.3800773868


@functools.lru_cache(maxsize=8)
def _isolated_kernels(grid: int, box: tuple, softening: float, G: float, x64: bool, r_s: float = 0.0,
                      order: int = 0):
    """rfftn of the real-space potential and force kernels on the doubled (2 grid)^3 mesh (host); ``r_s`` > 0:
    the long-range kernels of TreePM, -G erf(r / 2 r_s) / r and its gradient (finite at r = 0), divided in
    k-space by the squared window of ``order`` (as GADGET-2's pm_nonperiodic.c; the Gaussian has cut the
    high k that this would amplify)."""
    from scipy.special import erf
    n2 = 2 * grid
    delta = np.asarray(box) / grid
    axes = []
    for a in range(3):
        i = np.arange(n2)
        r = np.where(i <= grid, i, i - n2) * delta[a]     # signed minimum image on the doubled mesh
        shape = [1, 1, 1]
        shape[a] = n2
        axes.append(r.reshape(shape))
    r2 = axes[0] ** 2 + axes[1] ** 2 + axes[2] ** 2
    if r_s > 0:
        r = np.sqrt(r2)
        u = r / (2.0 * r_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(r > 0, erf(u) / r, 1.0 / (np.sqrt(np.pi) * r_s))
            inv3 = np.where(r > 0, (erf(u) - 2.0 * u / np.sqrt(np.pi) * np.exp(-u * u)) / r**3, 0.0)
    elif softening > 0:
        inv = 1.0 / np.sqrt(r2 + softening**2)
        inv3 = inv**3
    else:
        with np.errstate(divide="ignore"):
            inv = np.where(r2 > 0, 1.0 / np.sqrt(r2), _CUBE_MEAN_INV_R / np.cbrt(np.prod(delta)))
            inv3 = np.where(r2 > 0, inv**3, 0.0)
    kernels = [np.fft.rfftn(k) for k in [-G * inv] + [-G * axes[a] * inv3 for a in range(3)]]
    if r_s > 0 and order > 0:
        window = np.ones(kernels[0].shape)
        for a, k in enumerate(_kvectors((n2,) * 3, tuple(n2 * d for d in delta))):
            window = window * np.sinc(0.5 * k * delta[a] / np.pi) ** order
        kernels = [k / window**2 for k in kernels]
    dtype = np.float64 if x64 else np.float32
    return tuple(k.astype(np.complex128 if x64 else np.complex64) for k in kernels), dtype


def _isolated(pos, mass, box, pm: PMConfig):
    if pos.shape[1] != 3:
        raise ValueError("isolated PM gravity is three-dimensional (1/r kernel); use periodic = true in 1 and 2 D")
    n2 = 2 * pm.grid
    mesh_shape = (n2,) * 3
    mesh, (flat, weight) = assign(pos, mass, box, pm.grid, pm.assignment, mesh_shape)
    kern, _ = _isolated_kernels(pm.grid, tuple(box), pm.softening, pm.G, pos.dtype == jnp.float64,
                                pm.split_scale(box) if pm.short_range else 0.0, pm.assignment.order)
    m_k = jnp.fft.rfftn(mesh)
    fields = [jnp.fft.irfftn(jnp.asarray(k) * m_k, s=mesh_shape) for k in kern]
    phi = _interpolate(fields[0], flat, weight)
    acc = jnp.stack([_interpolate(f, flat, weight) for f in fields[1:]], axis=1)
    return acc, phi


def pm_gravity(pos, mass, box, pm: PMConfig):
    """Gravitational acceleration (N, D) and potential (N,) of all particles on each other (PM).

    pos: (N, D) in [0, L_a); mass: (N,) (zero-mass particles feel the field without sourcing it);
    box: the D side lengths.  The potential includes the particle's own mesh-smoothed self-potential
    (a constant ~ -G m / (cell size) for an unsoftened mesh; it exerts no force).  With ``pm.short_range``
    this is the long-range part only (``jaxsph.treepm`` adds the short-range pairs).
    """
    box = tuple(float(b) for b in box)
    if pm.short_range and pos.shape[1] != 3:
        raise ValueError("the short-range (TreePM) split is three-dimensional; use plain PM in 1 and 2 D")
    if pm.periodic:
        return _periodic(pos, mass, box, pm)
    return _isolated(pos, mass, box, pm)


pm_gravity_jit = jax.jit(pm_gravity, static_argnames=("box", "pm"))


# --- external fields ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class NFWConfig:
    """Static part of an external NFW halo (``gravity.external = { kind = "nfw", ... }``): its centre
    [length], the critical density of its redshift and cosmology [mass / length^3] and G in code units.
    M200 and the concentration are ``Params`` (nfw_m200, nfw_concentration): differentiable."""

    centre: tuple = (0.0, 0.0, 0.0)
    rho_crit: float = 1.0
    G: float = 1.0


def nfw_mass_profile(x, xp=jnp):
    """m(x) = ln(1 + x) - x / (1 + x): the NFW enclosed mass in units of 4 pi rho_s r_s^3 (x = r / r_s).
    ``xp``: the array module, ``numpy`` for host code (``problems.hydrostatic_nfw``)."""
    return xp.log1p(x) - x / (1.0 + x)


def nfw_r200(m200, rho_crit):
    """R200 with M200 = (4 pi / 3) 200 rho_crit R200^3 [length] (M200 [mass], rho_crit [mass / length^3]);
    a Python float for float arguments (host code)."""
    return (3.0 * m200 / (800.0 * jnp.pi * rho_crit)) ** (1.0 / 3.0)


def nfw_potential(dx, m200, concentration, rho_crit, G: float):
    """Potential of a static NFW halo (Navarro, Frenk & White 1997) at offsets dx (N, 3) from its centre:
    phi(r) = -G M200 ln(1 + r / r_s) / (m(c) r), r_s = R200 / c [velocity^2]; -G M200 / (m(c) r_s) at r = 0."""
    r_s = nfw_r200(m200, rho_crit) / concentration
    r = jnp.sqrt(jnp.sum(dx * dx, axis=-1))
    x = r / r_s
    small = x < 1e-6
    xs = jnp.where(small, 1.0, x)
    f = jnp.where(small, 1.0 - 0.5 * x, jnp.log1p(xs) / xs)     # ln(1 + x) / x, its series at 0
    return -G * m200 / (nfw_mass_profile(concentration) * r_s) * f


def nfw_acceleration(dx, m200, concentration, rho_crit, G: float):
    """g = -G M(<r) / r^2 r_hat with M(<r) = M200 m(r / r_s) / m(c) [length / time^2]; finite at r = 0
    (M(<r) ~ r^2 / 2 r_s^2: |g| -> G M200 / (2 m(c) r_s^2), direction taken as 0 there)."""
    r_s = nfw_r200(m200, rho_crit) / concentration
    r2 = jnp.sum(dx * dx, axis=-1)
    r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0))
    x = r / r_s
    # m(x) / x^2 with its series x^2/2 - 2x^3/3 near 0 (cancellation in ln(1+x) - x/(1+x))
    small = x < 1e-4
    m_over_x2 = jnp.where(small, 0.5 - 2.0 * x / 3.0, nfw_mass_profile(x) / (x * x))
    g = -G * m200 / (nfw_mass_profile(concentration) * r_s**2) * m_over_x2 / r
    return jnp.where((r2 > 0)[..., None], g[..., None] * dx, 0.0)
