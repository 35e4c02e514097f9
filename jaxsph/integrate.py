"""Kick-drift-kick leapfrog with a global adaptive time step (Springel 2005 sec. 4).

``make_step(config)`` returns the pure, jit-able ``step(state, nbrs, params, t_stop) -> (state, nbrs, info)``,
written in the named pieces below (docs/architecture.md: where the next physics enters them):

1. ``timestep``: dt = min(2 C h_i / v_sig,i ; sqrt(2 eta h_i / |a_i|) ; t_stop - t) over fluid particles
   (GADGET-2's Courant condition on the Monaghan signal velocity, h the kernel support, so C h / c for gas at
   rest, and the acceleration criterion with h in place of the softening), so a step lands exactly on
   ``t_stop`` (an output time);
2. ``kick`` by dt/2 (v and A with the old rates), ``drift`` of x by dt, ``predict`` of v and A at the end of
   the step for the velocity-dependent terms (and of h from div v);
3. ``evaluate`` there: neighbour update (rebuild only when needed), h solve, density pass, force pass, gravity;
   ``with_evaluation`` copies its fields into the State;
4. the second ``kick`` by dt/2 with the new rates, ``advance_clock``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import cosmology, density, hydro, kernels, neighbours, stepping, walls
from .neighbours import Neighbours
from .pairwise import attach, interacting
from .state import Config, Params, State, TimeStepping
from .stepping import (  # noqa: F401  (the step's shared pieces, also reached as integrate.<name>)
    StepInfo,
    _acceleration_dt,
    _dm_fields,
    _finite,
    _gravity,
    _inside_mesh,
    _no_gas,
    courant_dt,
    gravity_softening,
    h_tolerance,
    particle_timesteps,
    update_gravity_pairs,
    with_evaluation,
)


def evaluate(config: Config, nbrs: Neighbours, pos, vel, mass, entropy, h_guess, boundary, params: Params,
             axis_name=None, dm_pos=None, dm_mass=None, remat: bool = True, time=None, exchange=None):
    """Neighbours, smoothing lengths, density and forces at positions ``pos`` (velocities ``vel``).

    Returns (nbrs, h, DensityResult, Forces).  The list is rebuilt first if the guess h needs it, and again
    (with a second h solve) if the solved h does.  ``axis_name``: the member axis when vmapped over a batch of
    runs (``neighbours.member_cond``).  ``dm_pos``, ``dm_mass``: dark-matter particles, which source and feel
    gravity only (their accelerations and potentials are the Forces' dm_* fields).  With no gas particles
    (N = 0, a static shape) the SPH part is skipped.  ``remat``: rematerialise the pair passes in reverse mode
    (``_hydro``; no effect on a forward run).  ``time``: the cosmic time of the evaluation, needed (and only
    used) in a cosmological run, whose ``vel`` are canonical momenta p = a^2 dx/dt: the accelerations returned
    are then dp/dt and the entropy rates physical (``cosmology``: the SPH passes see the peculiar velocities
    and the Hubble flow in the units of the comoving sound speed).  ``exchange``: a domain of a run over
    several devices (``jaxsph.domains.Exchange``): its ghosts take their owners' solved h, extrapolated wall
    fields and density-pass fields before the passes that read them, and its decisions to repeat the h solve
    are taken by all domains together.
    """
    cos = config.cosmology
    if cos is not None:
        if time is None:
            raise ValueError("a cosmological evaluation needs its time (evaluate(..., time=t))")
        a = cosmology.scale_factor(cos, jnp.asarray(time, pos.dtype))
        vel, frame = cosmology.sph_velocities(cos, a, vel, config.hydro.gamma)
    else:
        frame = None
    if pos.shape[0] == 0:
        dens, frc = _no_gas(config, pos)
        h = jnp.zeros((0,), pos.dtype)
    else:
        nbrs, h, dens, frc = _hydro(config, nbrs, pos, vel, mass, entropy, h_guess, boundary, params, axis_name,
                                    remat, frame, exchange)
    nbrs = update_gravity_pairs(config, nbrs, pos, dm_pos, axis_name)
    if cos is None:
        return nbrs, h, dens, _gravity(config, params, frc, pos, mass, boundary, dm_pos, dm_mass,
                                       pairs=nbrs.gravity)
    # to the canonical equations of motion: dp/dt = a^-3(gamma-1) (SPH) + g_c / a (cosmology module docstring)
    accel, rate, divv, curl, vsig = cosmology.to_canonical(a, config.hydro.gamma, frc.accel, frc.entropy_rate,
                                                           dens.divv, dens.curl, frc.vsig)
    dens = dataclasses.replace(dens, divv=divv, curl=curl)
    frc = _gravity(config, params, dataclasses.replace(frc, accel=accel * a, entropy_rate=rate, vsig=vsig), pos,
                   mass, boundary, dm_pos, dm_mass, pairs=nbrs.gravity)
    return nbrs, h, dens, dataclasses.replace(
        frc, accel=frc.accel / a, dm_accel=None if frc.dm_accel is None else frc.dm_accel / a)


def _hydro(config: Config, nbrs: Neighbours, pos, vel, mass, entropy, h_guess, boundary, params: Params,
           axis_name, remat: bool = True, comoving=None, exchange=None):
    dim = config.dimension
    # a domain of a decomposed run: the ghosts' fields are their owners' (identity on one device)
    sync = (lambda x: x) if exchange is None else exchange.sync
    anywhere = (lambda p: p) if exchange is None else exchange.any
    n_ngb = kernels.equivalent_neighbours(config.hydro.neighbours, dim)
    tol = h_tolerance(config)
    maxit = config.hydro.h_max_iterations

    # the pair list is integer data: its search gets no tangents (stop_gradient is the identity forward), so
    # reverse mode stores no residuals of the cell search at every step (the list's ref_pos / ref_h floats
    # would otherwise carry tangents through the rebuild's lax.cond)
    sg = jax.lax.stop_gradient
    h_guess = sg(h_guess)

    def newton(g, h0):   # -> (h, (rho, d rho / d h) at h): the density pass does not sum them again
        with jax.named_scope("h_solve"):
            return density.newton_h(g, sg(mass), h0, dim, n_ngb, tol, maxit, with_sums=True)

    # One attempt: the list updated for h_ref (rebuilt only if it may be inexact there), the listed pairs that
    # interact at h_ref (+ a margin; see neighbours, "The pairs of a step"), h solved by plain Newton
    # iterations from h_ref on them.  The first attempt is at the predicted h; a second, at the solved h, when
    # that h needs a new list or (with a per-step list) reaches beyond the margin.  The attempts are one
    # while loop (one or two trips), so the search, the pair selection and the Newton solve are traced and
    # compiled once per step program, not once per attempt.  Everything in it is without tangents (the
    # geometry's derivative in pos is attached after it, pairwise.attach): reverse mode keeps none of it, and
    # the differentiable solve is formed once, on the final pairs, after the loop (it returns the Newton root
    # as it is unless the pairs changed).
    def attempt(carry):
        nb, h_ref, _, _, h1, _, k = carry
        h_ref = jnp.where(k == 0, h_ref, h1)
        with jax.named_scope("neighbour_update"):
            nb = neighbours.update(nb, sg(pos), h_ref, axis_name)
        with jax.named_scope("interacting_pairs"):
            geom, count = interacting(nb, sg(pos), h_ref)
        h1, sums = newton(geom, h_ref)
        return nb, h_ref, geom, count, sync(h1), sums, k + 1

    def again(carry):   # a second attempt at the solved h?
        nb, h_ref, _, _, h1, _, k = carry
        redo = neighbours.needs_rebuild(nb, sg(pos), h1)
        if nb.active_capacity:
            redo = redo | jnp.any(h1 > (1.0 + neighbours.ACTIVE_MARGIN) * h_ref)
        return (k == 0) | ((k == 1) & anywhere(redo))

    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                         jax.eval_shape(lambda: interacting(nbrs, sg(pos), h_guess)))
    zero = jnp.zeros_like(h_guess)
    nbrs, _, geom, count, h1, sums, _ = jax.lax.while_loop(
        again, attempt, (nbrs, h_guess, *blank, h_guess, (zero, zero), jnp.zeros((), jnp.int32)))
    if nbrs.active_capacity:   # (more interacting pairs than slots: the list is invalid, the chunk redone)
        nbrs = dataclasses.replace(nbrs, n_active=jnp.maximum(nbrs.n_active, count),
                                   overflow=nbrs.overflow | (count > nbrs.active_capacity))
    geom = attach(geom, pos)
    # the differentiable solve returns the root found as it is (iterate: identity) with its implicit derivative
    h = density.solve_h(geom, mass, h1, dim, n_ngb, tol, maxit, iterate=lambda h0: h0, remat=remat)
    if exchange is not None:   # (the ghosts' derivative of h too is their owners')
        h = sync(h)
    # with ``remat`` the pair passes are rematerialised in reverse mode: it keeps their per-particle inputs
    # and the geometry, not the ~100 pair-sized intermediates of each (recomputed in the backward pass; a
    # caller that differentiates one step at a time, as adjoint="recursive" does, turns it off)
    if config.boundaries.extrapolated:   # the walls show the fluid's flow continued into them (jaxsph.walls)
        with jax.named_scope("wall_extrapolation"):
            rho = sync(density.reuse_sums(sums, geom, h, mass, dim)[0])
            vel, entropy = (_ghosts if remat else walls.ghosts)(config, geom, h, mass, rho, vel, entropy,
                                                                boundary, pos)
            vel, entropy = sync(vel), sync(entropy)

    with jax.named_scope("density_pass"):
        dens = (_density_pass if remat else density.density_pass)(geom, h, mass, vel, dim, n_ngb,
                                                                  config.viscosity.gradient_mode, sums)
        if exchange is not None:
            dens = jax.tree.map(sync, dens)
    with jax.named_scope("force_pass"):
        frc = (_forces if remat else hydro.forces)(config, geom, vel, mass, entropy, h, dens, params, boundary,
                                                   comoving)
    return nbrs, h, dens, frc


_density_pass, _forces = stepping.remat_density_pass, stepping.remat_forces
_ghosts = jax.checkpoint(walls.ghosts, static_argnums=(0,), prevent_cse=False)


#: ``evaluate`` compiled once per (config, shapes), on the host (``initial.initial_state``: initial states of
#: equal-sized problems share it; tests)
evaluate_jit = jax.jit(evaluate, static_argnums=0)


def timestep(config: Config, state: State, t_stop):
    """Global step: the smallest ``particle_timesteps`` over fluid particles, with PM gravity also
    sqrt(2 eta eps / |a|) over dark-matter particles, capped at t_stop - t."""
    fluid = ~state.boundary
    dt = jnp.min(jnp.where(fluid, particle_timesteps(config, state), jnp.inf), initial=jnp.inf)
    cos = config.cosmology
    a = None if cos is None else cosmology.scale_factor(cos, state.time)
    if state.dm_pos is not None and config.pm is not None:
        eta_acc = config.hydro.acceleration_accuracy
        eps = gravity_softening(config) * (1.0 if cos is None else a * a)   # (as particle_timesteps)
        dt = jnp.minimum(dt, jnp.min(_acceleration_dt(state.dm_accel, eps, eta_acc), initial=jnp.inf))
    if cos is not None:   # the expansion resolved: at most max_dlna in ln a (GADGET-2's MaxSizeTimestep)
        dt = jnp.minimum(dt, cos.max_dlna / cosmology.hubble(cos, a))
    return jnp.minimum(dt, t_stop - state.time)


# The pieces of the step (pmwd's nbody.py style: each a few lines on the State).  ``dt`` of kick and drift is
# the interval the rates are integrated over; docs/architecture.md says what replaces it in a comoving run.

def kick(state: State, dt) -> State:
    """v += a dt and A += (dA/dt) dt with the state's rates (dark matter: v += a dt)."""
    dm = {} if state.dm_pos is None else {"dm_vel": state.dm_vel + state.dm_accel * dt}
    return state.replace(vel=state.vel + state.accel * dt, entropy=state.entropy + state.entropy_rate * dt, **dm)


def drift(state: State, dt, shift, dm_shift) -> State:
    """x += v dt (``shift(x, dx)``: the space's shift, periodic wrap included; ``dm_shift`` for the dark
    matter)."""
    dm = {} if state.dm_pos is None else {"dm_pos": dm_shift(state.dm_pos, state.dm_vel * dt)}
    return state.replace(pos=shift(state.pos, state.vel * dt), **dm)


def predict(state: State, dt, dt_h, dim: int) -> State:
    """The gas fields at the end of the step that the evaluation needs before the second kick: v and A
    kicked by ``dt`` with the old rates, and h from div v over ``dt_h`` (h ~ rho^(-1/D), the change capped
    at a factor e^0.5)."""
    return state.replace(vel=state.vel + state.accel * dt, entropy=state.entropy + state.entropy_rate * dt,
                         h=state.h * jnp.exp(jnp.clip(state.divv * dt_h / dim, -0.5, 0.5)))


def advance_clock(state: State, dt, t_stop) -> State:
    """time += dt (exactly ``t_stop`` when the step lands there), the step's dt recorded, step += 1."""
    landed = dt >= t_stop - state.time
    time = jnp.where(landed, t_stop, state.time + dt).astype(state.time.dtype)
    return state.replace(time=time, dt=dt.astype(state.dt.dtype), step=state.step + 1)


def make_step(config: Config, axis_name=None, remat: bool = True, differentiable: bool = False):
    """The jit-able step function for ``config`` (see module docstring); ``axis_name`` names the member axis
    when the step is vmapped over a batch of runs (``runner.run_batch``); ``remat``: what reverse mode keeps
    of a step, its inputs (True: ~4 MB per 73k pairs) or its pair intermediates (False: ~17x more, no
    recomputation; ``evaluate``).  With ``hydro.time_stepping = "hierarchical"`` it is a sub-step of
    ``timebins.make_step`` (the state must carry bins: ``timebins.with_bins``); ``differentiable``: one that
    reverse mode can differentiate (global steps always are)."""
    if config.hydro.time_stepping is TimeStepping.HIERARCHICAL:   # (never with a cosmology: Config says so)
        from . import timebins
        return timebins.make_step(config, axis_name, differentiable, remat)
    dim = config.dimension

    def step(state: State, nbrs: Neighbours, params: Params, t_stop=jnp.inf):
        dt = timestep(config, state, t_stop)
        half = 0.5 * dt
        rebuilds = nbrs.rebuilds
        dm_shift = neighbours.make_space(config.box, config.periodic)[1]   # (the dark matter has no list)
        # (comoving: x moves by p times the integral of dt / a^2; the kicks integrate dp/dt and dA/dt in t)
        t_end = jnp.where(dt >= t_stop - state.time, t_stop, state.time + dt)
        drift_dt = dt if config.cosmology is None else cosmology.drift_factor(config.cosmology, state.time, t_end)
        mid = drift(kick(state, half), drift_dt, nbrs.shift, dm_shift)    # v(t + dt/2), x(t + dt)
        pred = predict(mid, half, dt, dim)                                # v, A, h at t + dt for the rates
        nbrs, h, dens, frc = evaluate(config, nbrs, pred.pos, pred.vel, pred.mass, pred.entropy, pred.h,
                                      pred.boundary, params, axis_name, pred.dm_pos, pred.dm_mass, remat,
                                      time=t_end)
        new = advance_clock(kick(with_evaluation(mid, h, dens, frc), half), dt, t_stop)
        # cooling and star formation (operator split, at rho(t + dt))
        new, star_overflow = stepping.apply_sources(config, new, dt)
        finite = _finite(config, new, dt)
        info = StepInfo(dt=dt, rebuilt=nbrs.rebuilds > rebuilds, invalid=nbrs.invalid,
                        h_converged=jnp.all(jnp.abs(dens.residual) < 10 * h_tolerance(config)), finite=finite,
                        updates=jnp.asarray(new.pos.shape[0], jnp.int32), star_overflow=star_overflow)
        return new, nbrs, info

    return step


def refresh(config: Config, state: State, nbrs: Neighbours, params: Params):
    """``state`` with h, density, gradients and forces re-evaluated at ``params`` (jit-able, differentiable):
    the accelerations of an initial state depend on the parameters it was built with, so a run at other
    parameters must start from refreshed ones.  Returns (state, nbrs)."""
    nbrs, h, dens, frc = evaluate(config, nbrs, state.pos, state.vel, state.mass, state.entropy, state.h,
                                  state.boundary, params, None, state.dm_pos, state.dm_mass, time=state.time)
    return with_evaluation(state, h, dens, frc), nbrs
