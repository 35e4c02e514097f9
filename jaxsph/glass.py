"""Relaxed SPH glasses (issue 27): particle arrangements without order that sit still under this code's forces.

A glass is made as GADGET-2's glass files are -- random particles relaxed by damped dynamics until they stop --
but with this code's own SPH forces (entropy formulation with grad-h terms, the cubic spline, the requested
neighbour number and gamma, float64), so that it is an equilibrium of the very equations a run integrates:

- start: one particle at a random point of each cell of the cubic lattice of the spacing (stratified random, so
  there are no close pairs to separate), boundary particles (``fixed``) where the caller puts them;
- uniform entropy A (the forces are then exactly -grad E / m of the thermal energy
  E = sum m A rho^(gamma-1) / (gamma - 1)), no artificial viscosity, h solved to 1e-12;
- FIRE (Bitzek et al. 2006, PRL 97, 170201): velocity-Verlet steps whose velocity is turned towards the force
  and zeroed when it climbs, with the step growing to half a sound-crossing time of a spacing.  It stops when
  the largest acceleration is below ``tolerance`` c^2 / spacing.

Released without viscosity such a glass stays put: velocities of ~1e-8 c after two sound-crossing times of the
box at the default tolerance (docs/validation.md, "Glasses"), where the damped or quenched relaxations tried
before (which stall at 1e-4 - 7e-3 c^2 / spacing) flow at 5e-3 - 4e-2 c.  Two conditions, both kept by the
problems that use it (``arrangement = "glass"``):

- the run's gas has the **uniform entropy** the glass was relaxed at (``InitialConditions.entropy``).  A uniform
  *u* makes P proportional to the SPH density, which scatters by ~0.25 % on a glass, and pushes the particles
  (velocity noise ~4e-4 c);
- the run's ``neighbours`` and ``gamma`` are the glass's (both are in the cache key): the force balance
  weighs each pair by rho^(gamma - 2), so another gamma unbalances it at the level of the density scatter.

Glasses are cached on disk (``cache_dir()``, ``JAXSPH_GLASS_CACHE`` to move it, by a hash of the start, the
boundary particles, the wall treatment, the neighbour number, gamma, the tolerance and ``VERSION``): the first
use of a shape relaxes it (10 s for 10^3 particles, minutes for 4 x 10^3 in 3-D: benchmarks/RESULTS.md;
``python -m jaxsph glass`` writes one to a file), later ones read it.  Everything is in units of the spacing,
so one glass serves every density, sound speed and box scale.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: bumped whenever the relaxation changes what it produces (it is part of the cache key)
VERSION = 1
#: largest acceleration of a finished glass, in units of c^2 / spacing
TOLERANCE = 1e-8
#: FIRE's parameters (Bitzek et al. 2006; time in spacing / c)
FIRE_DT_MAX = 0.5
FIRE_DT_START = 0.05
FIRE_N_MIN = 5
FIRE_F_INC = 1.1
FIRE_F_DEC = 0.5
FIRE_ALPHA = 0.1
FIRE_F_ALPHA = 0.99
#: FIRE steps per compiled chunk (convergence and the neighbour list are checked between chunks)
CHUNK = 100


class GlassError(RuntimeError):
    """A relaxation that did not reach its tolerance within its iterations."""


@dataclass
class Glass:
    """A relaxed arrangement: ``pos`` (N, D) in the box's units, ``iterations`` FIRE steps taken,
    ``max_accel`` the largest acceleration left (c^2 / spacing), ``density_scatter`` the rms relative scatter
    of the SPH density of the free particles, ``cached`` whether it was read from the cache."""

    pos: np.ndarray
    iterations: int
    max_accel: float
    density_scatter: float
    cached: bool = False


def cache_dir() -> Path:
    """Where glasses are kept: ``$JAXSPH_GLASS_CACHE``, else ``$XDG_CACHE_HOME/jaxsph/glass`` (~/.cache)."""
    if os.environ.get("JAXSPH_GLASS_CACHE"):
        return Path(os.environ["JAXSPH_GLASS_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "jaxsph" / "glass"


def cubic_counts(box, spacing: float) -> list[int]:
    """The cubic lattice's counts along each side (a glass has as many particles); the sides must be multiples
    of ``spacing`` (``arrangements.cubic_counts`` too)."""
    counts = [int(round(side / spacing)) for side in box]
    for side, c in zip(box, counts):
        if c < 1 or abs(c * spacing - side) > 1e-9 * max(side, spacing):
            raise ValueError(f"box side {side:g} is not a multiple of the spacing {spacing:g}")
    return counts


def stratified_start(counts, seed: int = 0) -> np.ndarray:
    """One particle at a uniformly random point of each unit cell of a ``counts`` grid (units of the spacing),
    reproducible by ``seed``."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), axis=-1).reshape(-1, len(counts))
    return (grid + rng.random(grid.shape)).astype(np.float64)


def periodic(box, spacing: float, seed: int = 0, neighbours: float = 50.0, gamma: float = 5.0 / 3.0,
             tolerance: float = TOLERANCE, max_iterations: int = 50_000, cache: bool = True,
             verbose: bool = False) -> Glass:
    """A glass filling the periodic ``box`` with the number density of the cubic lattice of ``spacing`` (each
    side a multiple of it; as many particles as that lattice).  ``neighbours`` (3-D count; in 1 and 2-D the
    equivalent one, as ``HydroConfig.neighbours``) and ``gamma`` must be the run's.  The box must be at least
    the search diameter (about 5 spacings at 50 neighbours) across, as every periodic run's."""
    box = tuple(float(b) for b in box)
    counts = cubic_counts(box, spacing)
    start = stratified_start(counts, seed)
    res = relax(start, tuple(float(c) for c in counts), neighbours=neighbours, gamma=gamma, tolerance=tolerance,
                max_iterations=max_iterations, cache=cache, verbose=verbose)
    res.pos = np.mod(res.pos * spacing, np.asarray(box))
    return res


def relax(start, box, fixed=None, neighbours: float = 50.0, gamma: float = 5.0 / 3.0,
          tolerance: float = TOLERANCE, max_iterations: int = 50_000, cache: bool = True,
          verbose: bool = False, walls: str = "prescribed") -> Glass:
    """Relax the particles ``start`` (N, D), in units of the spacing (one particle per unit volume), in the
    periodic ``box`` (same units) by FIRE under this code's SPH forces at uniform entropy; the particles where
    ``fixed`` (N,) is True are boundary particles (walls: they stay where they are, the others feel them).
    Returns a ``Glass`` in the same units; raises ``GlassError`` if the largest acceleration of the free
    particles is still above ``tolerance`` (c^2 / spacing) after ``max_iterations`` steps.  ``walls``: the
    wall treatment the forces are computed with ("prescribed", or "extrapolated" with the faces found from the
    fixed particles, ``jaxsph.walls``), the run's: a glass is an equilibrium of one treatment only."""
    start = np.ascontiguousarray(np.asarray(start, np.float64))
    n, dim = start.shape
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    if fixed.shape != (n,):
        raise ValueError(f"fixed has shape {fixed.shape}, expected ({n},)")
    if fixed.all():
        raise ValueError("every particle is fixed: there is nothing to relax")
    if not (tolerance > 0 and max_iterations > 0):
        raise ValueError(f"tolerance ({tolerance}) and max_iterations ({max_iterations}) must be positive")
    if walls not in ("prescribed", "extrapolated"):
        raise ValueError(f"walls = {walls!r}: expected 'prescribed' or 'extrapolated'")
    if walls == "extrapolated" and not fixed.any():
        raise ValueError("walls = 'extrapolated' needs wall particles (fixed)")
    key = _key(start, box, fixed, neighbours, gamma, tolerance, walls)
    path = cache_dir() / f"glass-{dim}d-{n}-{key}.npz"
    if cache and path.exists():
        with np.load(path) as f:
            return Glass(pos=f["pos"].copy(), iterations=int(f["iterations"]), max_accel=float(f["max_accel"]),
                         density_scatter=float(f["density_scatter"]), cached=True)
    res = _fire(start, box, fixed, neighbours, gamma, tolerance, max_iterations, verbose, walls)
    if res.max_accel > tolerance:
        raise GlassError(f"the glass of {n} particles did not relax within {max_iterations} FIRE steps: largest "
                         f"acceleration {res.max_accel:.3g} c^2/spacing, tolerance {tolerance:g} (raise "
                         "max_iterations, or try another seed)")
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez(tmp, pos=res.pos, iterations=res.iterations, max_accel=res.max_accel,
                 density_scatter=res.density_scatter)
        os.replace(tmp, path)     # (atomic: a concurrent reader sees the whole file or none)
    return res


def _key(start, box, fixed, neighbours, gamma, tolerance, walls="prescribed") -> str:
    h = hashlib.sha256()
    h.update(repr((VERSION, tuple(float(b) for b in box), float(neighbours), float(gamma),
                   float(tolerance)) + (() if walls == "prescribed" else (walls,))).encode())
    h.update(np.round(start, 12).tobytes())
    h.update(fixed.tobytes())
    return h.hexdigest()[:20]


def _fire(start, box, fixed, neighbours, gamma, tolerance, max_iterations, verbose, walls) -> Glass:
    import jax
    import jax.numpy as jnp

    from . import integrate
    from .initial import initial_state
    from .neighbours import host as nb_host
    from .state import BoundaryConfig, Config, HydroConfig, NeighbourBackend, Params, Precision, WallTreatment

    n, dim = start.shape
    boundaries = BoundaryConfig()
    if walls == "extrapolated":
        from . import walls as walls_mod
        faces = walls_mod.infer_faces(np.mod(start, box), fixed, tuple(box), True, dim)
        boundaries = BoundaryConfig(treatment=WallTreatment.EXTRAPOLATED, faces=faces)
    config = Config(dimension=dim, box=tuple(box), periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(gamma=gamma, neighbours=neighbours, h_tolerance=1e-12,
                                      neighbour_backend=NeighbourBackend.CELLS), boundaries=boundaries)
    params = Params(alpha=0.0)
    a0 = 1.0 / gamma                       # rho = 1, c = 1: P = 1 / gamma = A
    with config.precision_scope():
        try:
            state, nbrs = initial_state(config, params, np.mod(start, box), np.ones(n),
                                        np.full(n, a0 / (gamma - 1)), boundary=fixed, entropy=np.full(n, a0))
        except ValueError as e:   # (a box too small for the pair search: name it in spacings)
            raise ValueError(f"no glass of {n} particles in a periodic box of {' x '.join(f'{b:g}' for b in box)} "
                             f"spacings at N_ngb = {neighbours:g}: {e} (lengths in spacings); make the box wider "
                             "or choose a lattice arrangement") from None
        L = jnp.asarray(box, jnp.float64)
        free = jnp.asarray(~fixed)[:, None]

        def force(x, h, nb):
            nb, h, dens, frc = integrate.evaluate(config, nb, x, jnp.zeros_like(x), state.mass, state.entropy, h,
                                                  state.boundary, params)
            return jnp.where(free, frc.accel, 0.0), h, dens.rho, nb

        @jax.jit
        def chunk(carry):
            def body(_, c):
                x, v, f, h, nb, dt, alpha, npos = c
                p = jnp.sum(f * v)
                fn = jnp.sqrt(jnp.sum(f * f))
                vn = jnp.sqrt(jnp.sum(v * v))
                up = p > 0
                v = jnp.where(up, (1 - alpha) * v + alpha * vn * f / jnp.maximum(fn, 1e-300), 0.0)
                npos = jnp.where(up, npos + 1, 0)
                grow = up & (npos > FIRE_N_MIN)
                dt = jnp.where(grow, jnp.minimum(dt * FIRE_F_INC, FIRE_DT_MAX), jnp.where(up, dt, dt * FIRE_F_DEC))
                alpha = jnp.where(grow, alpha * FIRE_F_ALPHA, jnp.where(up, alpha, FIRE_ALPHA))
                v = v + dt * f
                x = jnp.mod(x + dt * v, L)
                f, h, _, nb = force(x, h, nb)
                return x, v, f, h, nb, dt, alpha, npos
            return jax.lax.fori_loop(0, CHUNK, body, carry)

        f, h, rho, nbrs = jax.jit(force)(state.pos, state.h, nbrs)
        carry = (state.pos, jnp.zeros_like(state.pos), f, h, nbrs, jnp.float64(FIRE_DT_START),
                 jnp.float64(FIRE_ALPHA), jnp.int32(0))
        it = 0
        worst = float(jnp.max(jnp.abs(f)))
        while worst > tolerance and it < max_iterations:
            new = chunk(carry)
            if bool(new[4].invalid):        # the list overflowed: enlarge it and redo the chunk
                carry = carry[:4] + (nb_host.reallocate(carry[4], new[4]),) + carry[5:]
                continue
            carry, it = new, it + CHUNK
            worst = float(jnp.max(jnp.abs(carry[2])))
            if verbose:
                print(f"glass: {it} FIRE steps, largest acceleration {worst:.3g} c^2/spacing", flush=True)
        x = carry[0]
        _, _, rho, _ = jax.jit(force)(x, carry[3], carry[4])
        r = np.asarray(rho)[~fixed]
        return Glass(pos=np.asarray(x), iterations=it, max_accel=worst,
                     density_scatter=float(np.std(r) / np.mean(r)))
