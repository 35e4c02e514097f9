"""Built-in initial-condition generators and their presets.

Each generator returns an ``InitialConditions`` (numpy arrays in code units, the box, periodicity) and a
``meta`` dict with the exact parameters realised (for analytic comparison).  ``PROBLEMS`` is the registry used
by the command line (``python -m jaxsph problems``).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import arrangements, gravity, kernels
from .ics import InitialConditions


def lattice_h(spacing_volume: float, dim: int, neighbours_3d: float) -> float:
    """h of a particle occupying ``spacing_volume`` (= m / rho) for the configured neighbour number."""
    n_ngb = kernels.equivalent_neighbours(neighbours_3d, dim)
    return (n_ngb * spacing_volume / kernels.UNIT_BALL_VOLUME[dim]) ** (1.0 / dim)


def pressure_ratio_for_mach(mach: float, density_ratio: float, gamma: float) -> float:
    """P_L / P_R that drives a right-moving shock of Mach number ``mach`` into gas at rest, for rho_L/rho_R
    = ``density_ratio`` (left rarefaction + right shock; Rankine-Hugoniot and the isentropic fan relation)."""
    if mach <= 1.0:
        raise ValueError(f"mach must be > 1, got {mach}")
    p_r, rho_r = 1.0, 1.0
    rho_l = density_ratio * rho_r
    c_r = math.sqrt(gamma * p_r / rho_r)
    p_star = p_r * (2 * gamma * mach**2 - (gamma - 1)) / (gamma + 1)
    u_star = 2 * c_r / (gamma + 1) * (mach - 1 / mach)
    z = (gamma - 1) / (2 * gamma)

    def excess(log_pl):
        p_l = math.exp(log_pl)
        c_l = math.sqrt(gamma * p_l / rho_l)
        return 2 * c_l / (gamma - 1) * (1 - (p_star / p_l) ** z) - u_star

    lo, hi = math.log(p_star), math.log(p_star) + 60.0
    if excess(hi) < 0:
        raise ValueError(f"no rarefaction can drive a Mach {mach} shock at density ratio {density_ratio}")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) < 0 else (lo, mid)
    return math.exp(0.5 * (lo + hi)) / p_r


def _lattice(counts, spacings, origin):
    axes = [origin[k] + (np.arange(c) + 0.5) * s for k, (c, s) in enumerate(zip(counts, spacings))]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)


def sod(dimension: int = 3, resolution: int = 32, density_ratio: float = 8.0, pressure_ratio: float = 10.0,
        mach: float | None = None, rho_left: float = 1.0, p_left: float = 1.0, half_length: float = 1.0,
        width: float | None = None, gamma: float = 1.4, neighbours: float = 50.0,
        right_length: float | None = None) -> InitialConditions:
    """Shock tube in a periodic box elongated in x (SS06 sec. 4.3): equal-mass particles on lattices, gas at
    rest, the high-pressure state on [0, half_length), the low one on [half_length, half_length + right_length)
    (right_length defaults to half_length).  The low-density side holds two shocks (this tube's and the
    mirrored one's) and the high-density side two rarefactions: for Sod up to time t they stay apart while
    right_length > 3.5 t and half_length > 2.4 t.

    resolution: particles per unit length on the high-density (left) side; the right lattice is coarser by
    density_ratio^(1/D) (cross-section counts rounded, x spacing set for the exact density).  ``mach``, if
    given, overrides ``pressure_ratio`` with the ratio that drives a shock of that Mach number.  Because the
    box is periodic, a second (mirrored) tube starts at x = 0; ``meta['x0']`` is the main interface.
    ``width``: side of the cross-section in 2/3 D (default: 24 left spacings, enough for a cell list).
    """
    if dimension not in (1, 2, 3):
        raise ValueError(f"dimension must be 1, 2 or 3, got {dimension}")
    if mach is not None:
        pressure_ratio = pressure_ratio_for_mach(mach, density_ratio, gamma)
    dx_l = 1.0 / resolution
    rho_r = rho_left / density_ratio
    p_r = p_left / pressure_ratio
    if width is None:
        width = 24 * dx_l
    nperp_l = max(1, int(round(width / dx_l)))
    width = nperp_l * dx_l
    mass = rho_left * dx_l**dimension
    # right lattice: cross-section count from the nominal spacing, x spacing for the exact density
    dx_r_nominal = dx_l * density_ratio ** (1.0 / dimension)
    nperp_r = max(1, int(round(width / dx_r_nominal)))
    dy_r = width / nperp_r
    dx_r = mass / (rho_r * dy_r ** (dimension - 1))
    nx_l = int(round(half_length / dx_l))
    right_length = half_length if right_length is None else right_length
    nx_r = int(round(right_length / dx_r))
    dx_r = right_length / nx_r
    rho_r = mass / (dx_r * dy_r ** (dimension - 1))  # realised density
    left = _lattice([nx_l] + [nperp_l] * (dimension - 1), [dx_l] + [dx_l] * (dimension - 1),
                    [0.0] * dimension)
    right = _lattice([nx_r] + [nperp_r] * (dimension - 1), [dx_r] + [dy_r] * (dimension - 1),
                     [half_length] + [0.0] * (dimension - 1))
    pos = np.concatenate([left, right])
    n_l = left.shape[0]
    n = pos.shape[0]
    is_left = np.arange(n) < n_l
    rho = np.where(is_left, rho_left, rho_r)
    p = np.where(is_left, p_left, p_r)
    u = p / ((gamma - 1.0) * rho)
    h = np.where(is_left, lattice_h(mass / rho_left, dimension, neighbours),
                 lattice_h(mass / rho_r, dimension, neighbours))
    box = (half_length + right_length,) + (width,) * (dimension - 1)
    meta = dict(problem="sod", rho_l=rho_left, p_l=p_left, rho_r=rho_r, p_r=p_r, gamma=gamma,
                x0=half_length, half_length=half_length, right_length=right_length, resolution=resolution,
                mass=mass)
    return InitialConditions(pos=pos, vel=np.zeros_like(pos), mass=np.full(n, mass), u=u, h=h, box=box,
                             periodic=True, ids=np.arange(n, dtype=np.int64), meta=meta)


def uniform_lattice(dimension: int = 3, n_side: int = 16, box_side: float = 1.0, rho: float = 1.0,
                    pressure: float = 1.0, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
                    jitter: float = 0.0, seed: int = 0, velocity_amplitude: float = 0.0,
                    arrangement: str | None = None) -> InitialConditions:
    """Uniform periodic gas, ``n_side`` spacings a side, on the ``arrangement`` (``jaxsph.arrangements``:
    "cubic", "fcc", "hcp", "hexagonal" or "glass" -- a glass of ``seed``, at uniform entropy; default: the
    stable one of the dimension, ``arrangements.stable``; optionally jittered by ``jitter`` spacings and given
    random velocities of rms ``velocity_amplitude``): the gas-at-rest test and the throughput benchmark."""
    dx = box_side / n_side
    if arrangement is None:
        arrangement = arrangements.stable((box_side,) * dimension, dx)
    pos = arrangements.positions(arrangement, (box_side,) * dimension, dx, seed=seed, neighbours=neighbours,
                                 gamma=gamma)
    rng = np.random.default_rng(seed)
    if jitter:
        pos = np.mod(pos + rng.uniform(-0.5, 0.5, pos.shape) * jitter * dx, box_side)
    n = pos.shape[0]
    # (fcc/hcp: the volume per particle of the count of whole cells that fit the box)
    volume = dx**dimension if arrangement in ("cubic", "glass") else box_side**dimension / n
    vel = rng.normal(size=pos.shape) * velocity_amplitude
    u = np.full(n, pressure / ((gamma - 1.0) * rho))
    h = np.full(n, lattice_h(volume, dimension, neighbours))
    return InitialConditions(pos=pos, vel=vel, mass=np.full(n, rho * volume), u=u, h=h,
                             box=(box_side,) * dimension, periodic=True, ids=np.arange(n, dtype=np.int64),
                             meta=dict(problem="lattice", rho=rho, pressure=pressure, arrangement=arrangement),
                             entropy=_glass_entropy(arrangement, n, pressure, rho, gamma))


def _glass_entropy(arrangement, n, pressure, rho, gamma):
    """The uniform entropy a glass needs (``jaxsph.glass``), or None (the lattices: A from u and the SPH
    density, which is uniform there)."""
    return np.full(n, pressure / rho**gamma) if arrangement == "glass" else None


def _check_walls(wall, dx, h):
    # a fluid particle sees wall particles down to (wall + dx/2 - h); those must not see across the periodic
    # seam into the opposite wall (moving at another velocity), so the wall must be >= 2h - dx/2 thick
    need = 2.0 * h - 0.5 * dx
    if wall < need - 1e-12:
        raise ValueError(f"wall thickness {wall:g} is thinner than 2h - dx/2 = {need:.4g} at this resolution "
                         f"(h = {h:.4g}): raise resolution or wall thickness")


def _channel(dimension, resolution, length, depth, gap, wall, rho, sound_speed, gamma, neighbours, jitter=0.0,
             seed=0, temperature_ratio=1.0, arrangement="cubic", wall_treatment="prescribed"):
    """Lattice filling (length, gap + 2 wall, depth) with the walls the bottom and top ``wall`` of y; fluid
    particles displaced at random by up to +-jitter/2 spacings per axis.  With ``temperature_ratio`` != 1 the
    temperature rises linearly across the gap from 1 at the bottom face to ``temperature_ratio`` at the top
    face (constant in the walls) at uniform pressure: masses (hence densities) scale as 1 / T.
    ``arrangement = "glass"``: the fluid is a glass relaxed between the wall lattices held fixed
    (``jaxsph.glass.relax``, cached) under the run's ``wall_treatment``, at uniform entropy
    (``meta["entropy"]``)."""
    if dimension not in (2, 3):
        raise ValueError(f"channel flows need dimension 2 or 3, got {dimension}")
    dx = 1.0 / resolution
    ny = int(round((gap + 2 * wall) / dx))
    n_wall = int(round(wall / dx))
    if abs(n_wall * dx - wall) > 1e-9 * wall or abs(ny * dx - gap - 2 * wall) > 1e-9:
        raise ValueError(f"wall = {wall:g} and gap = {gap:g} must be multiples of the spacing 1/resolution = {dx:g}")
    nx = max(1, int(round(length / dx)))
    counts = [nx, ny] + ([max(1, int(round(depth / dx)))] if dimension == 3 else [])
    pos = _lattice(counts, [dx] * dimension, [0.0] * dimension)
    box = tuple(c * dx for c in counts)
    n = pos.shape[0]
    mass = rho * dx**dimension
    h = lattice_h(dx**dimension, dimension, neighbours)
    _check_walls(wall, dx, h)
    row = np.floor(pos[:, 1] / dx).astype(int)
    bottom, top = row < n_wall, row >= ny - n_wall
    if arrangement not in ("cubic", "glass"):
        raise ValueError(f"a channel's fluid arrangement is 'cubic' or 'glass', got {arrangement!r}")
    if arrangement == "glass":
        if jitter or temperature_ratio != 1.0:
            raise ValueError("a glass channel has no jitter and uniform temperature (it is relaxed at uniform "
                             f"entropy): got jitter = {jitter:g}, temperature_ratio = {temperature_ratio:g}")
        from . import glass
        walls = bottom | top
        start = np.where(walls[:, None], pos / dx, glass.stratified_start(counts, seed))
        pos = np.mod(glass.relax(start, tuple(float(c) for c in counts), fixed=walls, neighbours=neighbours,
                                 gamma=gamma, walls=wall_treatment).pos * dx, np.asarray([c * dx for c in counts]))
    if jitter:
        fluid = ~(bottom | top)
        shift = np.random.default_rng(seed).uniform(-0.5, 0.5, pos.shape) * jitter * dx
        pos = np.where(fluid[:, None], np.mod(pos + shift, np.asarray(box)), pos)
    if not temperature_ratio > 0:
        raise ValueError(f"temperature_ratio must be > 0, got {temperature_ratio}")
    y_b, y_t = n_wall * dx, (ny - n_wall) * dx
    t_rel = 1.0 + (temperature_ratio - 1.0) * np.clip((pos[:, 1] - y_b) / (y_t - y_b), 0.0, 1.0)
    pressure = rho * sound_speed**2 / gamma
    u = pressure / ((gamma - 1.0) * rho / t_rel)
    meta = dict(rho=rho, pressure=pressure, sound_speed=sound_speed, gamma=gamma, spacing=dx, h=h,
                wall=wall, y_bottom=y_b, y_top=y_t, gap=gap, mass=mass, temperature_ratio=temperature_ratio,
                arrangement=arrangement)
    if arrangement == "glass":
        meta["entropy"] = np.full(n, pressure / rho**gamma)
    return pos, box, mass / t_rel, u, np.full(n, h), bottom, top, meta


def couette(dimension: int = 3, resolution: int = 48, length: float = 1.0, depth: float = 0.5,
            gap: float = 0.8, wall: float = 0.1, wall_speed: float = 1.0, rho: float = 1.0,
            sound_speed: float = 3.0, gamma: float = 5.0 / 3.0, neighbours: float = 50.0, jitter: float = 0.0,
            seed: int = 0, u_bottom: float | None = None, u_top: float | None = None,
            temperature_ratio: float = 1.0, arrangement: str = "cubic",
            wall_treatment: str = "prescribed") -> InitialConditions:
    """Flow between two sheets moving at -+wall_speed along x (SS06 sec. 4.1; ``u_bottom``/``u_top`` set the
    two speeds separately): a periodic lattice in a box
    (length, gap + 2 wall, depth), shorter in y than in x by default; the bottom and top ``wall`` of y are
    boundary particles moving at -wall_speed and +wall_speed, the fluid between them starts at rest with
    uniform density and pressure (sound speed ``sound_speed``, so the wall Mach number is
    wall_speed/sound_speed).  Stationary solution v_x = u_1 + (u_2 - u_1)(y - y_bottom)/gap (SS06 eq. 32)
    with u_1 = -wall_speed at y_bottom = wall and u_2 = +wall_speed at y_top = wall + gap (the faces of the
    wall lattices; the fluid's effective gap is about gap + 2 spacings, see the README).  ``jitter`` displaces
    the fluid particles at random by up to +-jitter/2 spacings (breaks the lattice's zigzag null mode of
    eq. 18).  The walls must be at least 2h - spacing/2 thick (checked).  ``temperature_ratio``: temperature
    rising linearly across the gap to this multiple of the bottom's at uniform pressure (``rho`` and
    ``sound_speed`` are the bottom's; densities scale as 1 / T) -- a Braginskii eta ~ T^(5/2) then varies
    across the channel.  ``arrangement = "glass"``: the fluid is a glass of ``seed`` relaxed between the
    wall lattices (``jaxsph.glass``), at uniform entropy, instead of the cubic lattice, under the forces of
    ``wall_treatment`` ("prescribed" or "extrapolated": the run's ``boundaries.treatment``, which a
    configuration passes; a glass is at rest under one treatment only)."""
    pos, box, mass, u, h, bottom, top, meta = _channel(dimension, resolution, length, depth, gap, wall, rho,
                                                       sound_speed, gamma, neighbours, jitter, seed,
                                                       temperature_ratio, arrangement, wall_treatment)
    u1 = -wall_speed if u_bottom is None else u_bottom
    u2 = wall_speed if u_top is None else u_top
    vel = np.zeros_like(pos)
    vel[bottom, 0] = u1
    vel[top, 0] = u2
    meta.update(problem="couette", u1=u1, u2=u2)
    return InitialConditions(pos=pos, vel=vel, mass=mass, u=u, h=h, box=box, periodic=True,
                             boundary=bottom | top, ids=np.arange(pos.shape[0], dtype=np.int64), meta=meta,
                             entropy=meta.pop("entropy", None))


def poiseuille(dimension: int = 3, resolution: int = 48, length: float = 1.0, depth: float = 0.5,
               gap: float = 0.8, wall: float = 0.1, rho: float = 1.0, sound_speed: float = 3.0,
               gamma: float = 5.0 / 3.0, neighbours: float = 50.0, jitter: float = 0.0,
               seed: int = 0, arrangement: str = "cubic",
               wall_treatment: str = "prescribed") -> InitialConditions:
    """Flow between two fixed planes driven by a constant acceleration along x (SS06 sec. 4.2; the
    acceleration is ``gravity.constant``, acting on the fluid only).  Same lattice and walls as ``couette``,
    walls at rest.  Stationary solution v_x = g (y - y_bottom)(y_top - y) / (2 nu) (SS06 eq. 34 with
    v = 0 at the wall faces), peak rho g gap^2 / (8 eta).  ``arrangement``, ``wall_treatment``: as
    ``couette``'s."""
    pos, box, mass, u, h, bottom, top, meta = _channel(dimension, resolution, length, depth, gap, wall, rho,
                                                       sound_speed, gamma, neighbours, jitter, seed,
                                                       arrangement=arrangement, wall_treatment=wall_treatment)
    meta.update(problem="poiseuille")
    return InitialConditions(pos=pos, vel=np.zeros_like(pos), mass=mass, u=u, h=h, box=box, periodic=True,
                             boundary=bottom | top, ids=np.arange(pos.shape[0], dtype=np.int64), meta=meta,
                             entropy=meta.pop("entropy", None))


def shear_wave(dimension: int = 3, resolution: int = 32, wavelength: float = 1.0, width: float | None = None,
               amplitude: float = 0.05, compressive_amplitude: float = 0.0, rho: float = 1.0,
               sound_speed: float = 1.0, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
               arrangement: str = "cubic", seed: int = 0) -> InitialConditions:
    """Decaying transverse wave v_x = U sin(2 pi y / L) in a periodic box (no walls), L = ``wavelength``
    along y, ``width`` (default 8 spacings, the least a periodic cell list allows) along x and z.  With
    viscosity its amplitude decays as exp(-nu k^2 t), k = 2 pi / L, nu = eta / rho (dimension 2 or 3).
    ``compressive_amplitude`` adds a standing sound wave v_y = U' sin(2 pi y / L)
    (exercises the bulk viscosity).  ``arrangement``: the particles' (``jaxsph.arrangements``; "glass": the
    glass of ``seed``, at uniform entropy)."""
    if dimension not in (2, 3):
        raise ValueError(f"a shear wave needs dimension 2 or 3, got {dimension}")
    dx = wavelength / resolution
    width = 8 * dx if width is None else width
    n_w = max(1, int(round(width / dx)))
    counts = [n_w, resolution] + ([n_w] if dimension == 3 else [])
    box = tuple(c * dx for c in counts)
    pos = arrangements.positions(arrangement, box, dx, seed=seed, neighbours=neighbours, gamma=gamma)
    n = pos.shape[0]
    volume = dx**dimension if arrangement in ("cubic", "glass") else float(np.prod(box)) / n
    k = 2.0 * np.pi / wavelength
    vel = np.zeros_like(pos)
    vel[:, 0] = amplitude * np.sin(k * pos[:, 1])
    if compressive_amplitude:
        vel[:, 1] += compressive_amplitude * np.sin(k * pos[:, 1])
    pressure = rho * sound_speed**2 / gamma
    u = np.full(n, pressure / ((gamma - 1.0) * rho))
    h = lattice_h(volume, dimension, neighbours)
    meta = dict(problem="shear_wave", k=k, amplitude=amplitude, rho=rho, pressure=pressure, spacing=dx,
                arrangement=arrangement)
    return InitialConditions(pos=pos, vel=vel, mass=np.full(n, rho * volume), u=u, h=np.full(n, h),
                             box=box, periodic=True, ids=np.arange(n, dtype=np.int64), meta=meta,
                             entropy=_glass_entropy(arrangement, n, pressure, rho, gamma))


def sound_wave(dimension: int = 3, resolution: int = 64, wavelength: float = 1.0, width: float | None = None,
               amplitude: float = 1e-3, rho: float = 1.0, sound_speed: float = 1.0, gamma: float = 5.0 / 3.0,
               neighbours: float = 50.0, arrangement: str | None = None, seed: int = 0) -> InitialConditions:
    """A travelling adiabatic sound wave along x in a periodic box one ``wavelength`` long and ``width``
    (default 8 spacings, the least a periodic cell list allows) across: rho = rho_0 (1 + A cos k x),
    v_x = A c cos k x, P = P_0 (1 + A cos k x)^gamma, k = 2 pi / wavelength, spacing = wavelength /
    ``resolution``.  The density is made by moving the particles of the ``arrangement`` (default: "fcc" in
    3-D, "hexagonal" in 2-D, "cubic" in 1-D; ``jaxsph.arrangements``; "glass": the glass of ``seed``, every
    particle at the wave's uniform entropy P_0 / rho_0^gamma) by xi = -(A / k) sin k x.  Without
    viscosity the wave keeps its amplitude; with shear viscosity eta and bulk zeta it decays as
    exp(-Gamma t), Gamma = k^2 (2 (1 - 1/D) eta + zeta) / (2 rho) (4 eta / 3 + zeta in 3-D).  On the cubic
    lattice the particles do not stay put: the lattice melts (docs/validation.md)."""
    if arrangement is None:
        arrangement = {1: "cubic", 2: "hexagonal", 3: "fcc"}[dimension]
    dx = wavelength / resolution
    width = 8 * dx if width is None else width
    box = (wavelength,) + (width,) * (dimension - 1)
    pos = arrangements.positions(arrangement, box, dx, seed=seed, neighbours=neighbours, gamma=gamma)
    n = pos.shape[0]
    volume = float(np.prod(box)) / n
    k = 2.0 * np.pi / wavelength
    x0 = pos[:, 0].copy()
    pos[:, 0] = np.mod(x0 - amplitude / k * np.sin(k * x0), wavelength)   # (rho / rho_0 = 1 - d xi / dx)
    phase = np.cos(k * pos[:, 0])
    vel = np.zeros_like(pos)
    vel[:, 0] = amplitude * sound_speed * phase
    pressure = rho * sound_speed**2 / gamma
    u = pressure / ((gamma - 1.0) * rho) * (1.0 + amplitude * phase) ** (gamma - 1.0)
    h = lattice_h(volume, dimension, neighbours)
    meta = dict(problem="sound_wave", k=k, amplitude=amplitude, rho=rho, pressure=pressure,
                sound_speed=sound_speed, spacing=dx, arrangement=arrangement)
    return InitialConditions(pos=pos, vel=vel, mass=np.full(n, rho * volume), u=u, h=np.full(n, h), box=box,
                             periodic=True, ids=np.arange(n, dtype=np.int64), meta=meta,
                             entropy=_glass_entropy(arrangement, n, pressure, rho, gamma))


def _ball_lattice(n: int, seed: int = 0):
    """About n points of a cubic lattice inside the unit ball (randomly offset and rotated), and their radii in
    units of the radius the points fill (so that radius^3 is their enclosed fraction)."""
    rng = np.random.default_rng(seed)
    dx = (4.0 / 3.0 * np.pi / n) ** (1.0 / 3.0)
    k = int(np.ceil(1.0 / dx)) + 1
    ax = (np.arange(-k, k + 1) + rng.uniform(-0.5, 0.5)) * dx
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    g = g @ q
    r = np.linalg.norm(g, axis=1)
    keep = r < 1.0
    # the radius of the ball the kept points fill at the lattice's density (their count times dx^3): a point's
    # enclosed fraction is (r / r_eff)^3 on average
    r_eff = (keep.sum() * dx**3 * 3.0 / (4.0 * np.pi)) ** (1.0 / 3.0)
    return g[keep], r[keep] / r_eff


def _radial_map(n: int, radius_of_fraction, seed: int):
    """Points whose enclosed-mass fractions follow a profile: a lattice in the unit ball whose radii q are
    moved to r = radius_of_fraction(q^3) (q^3 is the lattice's own enclosed fraction), so the local order
    of the lattice survives and the density carries no Poisson noise."""
    x, q = _ball_lattice(n, seed)
    r = radius_of_fraction(np.minimum(q**3, 1.0))
    return x / np.maximum(np.linalg.norm(x, axis=1), 1e-300)[:, None] * r[:, None]


def nfw_gas_profile(r, r200: float, concentration: float, core: float):
    """Shape of the gas density of ``hydrostatic_nfw``: 1 / (((r + r_c) / r_s) (1 + r / r_s)^2), r_s = R200 / c,
    r_c = core r_s -- the NFW profile with its cusp softened inside r_c (unnormalised)."""
    r_s = r200 / concentration
    return 1.0 / (((r + core * r_s) / r_s) * (1.0 + r / r_s) ** 2)


def hydrostatic_nfw(dimension: int = 3, n_gas: int = 20000, halo: dict | None = None, gas_fraction: float = 0.1,
                    core: float = 0.25, r_max: float = 2.0, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
                    seed: int = 0, self_gravity: bool = False, edge: str = "open",
                    spin: float = 0.0, pm=None) -> InitialConditions:
    """Gas in hydrostatic equilibrium in a static NFW halo: the isolated cluster of SS06 sec. 5 without its
    bubbles.

    halo: the NFW halo in code units, dict(m200, concentration, rho_crit, G) -- the run's
    ``gravity.external`` (the command line passes it in).  The gas density follows the halo with a softened
    core (``nfw_gas_profile``: core radius ``core`` r_s), normalised to ``gas_fraction`` M200 inside R200, out
    to ``r_max`` R200, where it ends (vacuum outside).  The pressure is hydrostatic,
    P(r) = int_r^R rho_gas(s) g(s) ds, with g = G M_NFW(r) / r^2, plus, with ``self_gravity``, the gas's own
    G M_gas(r) / r^2 (the run then needs isolated PM self-gravity; ``pm``, its ``gravity.PMConfig``, which the
    command line passes in: the gas's field is then the one that PM solve exerts on the generated particles,
    radially averaged, so that the equilibrium holds for the force the run computes -- a 64^3 mesh on the
    cluster's box smooths the gas's gravity inside ~2 cells, 0.15 R200 in the ``ss06_cluster`` preset).
    ``edge``: "open" integrates to R = infinity
    over the untruncated profile (the gas's edge then holds P(r_max) > 0 against vacuum: 11 % of P(R200) at
    r_max = 2); "vacuum" to the edge R = r_max R200, so that P = 0 there, as the vacuum outside asks.  The
    temperature is P / rho.  ``spin``: rotation about the z axis with the spin parameter lambda = J |E|^(1/2) /
    (G M^(5/2)) of Peebles (1969) for the halo (E = -G M200^2 f_c / (2 R200), the NFW energy of Mo, Mao & White
    1998, eq. 23, and the gas's specific angular momentum that of the halo, as they assume); the gas within
    R200 rotates as a solid body, v = omega z x r, with omega set so that its own lambda, measured on the
    particles within R200, is ``spin`` (the particles outside rotate with the same omega).  The equilibrium
    takes the centrifugal acceleration's spherical average, (2/3) omega^2 r (at spin 0.05 in the preset, 6 %
    of gravity at R200); its anisotropic part is left (the gas then flattens slowly).  ``n_gas``
    equal-mass particles on a radially mapped lattice (``_radial_map``) in an open box of side 2.2 r_max R200
    centred on the halo.  meta: r200, r_s, r_core, t_core = r_core / c_s(0) (the core's sound-crossing time),
    the profile constants, and with a spin omega, the halo's E and the measured lambda.
    """
    if dimension != 3:
        raise ValueError(f"hydrostatic_nfw is three-dimensional (got dimension {dimension})")
    if not halo:
        raise ValueError("hydrostatic_nfw needs its halo: set gravity.external = { kind = \"nfw\", m200 = ..., "
                         "concentration = ... }")
    if not (0 < core and 1.0 < r_max and 0 < gas_fraction and n_gas >= 100):
        raise ValueError(f"need core > 0, r_max > 1, gas_fraction > 0 and n_gas >= 100 (got core = {core}, "
                         f"r_max = {r_max}, gas_fraction = {gas_fraction}, n_gas = {n_gas})")
    if edge not in ("open", "vacuum"):
        raise ValueError(f"edge = {edge!r}: 'open' (pressure of the untruncated profile) or 'vacuum' (P = 0 at the "
                         "gas's edge)")
    if not 0.0 <= spin < 0.5:
        raise ValueError(f"spin = {spin}: the spin parameter lambda must lie in [0, 0.5)")
    m200, c, rho_crit, G = (float(halo[k]) for k in ("m200", "concentration", "rho_crit", "G"))
    r200 = gravity.nfw_r200(m200, rho_crit)
    r_s = r200 / c
    mu = lambda x: gravity.nfw_mass_profile(x, np)
    # cumulative gas mass and hydrostatic pressure on a fine logarithmic grid (trapezoid rule; converged to
    # < 1e-6 relative at 20 000 points)
    r = np.geomspace(1e-6 * r200, 100.0 * r200, 20000)
    shape = nfw_gas_profile(r, r200, c, core)
    dm = 4.0 * np.pi * r**2 * shape
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dm[1:] + dm[:-1]) * np.diff(r))])
    rho0 = gas_fraction * m200 / np.interp(r200, r, cum)
    rho = rho0 * shape
    g = G * m200 * mu(r / r_s) / mu(c) / r**2
    m_gas = rho0 * np.interp(r_max * r200, r, cum)
    inside = r <= r_max * r200
    frac = rho0 * cum / m_gas
    pos = _radial_map(n_gas, lambda f: np.interp(f, frac, r), seed)
    n = pos.shape[0]
    rad = np.linalg.norm(pos, axis=1)
    side = 2.2 * r_max * r200
    pm_ratio = None
    if self_gravity:   # the gas's own field (its mass stops at the edge)
        newton = G * np.where(inside, rho0 * cum, m_gas) / r**2
        if pm is not None:
            pm_ratio = _pm_radial_ratio(pos, np.full(n, m_gas / n), side, pm, r, newton)
            newton = newton * pm_ratio
        g = g + newton
    omega = energy = None
    if spin > 0:
        energy = nfw_energy(m200, r200, c, G)
        r_cyl2 = np.sum(pos[rad < r200, :2] ** 2, axis=1)
        # lambda = j |E|^1/2 / (G M^3/2) with j = omega <R_cyl^2> of the gas within R200
        omega = spin * G * m200**1.5 / (np.sqrt(abs(energy)) * np.mean(r_cyl2))
        # the centrifugal acceleration omega^2 R_cyl averaged over a sphere: (2/3) omega^2 r outward
        g = g - (2.0 / 3.0) * omega**2 * r
    integrand = rho * g if edge == "open" else np.where(inside, rho * g, 0.0)
    seg = 0.5 * (integrand[1:] + integrand[:-1]) * np.diff(r)
    pressure = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
    rho_p = rho0 * nfw_gas_profile(rad, r200, c, core)
    u = np.interp(rad, r, pressure) / ((gamma - 1.0) * rho_p)
    mass = m_gas / n
    h = (kernels.equivalent_neighbours(neighbours, 3) * mass / (kernels.UNIT_BALL_VOLUME[3] * rho_p)) ** (1.0 / 3.0)
    r_core = core * r_s
    c0 = float(np.sqrt(gamma * pressure[0] / rho[0]))
    meta = dict(problem="hydrostatic_nfw", r200=r200, r_s=r_s, r_core=r_core, rho0=rho0, m_gas=m_gas,
                gas_fraction=gas_fraction, core=core, concentration=c, m200=m200, G=G, sound_speed_centre=c0,
                t_core=r_core / c0, mass=mass, self_gravity=self_gravity, edge=edge, spin=spin)
    if pm_ratio is not None:   # (the PM's gas field against Newton's at 0.05, 0.1, 0.2, 0.5 R200)
        meta["pm_ratio"] = [float(np.interp(f * r200, r, pm_ratio)) for f in (0.05, 0.1, 0.2, 0.5)]
    vel = np.zeros_like(pos)
    if spin > 0:
        vel = np.stack([-omega * pos[:, 1], omega * pos[:, 0], np.zeros(n)], axis=1)
        meta.update(omega=omega, energy=energy, spin_measured=spin_parameter(pos, vel, mass, r200, m200, energy, G))
    return InitialConditions(pos=pos + 0.5 * side, vel=vel, mass=np.full(n, mass), u=u, h=h,
                             box=(side,) * 3, periodic=False, ids=np.arange(n, dtype=np.int64), meta=meta)


def _pm_radial_ratio(pos, mass, side: float, pm, r, newton):
    """The radial PM acceleration the gas ``pos`` (centred on 0) exerts on itself, averaged in 60 logarithmic
    shells, as a ratio to Newton's G M_gas(r) / r^2 (``newton`` on the grid ``r``), interpolated onto ``r``
    (the innermost shell's ratio inside it, 1 beyond the outermost)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    cfg = dataclasses.replace(pm, periodic=False)
    with jax.enable_x64(True):
        x = jnp.asarray(pos + 0.5 * side)
        if cfg.short_range:   # (TreePM: the close pairs from a k-d tree)
            from scipy.spatial import cKDTree

            from . import treepm
            pairs = cKDTree(pos).query_pairs(cfg.short_range_cutoff((side,) * 3), output_type="ndarray")
            acc, _ = treepm.treepm_gravity(x, jnp.asarray(mass), (side,) * 3, cfg, jnp.asarray(pairs[:, 0]),
                                            jnp.asarray(pairs[:, 1]))
        else:
            acc, _ = gravity.pm_gravity(x, jnp.asarray(mass), (side,) * 3, cfg)
    acc = np.asarray(acc, np.float64)
    rad = np.linalg.norm(pos, axis=1)
    a_r = -np.sum(acc * pos, axis=1) / np.maximum(rad, 1e-300)
    edges = np.geomspace(np.quantile(rad, 0.002), rad.max(), 61)
    which = np.clip(np.searchsorted(edges, rad) - 1, 0, 59)
    counts = np.bincount(which, minlength=60)
    mean_a = np.bincount(which, a_r, minlength=60) / np.maximum(counts, 1)
    mean_r = np.bincount(which, rad, minlength=60) / np.maximum(counts, 1)
    ok = counts > 0
    ratio = mean_a[ok] / np.interp(mean_r[ok], r, newton)
    return np.interp(np.log(r), np.log(mean_r[ok]), ratio, left=ratio[0], right=1.0)


def nfw_energy(m200: float, r200: float, concentration: float, G: float) -> float:
    """The total energy of an NFW halo truncated at R200 in virial equilibrium, E = -G M200^2 f_c / (2 R200),
    f_c = (c / 2) [1 - 1/(1+c)^2 - 2 ln(1+c)/(1+c)] / [c/(1+c) - ln(1+c)]^2 (Mo, Mao & White 1998, eq. 23)."""
    cc = concentration
    f_c = 0.5 * cc * (1 - 1 / (1 + cc) ** 2 - 2 * np.log1p(cc) / (1 + cc)) / (cc / (1 + cc) - np.log1p(cc)) ** 2
    return float(-G * m200**2 * f_c / (2.0 * r200))


def spin_parameter(pos, vel, mass, r200: float, m200: float, energy: float, G: float) -> float:
    """Peebles' lambda = j |E|^(1/2) / (G M200^(3/2)) of the particles within R200 of the origin (``pos``
    relative to the halo centre), with j their specific angular momentum |sum m x x v| / sum m."""
    pos, vel = np.asarray(pos, np.float64), np.asarray(vel, np.float64)
    m = np.broadcast_to(np.asarray(mass, np.float64), pos.shape[:1])
    within = np.linalg.norm(pos, axis=1) < r200
    j = np.linalg.norm(np.sum(m[within, None] * np.cross(pos[within], vel[within]), axis=0)) / m[within].sum()
    return float(j * np.sqrt(abs(energy)) / (G * m200**1.5))


def evrard(dimension: int = 3, n_gas: int = 10000, radius: float = 1.0, total_mass: float = 1.0,
           u0: float = 0.05, box: float = 2.5, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
           seed: int = 0) -> InitialConditions:
    """Evrard (1988) adiabatic collapse: a cold gas sphere, rho = M / (2 pi R^2 r) inside R, at rest with
    u = ``u0`` G M / R (G = 1 in the preset, set by gravity.pm.G), collapsing under its own (isolated PM)
    gravity; the standard energy-conservation test of gravity and SPH together (Springel 2005, sec. 5.2).
    Equal-mass particles on a radially mapped lattice (r = R q^(3/2)), centred in an open cubic box of side
    ``box`` (isolated PM needs every particle inside it)."""
    if dimension != 3:
        raise ValueError(f"evrard is three-dimensional (got dimension {dimension})")
    if box <= 2.0 * radius:
        raise ValueError(f"box = {box} must exceed the sphere's diameter {2.0 * radius}")
    pos = _radial_map(n_gas, lambda f: radius * f**0.5, seed)
    n = pos.shape[0]
    r = np.linalg.norm(pos, axis=1)
    mass = total_mass / n
    rho = total_mass / (2.0 * np.pi * radius**2 * np.maximum(r, 1e-3 * radius))
    h = (kernels.equivalent_neighbours(neighbours, 3) * mass / (kernels.UNIT_BALL_VOLUME[3] * rho)) ** (1.0 / 3.0)
    meta = dict(problem="evrard", radius=radius, total_mass=total_mass, u0=u0, mass=mass)
    return InitialConditions(pos=pos + 0.5 * box, vel=np.zeros_like(pos), mass=np.full(n, mass),
                             u=np.full(n, u0), h=np.minimum(h, 0.5 * radius), box=(box,) * 3, periodic=False,
                             ids=np.arange(n, dtype=np.int64), meta=meta)


def sedov(dimension: int = 3, n_side: int = 32, box_side: float = 1.0, rho: float = 1.0, energy: float = 1.0,
          pressure: float = 1e-6, gamma: float = 5.0 / 3.0, neighbours: float = 50.0,
          injection_radius: float | None = None) -> InitialConditions:
    """Sedov-Taylor blast: energy ``energy`` deposited at the centre of a uniform periodic cubic lattice
    (density ``rho``, counter-pressure ``pressure``), at rest.  The energy goes, as internal energy, to the
    particles within ``injection_radius`` of the centre (default: the lattice's kernel support h), weighted by
    the cubic spline W(r, injection_radius) (the centre lies between lattice sites, so the weights are
    symmetric).  The blast's shock radius is R(t) = xi(gamma) (E t^2 / rho)^(1/5) (3 D) while R is well above
    the injection radius and P behind the shock well above ``pressure``.  The step criteria span the hot
    centre's and the cold gas's sound speeds (a factor ~10^4 by default): the test of hierarchical time steps
    and their limiter."""
    dx = box_side / n_side
    pos = _lattice([n_side] * dimension, [dx] * dimension, [0.0] * dimension)
    n = pos.shape[0]
    mass = rho * dx**dimension
    h0 = lattice_h(dx**dimension, dimension, neighbours)
    r_inj = h0 if injection_radius is None else float(injection_radius)
    if not 0.0 < r_inj < 0.25 * box_side:
        raise ValueError(f"injection_radius = {r_inj:g} must be > 0 and below a quarter of the box {box_side:g}")
    r = np.linalg.norm(pos - 0.5 * box_side, axis=1)
    weight = kernels.spline(r / r_inj, np)
    if not np.any(weight > 0):
        raise ValueError(f"no particle within injection_radius = {r_inj:g} of the centre")
    u_background = pressure / ((gamma - 1.0) * rho)
    u = u_background + energy * weight / (mass * np.sum(weight))
    meta = dict(problem="sedov", rho=rho, energy=energy, pressure=pressure, gamma=gamma,
                centre=[0.5 * box_side] * dimension, injection_radius=r_inj, injected=int(np.sum(weight > 0)),
                spacing=dx)
    return InitialConditions(pos=pos, vel=np.zeros_like(pos), mass=np.full(n, mass), u=u,
                             h=np.full(n, h0), box=(box_side,) * dimension, periodic=True,
                             ids=np.arange(n, dtype=np.int64), meta=meta)


def zeldovich_pancake(dimension: int = 1, n_gas: int = 128, n_dm: int = 128, box_side: float = 64000.0,
                      a_start: float = 1.0 / 21.0, a_caustic: float = 0.5, temperature: float = 100.0,
                      transverse: int = 4, gamma: float = 5.0 / 3.0, cosmology=None, G: float = 1.0,
                      units: dict | None = None, mean_molecular_weight: float = 1.22) -> InitialConditions:
    """Zel'dovich (1970) pancake in an Einstein-de Sitter universe: one plane wave of comoving wavelength
    ``box_side`` along x that forms a caustic at the scale factor ``a_caustic`` (the standard test of
    comoving integration: Bryan et al. 1995, Springel 2010 sec. 8.7).  Lagrangian coordinates q on a lattice
    (the gas offset by half a spacing from the dark matter), the growing mode D(a) = a::

        x(q, a) = q - (a / a_c) sin(k q) / k,   p = a^2 dx/dt = -H a^3 sin(k q) / (k a_c),
        rho_c(x, a) = mean / (1 - (a / a_c) cos(k q))           (k = 2 pi / box_side)

    (exact for collisionless matter until the caustic).  The masses make the comoving mean matter density
    omega_matter rho_crit (``cosmology``: a ``CosmologyConfig`` with omega_matter = 1, H0 and G in code units),
    split omega_baryon : omega_matter - omega_baryon between gas and dark matter.  The gas has the uniform
    entropy of ``temperature`` [K] at the mean density at a_start (``mean_molecular_weight``; ``units``: the
    run's cgs units), so it heats adiabatically as it is compressed.  ``dimension`` 2 and 3: ``transverse``
    lattice spacings across (n_gas transverse^(D-1) gas particles)."""
    from .cosmology import hubble

    if cosmology is None:
        raise ValueError("the pancake needs a [cosmology] (Einstein-de Sitter: omega_matter = 1)")
    if abs(cosmology.omega_matter - 1.0) > 1e-9:
        raise ValueError(f"the pancake's initial conditions are for Einstein-de Sitter (omega_matter = 1, got "
                         f"{cosmology.omega_matter})")
    if not 0 < a_start < a_caustic:
        raise ValueError(f"a_start = {a_start} must be in (0, a_caustic = {a_caustic})")
    if not 0 < cosmology.omega_baryon < 1:
        raise ValueError(f"omega_baryon = {cosmology.omega_baryon}: the pancake needs gas and dark matter "
                         "(0 < omega_baryon < omega_matter)")
    if n_gas < 8 or n_dm < 8 or transverse < 1:
        raise ValueError(f"n_gas = {n_gas}, n_dm = {n_dm} must be >= 8 and transverse = {transverse} >= 1")
    k = 2.0 * np.pi / box_side
    rho_mean = cosmology.omega_matter * cosmology.critical_density(G)
    f_b = cosmology.omega_baryon / cosmology.omega_matter
    h_a = float(hubble(cosmology, a_start, np))

    def species(n, offset):
        dx = box_side / n
        q = (np.arange(n) + offset) * dx
        x = np.mod(q - (a_start / a_caustic) * np.sin(k * q) / k, box_side)
        p = -h_a * a_start**3 * np.sin(k * q) / (k * a_caustic)
        cross = (_lattice([transverse] * (dimension - 1), [dx] * (dimension - 1), [0.0] * (dimension - 1))
                 if dimension > 1 else np.zeros((1, 0)))
        m = max(cross.shape[0], 1)
        pos = np.zeros((n * m, dimension))
        vel = np.zeros((n * m, dimension))
        pos[:, 0], vel[:, 0] = np.repeat(x, m), np.repeat(p, m)
        if dimension > 1:
            pos[:, 1:] = np.tile(cross, (n, 1))
        return pos, vel, dx, np.repeat(q, m)

    gpos, gvel, gdx, q_gas = species(n_gas, 0.5)
    dpos, dvel, ddx, q_dm = species(n_dm, 0.0)
    side = (box_side,) + (gdx * transverse,) * (dimension - 1)
    if dimension > 1 and abs(ddx - gdx) > 1e-12 * gdx:
        raise ValueError("dimension > 1: n_gas and n_dm must be equal (one transverse lattice)")
    volume = float(np.prod(side))
    m_gas = f_b * rho_mean * volume / gpos.shape[0]
    m_dm = (1.0 - f_b) * rho_mean * volume / dpos.shape[0]
    # the uniform entropy of gas at `temperature` at the mean physical density of a_start
    from astropy import constants as c

    uv = (units or {}).get("UnitVelocity_in_cm_per_s", 1.0)
    u0 = float(c.k_B.cgs.value) * temperature / ((gamma - 1.0) * mean_molecular_weight * float(c.m_p.cgs.value))
    u0 /= uv**2
    entropy = (gamma - 1.0) * u0 / (f_b * rho_mean / a_start**3) ** (gamma - 1.0)
    n = gpos.shape[0]
    h0 = lattice_h(gdx, 1, 50.0)
    meta = dict(problem="zeldovich_pancake", scale_factor=a_start, a_caustic=a_caustic, wavelength=box_side,
                gas_mean_density=f_b * rho_mean, dm_mean_density=(1.0 - f_b) * rho_mean, temperature=temperature,
                gas_lagrangian=q_gas, dm_lagrangian=q_dm)
    return InitialConditions(pos=gpos, vel=gvel, mass=np.full(n, m_gas), u=np.full(n, u0), h=np.full(n, h0),
                             box=side, periodic=True, ids=np.arange(n, dtype=np.int64), meta=meta,
                             dm_pos=dpos, dm_vel=dvel, dm_mass=np.full(dpos.shape[0], m_dm),
                             dm_ids=np.arange(n, n + dpos.shape[0], dtype=np.int64),
                             entropy=np.full(n, entropy))


@dataclass(frozen=True)
class Problem:
    """A built-in problem: generator, the paper section it reproduces, and its default configuration."""

    name: str
    section: str
    description: str
    generator: Callable[..., InitialConditions]
    defaults: dict


def _channel_preset(params: dict, extra: dict | None = None) -> dict:
    """Default configuration shared by the channel flows (SS06 secs. 4.1-4.2): 3-D, float32, eta = 0.5, AV off,
    walls of 0.1 at 50 particles per unit length."""
    ic = {"resolution": 50, "length": 0.32, "depth": 0.16, "gap": 0.8, "wall": 0.1, **params}
    return {"run": {"dimension": 3, "t_end": 0.6, "precision": "float32"},
            "hydro": {"neighbour_backend": "cells"},
            "artificial_viscosity": {"alpha": 0.0},
            "viscosity": {"model": "constant", "eta": 0.5},
            "initial_conditions": {"params": ic},
            "output": {"times": [0.1, 0.3, 0.6]},
            **(extra or {})}


PROBLEMS = {
    "sod": Problem(
        "sod", "Sod (1978), SS06 sec. 4.3 set-up",
        "Sod shock tube, 3D periodic box elongated in x, artificial viscosity (Mach set by pressure ratio or mach)",
        sod,
        {"run": {"dimension": 3, "t_end": 0.6, "precision": "float32"},
         # h differs by 2 across the tube (8 in 1 D): jax-md's single cutoff would list ~20x the pairs on
         # the dense side, so the tube uses the per-particle-radius backend (same pair set, tested).
         "hydro": {"gamma": 1.4, "neighbour_backend": "cells"},
         "artificial_viscosity": {"alpha": 0.8, "balsara": False},
         # long enough in x that the mirrored tube's waves stay apart until t = 0.6 (see ``sod``)
         "initial_conditions": {"params": {"resolution": 24, "half_length": 1.6, "right_length": 2.2,
                                           "width": 0.625}},
         "output": {"times": [0.2, 0.4, 0.6]}},
    ),
    "couette": Problem(
        "couette", "SS06 sec. 4.1 (Fig. 1)",
        "flow between two sheets moving at -+1 (boundary particles), constant shear viscosity, AV off",
        couette,
        _channel_preset({"sound_speed": 2.0}),
    ),
    "poiseuille": Problem(
        "poiseuille", "SS06 sec. 4.2 (Fig. 2)",
        "flow between two fixed planes driven by a constant acceleration along x, constant shear viscosity",
        poiseuille,
        _channel_preset({"sound_speed": 1.5, "jitter": 0.3}, {"gravity": {"constant": [2.0, 0.0, 0.0]}}),
    ),
    "shear_wave": Problem(
        "shear_wave", "-", "decaying shear wave v_x = U sin(2 pi y / L) in a periodic box (rate nu k^2)",
        shear_wave,
        {"run": {"dimension": 3, "t_end": 0.5},
         "hydro": {"neighbour_backend": "cells", "neighbours": 80},
         "artificial_viscosity": {"alpha": 0.0},
         "viscosity": {"model": "constant", "eta": 0.1},
         "initial_conditions": {"params": {"resolution": 32, "amplitude": 0.01, "sound_speed": 0.3}},
         "output": {"interval": 0.05}},
    ),
}
# SS06 sec. 4.3: the same Mach 1.48 tube with AV (Fig. 3 left), shear viscosity (middle) or bulk (right)
_TUBE = {"resolution": 10, "density_ratio": 4.0, "mach": 1.48, "rho_left": 1.0, "p_left": 1.0,
         "half_length": 10.0, "right_length": 13.0, "width": 1.2}
for _name, _col, _what, _visc, _alpha in (
        ("shock_av", "left", "artificial viscosity alpha = 0.7", {}, 0.7),
        ("shock_shear", "middle", "shear viscosity eta = 0.04, AV off", {"model": "constant", "eta": 0.04}, 0.0),
        ("shock_bulk", "right", "bulk viscosity zeta = 0.03, AV off", {"model": "constant", "zeta": 0.03}, 0.0)):
    PROBLEMS[_name] = Problem(
        _name, f"SS06 sec. 4.3 (Figs. 3-4, {_col})", f"Mach 1.48 shock tube to t = 3.5 with {_what}", sod,
        {"run": {"dimension": 3, "t_end": 3.5, "precision": "float32"},
         "hydro": {"gamma": 1.4, "neighbour_backend": "cells"},
         "artificial_viscosity": {"alpha": _alpha, "balsara": False},
         "viscosity": _visc,
         "initial_conditions": {"params": dict(_TUBE)},
         "output": {"times": [1.0, 2.0, 3.5]}})
PROBLEMS["hydrostatic_nfw"] = Problem(
    "hydrostatic_nfw", "SS06 sec. 5 (initial state, no bubbles)",
    "gas in hydrostatic equilibrium in a static 1e15 Msun NFW halo (c = 5), softened core; the profiles stay put",
    hydrostatic_nfw,
    {"run": {"dimension": 3, "t_end": 0.3, "precision": "float32"},
     "units": {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"},
     # (the default ``auto`` backend: ``cells`` for this cluster, whose h spreads by 3 about the median --
     # 1.7x faster than ``levels`` at 2e4 gas particles since the cells search reads one candidate sequence
     # per particle, benchmarks/RESULTS.md)
     "artificial_viscosity": {"alpha": 0.8, "balsara": True},
     "gravity": {"external": {"kind": "nfw", "m200": "1e15 solMass", "concentration": 5.0}},
     "initial_conditions": {"params": {"n_gas": 20000}},
     "output": {"times": [0.1, 0.2, 0.3]}})
PROBLEMS["ss06_cluster"] = Problem(
    "ss06_cluster", "SS06 sec. 5 (initial state)",
    "the paper's isolated cluster: 1e15 Msun/h NFW halo (H0 = 70, Om0 = 0.3), gas with its own gravity, P = 0 at "
    "its edge, spin 0.05",
    hydrostatic_nfw,
    {"run": {"dimension": 3, "t_end": 1.0, "precision": "float32"},
     "units": {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"},
     "artificial_viscosity": {"alpha": 0.8, "balsara": True},
     "gravity": {"external": {"kind": "nfw", "m200": "1e15 solMass/h", "concentration": 5.0,
                              "cosmology": {"H0": 70.0, "Om0": 0.3}},
                 "pm": {"grid": 64, "periodic": False, "softening": 9.3}},
     # the cosmic baryon fraction of the paper's cosmology (Omega_b / Omega_m = 0.04 / 0.3, SS06 sec. 6); the
     # core (0.25 r_s) and c = 5 are this code's choices: SS06 say only "a slightly softened core"
     "initial_conditions": {"params": {"n_gas": 20000, "gas_fraction": 0.04 / 0.3, "self_gravity": True,
                                       "edge": "vacuum", "spin": 0.05}},
     "output": {"times": [0.25, 0.5, 0.75, 1.0]}})
# SS06 sec. 5: the four AGN runs from the same initial state (issue 24): (1) cooling + star formation + AV;
# (2) + bubbles, AV; (3) + bubbles, Braginskii shear viscosity with f = 0.3 and AV off; (4) the same with f = 1.
# To 0.15 t_H (t_H = 1 / H0 = 13.97 Gyr at h = 0.7: 2.14 in the 0.978 Gyr time unit), hierarchical steps.
_T_HUBBLE = 13.968 / 0.97779   # 1 / H0 at H0 = 70 in the kpc, km/s time unit
_AGN_BASE = {
    "run": {"dimension": 3, "t_end": round(0.15 * _T_HUBBLE, 4), "precision": "float32"},
    "units": {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"},
    "hydro": {"time_stepping": "hierarchical"},
    "artificial_viscosity": {"alpha": 0.8, "balsara": True},
    "gravity": {"external": {"kind": "nfw", "m200": "1e15 solMass/h", "concentration": 5.0,
                             "cosmology": {"H0": 70.0, "Om0": 0.3}},
                "pm": {"grid": 64, "periodic": False, "softening": 9.3}},
    "cooling": {"model": "kwh96"},
    "star_formation": {"model": "sh03"},
    # a core of 0.1 r_s (28 kpc), not ss06_cluster's 0.25: SS06's cooling-only run has a cooling flow within
    # 0.15 t_H, and with 0.25 r_s the central cooling time is 3.9 Gyr within 30 kpc/h (no star forms by
    # 0.15 t_H); with 0.1 r_s it is 1.9 Gyr (1.1 within 15 kpc/h) and the cooling run forms 6.8e10 Msun of
    # stars at 2e4 particles (docs/validation.md)
    "initial_conditions": {"params": {"n_gas": 20000, "gas_fraction": 0.04 / 0.3, "self_gravity": True,
                                      "edge": "vacuum", "spin": 0.05, "core": 0.1}},
    "output": {"times": [round(f * _T_HUBBLE, 4) for f in (0.05, 0.1, 0.15)]}}
# SS06's bubbles: 2.5e60 erg, 30 kpc/h, every 1e8 yr along a fixed axis.  Their distance from the centre is
# SS06a's (Sijacki & Springel 2006, MNRAS 366, 397), which is not at hand: 50 kpc/h is this code's choice (a
# bubble that touches the centre's core of 0.25 r_s = 69 kpc, as SS06a's cavities sit at 1-2 bubble radii).
_BUBBLES = {"bubbles": {"energy": "2.5e60 erg", "radius": "30 kpc/h", "distance": "50 kpc/h",
                        "interval": "1e8 yr", "axis": [0.0, 0.0, 1.0], "h": 0.7}}
for _name, _what, _extra in (
        ("agn_cluster_cooling", "run (1): cooling, star formation, artificial viscosity", {}),
        ("agn_cluster_bubbles", "run (2): + AGN bubbles, artificial viscosity", {"feedback": _BUBBLES}),
        ("agn_cluster_f03", "run (3): + AGN bubbles, Braginskii shear viscosity f = 0.3, AV off",
         {"feedback": _BUBBLES, "viscosity": {"model": "braginskii", "suppression": 0.3},
          "artificial_viscosity": {"alpha": 0.0, "balsara": True}}),
        ("agn_cluster_f1", "run (4): + AGN bubbles, Braginskii shear viscosity f = 1, AV off",
         {"feedback": _BUBBLES, "viscosity": {"model": "braginskii", "suppression": 1.0},
          "artificial_viscosity": {"alpha": 0.0, "balsara": True}})):
    PROBLEMS[_name] = Problem(
        _name, f"SS06 sec. 5, {_what.split(':')[0]} (Figs. 5-7)",
        f"the SS06 cluster to 0.15 t_H, {_what.split(': ')[1]}", hydrostatic_nfw, {**_AGN_BASE, **_extra})
PROBLEMS["evrard"] = Problem(
    "evrard", "Evrard (1988); Springel (2005) sec. 5.2",
    "adiabatic collapse of a cold gas sphere (rho ~ 1/r) under isolated PM self-gravity, G = M = R = 1",
    evrard,
    {"run": {"dimension": 3, "t_end": 1.5, "precision": "float64"},
     # (the default ``auto`` backend: ``cells`` here, h spreading by 1.4 about the median at the start; to
     # t = 1.3 at 1e4 gas particles 288 s of stepping against 616 s with ``levels``, benchmarks/RESULTS.md)
     "artificial_viscosity": {"alpha": 0.8, "balsara": True},
     "gravity": {"pm": {"grid": 64, "periodic": False, "softening": 0.0, "G": 1.0}},
     "initial_conditions": {"params": {"n_gas": 10000}},
     "output": {"times": [0.5, 0.8, 1.1, 1.5]}})
PROBLEMS["sedov"] = Problem(
    "sedov", "Sedov (1959); Springel (2005) sec. 5; Saitoh & Makino (2009)",
    "Sedov-Taylor point explosion (E = 1) in a cold uniform periodic lattice: hierarchical time steps and limiter",
    sedov,
    {"run": {"dimension": 3, "t_end": 0.06, "precision": "float32"},
     "hydro": {"gamma": 5.0 / 3.0, "neighbour_backend": "cells", "time_stepping": "hierarchical"},
     "artificial_viscosity": {"alpha": 0.8, "balsara": False},
     "initial_conditions": {"params": {"n_side": 32}},
     "output": {"times": [0.03, 0.06]}})
from .cosmic_ics import box as cosmological_box  # noqa: E402  (numpy only; no import cycle)

PROBLEMS["zeldovich_pancake"] = Problem(
    "zeldovich_pancake", "comoving integration (Zel'dovich 1970; Bryan et al. 1995)",
    "a plane wave in an Einstein-de Sitter universe (64 Mpc comoving, h = 1) collapsing to a caustic at z = 1: "
    "dark matter and cold gas, comoving integration, 1-D",
    zeldovich_pancake,
    {"run": {"dimension": 1, "t_end": 1.0, "precision": "float64"},
     "units": {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"},
     "cosmology": {"H0": 100.0, "omega_matter": 1.0, "omega_lambda": 0.0, "omega_baryon": 0.1},
     "artificial_viscosity": {"alpha": 1.0, "balsara": False},
     "gravity": {"pm": {"grid": 512}},
     "initial_conditions": {"params": {"n_gas": 128, "n_dm": 128}},
     "output": {"times": [0.2, 0.4, 0.5, 0.7]}})
PROBLEMS["cosmological_box"] = Problem(
    "cosmological_box", "SS06 sec. 6 cosmology (issue 25)",
    "a periodic Lambda-CDM box (Omega_m = 0.3, Omega_b = 0.04, sigma_8 = 0.9, H0 = 70; 100 Mpc/h comoving), dark "
    "matter and gas on 32^3 lattices, 2LPT from z = 50, comoving integration",
    cosmological_box,   # (cosmic_ics.box)
    {"run": {"dimension": 3, "t_end": 1.0, "precision": "float32"},
     "units": {"length": "1 kpc", "mass": "1e10 solMass", "velocity": "1 km/s"},
     "cosmology": {"H0": 70.0, "omega_matter": 0.3, "omega_lambda": 0.7, "omega_baryon": 0.04},
     "artificial_viscosity": {"alpha": 0.8, "balsara": True},
     "gravity": {"pm": {"grid": 64}},
     "initial_conditions": {"params": {"n": 32, "box_side": 142857.14285714287, "a_start": 1.0 / 51.0}},
     "output": {"redshifts": [10.0, 3.0, 1.0]}})
PROBLEMS["sound_wave"] = Problem(
    "sound_wave", "-",
    "travelling sound wave (amplitude 1e-3) on an fcc lattice: amplitude kept, or damped at k^2 (4 eta/3 + zeta)/2 rho",
    sound_wave,
    {"run": {"dimension": 3, "t_end": 5.0, "precision": "float64"},
     "hydro": {"neighbour_backend": "cells"},
     "artificial_viscosity": {"alpha": 0.0},
     "initial_conditions": {"params": {"resolution": 64, "amplitude": 1e-3}},
     "output": {"interval": 0.25}})
PROBLEMS["lattice"] = Problem(
        "lattice", "-", "uniform gas at rest, on fcc by default (the stable arrangement; a stability check)",
        uniform_lattice,
        {"run": {"dimension": 3, "t_end": 0.1}, "output": {"times": [0.1]},
         "initial_conditions": {"params": {"n_side": 16}}},
)
