"""The run loop: ``lax.while_loop`` chunks of steps under jit, host checks once per chunk.

Users never write the step loop.  ``advance`` runs up to ``chunk`` steps or until ``t_stop``; it stops early
when the neighbour list became invalid (overflow or cutoff exceeded) or the state went bad.  ``run`` then
reallocates the list on the host and redoes the chunk from its first state (so an overflow never changes
the result), or raises ``NumericalError`` naming the step and the particles involved.
``run_steps`` is the differentiable variant: a fixed number of steps in ``lax.scan``.
"""
from __future__ import annotations

import functools
import time as _time
from dataclasses import dataclass
from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbours as nb_mod
from .integrate import make_step
from .neighbours import Neighbours
from .state import Config, Params, State


class NumericalError(RuntimeError):
    """The run produced NaN/inf, negative entropy, a vanishing time step or an unconverged h solve."""

    def __init__(self, message, step=None, time=None, particle_ids=(), last_good=None):
        super().__init__(message)
        self.step, self.time, self.particle_ids = step, time, tuple(particle_ids)
        self.last_good = last_good  # the State at the start of the failed chunk


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ChunkResult:
    state: State
    nbrs: Neighbours
    steps: jax.Array
    rebuilds: jax.Array
    invalid: jax.Array
    bad: jax.Array
    h_failed: jax.Array


@functools.lru_cache(maxsize=32)
def _advance_fn(config: Config):
    step = make_step(config)

    def advance(state, nbrs, params, t_stop, chunk):
        def cond(c):
            st, nb, k, nreb, invalid, bad, hfail = c
            return (st.time < t_stop) & (k < chunk) & ~invalid & ~bad & ~hfail

        def body(c):
            st, nb, k, nreb, invalid, bad, hfail = c
            st2, nb2, info = step(st, nb, params, t_stop)
            return (st2, nb2, k + 1, nreb + info.rebuilt.astype(jnp.int32), info.invalid, ~info.finite,
                    ~info.h_converged)

        z = jnp.zeros((), jnp.int32)
        f = jnp.zeros((), bool)
        st, nb, k, nreb, invalid, bad, hfail = jax.lax.while_loop(cond, body, (state, nbrs, z, z, f, f, f))
        return ChunkResult(st, nb, k, nreb, invalid, bad, hfail)

    return jax.jit(advance)


@dataclass
class RunStats:
    steps: int = 0
    rebuilds: int = 0
    reallocations: int = 0
    wall: float = 0.0


def _bad_particles(state: State) -> list:
    bad = ~(np.isfinite(np.asarray(state.pos)).all(axis=1) & np.isfinite(np.asarray(state.vel)).all(axis=1)
            & np.isfinite(np.asarray(state.entropy)) & (np.asarray(state.entropy) >= 0))
    return [int(i) for i in np.asarray(state.ids)[bad][:20]]


def run(config: Config, params: Params, state: State, nbrs: Neighbours, times: Iterable[float],
        max_steps: int = 10**7, chunk: int = 256, on_output: Callable | None = None,
        on_chunk: Callable | None = None, stats: RunStats | None = None):
    """Advance to each of ``times`` in turn (the last step lands on each exactly); calls
    ``on_output(state, nbrs)`` at each.  Returns (state, nbrs, stats).  Must run inside
    ``config.precision_scope()`` for float64 (``simulate`` does that)."""
    advance = _advance_fn(config)
    stats = stats or RunStats()
    params = params.astype(config.dtype)
    for t_out in times:
        t_out_arr = jnp.asarray(t_out, config.dtype)
        # compare in the run's precision: in float32 the landed time is float32(t_out), not t_out
        while float(state.time) < float(t_out_arr) and stats.steps < max_steps:
            todo = min(chunk, max_steps - stats.steps)
            t0 = _time.perf_counter()
            res = advance(state, nbrs, params, t_out_arr, jnp.asarray(todo, jnp.int32))
            jax.block_until_ready(res.state.time)
            stats.wall += _time.perf_counter() - t0
            if bool(res.invalid):
                # the list could not hold the pairs: enlarge it and redo the chunk from its first state
                try:
                    nbrs = nb_mod.reallocate(nbrs, res.nbrs, config.hydro.capacity_factor)
                except nb_mod.NeighbourError as e:
                    raise NumericalError(f"at step {int(state.step)}, t = {float(state.time):.6g}: {e}",
                                         step=int(state.step), time=float(state.time), last_good=state) from None
                stats.reallocations += 1
                if stats.reallocations > 50:
                    raise NumericalError("neighbour list reallocated 50 times; smoothing lengths run away")
                continue
            if bool(res.bad) or bool(res.h_failed):
                what = ("non-finite values, negative entropy or a vanishing time step" if bool(res.bad)
                        else "smoothing-length solve did not converge")
                ids = _bad_particles(res.state)
                raise NumericalError(
                    f"{what} at step {int(res.state.step)}, t = {float(res.state.time):.6g}"
                    + (f"; particle IDs {ids}" if ids else ""),
                    step=int(res.state.step), time=float(res.state.time), particle_ids=ids, last_good=state)
            state, nbrs = res.state, res.nbrs
            stats.steps += int(res.steps)
            stats.rebuilds += int(res.rebuilds)
            if on_chunk is not None:
                on_chunk(state, stats)
        if on_output is not None:
            on_output(state, nbrs)
    return state, nbrs, stats


def run_steps(config: Config, state: State, nbrs: Neighbours, params: Params, n_steps: int,
              t_stop=jnp.inf, checkpoint_every: int | None = None):
    """Differentiable run of exactly ``n_steps`` steps (``lax.scan``; no host work).  The neighbour capacity is
    fixed; ``info.invalid`` (returned, per step) must be checked by the caller -- ``final_state`` does.
    ``checkpoint_every``: rematerialise chunks of this many steps in reverse mode (memory ~ sqrt(n))."""
    step = make_step(config)

    def body(carry, _):
        st, nb = carry
        st, nb, info = step(st, nb, params, t_stop)
        return (st, nb), info

    if checkpoint_every:
        n_outer, rem = divmod(n_steps, checkpoint_every)
        if rem:
            raise ValueError("n_steps must be a multiple of checkpoint_every")

        @jax.checkpoint
        def inner(carry, _):
            return jax.lax.scan(body, carry, None, length=checkpoint_every)

        (state, nbrs), info = jax.lax.scan(inner, (state, nbrs), None, length=n_outer)
        info = jax.tree_util.tree_map(lambda x: x.reshape(-1), info)
    else:
        (state, nbrs), info = jax.lax.scan(body, (state, nbrs), None, length=n_steps)
    return state, nbrs, info


def simulate(config: Config, params: Params, ic, times: Iterable[float], max_steps: int = 10**7,
             chunk: int = 256, to_numpy: bool = True):
    """The high-level entry point: initial conditions (``problems.InitialConditions``) -> states at ``times``.

    Runs inside the config's precision scope, builds the initial state and neighbour list, advances with
    ``run`` and returns ``(snapshots, stats)`` where ``snapshots`` is a list of States (numpy leaves when
    ``to_numpy``) at t = 0 and at each requested time.
    """
    from .integrate import initial_state

    out = []
    convert = (lambda s: jax.tree_util.tree_map(np.asarray, s)) if to_numpy else (lambda s: s)
    with config.precision_scope():
        state, nbrs = initial_state(config, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h,
                                    boundary=ic.boundary, ids=ic.ids)
        out.append(convert(state))
        _, _, stats = run(config, params, state, nbrs, times, max_steps=max_steps, chunk=chunk,
                          on_output=lambda s, nb: out.append(convert(s)))
    return out, stats
