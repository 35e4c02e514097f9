"""The pieces of a step that global steps (``integrate``) and hierarchical time bins (``timebins``) share:
the step diagnostics, the step criteria of each particle, gravity added to the gas forces, an evaluation
copied into the State, and the finiteness check of a stepped state.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from . import cooling, cosmology, density, gravity, hydro, neighbours, subsets, treepm, viscosity, walls
from .state import Config, Params, State


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class StepInfo:
    """Per-step diagnostics: dt taken, whether the neighbour list was rebuilt, whether the list is invalid
    (overflow / cutoff exceeded: the chunk must be redone), h solve converged, state finite, and the gas
    particles updated (all of them with global steps; the active ones of a hierarchical sub-step)."""

    dt: jax.Array
    rebuilt: jax.Array
    invalid: jax.Array
    h_converged: jax.Array
    finite: jax.Array
    updates: jax.Array = 0
    #: star formation needed more free star slots than the state has (the chunk is redone with more)
    star_overflow: jax.Array = False
    #: hierarchical sub-steps: the bin decisions the sub-step made (``timebins.Schedule``), which a replay
    #: imposes (``DifferentiableRun``); None with global steps
    bins: Any = None


#: the density and force passes rematerialised in reverse mode: it keeps their per-particle inputs and the
#: geometry, not their ~100 pair-sized intermediates (``integrate.evaluate``, ``timebins.evaluate_active``)
remat_density_pass = jax.checkpoint(density.density_pass, static_argnums=(4, 5, 6), prevent_cse=False)
remat_forces = jax.checkpoint(hydro.forces, static_argnums=(0,), prevent_cse=False)


def h_tolerance(config: Config) -> float:
    return max(config.hydro.h_tolerance, 100.0 * float(jnp.finfo(config.dtype).eps))


def _gravity(config: Config, params: Params, frc, pos, mass, boundary, dm_pos, dm_mass, pm: bool = True,
             pairs=None, pm_fn=None):
    """Add PM self-gravity and the external NFW field to the gas forces (fluid particles only: boundary
    particles source gravity but feel none) and give the dark matter its gravity (PM, NFW and the constant
    field).  ``pm=False``: the NFW field only (hierarchical steps take PM on the cycle, ``pm_forces``).
    ``pairs``: the gravity list (``Neighbours.gravity``) of a TreePM run, updated to these positions
    (``update_gravity_pairs``).  ``pm_fn``: the PM solve ``(positions, masses) -> (acceleration, potential)``
    of every particle, if not ``gravity.pm_gravity`` (a run over several devices: ``jaxsph.slab_pm``)."""
    has_dm = dm_pos is not None
    if has_dm and config.pm is None and not config.star_formation.on:
        raise ValueError("dark-matter particles need PM gravity (gravity.pm): it is their only force and its "
                         "softening sets their time step")
    dtype = frc.accel.dtype
    fluid = ~boundary[:, None]
    upd = {}
    acc = frc.accel
    dm_acc = jnp.zeros_like(dm_pos) if has_dm else None
    if config.pm is not None and pm:   # PM self-gravity: every particle sources it
        g, phi, g_dm, phi_dm = pm_forces(config, pos, mass, boundary, dm_pos, dm_mass, dtype, pairs, pm_fn)
        acc = acc + g
        upd["potential"] = phi
        if has_dm:
            dm_acc = dm_acc + g_dm
            upd["dm_potential"] = phi_dm
    if config.nfw is not None:   # static NFW halo (M200, c are Params)
        g, phi = _nfw(config, params, pos, dtype)
        acc = acc + jnp.where(fluid, g, 0.0)
        upd["potential_ext"] = phi
    if has_dm:
        dm_acc, phi_ext = dm_external(config, params, dm_pos, dm_acc, dm_mass)
        if phi_ext is not None:
            upd["dm_potential_ext"] = phi_ext
        upd["dm_accel"] = dm_acc
    return dataclasses.replace(frc, accel=acc, **upd)


def pm_forces(config: Config, pos, mass, boundary, dm_pos, dm_mass, dtype, pairs=None, pm_fn=None):
    """PM self-gravity, sourced by every particle: (gas acceleration (fluid particles only; boundary particles
    feel none), gas potential, dark-matter acceleration, dark-matter potential) (the dark matter's None
    without it).  TreePM (``pm.short_range``): plus the short-range force over the gravity list ``pairs``.
    ``pm_fn``: the PM solve, if not ``gravity.pm_gravity`` (``_gravity``)."""
    n = pos.shape[0]
    has_dm = dm_pos is not None
    all_pos = jnp.concatenate([pos, dm_pos]) if has_dm else pos
    all_mass = jnp.concatenate([mass, dm_mass]) if has_dm else mass
    if config.pm.short_range:
        if pairs is None:
            raise ValueError("TreePM gravity (gravity.pm.short_range) needs its pair list (Neighbours.gravity)")
        g, phi = treepm.treepm_gravity(all_pos, all_mass, config.box, config.pm, pairs.i, pairs.j)
    elif pm_fn is not None:
        g, phi = pm_fn(all_pos, all_mass)
    else:
        g, phi = gravity.pm_gravity(all_pos, all_mass, config.box, config.pm)
    g, phi = g.astype(dtype), phi.astype(dtype)
    g_gas = jnp.where(~boundary[:, None], g[:n], 0.0)
    return g_gas, phi[:n], (g[n:] if has_dm else None), (phi[n:] if has_dm else None)


def gravity_positions(pos, dm_pos):
    """The positions the gravity list is made of: the gas's, then the dark matter's."""
    return pos if dm_pos is None else jnp.concatenate([pos, dm_pos])


def allocate_gravity_pairs(config: Config, pos, dm_pos, capacity_factor: float):
    """The short-range gravity's pair list on the host (``Neighbours`` of the ``cells`` backend, every particle
    at one radius rcut r_s), or None without TreePM."""
    pm = config.pm
    if pm is None or not pm.short_range:
        return None
    all_pos = gravity_positions(pos, dm_pos)
    reach = jnp.full((all_pos.shape[0],), pm.short_range_cutoff(config.box), all_pos.dtype)
    return neighbours.allocate(config.box, pm.periodic, all_pos, reach, skin=gravity.GRAVITY_SKIN,
                               capacity_factor=capacity_factor, backend="cells",
                               cutoff=pm.short_range_search(config.box))


def reallocate_gravity_pairs(config: Config, state, nbrs):
    """``nbrs`` with its gravity list (TreePM) allocated afresh for the state's gas and collisionless slots --
    after the slots changed in number (star formation's free slots made or grown); as it is without TreePM."""
    if nbrs.gravity is None:
        return nbrs
    return dataclasses.replace(nbrs, gravity=allocate_gravity_pairs(config, state.pos, state.dm_pos,
                                                                    config.hydro.capacity_factor))


def update_gravity_pairs(config: Config, nbrs, pos, dm_pos, axis_name=None):
    """``nbrs`` with its gravity list updated (rebuilt where a particle moved beyond the skin's bound) for
    the positions ``pos`` and ``dm_pos``; the list as it is without TreePM."""
    if nbrs.gravity is None:
        return nbrs
    sg = jax.lax.stop_gradient
    all_pos = sg(gravity_positions(pos, dm_pos))
    g = nbrs.gravity
    return dataclasses.replace(nbrs, gravity=neighbours.update(g, all_pos, g.ref_h, axis_name))


def _nfw(config: Config, params: Params, x, dtype):
    """The static NFW halo's acceleration and potential at x (M200, c are Params)."""
    dx = x - jnp.asarray(config.nfw.centre, x.dtype)
    args = (params.nfw_m200, params.nfw_concentration, config.nfw.rho_crit, config.nfw.G)
    return gravity.nfw_acceleration(dx, *args).astype(dtype), gravity.nfw_potential(dx, *args).astype(dtype)


def dm_external(config: Config, params: Params, dm_pos, dm_acc, dm_mass=None):
    """The dark matter's acceleration ``dm_acc`` plus the NFW halo and the constant field: (acceleration, NFW
    potential or None).  With ``dm_mass``, slots of mass 0 (free star slots) get none: they stay at rest."""
    phi = None
    if config.nfw is not None:
        g, phi = _nfw(config, params, dm_pos, dm_acc.dtype)
        dm_acc = dm_acc + g
    if config.constant_gravity:   # (the gas gets it in hydro.forces)
        dm_acc = dm_acc + jnp.asarray(params.gravity, dm_acc.dtype)[:config.dimension]
    if dm_mass is not None and config.star_formation.on:
        dm_acc = jnp.where((dm_mass > 0)[:, None], dm_acc, 0.0)
    return dm_acc, phi


def gravity_softening(config: Config) -> float:
    """The length of GADGET-2's gravitational time-step criterion: the PM softening or, unsoftened, the mesh
    cell (the scale below which the PM force is smoothed)."""
    return config.pm.softening or min(config.box) / config.pm.grid


def courant_dt(config: Config, h, vsig):
    """GADGET-2's Courant step 2 C h / v_sig (timestep.c: h the kernel support radius, v_sig the largest
    c_i + c_j - 3 w_ij over the particle's pairs, >= 2 c), i.e. C h / c for a gas at rest."""
    return 2.0 * config.hydro.courant * h / vsig


def _acceleration_dt(accel, length, accuracy):
    """sqrt(2 eta length / |a|) per particle, inf where a = 0 (with a NaN-free gradient there)."""
    a2 = jnp.sum(accel**2, axis=-1)
    moving = a2 > 0
    a = jnp.sqrt(jnp.where(moving, a2, 1.0))
    return jnp.where(moving, jnp.sqrt(2.0 * accuracy * length / a), jnp.inf)


def particle_timesteps(config: Config, state: State):
    """Each gas particle's own step criterion (N,): Courant 2 C h / v_sig and sqrt(2 eta h / |a|), with PM
    gravity also sqrt(2 eta eps / |a|), with physical viscosity also the viscous criteria of
    ``viscosity.timestep`` (SS06 eq. 27 and the diffusion bound).  The global step is their minimum over
    fluid particles; hierarchical steps (``timebins``) put each particle on the largest power-of-two
    fraction of the cycle below its own."""
    eta_acc = config.hydro.acceleration_accuracy
    # (a cosmological run: the physical criteria, with h and eps physical (a times the comoving ones) and the
    # peculiar acceleration dp/dt / a: sqrt(2 eta a h / (|dp/dt| / a)); vsig is already the physical one)
    a2 = 1.0 if config.cosmology is None else cosmology.scale_factor(config.cosmology, state.time) ** 2
    h = state.h if config.cosmology is None else state.h * jnp.sqrt(a2)
    dt_i = jnp.minimum(courant_dt(config, h, state.vsig), _acceleration_dt(state.accel, state.h * a2, eta_acc))
    if config.pm is not None:
        # GADGET-2's gravitational criterion sqrt(2 eta eps / |a|) (Springel 2005, sec. 4)
        dt_i = jnp.minimum(dt_i, _acceleration_dt(state.accel, gravity_softening(config) * a2, eta_acc))
    if config.viscosity.on:   # (a cosmological run: the physical density and h)
        rho_v = state.rho if config.cosmology is None else state.rho / jnp.sqrt(a2) ** 3
        dt_i = jnp.minimum(dt_i, viscosity.timestep(config.viscosity, state.entropy, state.entropy_rate_visc,
                                                    rho_v, h, state.eta, state.zeta,
                                                    walls.DIFFUSION_SCALE if config.boundaries.extrapolated
                                                    else 1.0))
    if config.cooling.on and config.cooling.timestep_factor > 0:
        dt_i = jnp.minimum(dt_i, cooling.timestep(config.cooling, state.entropy, state.entropy_rate_cool))
    if config.star_formation.on:   # (gas turned wholly into stars: no step of its own)
        dt_i = jnp.where(state.mass > 0, dt_i, jnp.inf)
    return dt_i


def apply_sources(config: Config, state: State, dt, active=None, time=None, next_half=None):
    """The source terms over the step just taken, after its last kick: star formation
    (``star_formation.form_stars``) for the gas above its threshold, radiative cooling (``apply_cooling``) for
    the rest.  ``active``: the active particles of a sub-step (``dt`` then their step lengths); ``time``: the
    step's end, if not ``state.time``; ``next_half``: hierarchical sub-steps, half the next step of each
    particle (``star_formation.form_stars``).  Returns (state, star overflow: the free star slots did not
    suffice, the chunk must be redone with more)."""
    comoving = config.cosmology is not None and (config.cooling.on or config.star_formation.on)
    if comoving:   # (a cosmological run: the source terms see the physical density; A is physical already)
        rho_c = state.rho
        a = cosmology.scale_factor(config.cosmology, state.time if time is None else time)
        state = state.replace(rho=rho_c / a**3)
        redshift = 1.0 / a - 1.0
    else:
        redshift = None
    if not config.star_formation.on:
        state = apply_cooling(config, state, dt, active, subset=active is not None, redshift=redshift)
        return (state.replace(rho=rho_c) if comoving else state), jnp.asarray(False)
    from . import star_formation

    sfp = star_formation.forming(config.star_formation, state, active)
    cools = ~sfp if active is None else active & ~sfp
    state = apply_cooling(config, state, dt, cools, subset=active is not None, redshift=redshift)
    state, overflow = star_formation.form_stars(config, state, dt, active, time, next_half)
    return (state.replace(rho=rho_c) if comoving else state), overflow


def apply_cooling(config: Config, state: State, dt, cools=None, subset: bool = False, redshift=None) -> State:
    """Radiative cooling over the step just taken (operator split after its last kick, at the density of the
    step's end; ``cooling.cool``): the fluid particles' entropies (those where ``cools``, if given: the
    active particles of a sub-step, ``dt`` then their step lengths), their mean cooling rate over the step
    (``entropy_rate_cool``, for the next time-step criterion) and the energy radiated added to
    ``radiated``.  The state as it is without cooling.  ``subset``: the update evaluated for the particles
    that cool alone (``subsets.on_subset``: a sub-step's active particles; global steps cool everyone).
    ``redshift``: a cosmological run's (``state.rho`` then the physical density, ``apply_sources``)."""
    if not config.cooling.on:
        return state
    gas = ~state.boundary if cools is None else cools & ~state.boundary
    dt = jnp.broadcast_to(jnp.asarray(dt, state.entropy.dtype), state.entropy.shape)
    gamma = config.hydro.gamma

    def cool(where, entropy, rho, dt):
        return cooling.cool_entropy(config.cooling, entropy, rho, dt, gamma, where, redshift)

    # (a sub-step's active particles alone: the implicit update costs ~1 us a particle, N-sized otherwise)
    entropy, du = subsets.on_subset(gas & (dt > 0), cool, (state.entropy, state.rho, dt),
                                    (state.entropy, jnp.zeros_like(state.entropy)),
                                    subsets.FRACTIONS if subset else ())
    stepped = gas & (dt > 0)
    rate = jnp.where(stepped, (entropy - state.entropy) / jnp.where(stepped, dt, 1.0), state.entropy_rate_cool)
    radiated = state.radiated + jnp.sum(state.mass * du).astype(state.radiated.dtype)
    return state.replace(entropy=entropy, entropy_rate_cool=rate, radiated=radiated)


def with_cooling_fields(config: Config, state: State) -> State:
    """``state`` with the cooling fields of a run's start (none without cooling): the explicit cooling rate
    dA/dt at its (rho, u) and nothing radiated yet (kept where the state already has them)."""
    if not config.cooling.on:
        return state.replace(entropy_rate_cool=None, radiated=None)
    if state.entropy_rate_cool is not None and state.radiated is not None:
        return state
    from .eos import u_from_entropy

    gamma = config.hydro.gamma
    rho = jax.lax.stop_gradient(state.rho)
    redshift = None
    if config.cosmology is not None:   # (the physical density, the clock's redshift)
        a = cosmology.scale_factor(config.cosmology, state.time)
        rho, redshift = rho / a**3, 1.0 / a - 1.0
    u = u_from_entropy(jax.lax.stop_gradient(state.entropy), rho, gamma)
    du = cooling.cooling_rate(config.cooling, rho, u, redshift=redshift)
    rate = jnp.where(state.boundary, 0.0, (gamma - 1.0) * du / rho ** (gamma - 1.0)).astype(state.entropy.dtype)
    return state.replace(entropy_rate_cool=rate, radiated=jnp.zeros((), state.entropy.dtype))


def _inside_mesh(config: Config, *positions):
    """True while every particle is inside an isolated PM mesh [0, L)^3 (outside it the zero-padded solve
    would alias it); always True otherwise."""
    if config.pm is None or config.pm.periodic:
        return jnp.asarray(True)
    box = jnp.asarray(config.box)
    ok = jnp.asarray(True)
    for x in positions:
        if x is not None:
            ok = ok & jnp.all((x >= 0) & (x < box.astype(x.dtype)))
    return ok


def with_evaluation(state: State, h, dens, frc) -> State:
    """``state`` with an evaluation (``evaluate``'s h, DensityResult and Forces) copied into its fields."""
    dm = {} if state.dm_pos is None else _dm_fields(frc)
    return state.replace(h=h, rho=dens.rho, omega=dens.omega, divv=dens.divv, curl=dens.curl, accel=frc.accel,
                         entropy_rate=frc.entropy_rate, vsig=frc.vsig, grad_v=dens.grad_v,
                         grad_correction=dens.grad_correction, eta=frc.eta,
                         zeta=frc.zeta, entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                         potential_ext=frc.potential_ext, **dm)


def _dm_fields(frc) -> dict:
    return dict(dm_accel=frc.dm_accel, dm_potential=frc.dm_potential, dm_potential_ext=frc.dm_potential_ext)


def _finite(config: Config, state: State, dt) -> jax.Array:
    """StepInfo.finite of the state after a step of ``dt``: positions, velocities, entropies finite, entropies
    >= 0, dt finite and > 0, every particle inside an isolated mesh."""
    finite = (jnp.all(jnp.isfinite(state.pos)) & jnp.all(jnp.isfinite(state.vel))
              & jnp.all(jnp.isfinite(state.entropy)) & jnp.all(state.entropy >= 0) & jnp.isfinite(dt)
              & (dt > 0) & _inside_mesh(config, state.pos, state.dm_pos))
    if state.dm_pos is not None:
        finite = finite & jnp.all(jnp.isfinite(state.dm_pos)) & jnp.all(jnp.isfinite(state.dm_vel))
    return finite


def _no_gas(config: Config, pos):
    """Empty density and force results for a run without gas particles."""
    dim, dt = config.dimension, pos.dtype
    z = jnp.zeros((0,), dt)
    visc = config.viscosity.on
    dens = density.DensityResult(rho=z, omega=z, residual=z, divv=z, curl=z,
                                 grad_v=jnp.zeros((0, dim, dim), dt) if visc else None,
                                 grad_correction=(jnp.zeros((0, dim, dim), dt)
                                                  if config.viscosity.gradient_mode == "corrected" else None))
    frc = hydro.Forces(accel=jnp.zeros((0, dim), dt), entropy_rate=z, vsig=z, wall_force=jnp.zeros((dim,), dt),
                       eta=z if visc else None, zeta=z if visc else None, entropy_rate_visc=z if visc else None)
    return dens, frc
