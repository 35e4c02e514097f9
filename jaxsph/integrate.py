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
from .pairwise import geometry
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
             axis_name=None):
    """Neighbours, smoothing lengths, density and forces at positions ``pos`` (velocities ``vel``).

    Returns (nbrs, h, DensityResult, Forces).  The list is rebuilt first if the guess h needs it, and again
    (with a second h solve) if the solved h does.  ``axis_name``: the member axis when vmapped over a batch of
    runs (``neighbours.member_cond``).
    """
    dim = config.dimension
    n_ngb = kernels.equivalent_neighbours(config.hydro.neighbours, dim)
    tol = h_tolerance(config)
    maxit = config.hydro.h_max_iterations

    def solve(nb, h0):
        geom = geometry(nb, pos)
        return geom, density.solve_h(geom, mass, h0, dim, n_ngb, tol, maxit)

    # the pair list is integer data: its search gets no tangents (stop_gradient is the identity forward), so
    # reverse mode stores no residuals of the cell search at every step (the list's ref_pos / ref_h floats
    # would otherwise carry tangents through the rebuild's lax.cond)
    sg = jax.lax.stop_gradient
    nbrs = neighbours.update(nbrs, sg(pos), sg(h_guess), axis_name)
    geom, h = solve(nbrs, h_guess)

    def redo(args):
        nb, _, hh = args
        nb = neighbours.rebuild(nb, sg(pos), sg(hh))
        g, hh = solve(nb, hh)
        return nb, g, hh

    nbrs, geom, h = neighbours.member_cond(neighbours.needs_rebuild(nbrs, pos, h), redo, lambda a: a,
                                           (nbrs, geom, h), axis_name)
    dens = density.density_pass(geom, h, mass, vel, dim, n_ngb, velocity_gradient=config.viscosity.on)
    frc = hydro.forces(config, geom, vel, mass, entropy, h, dens, params, boundary)
    if config.pm is not None:   # PM self-gravity: every particle sources it, boundary particles feel none
        g, phi = gravity.pm_gravity(pos, mass, config.box, config.pm)
        frc = dataclasses.replace(frc, accel=frc.accel + jnp.where(boundary[:, None], 0.0, g).astype(frc.accel.dtype),
                                  potential=phi.astype(frc.accel.dtype))
    if config.nfw is not None:   # static NFW halo (M200, c are Params): fluid particles only
        dx = pos - jnp.asarray(config.nfw.centre, pos.dtype)
        g = gravity.nfw_acceleration(dx, params.nfw_m200, params.nfw_concentration, config.nfw.rho_crit,
                                     config.nfw.G)
        phi = gravity.nfw_potential(dx, params.nfw_m200, params.nfw_concentration, config.nfw.rho_crit,
                                    config.nfw.G)
        frc = dataclasses.replace(frc, accel=frc.accel + jnp.where(boundary[:, None], 0.0, g).astype(frc.accel.dtype),
                                  potential_ext=phi.astype(frc.accel.dtype))
    return nbrs, h, dens, frc


# compiled once per (config, shapes): initial states of equal-sized problems share it
_evaluate_jit = jax.jit(evaluate, static_argnums=0)


def timestep(config: Config, state: State, t_stop):
    """Global step: Courant C h / v_sig and sqrt(2 eta h / |a|) over fluid particles, with physical viscosity
    also the viscous criteria of ``viscosity.timestep`` (SS06 eq. 27 and the diffusion bound), capped at
    t_stop - t."""
    fluid = ~state.boundary
    dt_cfl = config.hydro.courant * state.h / state.vsig
    a2 = jnp.sum(state.accel**2, axis=-1)
    moving = a2 > 0
    a = jnp.sqrt(jnp.where(moving, a2, 1.0))  # NaN-free gradient where a = 0
    dt_acc = jnp.where(moving, jnp.sqrt(2.0 * config.hydro.acceleration_accuracy * state.h / a), jnp.inf)
    dt_i = jnp.minimum(dt_cfl, dt_acc)
    if config.pm is not None:
        # GADGET-2's gravitational criterion sqrt(2 eta eps / |a|) (Springel 2005, sec. 4), eps the softening
        # or, unsoftened, the mesh cell (the length below which the PM force is smoothed)
        eps = config.pm.softening or min(config.box) / config.pm.grid
        dt_i = jnp.minimum(dt_i, jnp.where(moving, jnp.sqrt(2.0 * config.hydro.acceleration_accuracy * eps / a),
                                           jnp.inf))
    if config.viscosity.on:
        dt_i = jnp.minimum(dt_i, viscosity.timestep(config.viscosity, state.entropy, state.entropy_rate_visc,
                                                    state.rho, state.h, state.eta, state.zeta))
    dt = jnp.min(jnp.where(fluid, dt_i, jnp.inf))
    return jnp.minimum(dt, t_stop - state.time)


def make_step(config: Config, axis_name=None):
    """The jit-able step function for ``config`` (see module docstring); ``axis_name`` names the member axis
    when the step is vmapped over a batch of runs (``simulate.run_batch``)."""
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
        nbrs, h, dens, frc = evaluate(config, nbrs, pos, vel_pred, state.mass, ent_pred, h_pred,
                                      state.boundary, params, axis_name)
        vel = vel_half + frc.accel * half
        entropy = ent_half + frc.entropy_rate * half
        landed = dt >= t_stop - state.time
        time = jnp.where(landed, t_stop, state.time + dt).astype(state.time.dtype)
        new = state.replace(pos=pos, vel=vel, entropy=entropy, h=h, rho=dens.rho, omega=dens.omega,
                            divv=dens.divv, curl=dens.curl, accel=frc.accel, entropy_rate=frc.entropy_rate,
                            vsig=frc.vsig, time=time, dt=dt.astype(state.dt.dtype), step=state.step + 1,
                            grad_v=dens.grad_v, eta=frc.eta, zeta=frc.zeta,
                            entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                            potential_ext=frc.potential_ext)
        finite = (jnp.all(jnp.isfinite(pos)) & jnp.all(jnp.isfinite(vel)) & jnp.all(jnp.isfinite(entropy))
                  & jnp.all(entropy >= 0) & jnp.isfinite(dt) & (dt > 0))
        info = StepInfo(dt=dt, rebuilt=nbrs.rebuilds > rebuilds, invalid=nbrs.invalid,
                        h_converged=jnp.all(jnp.abs(dens.residual) < 10 * h_tolerance(config)),
                        finite=finite)
        return new, nbrs, info

    return step


def refresh(config: Config, state: State, nbrs: Neighbours, params: Params):
    """``state`` with h, density, gradients and forces re-evaluated at ``params`` (jit-able, differentiable):
    the accelerations of an initial state depend on the parameters it was built with, so a run at other
    parameters must start from refreshed ones.  Returns (state, nbrs)."""
    nbrs, h, dens, frc = evaluate(config, nbrs, state.pos, state.vel, state.mass, state.entropy, state.h,
                                  state.boundary, params)
    state = state.replace(h=h, rho=dens.rho, omega=dens.omega, divv=dens.divv, curl=dens.curl, accel=frc.accel,
                          entropy_rate=frc.entropy_rate, vsig=frc.vsig, grad_v=dens.grad_v, eta=frc.eta,
                          zeta=frc.zeta, entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                            potential_ext=frc.potential_ext)
    return state, nbrs


def initial_state(config: Config, params: Params, pos, mass, u, vel=None, h=None, boundary=None, ids=None,
                  entropy=None, max_reallocations: int = 8):
    """Build the initial (State, Neighbours) on the host: allocate neighbours, solve h and rho, convert u to
    A = (gamma-1) u / rho^(gamma-1) after this first density estimate (or take ``entropy`` as given), and
    evaluate the forces for the first kick.  Inputs are numpy-like arrays in code units; ``h`` is a first
    guess (default: from the mean density)."""
    dtype = config.dtype
    dim = config.dimension
    pos = jnp.asarray(pos, dtype).reshape(-1, dim)
    n = pos.shape[0]
    mass = jnp.broadcast_to(jnp.asarray(mass, dtype), (n,))
    vel = jnp.zeros_like(pos) if vel is None else jnp.asarray(vel, dtype).reshape(n, dim)
    boundary = jnp.zeros(n, bool) if boundary is None else jnp.asarray(boundary, bool)
    ids = jnp.arange(n, dtype=jnp.int32) if ids is None else jnp.asarray(ids)
    n_ngb = kernels.equivalent_neighbours(config.hydro.neighbours, dim)
    if h is None:
        volume = float(jnp.prod(jnp.asarray(config.box)))
        rho_mean = float(jnp.sum(mass)) / volume
        h = (n_ngb * mass / (kernels.UNIT_BALL_VOLUME[dim] * rho_mean)) ** (1.0 / dim)
    h = jnp.broadcast_to(jnp.asarray(h, dtype), (n,))
    params = params.astype(dtype)
    a_dummy = jnp.ones(n, dtype)  # entropy does not enter the density; forces recomputed below

    nbrs = neighbours.allocate(config.box, config.periodic, pos, h, skin=config.hydro.neighbour_skin,
                               capacity_factor=config.hydro.capacity_factor,
                               backend=config.hydro.neighbour_backend.value)
    def eval_fn(nb, hh, ent):
        return _evaluate_jit(config, nb, pos, vel, mass, ent, hh, boundary, params)

    for _ in range(max_reallocations):
        nb2, h2, dens, _ = eval_fn(nbrs, h, a_dummy)
        if not bool(nb2.invalid) and not bool(neighbours.needs_rebuild(nb2, pos, h2)):
            break
        h = h2
        nbrs = neighbours.allocate(config.box, config.periodic, pos, h2, skin=config.hydro.neighbour_skin,
                                   capacity_factor=config.hydro.capacity_factor,
                                   backend=config.hydro.neighbour_backend.value,
                                   min_capacity=int(nb2.n_pairs * config.hydro.capacity_factor),
                                   cutoff=nbrs.cutoff * (1.25 if bool(nb2.cutoff_exceeded) else 1.0))
    else:
        raise RuntimeError("could not build a valid neighbour list for the initial conditions")
    nbrs, h = nb2, h2
    if entropy is None:
        u = jnp.broadcast_to(jnp.asarray(u, dtype), (n,))
        entropy = eos.entropy_from_u(u, dens.rho, config.hydro.gamma)
    entropy = jnp.broadcast_to(jnp.asarray(entropy, dtype), (n,))
    nbrs, h, dens, frc = eval_fn(nbrs, h, entropy)
    zero = jnp.zeros((), dtype)
    state = State(pos=pos, vel=vel, mass=mass, entropy=entropy, h=h, rho=dens.rho, omega=dens.omega,
                  divv=dens.divv, curl=dens.curl, accel=frc.accel, entropy_rate=frc.entropy_rate,
                  vsig=frc.vsig, boundary=boundary, ids=ids, time=zero, dt=zero,
                  step=jnp.zeros((), jnp.int32), grad_v=dens.grad_v, eta=frc.eta, zeta=frc.zeta,
                  entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                            potential_ext=frc.potential_ext)
    return state, nbrs
