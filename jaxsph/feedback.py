"""AGN feedback as hot bubbles injected at given times (SS06 sec. 5; the model of Sijacki & Springel 2006,
MNRAS 366, 397, "SS06a"): ``[feedback] bubbles = { energy, radius, distance, interval, first, axis, ... }``.

At each event k (times first, first + interval, ...) a sphere of radius R is centred on the axis at distance d
from the cluster centre, on alternating sides (k even: +axis, k odd: -axis; SS06 inject "along a fixed
spatial axis"), and the energy E goes into the gas particles inside it as heat, mass-weighted: every particle
gets the same specific energy, du = E / M_inside (as SS06a's ``bubble()`` in GADGET-3 with star formation on),
added to its entropy at its density, A += (gamma - 1) du / rho^(gamma-1).  So the total energy rises by E
exactly (to round-off).  With ``edge`` = e > 0 (not SS06's: for gradients, docs/calibration.md) the sphere's
outer e R is a smooth taper: particle i gets du_i = s_i E / sum_j m_j s_j with s the weight of ``weight``, 1
inside (1 - e) R and 0 beyond R.  Boundary particles get none.  An event with no gas inside its sphere injects nothing
and says so (``BubbleEvent.particles`` = 0).  The particles heated by event k carry ``bubble_tag`` = k + 1 (the
last event that heated them; 0: none) so that they can be followed.

The run loop (``runner.run``) lands on each event time as on an output time, applies the event, records its
energy in ``State.injected`` (``E_injected`` of ``statistics.csv``) and re-evaluates the forces at the new
entropies (``integrate.refresh``).  With hierarchical steps every particle is synchronised at an event time,
so the heated particles start the next cycle on the short steps their new sound speed asks for (the wake-up
of Durier & Dalla Vecchia 2012 happens by construction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .state import Config, FeedbackConfig, State


@dataclass(frozen=True)
class BubbleEvent:
    """What one event did (host side): its number, time, centre, the gas particles heated, their mass and the
    energy injected (code units)."""

    index: int
    time: float
    centre: tuple
    particles: int
    mass: float
    energy: float


def event_times(fb: FeedbackConfig, t_end: float, done: int = 0) -> list[tuple[int, float]]:
    """(k, t_k) of the events k >= ``done`` with t_k < ``t_end``: t_k = first + k interval (an event at the
    end time itself is left to a continuation of the run: the run's last state is what its last snapshot
    shows)."""
    out = []
    k = done
    while True:
        t = fb.first + k * fb.interval
        if t >= t_end * (1 - 1e-12):
            return out
        out.append((k, t))
        k += 1


def bubble_centre(fb: FeedbackConfig, k: int) -> np.ndarray:
    """The centre of bubble k: the cluster centre + (-1)^k distance x axis."""
    axis = np.asarray(fb.axis, np.float64)
    sign = 1.0 if k % 2 == 0 else -1.0
    return np.asarray(fb.centre, np.float64) + sign * fb.distance * axis


def _distance2(config: Config, pos, centre):
    """(N,) squared distances from ``centre`` (minimum image in a periodic box)."""
    dx = pos - jnp.asarray(centre, pos.dtype)[: pos.shape[1]]
    if config.periodic:
        box = jnp.asarray(config.box, pos.dtype)
        dx = dx - box * jnp.round(dx / box)
    return jnp.sum(dx * dx, axis=1)


def weight(config: Config, pos, centre):
    """(N,) the share of the heating each particle's mass gets: 1 inside the sphere and 0 outside for SS06's
    sharp bubble (``edge`` = 0); with ``edge`` = e > 0, 1 within (1 - e) R and falling to 0 at R as the C2
    polynomial s(x) = x^3 (10 - 15 x + 6 x^2), x = (R - r) / (e R), so that the heated set, and with it a
    differentiable run, varies smoothly with the particles' positions."""
    fb = config.feedback
    r2 = _distance2(config, pos, centre)
    if fb.edge <= 0:
        return (r2 < fb.radius**2).astype(pos.dtype)
    r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)) * (r2 > 0)   # (the derivative of sqrt is finite away from 0)
    x = jnp.clip((fb.radius - r) / (fb.edge * fb.radius), 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def inject(config: Config, state: State, centre, k):
    """The state after bubble ``k`` at ``centre`` (3,), jit-able: (state, (particles heated, their mass, energy
    injected)).  See the module docstring."""
    fb = config.feedback
    gamma = config.hydro.gamma
    w = jnp.where(state.boundary, 0.0, weight(config, state.pos, centre))
    hot = w > 0
    m_in = jnp.sum(w * state.mass)
    du = w * jnp.where(m_in > 0, fb.energy / jnp.where(m_in > 0, m_in, 1.0), 0.0)
    entropy = state.entropy + (gamma - 1.0) * du / state.rho ** (gamma - 1.0)
    injected = jnp.where(m_in > 0, jnp.asarray(fb.energy, state.injected.dtype), 0.0)
    new = state.replace(entropy=entropy, bubble_tag=jnp.where(hot, k + 1, state.bubble_tag),
                        injected=state.injected + injected, events_done=state.events_done + 1)
    return new, (jnp.sum(hot, dtype=jnp.int32), m_in, injected)


_inject_jit = jax.jit(inject, static_argnums=0)


def apply_event(config: Config, state: State, k: int) -> tuple[State, BubbleEvent]:
    """Event ``k`` on the host: the injection (jitted) and what it did."""
    centre = bubble_centre(config.feedback, k)
    new, (count, mass, energy) = _inject_jit(config, state, jnp.asarray(centre, state.pos.dtype),
                                             jnp.asarray(k, jnp.int32))
    return new, BubbleEvent(index=k, time=float(state.time), centre=tuple(float(c) for c in centre),
                            particles=int(count), mass=float(mass), energy=float(energy))


def with_feedback_fields(config: Config, state: State) -> State:
    """``state`` with the fields of a run with bubbles (none without): no energy injected yet, no event done,
    no particle tagged (kept where the state already has them)."""
    if config.feedback is None:
        return state.replace(injected=None, bubble_tag=None, events_done=None)
    if state.injected is not None:
        return state
    return state.replace(injected=jnp.zeros((), state.entropy.dtype), events_done=jnp.zeros((), jnp.int32),
                         bubble_tag=jnp.zeros(state.pos.shape[0], jnp.int32))


def unit_axis(axis) -> tuple:
    """``axis`` normalised to unit length (3 components)."""
    a = np.zeros(3)
    a[: len(axis)] = np.asarray(axis, np.float64)
    norm = float(np.linalg.norm(a))
    if not math.isfinite(norm) or norm == 0:
        raise ValueError(f"feedback.bubbles.axis = {list(axis)!r}: must be a non-zero vector")
    return tuple(float(x) for x in a / norm)
