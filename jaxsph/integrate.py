"""Kick-drift-kick leapfrog with a global adaptive time step (Springel 2005 sec. 4).

``make_step(config)`` returns the pure, jit-able ``step(state, nbrs, params, t_stop) -> (state, nbrs, info)``,
written in the named pieces below (docs/architecture.md: where the next physics enters them):

1. ``timestep``: dt = min(C h_i / v_sig,i ; sqrt(2 eta h_i / |a_i|) ; t_stop - t) over fluid particles
   (Courant condition on the Monaghan signal velocity as in GADGET-2, and the acceleration criterion with h in
   place of the softening), so a step lands exactly on ``t_stop`` (an output time);
2. ``kick`` by dt/2 (v and A with the old rates), ``drift`` of x by dt, ``predict`` of v and A at the end of
   the step for the velocity-dependent terms (and of h from div v);
3. ``evaluate`` there: neighbour update (rebuild only when needed), h solve, density pass, force pass, gravity;
   ``with_evaluation`` copies its fields into the State;
4. the second ``kick`` by dt/2 with the new rates, ``advance_clock``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import density, gravity, hydro, kernels, neighbours, viscosity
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
        return nb, h_ref, geom, count, h1, sums, k + 1

    def again(carry):   # a second attempt at the solved h?
        nb, h_ref, _, _, h1, _, k = carry
        redo = neighbours.needs_rebuild(nb, sg(pos), h1)
        if nb.active_capacity:
            redo = redo | jnp.any(h1 > (1.0 + neighbours.ACTIVE_MARGIN) * h_ref)
        return (k == 0) | ((k == 1) & redo)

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


#: ``evaluate`` compiled once per (config, shapes), on the host (``initial.initial_state``: initial states of
#: equal-sized problems share it; tests)
evaluate_jit = jax.jit(evaluate, static_argnums=0)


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


def with_evaluation(state: State, h, dens, frc) -> State:
    """``state`` with an evaluation (``evaluate``'s h, DensityResult and Forces) copied into its fields."""
    dm = {} if state.dm_pos is None else _dm_fields(frc)
    return state.replace(h=h, rho=dens.rho, omega=dens.omega, divv=dens.divv, curl=dens.curl, accel=frc.accel,
                         entropy_rate=frc.entropy_rate, vsig=frc.vsig, grad_v=dens.grad_v, eta=frc.eta,
                         zeta=frc.zeta, entropy_rate_visc=frc.entropy_rate_visc, potential=frc.potential,
                         potential_ext=frc.potential_ext, **dm)


def _dm_fields(frc) -> dict:
    return dict(dm_accel=frc.dm_accel, dm_potential=frc.dm_potential, dm_potential_ext=frc.dm_potential_ext)


def advance_clock(state: State, dt, t_stop) -> State:
    """time += dt (exactly ``t_stop`` when the step lands there), the step's dt recorded, step += 1."""
    landed = dt >= t_stop - state.time
    time = jnp.where(landed, t_stop, state.time + dt).astype(state.time.dtype)
    return state.replace(time=time, dt=dt.astype(state.dt.dtype), step=state.step + 1)


def _finite(config: Config, state: State, dt) -> jax.Array:
    """StepInfo.finite of the state after a step of ``dt``: positions, velocities, entropies finite, entropies
    >= 0, dt finite and > 0, every particle inside an isolated mesh."""
    finite = (jnp.all(jnp.isfinite(state.pos)) & jnp.all(jnp.isfinite(state.vel))
              & jnp.all(jnp.isfinite(state.entropy)) & jnp.all(state.entropy >= 0) & jnp.isfinite(dt)
              & (dt > 0) & _inside_mesh(config, state.pos, state.dm_pos))
    if state.dm_pos is not None:
        finite = finite & jnp.all(jnp.isfinite(state.dm_pos)) & jnp.all(jnp.isfinite(state.dm_vel))
    return finite


def make_step(config: Config, axis_name=None, remat: bool = True):
    """The jit-able step function for ``config`` (see module docstring); ``axis_name`` names the member axis
    when the step is vmapped over a batch of runs (``runner.run_batch``); ``remat``: what reverse mode keeps
    of a step, its inputs (True: ~4 MB per 73k pairs) or its pair intermediates (False: ~17x more, no
    recomputation; ``evaluate``)."""
    dim = config.dimension

    def step(state: State, nbrs: Neighbours, params: Params, t_stop=jnp.inf):
        dt = timestep(config, state, t_stop)
        half = 0.5 * dt
        rebuilds = nbrs.rebuilds
        dm_shift = neighbours.make_space(config.box, config.periodic)[1]   # (the dark matter has no list)
        mid = drift(kick(state, half), dt, nbrs.shift, dm_shift)        # v(t + dt/2), x(t + dt)
        pred = predict(mid, half, dt, dim)                                # v, A, h at t + dt for the rates
        nbrs, h, dens, frc = evaluate(config, nbrs, pred.pos, pred.vel, pred.mass, pred.entropy, pred.h,
                                      pred.boundary, params, axis_name, pred.dm_pos, pred.dm_mass, remat)
        new = advance_clock(kick(with_evaluation(mid, h, dens, frc), half), dt, t_stop)
        finite = _finite(config, new, dt)
        info = StepInfo(dt=dt, rebuilt=nbrs.rebuilds > rebuilds, invalid=nbrs.invalid,
                        h_converged=jnp.all(jnp.abs(dens.residual) < 10 * h_tolerance(config)), finite=finite)
        return new, nbrs, info

    return step


def refresh(config: Config, state: State, nbrs: Neighbours, params: Params):
    """``state`` with h, density, gradients and forces re-evaluated at ``params`` (jit-able, differentiable):
    the accelerations of an initial state depend on the parameters it was built with, so a run at other
    parameters must start from refreshed ones.  Returns (state, nbrs)."""
    nbrs, h, dens, frc = evaluate(config, nbrs, state.pos, state.vel, state.mass, state.entropy, state.h,
                                  state.boundary, params, None, state.dm_pos, state.dm_mass)
    return with_evaluation(state, h, dens, frc), nbrs
