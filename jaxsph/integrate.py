"""Kick-drift-kick leapfrog with a global adaptive time step (Springel 2005 sec. 4).

``make_step(config)`` returns the pure, jit-able ``step(state, nbrs, params, t_stop) -> (state, nbrs, info)``:

1. dt = min(C h_i / v_sig,i ; sqrt(2 eta h_i / |a_i|) ; t_stop - t) over fluid particles (Courant condition on
   the Monaghan signal velocity as in GADGET-2, and the acceleration criterion with h in place of the
   softening), so a step lands exactly on ``t_stop`` (an output time);
2. half kick of v and A with the old rates, drift of x (and a prediction of h from div v), prediction of v and A
   at the end of the step for the velocity-dependent terms;
3. neighbour update (rebuild only when needed), h solve, density pass, force pass;
4. second half kick.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import density, eos, gravity, hydro, kernels, neighbours, viscosity
from .neighbours import Neighbours
from .pairwise import attach, interacting
from .state import Config, Params, State


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class StepInfo:
    """Per-step diagnostics: dt taken, whether the neighbour list was rebuilt, whether the list is invalid
    (overflow / cutoff exceeded: the chunk must be redone), h solve converged, state finite."""

    dt: jax.Array
    rebuilt: jax.Array
    invalid: jax.Array
    h_converged: jax.Array
    finite: jax.Array


def h_tolerance(config: Config) -> float:
    return max(config.hydro.h_tolerance, 100.0 * float(jnp.finfo(config.dtype).eps))


def evaluate(config: Config, nbrs: Neighbours, pos, vel, mass, entropy, h_guess, boundary, params: Params,
             axis_name=None, dm_pos=None, dm_mass=None, remat: bool = True):
    """Neighbours, smoothing lengths, density and forces at positions ``pos`` (velocities ``vel``).

    Returns (nbrs, h, DensityResult, Forces).  The list is rebuilt first if the guess h needs it, and again
    (with a second h solve) if the solved h does.  ``axis_name``: the member axis when vmapped over a batch of
    runs (``neighbours.member_cond``).  ``dm_pos``, ``dm_mass``: dark-matter particles, which source and feel
    gravity only (their accelerations and potentials are the Forces' dm_* fields).  With no gas particles
    (N = 0, a static shape) the SPH part is skipped.  ``remat``: rematerialise the pair passes in reverse mode
    (``_hydro``; no effect on a forward run).
    """
    if pos.shape[0] == 0:
        dens, frc = _no_gas(config, pos)
        h = jnp.zeros((0,), pos.dtype)
    else:
        nbrs, h, dens, frc = _hydro(config, nbrs, pos, vel, mass, entropy, h_guess, boundary, params, axis_name,
                                    remat)
    return nbrs, h, dens, _gravity(config, params, frc, pos, mass, boundary, dm_pos, dm_mass)


def _hydro(config: Config, nbrs: Neighbours, pos, vel, mass, entropy, h_guess, boundary, params: Params,
           axis_name, remat: bool = True):
    dim = config.dimension
    n_ngb = kernels.equivalent_neighbours(config.hydro.neighbours, dim)
    tol = h_tolerance(config)
    maxit = config.hydro.h_max_iterations

    # the pair list is integer data: its search gets no tangents (stop_gradient is the identity forward), so
    # reverse mode stores no residuals of the cell search at every step (the list's ref_pos / ref_h floats
    # would otherwise carry tangents through the rebuild's lax.cond)
    sg = jax.lax.stop_gradient
    h_guess = sg(h_guess)
    # (the named scopes label the step's parts in XLA profiles, e.g. a jax.profiler trace of a run's chunk)
    with jax.named_scope("neighbour_update"):
        nbrs = neighbours.update(nbrs, sg(pos), h_guess, axis_name)
    # the geometry is built without tangents (in the rebuild branch too) and its derivative in pos attached
    # after the branch (pairwise.attach): reverse mode keeps none of the branch's intermediates.  The passes
    # run on the listed pairs that interact at h_guess (+ a margin; see neighbours, "The pairs of a step")
    with jax.named_scope("interacting_pairs"):
        geom, count = interacting(nbrs, sg(pos), h_guess)
    # h is solved by plain Newton iterations first; if the solved h needs a new list, the list is rebuilt at
    # it (if h outgrew the margin, the interacting pairs are taken again at it) and h solved again on the
    # new pairs.  Only then is the differentiable solve formed, once, on the final pairs (it returns the
    # Newton root as it is unless the pairs changed): with the solve inside the rebuild's branch, reverse
    # mode would store that branch's residuals at every step
    def newton(g, h0):   # -> (h, (rho, d rho / d h) at h): the density pass does not sum them again
        with jax.named_scope("h_solve"):
            return density.newton_h(g, sg(mass), h0, dim, n_ngb, tol, maxit, with_sums=True)

    h1, sums = newton(geom, h_guess)
    stale = neighbours.needs_rebuild(nbrs, sg(pos), h1)
    again = stale
    if nbrs.active_capacity:
        again = again | jnp.any(h1 > (1.0 + neighbours.ACTIVE_MARGIN) * h_guess)

    def redo(args):
        nb = neighbours.member_cond(stale, lambda a: neighbours.rebuild(a, sg(pos), h1), lambda a: a,
                                    args[0], axis_name)
        return (nb, *interacting(nb, sg(pos), h1))

    with jax.named_scope("neighbour_redo"):
        nbrs, geom, count = neighbours.member_cond(again, redo, lambda a: a, (nbrs, geom, count), axis_name)
    if nbrs.active_capacity:   # (more interacting pairs than slots: the list is invalid, the chunk redone)
        nbrs = dataclasses.replace(nbrs, n_active=jnp.maximum(nbrs.n_active, count),
                                   overflow=nbrs.overflow | (count > nbrs.active_capacity))

    h1, sums = neighbours.member_cond(again, lambda a: newton(geom, a[0]), lambda a: a, (h1, sums), axis_name)
    geom = attach(geom, pos)
    # the differentiable solve returns the root found as it is (iterate: identity) with its implicit derivative
    h = density.solve_h(geom, mass, h1, dim, n_ngb, tol, maxit, iterate=lambda h0: h0, remat=remat)
    # with ``remat`` the pair passes are rematerialised in reverse mode: it keeps their per-particle inputs
    # and the geometry, not the ~100 pair-sized intermediates of each (recomputed in the backward pass; a
    # caller that differentiates one step at a time, as adjoint="recursive" does, turns it off)
    with jax.named_scope("density_pass"):
        dens = (_density_pass if remat else density.density_pass)(geom, h, mass, vel, dim, n_ngb,
                                                                  config.viscosity.on, sums)
    with jax.named_scope("force_pass"):
        frc = (_forces if remat else hydro.forces)(config, geom, vel, mass, entropy, h, dens, params, boundary)
    return nbrs, h, dens, frc


_density_pass = jax.checkpoint(density.density_pass, static_argnums=(4, 5, 6), prevent_cse=False)
_forces = jax.checkpoint(hydro.forces, static_argnums=(0,), prevent_cse=False)


def _no_gas(config: Config, pos):
    """Empty density and force results for a run without gas particles."""
    dim, dt = config.dimension, pos.dtype
    z = jnp.zeros((0,), dt)
    visc = config.viscosity.on
    dens = density.DensityResult(rho=z, omega=z, residual=z, divv=z, curl=z,
                                 grad_v=jnp.zeros((0, dim, dim), dt) if visc else None)
    frc = hydro.Forces(accel=jnp.zeros((0, dim), dt), entropy_rate=z, vsig=z, wall_force=jnp.zeros((dim,), dt),
                       eta=z if visc else None, zeta=z if visc else None, entropy_rate_visc=z if visc else None)
    return dens, frc


def _gravity(config: Config, params: Params, frc, pos, mass, boundary, dm_pos, dm_mass):
    """Add PM self-gravity and the external NFW field to the gas forces (fluid particles only: boundary
    particles source gravity but feel none) and give the dark matter its gravity (PM, NFW and the constant
    field)."""
    n, dim = pos.shape[0], config.dimension
    dtype = frc.accel.dtype
    has_dm = dm_pos is not None
    if has_dm and config.pm is None:
        raise ValueError("dark-matter particles need PM gravity (gravity.pm): it is their only force and its "
                         "softening sets their time step")
    fluid = ~boundary[:, None]
    upd = {}
    acc = frc.accel
    dm_acc = jnp.zeros_like(dm_pos) if has_dm else None
    if config.pm is not None:   # PM self-gravity: every particle sources it
        all_pos = jnp.concatenate([pos, dm_pos]) if has_dm else pos
        all_mass = jnp.concatenate([mass, dm_mass]) if has_dm else mass
        g, phi = gravity.pm_gravity(all_pos, all_mass, config.box, config.pm)
        g, phi = g.astype(dtype), phi.astype(dtype)
        acc = acc + jnp.where(fluid, g[:n], 0.0)
        upd["potential"] = phi[:n]
        if has_dm:
            dm_acc = dm_acc + g[n:]
            upd["dm_potential"] = phi[n:]
    if config.nfw is not None:   # static NFW halo (M200, c are Params)
        def nfw(x):
            dx = x - jnp.asarray(config.nfw.centre, x.dtype)
            args = (params.nfw_m200, params.nfw_concentration, config.nfw.rho_crit, config.nfw.G)
            return (gravity.nfw_acceleration(dx, *args).astype(dtype),
                    gravity.nfw_potential(dx, *args).astype(dtype))

        g, phi = nfw(pos)
        acc = acc + jnp.where(fluid, g, 0.0)
        upd["potential_ext"] = phi
        if has_dm:
            g, phi = nfw(dm_pos)
            dm_acc = dm_acc + g
            upd["dm_potential_ext"] = phi
    if has_dm:
        if config.constant_gravity:   # (the gas gets it in hydro.forces)
            dm_acc = dm_acc + jnp.asarray(params.gravity, dtype)[:dim]
        upd["dm_accel"] = dm_acc
    return dataclasses.replace(frc, accel=acc, **upd)


# compiled once per (config, shapes): initial states of equal-sized problems share it
_evaluate_jit = jax.jit(evaluate, static_argnums=0)


def gravity_softening(config: Config) -> float:
    """The length of GADGET-2's gravitational time-step criterion: the PM softening or, unsoftened, the mesh
    cell (the scale below which the PM force is smoothed)."""
    return config.pm.softening or min(config.box) / config.pm.grid


def _acceleration_dt(accel, length, accuracy):
    """sqrt(2 eta length / |a|) per particle, inf where a = 0 (with a NaN-free gradient there)."""
    a2 = jnp.sum(accel**2, axis=-1)
    moving = a2 > 0
    a = jnp.sqrt(jnp.where(moving, a2, 1.0))
    return jnp.where(moving, jnp.sqrt(2.0 * accuracy * length / a), jnp.inf)


def timestep(config: Config, state: State, t_stop):
    """Global step: Courant C h / v_sig and sqrt(2 eta h / |a|) over fluid particles, with PM gravity also
    sqrt(2 eta eps / |a|) over fluid and dark-matter particles, with physical viscosity also the viscous
    criteria of ``viscosity.timestep`` (SS06 eq. 27 and the diffusion bound), capped at t_stop - t."""
    fluid = ~state.boundary
    eta_acc = config.hydro.acceleration_accuracy
    dt_i = jnp.minimum(config.hydro.courant * state.h / state.vsig, _acceleration_dt(state.accel, state.h, eta_acc))
    if config.pm is not None:
        # GADGET-2's gravitational criterion sqrt(2 eta eps / |a|) (Springel 2005, sec. 4)
        dt_i = jnp.minimum(dt_i, _acceleration_dt(state.accel, gravity_softening(config), eta_acc))
    if config.viscosity.on:
        dt_i = jnp.minimum(dt_i, viscosity.timestep(config.viscosity, state.entropy, state.entropy_rate_visc,
                                                    state.rho, state.h, state.eta, state.zeta))
    dt = jnp.min(jnp.where(fluid, dt_i, jnp.inf), initial=jnp.inf)
    if state.dm_pos is not None:
        dt = jnp.minimum(dt, jnp.min(_acceleration_dt(state.dm_accel, gravity_softening(config), eta_acc),
                                     initial=jnp.inf))
    return jnp.minimum(dt, t_stop - state.time)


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


def make_step(config: Config, axis_name=None, remat: bool = True):
    """The jit-able step function for ``config`` (see module docstring); ``axis_name`` names the member axis
    when the step is vmapped over a batch of runs (``simulate.run_batch``); ``remat``: what reverse mode keeps
    of a step, its inputs (True: ~4 MB per 73k pairs) or its pair intermediates (False: ~17x more, no
    recomputation; ``evaluate``)."""
    dim = config.dimension

    def step(state: State, nbrs: Neighbours, params: Params, t_stop=jnp.inf):
        dt = timestep(config, state, t_stop)
        half = 0.5 * dt
        vel_half = state.vel + state.accel * half
        ent_half = state.entropy + state.entropy_rate * half
        pos = nbrs.shift(state.pos, vel_half * dt)
        vel_pred = vel_half + state.accel * half
        ent_pred = ent_half + state.entropy_rate * half
        h_pred = state.h * jnp.exp(jnp.clip(state.divv * dt / dim, -0.5, 0.5))
        rebuilds = nbrs.rebuilds
        dm = {}
        if state.dm_pos is not None:   # collisionless: the same kick-drift-kick with gravity alone
            dm_vel_half = state.dm_vel + state.dm_accel * half
            dm["dm_pos"] = neighbours.make_space(config.box, config.periodic)[1](state.dm_pos, dm_vel_half * dt)
        nbrs, h, dens, frc = evaluate(config, nbrs, pos, vel_pred, state.mass, ent_pred, h_pred,
                                      state.boundary, params, axis_name, dm.get("dm_pos"), state.dm_mass, remat)
        if state.dm_pos is not None:
            dm.update(dm_vel=dm_vel_half + frc.dm_accel * half, dm_accel=frc.dm_accel,
                      dm_potential=frc.dm_potential, dm_potential_ext=frc.dm_potential_ext)
        vel = vel_half + frc.accel * half
        entropy = ent_half + frc.entropy_rate * half
        landed = dt >= t_stop - state.time
        time = jnp.where(landed, t_stop, state.time + dt).astype(state.time.dtype)
        new = state.replace(pos=pos, vel=vel, entropy=entropy, h=h, rho=dens.rho, omega=dens.omega,
                            divv=dens.divv, curl=dens.curl, accel=frc.accel, entropy_rate=frc.entropy_rate,
                            vsig=frc.vsig, time=time, dt=dt.astype(state.dt.dtype), step=state.step + 1,
                            grad_v=dens.grad_v, eta=frc.eta, zeta=frc.zeta,
                            entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                            potential_ext=frc.potential_ext, **dm)
        finite = (jnp.all(jnp.isfinite(pos)) & jnp.all(jnp.isfinite(vel)) & jnp.all(jnp.isfinite(entropy))
                  & jnp.all(entropy >= 0) & jnp.isfinite(dt) & (dt > 0) & _inside_mesh(config, pos, dm.get("dm_pos")))
        if state.dm_pos is not None:
            finite = finite & jnp.all(jnp.isfinite(dm["dm_pos"])) & jnp.all(jnp.isfinite(dm["dm_vel"]))
        info = StepInfo(dt=dt, rebuilt=nbrs.rebuilds > rebuilds, invalid=nbrs.invalid,
                        h_converged=jnp.all(jnp.abs(dens.residual) < 10 * h_tolerance(config)),
                        finite=finite)
        return new, nbrs, info

    return step


def _dm_fields(frc) -> dict:
    return dict(dm_accel=frc.dm_accel, dm_potential=frc.dm_potential, dm_potential_ext=frc.dm_potential_ext)


def refresh(config: Config, state: State, nbrs: Neighbours, params: Params):
    """``state`` with h, density, gradients and forces re-evaluated at ``params`` (jit-able, differentiable):
    the accelerations of an initial state depend on the parameters it was built with, so a run at other
    parameters must start from refreshed ones.  Returns (state, nbrs)."""
    nbrs, h, dens, frc = evaluate(config, nbrs, state.pos, state.vel, state.mass, state.entropy, state.h,
                                  state.boundary, params, None, state.dm_pos, state.dm_mass)
    state = state.replace(h=h, rho=dens.rho, omega=dens.omega, divv=dens.divv, curl=dens.curl, accel=frc.accel,
                          entropy_rate=frc.entropy_rate, vsig=frc.vsig, grad_v=dens.grad_v, eta=frc.eta,
                          zeta=frc.zeta, entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                          potential_ext=frc.potential_ext,
                          **(_dm_fields(frc) if state.dm_pos is not None else {}))
    return state, nbrs


def initial_state(config: Config, params: Params, pos, mass, u, vel=None, h=None, boundary=None, ids=None,
                  entropy=None, max_reallocations: int = 8, dm=None):
    """Build the initial (State, Neighbours) on the host: allocate neighbours, solve h and rho, convert u to
    A = (gamma-1) u / rho^(gamma-1) after this first density estimate (or take ``entropy`` as given), and
    evaluate the forces for the first kick.  Inputs are numpy-like arrays in code units; ``h`` is a first
    guess (default: from the mean density).  ``dm``: dark matter as a dict with pos (M, D), mass (M,) and
    optionally vel and ids (default: following the gas IDs); gas may then be absent (N = 0)."""
    dtype = config.dtype
    dim = config.dimension
    pos = jnp.asarray(pos, dtype).reshape(-1, dim)
    n = pos.shape[0]
    mass = jnp.broadcast_to(jnp.asarray(mass, dtype), (n,))
    vel = jnp.zeros_like(pos) if vel is None else jnp.asarray(vel, dtype).reshape(n, dim)
    boundary = jnp.zeros(n, bool) if boundary is None else jnp.asarray(boundary, bool)
    ids = jnp.arange(n, dtype=jnp.int32) if ids is None else jnp.asarray(ids)
    params = params.astype(dtype)
    dm_state = {}
    if dm is not None:
        dm_pos = jnp.asarray(dm["pos"], dtype).reshape(-1, dim)
        m = dm_pos.shape[0]
        first = int(jnp.max(ids)) + 1 if n else 0
        dm_ids = dm.get("ids")
        dm_state = dict(
            dm_pos=dm_pos, dm_mass=jnp.broadcast_to(jnp.asarray(dm["mass"], dtype), (m,)),
            dm_vel=(jnp.zeros_like(dm_pos) if dm.get("vel") is None else jnp.asarray(dm["vel"], dtype).reshape(m, dim)),
            dm_ids=(jnp.arange(first, first + m, dtype=ids.dtype) if dm_ids is None else jnp.asarray(dm_ids)))
        if config.pm is None:
            raise ValueError("dark-matter particles need PM gravity (gravity.pm): it is their only force and its "
                             "softening sets their time step")
    elif n == 0:
        raise ValueError("no particles: the initial conditions hold neither gas nor dark matter")
    dmp, dmm = dm_state.get("dm_pos"), dm_state.get("dm_mass")

    def eval_fn(nb, hh, ent):
        return _evaluate_jit(config, nb, pos, vel, mass, ent, hh, boundary, params, None, dmp, dmm)

    if n == 0:   # dark matter only: no pair list, no SPH
        nbrs = neighbours.empty(config.box, config.periodic, dim, dtype)
        h = jnp.zeros((0,), dtype)
        entropy = jnp.zeros((0,), dtype)
    else:
        nbrs, h, dens = _initial_neighbours(config, pos, mass, h, eval_fn, max_reallocations)
        if entropy is None:
            u = jnp.broadcast_to(jnp.asarray(u, dtype), (n,))
            entropy = eos.entropy_from_u(u, dens.rho, config.hydro.gamma)
        entropy = jnp.broadcast_to(jnp.asarray(entropy, dtype), (n,))
    nbrs, h, dens, frc = eval_fn(nbrs, h, entropy)
    zero = jnp.zeros((), dtype)
    if dm_state:
        dm_state.update(_dm_fields(frc))
    state = State(pos=pos, vel=vel, mass=mass, entropy=entropy, h=h, rho=dens.rho, omega=dens.omega,
                  divv=dens.divv, curl=dens.curl, accel=frc.accel, entropy_rate=frc.entropy_rate,
                  vsig=frc.vsig, boundary=boundary, ids=ids, time=zero, dt=zero,
                  step=jnp.zeros((), jnp.int32), grad_v=dens.grad_v, eta=frc.eta, zeta=frc.zeta,
                  entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                  potential_ext=frc.potential_ext, **dm_state)
    return state, nbrs


def _initial_neighbours(config, pos, mass, h, eval_fn, max_reallocations):
    """A neighbour list valid for the solved smoothing lengths of the initial positions, those h and the
    density there."""
    dim, dtype, n = config.dimension, config.dtype, pos.shape[0]
    n_ngb = kernels.equivalent_neighbours(config.hydro.neighbours, dim)
    if h is None:
        volume = float(jnp.prod(jnp.asarray(config.box)))
        rho_mean = float(jnp.sum(mass)) / volume
        h = (n_ngb * mass / (kernels.UNIT_BALL_VOLUME[dim] * rho_mean)) ** (1.0 / dim)
    if config.hydro.neighbour_backend.value == "levels":   # (clustered ICs: start the list from solved h)
        h = density.host_smoothing_lengths(pos, mass, config.box, config.periodic, dim, n_ngb)
    h = jnp.broadcast_to(jnp.asarray(h, dtype), (n,))
    a_dummy = jnp.ones(n, dtype)  # entropy does not enter the density
    nbrs = neighbours.allocate(config.box, config.periodic, pos, h, skin=config.hydro.neighbour_skin,
                               capacity_factor=config.hydro.capacity_factor,
                               backend=config.hydro.neighbour_backend.value)
    for _ in range(max_reallocations):
        nb2, h2, dens, _ = eval_fn(nbrs, h, a_dummy)
        if not bool(nb2.invalid) and not bool(neighbours.needs_rebuild(nb2, pos, h2)):
            return nb2, h2, dens
        h = h2
        nbrs = neighbours.allocate(config.box, config.periodic, pos, h2, skin=config.hydro.neighbour_skin,
                                   capacity_factor=config.hydro.capacity_factor,
                                   backend=config.hydro.neighbour_backend.value,
                                   min_capacity=int(nb2.n_pairs * config.hydro.capacity_factor),
                                   min_active_capacity=int(nb2.n_active * config.hydro.capacity_factor),
                                   cutoff=nbrs.cutoff * (1.25 if bool(nb2.cutoff_exceeded) else 1.0))
    raise RuntimeError("could not build a valid neighbour list for the initial conditions")


def initial_state_from_ic(config: Config, params: Params, ic):
    """``initial_state`` of a ``problems.InitialConditions`` (gas and, when present, dark matter)."""
    dm = None
    if ic.dm_pos is not None:
        dm = dict(pos=ic.dm_pos, vel=ic.dm_vel, mass=ic.dm_mass, ids=ic.dm_ids)
    return initial_state(config, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h, boundary=ic.boundary,
                         ids=ic.ids, dm=dm)
