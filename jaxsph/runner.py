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
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import feedback, star_formation, stepping
from . import neighbours as nb_mod
from .initial import _cooling_fields_jit, initial_state_from_ic
from .integrate import make_step, refresh
from .neighbours import Neighbours
from .state import Config, Params, State, TimeStepping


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
    #: gas-particle updates of the chunk (particles x steps; active particles with hierarchical steps)
    updates: jax.Array = 0
    #: the chunk stopped because star formation needed more free star slots (``star_formation.grow``)
    star_overflow: jax.Array = False


@functools.lru_cache(maxsize=32)
def _advance_fn(config: Config):
    return jax.jit(_make_advance(config))


@functools.lru_cache(maxsize=8)
def _advance_batch_fn(config: Config):
    """``advance`` vmapped over members (state, nbrs, params, chunk); each member keeps its own time step,
    step counter and stop condition, so it takes exactly the steps of its single run."""
    return jax.jit(jax.vmap(_make_advance(config, "members"), in_axes=(0, 0, 0, None, 0), axis_name="members"))


def _make_advance(config: Config, axis_name=None):
    step = make_step(config, axis_name)
    hierarchical = config.hydro.time_stepping is TimeStepping.HIERARCHICAL

    def advance(state, nbrs, params, t_stop, chunk):
        if hierarchical:
            from .timebins import with_bins
            state = with_bins(state, config, nbrs)

        def cond(c):
            st, nb, k, nreb, invalid, bad, hfail, _, full = c
            return (st.time < t_stop) & (k < chunk) & ~invalid & ~bad & ~hfail & ~full

        def body(c):
            st, nb, k, nreb, invalid, bad, hfail, upd, _ = c
            st2, nb2, info = step(st, nb, params, t_stop)
            return (st2, nb2, k + 1, nreb + info.rebuilt.astype(jnp.int32), info.invalid, ~info.finite,
                    ~info.h_converged, upd + info.updates.astype(jnp.float32), jnp.asarray(info.star_overflow))

        z = jnp.zeros((), jnp.int32)
        f = jnp.zeros((), bool)
        st, nb, k, nreb, invalid, bad, hfail, upd, full = jax.lax.while_loop(
            cond, body, (state, nbrs, z, z, f, f, f, jnp.zeros((), jnp.float32), f))
        return ChunkResult(st, nb, k, nreb, invalid, bad, hfail, upd, full)

    return advance


@dataclass
class RunStats:
    steps: int = 0
    rebuilds: int = 0
    #: of the ``rebuilds``, those that re-searched the stale particles only (``neighbours.partial_rebuild``)
    partial_rebuilds: int = 0
    reallocations: int = 0
    wall: float = 0.0
    #: gas-particle updates (particles x steps; the active particles of hierarchical sub-steps)
    updates: float = 0.0
    #: the run stopped before its last output time because ``max_steps`` steps were taken
    max_steps_reached: bool = False
    #: times the star slots were enlarged (``star_formation.grow``; each redoes a chunk)
    star_slot_growths: int = 0
    #: rebuilds of the TreePM gravity list (``Neighbours.gravity``) in this call's chunks (not in checkpoints)
    gravity_rebuilds: int = 0
    #: the last chunk ended neither at a multiple of the chunk length nor at a stop: ``max_steps`` cut it (an
    #: uninterrupted run has no chunk boundary there; the command line writes no statistics row for it)
    cut: bool = False


def _outside(config: Config, pos):
    """Rows of ``pos`` outside an isolated PM mesh [0, L) (none for other runs)."""
    if config.pm is None or config.pm.periodic:
        return np.zeros(pos.shape[0], bool)
    return ((pos < 0) | (pos >= np.asarray(config.box))).any(axis=1)


def _failure(config: Config, state: State, bad: bool):
    """What went wrong in the chunk that ended in ``state`` (``bad``: StepInfo.finite failed, else the h
    solve): ((message head, message tail), IDs of the particles concerned)."""
    if not bad:
        return ("smoothing-length solve did not converge", ""), []
    pos, vel, ent = (np.asarray(x) for x in (state.pos, state.vel, state.entropy))
    broken = ~(np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1) & np.isfinite(ent) & (ent >= 0))
    escaped = _outside(config, pos)
    ids, esc_ids = list(np.asarray(state.ids)[broken]), list(np.asarray(state.ids)[escaped & ~broken])
    if state.dm_pos is not None:
        dpos, dvel = np.asarray(state.dm_pos), np.asarray(state.dm_vel)
        dm_broken = ~(np.isfinite(dpos).all(axis=1) & np.isfinite(dvel).all(axis=1))
        ids += list(np.asarray(state.dm_ids)[dm_broken])
        esc_ids += list(np.asarray(state.dm_ids)[_outside(config, dpos) & ~dm_broken])
    if esc_ids and not ids:
        esc_ids = [int(i) for i in esc_ids[:20]]
        return ((f"particles left the isolated PM mesh [0, L) of the box {config.box}",
                 f"; particle IDs {esc_ids}; use a larger box"), esc_ids)
    ids = [int(i) for i in ids[:20]]
    return (("non-finite values, negative entropy or a vanishing time step",
             f"; particle IDs {ids}" if ids else ""), ids)


def _settle(config: Config, start: State, nbrs: Neighbours, res: ChunkResult) -> Neighbours | None:
    """What the chunk ``res`` of one run (or batch member) that started from ``start`` with the list ``nbrs``
    means: None, it stands; a Neighbours, the list overflowed (or its cutoff was exceeded) and the chunk is
    to be redone from ``start`` with this enlarged list (so an overflow never changes the result); or it raises
    ``NumericalError`` (a list that cannot be enlarged, or a bad state: ``_failure`` names the culprits) with
    ``start`` as the last good state.  Shared by ``run`` and ``run_batch``."""
    if bool(res.invalid):
        try:
            return nb_mod.reallocate(nbrs, res.nbrs, config.hydro.capacity_factor)
        except nb_mod.NeighbourError as e:
            raise NumericalError(f"at step {int(start.step)}, t = {float(start.time):.6g}: {e}",
                                 step=int(start.step), time=float(start.time), last_good=start) from None
    if bool(res.bad) or bool(res.h_failed):
        end = res.state
        what, ids = _failure(config, end, bool(res.bad))
        raise NumericalError(f"{what[0]} at step {int(end.step)}, t = {float(end.time):.6g}" + what[1],
                             step=int(end.step), time=float(end.time), particle_ids=ids, last_good=start)
    return None


def _count_reallocation(stats, lists: str):
    """One more reallocation in ``stats``; past 50 the run is stopped (smoothing lengths that keep growing)."""
    stats.reallocations += 1
    if stats.reallocations > 50:
        raise NumericalError(f"{lists} reallocated 50 times; smoothing lengths run away")


def run(config: Config, params: Params, state: State, nbrs: Neighbours, times: Iterable[float],
        max_steps: int = 10**7, chunk: int = 256, on_output: Callable | None = None,
        on_chunk: Callable | None = None, stats: RunStats | None = None, on_event: Callable | None = None,
        devices: int = 1):
    """Advance to each of ``times`` in turn (the last step lands on each exactly); calls
    ``on_output(state, nbrs)`` at each and ``on_chunk(state, stats, nbrs)`` after every chunk of steps.  With
    ``config.feedback`` (AGN bubbles) each event's time up to the last of ``times`` is a stop too: the event
    is applied there (``feedback.apply_event``), the forces re-evaluated, and ``on_event(state, nbrs,
    event)`` called.
    Returns (state, nbrs, stats); when ``max_steps`` (counted in ``stats.steps``, which may start > 0 on a
    restart) runs out first, it returns early with ``stats.max_steps_reached``.  Must run inside
    ``config.precision_scope()`` for float64 (``simulate`` does that).

    The result does not depend on how the steps are cut into chunks: a run continued from the state and list
    of any chunk boundary is the uninterrupted run, bit for bit (restart checkpoints rely on it).

    ``devices`` > 1: each chunk runs decomposed over that many devices (``jaxsph.domains``; the state between
    chunks, and so every output and checkpoint, is the whole run's as with one device)."""
    if devices > 1:
        from . import domains
        domains.check(config, devices, state.pos.shape[0])
        decomposed = domains.Decomposed(config, devices)

        def advance(*args):
            return ChunkResult(**decomposed.advance(*args))
    else:
        advance = _advance_fn(config)
    stats = stats or RunStats()
    params = params.astype(config.dtype)
    times = list(times)
    if config.cooling.on and (state.radiated is None or state.entropy_rate_cool is None):
        state = _cooling_fields_jit(config, state)   # (a state made without them: nothing radiated yet)
    if config.star_formation.on and state.dm_type is None:
        state = star_formation.with_star_fields(config, state)   # (no star formed yet)
        nbrs = stepping.reallocate_gravity_pairs(config, state, nbrs)   # (TreePM: the new free slots too)
    stops = [(t, None) for t in times]
    if config.feedback is not None and times:   # AGN bubbles: their times are stops too (jaxsph.feedback)
        state = feedback.with_feedback_fields(config, state)
        events = feedback.event_times(config.feedback, times[-1], int(state.events_done))
        late = [k for k, t in events if float(jnp.asarray(t, config.dtype)) < float(state.time)]
        if late:
            raise ValueError(f"bubble event {late[0]} (t = {events[0][1]:.6g}) lies before the state's time "
                             f"{float(state.time):.6g} but has not been applied (events_done = "
                             f"{int(state.events_done)})")
        # (at a time that is both, the output comes first: the snapshot is the state the dynamics reached)
        stops = sorted(stops + [(t, k) for k, t in events], key=lambda s: (s[0], s[1] is not None))
    for t_out, event in stops:
        t_out_arr = jnp.asarray(t_out, config.dtype)
        # compare in the run's precision: in float32 the landed time is float32(t_out), not t_out
        while float(state.time) < float(t_out_arr) and stats.steps < max_steps:
            # chunks end at multiples of ``chunk`` steps (and at the stops): a run continued from any chunk
            # boundary, a max_steps stop's included, keeps the uninterrupted run's boundaries (its
            # statistics rows)
            todo = min(chunk - stats.steps % chunk, max_steps - stats.steps)
            t0 = _time.perf_counter()
            res = advance(state, nbrs, params, t_out_arr, jnp.asarray(todo, jnp.int32))
            jax.block_until_ready(res.state.time)
            stats.wall += _time.perf_counter() - t0
            if bool(res.star_overflow) and not bool(res.invalid):
                # more stars formed than there were free slots: redo the chunk with twice the slots (the
                # random numbers follow the step number: the redone chunk forms the same stars)
                state = star_formation.grow(config, state, max(64, state.n_dm))
                nbrs = stepping.reallocate_gravity_pairs(config, state, nbrs)   # (TreePM: every slot listed)
                stats.star_slot_growths += 1
                continue
            redo = _settle(config, state, nbrs, res)
            if redo is not None:   # the list could not hold the pairs: redo the chunk with the enlarged one
                nbrs = redo
                _count_reallocation(stats, "neighbour list")
                continue
            stats.partial_rebuilds += int(res.nbrs.partial_rebuilds) - int(nbrs.partial_rebuilds)
            if nbrs.gravity is not None:
                stats.gravity_rebuilds += int(res.nbrs.gravity.rebuilds) - int(nbrs.gravity.rebuilds)
            state, nbrs = res.state, res.nbrs
            stats.steps += int(res.steps)
            stats.rebuilds += int(res.rebuilds)
            stats.updates += float(res.updates)
            stats.cut = stats.steps % chunk != 0 and float(state.time) < float(t_out_arr)
            if on_chunk is not None:
                on_chunk(state, stats, nbrs)
        if float(state.time) < float(t_out_arr):
            stats.max_steps_reached = True
            break
        if event is None:
            if on_output is not None:
                on_output(state, nbrs)
            continue
        state, nbrs, done = _apply_event(config, params, state, nbrs, event)
        if on_event is not None:
            on_event(state, nbrs, done)
    return state, nbrs, stats


def _apply_event(config: Config, params: Params, state: State, nbrs: Neighbours, k: int):
    """Bubble event ``k`` at the state's time (every particle synchronised there), then the forces at the new
    entropies (``integrate.refresh``): (state, nbrs, feedback.BubbleEvent)."""
    from .timebins import without_bins

    hierarchical = state.bin_level is not None
    state = without_bins(state)   # (folds a PM part back into accel; the next chunk splits it again)
    state, done = feedback.apply_event(config, state, k)
    state, nbrs = _refresh_jit(config, state, nbrs, params)
    if hierarchical:
        from .timebins import with_bins
        state = with_bins(state, config, nbrs)
    return state, nbrs, done


_refresh_jit = jax.jit(refresh, static_argnums=0)


def stack(trees):
    """Stack a list of pytrees of equal structure along a new leading (member) axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def member(tree, m: int):
    """Member ``m`` of a stacked pytree (jax or numpy leaves)."""
    return jax.tree_util.tree_map(lambda x: x[m], tree)


def _shard(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


def member_sharding(n_members: int):
    """A ``NamedSharding`` splitting the member axis over all local devices, or None with one device.
    The batch must be a multiple of the device count (``run_batch`` pads it)."""
    devices = jax.local_devices()
    if len(devices) < 2:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return NamedSharding(Mesh(np.array(devices), ("members",)), PartitionSpec("members"))


@dataclass
class BatchStats:
    steps: np.ndarray            # per member
    rebuilds: np.ndarray
    failed: list                 # per member: None or the NumericalError that stopped it
    reallocations: int = 0
    wall: float = 0.0
    #: gas-particle updates (particles x steps; the active particles of hierarchical sub-steps)
    updates: float = 0.0
    max_steps_reached: np.ndarray | None = None


def run_batch(config: Config, params: list, states: list, nbrs: list, times: Iterable[float],
              max_steps: int = 10**7, chunk: int = 256, on_output: Callable | None = None,
              on_chunk: Callable | None = None, on_failure: Callable | None = None, last: list | None = None):
    """``run`` for a batch of members that share ``config`` and particle number (a sweep over ``Params``):
    one vmapped program advances all of them, the member axis split over all local devices.

    ``params``, ``states``, ``nbrs``: lists (one per member).  Every member takes the steps its single run
    would take (own time step, own chunking, own neighbour rebuilds); callbacks get the member index:
    ``on_chunk(m, state, steps, rebuilds)`` after each chunk in which member m advanced, ``on_output(m, state)``
    at each output time (these two get numpy states), ``on_failure(m, error)`` when member m fails (it is then
    frozen at its last good state while the others go on).  Returns (states, nbrs, BatchStats) as lists.
    ``last``, if given, is kept equal to ``[states, nbrs, steps, rebuilds]`` (stacked states and lists, per-member
    counts) at the newest point where every callback has run: what an interrupted sweep checkpoints.
    """
    if config.feedback is not None:
        raise ValueError("feedback.bubbles (events at given times) is not supported in sweeps yet: run the members "
                         "one by one with `python -m jaxsph run`")
    if config.star_formation.on:
        raise ValueError("star formation (star_formation.model) is not supported in sweeps yet: run the members "
                         "one by one with `python -m jaxsph run`")
    n_members = len(states)
    n_dev = max(1, len(jax.local_devices()))
    pad = (-n_members) % n_dev
    # padding members (copies of the last one, never advanced) make the batch a multiple of the devices
    params = [p.astype(config.dtype) for p in params] + [params[-1].astype(config.dtype)] * pad
    states = list(states) + [states[-1]] * pad
    if config.hydro.time_stepping is TimeStepping.HIERARCHICAL:   # (the chunks return states with bins)
        from .timebins import with_bins
        states = [with_bins(s, config, nb) for s, nb in zip(states, list(nbrs) + [nbrs[-1]] * pad)]
    nbrs = nb_mod.harmonize(list(nbrs) + [nbrs[-1]] * pad)
    n_all = n_members + pad
    sharding = member_sharding(n_all)
    advance = _advance_batch_fn(config)
    bstats = BatchStats(steps=np.zeros(n_members, np.int64), rebuilds=np.zeros(n_members, np.int64),
                        failed=[None] * n_members, max_steps_reached=np.zeros(n_members, bool))
    b_params = _shard(stack(params), sharding)
    b_state = _shard(stack(states), sharding)
    b_nbrs = _shard(stack(nbrs), sharding)
    alive = np.array([True] * n_members + [False] * pad)
    for t_out in times:
        t_out_arr = jnp.asarray(t_out, config.dtype)
        t_lim = float(t_out_arr)
        while True:
            t_now = np.asarray(b_state.time)
            steps_all = np.concatenate([bstats.steps, np.zeros(pad, np.int64)])
            todo = np.where(alive & (t_now < t_lim), np.minimum(chunk - steps_all % chunk, max_steps - steps_all),
                            0).clip(0)   # (chunk boundaries at multiples of chunk, as in ``run``)
            if not todo.any():
                break
            t0 = _time.perf_counter()
            res = advance(b_state, b_nbrs, b_params, t_out_arr, _shard(jnp.asarray(todo, jnp.int32), sharding))
            jax.block_until_ready(res.state.time)
            bstats.wall += _time.perf_counter() - t0
            invalid = np.asarray(res.invalid) & alive
            # a member's chunk stands, or its list overflowed (redo it: all members redo theirs, identically for
            # the others), or it failed: the member is frozen at the chunk's first state (_settle)
            flagged = invalid if invalid.any() else (np.asarray(res.bad) | np.asarray(res.h_failed)) & alive
            new = [member(b_nbrs, m) for m in range(n_all)] if invalid.any() else None
            for m in map(int, np.flatnonzero(flagged)):
                try:   # (a flagged member's chunk never stands: _settle returns a list or raises)
                    new[m] = _settle(config, member(b_state, m), member(b_nbrs, m), member(res, m))
                except NumericalError as e:
                    _fail(bstats, alive, m, on_failure, e)
            if invalid.any():
                _count_reallocation(bstats, "neighbour lists")
                b_nbrs = _shard(stack(nb_mod.harmonize(new)), sharding)
                continue
            # failed members keep their last good state; the others take the chunk
            keep = jnp.asarray(alive)
            sel = lambda new, old: jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: B023 (used now)
            b_state = jax.tree_util.tree_map(sel, res.state, b_state)
            b_nbrs = jax.tree_util.tree_map(sel, res.nbrs, b_nbrs)
            k = np.asarray(res.steps)[:n_members] * alive[:n_members]
            bstats.steps += k
            bstats.rebuilds += np.asarray(res.rebuilds)[:n_members] * alive[:n_members]
            if on_chunk is not None and (k > 0).any():
                host = jax.device_get(b_state)   # one transfer; members are numpy slices of it
                for m in np.flatnonzero(k > 0):
                    on_chunk(int(m), member(host, int(m)), int(bstats.steps[m]), int(bstats.rebuilds[m]))
            if last is not None:
                last[:] = [b_state, b_nbrs, bstats.steps.copy(), bstats.rebuilds.copy()]
        t_now = np.asarray(b_state.time)[:n_members]
        host = jax.device_get(b_state) if on_output is not None else None
        for m in range(n_members):
            if not alive[m]:
                continue
            if t_now[m] < t_lim:
                bstats.max_steps_reached[m] = True
                alive[m] = False
            elif on_output is not None:
                on_output(m, member(host, m))
        if last is not None:
            last[:] = [b_state, b_nbrs, bstats.steps.copy(), bstats.rebuilds.copy()]
    return ([member(b_state, m) for m in range(n_members)], [member(b_nbrs, m) for m in range(n_members)],
            bstats)


def _fail(bstats, alive, m, on_failure, error):
    alive[m] = False
    bstats.failed[m] = error
    if on_failure is not None:
        on_failure(m, error)


def run_steps(config: Config, state: State, nbrs: Neighbours, params: Params, n_steps: int,
              t_stop=jnp.inf, checkpoint_every: int | None = None):
    """Differentiable run of exactly ``n_steps`` steps (``lax.scan``; no host work).  The neighbour capacity is
    fixed; ``info.invalid`` (returned, per step) must be checked by the caller -- ``final_state`` does.
    ``checkpoint_every``: rematerialise chunks of this many steps in reverse mode (memory ~ sqrt(n)).
    With hierarchical time steps these are sub-steps (``timebins.make_step(..., differentiable=True)``; the bin
    schedule's integers carry no derivative: docs/timesteps.md)."""
    step = make_step(config, differentiable=True)
    if config.hydro.time_stepping is TimeStepping.HIERARCHICAL:
        from .timebins import with_bins
        state = with_bins(state, config, nbrs)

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
    out = []
    convert = (lambda s: jax.tree_util.tree_map(np.asarray, s)) if to_numpy else (lambda s: s)
    with config.precision_scope():
        state, nbrs = initial_state_from_ic(config, params, ic)
        out.append(convert(state))
        _, _, stats = run(config, params, state, nbrs, times, max_steps=max_steps, chunk=chunk,
                          on_output=lambda s, nb: out.append(convert(s)))
    return out, stats
