"""Elementwise per-particle work evaluated on a subset of the particles: a hierarchical sub-step's active
particles gathered into one of a few fixed capacities (``on_subset``), so that work whose cost per particle is
high (a Newton solve per particle: radiative cooling, the star-formation model) follows the active fraction
instead of N.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

#: the capacities, as fractions of the particles, of the per-particle source terms of a sub-step evaluated on
#: its active particles alone (``on_subset``): a handful of compiled variants for every active fraction
FRACTIONS = (1 / 64, 1 / 8)
#: below this many particles the source terms are evaluated for everyone (no variants to compile)
MIN_PARTICLES = 2048


def on_subset(mask, fn, args, defaults, fractions=FRACTIONS):
    """``fn(mask, *args)`` (each arg and each output (N,); the outputs are those of an elementwise
    computation, ``defaults`` where not ``mask``) evaluated only for the entries where ``mask``: they are
    gathered into the shortest of a few capacities (``fractions`` of N) that holds them, ``fn`` is called on
    those, and its results are scattered into ``defaults``; with more entries than the largest capacity, on
    everyone.  The cost of expensive per-particle work of a hierarchical sub-step (cooling, star formation)
    then follows its active fraction; the values are those of the evaluation on everyone (to the bit, in
    tests/test_cooling.py; their derivatives to round-off).  A ``jax.lax.switch``: traced once per capacity,
    and differentiable."""
    n = mask.shape[0]
    caps = sorted({int(-(-n * f // 1)) for f in fractions if n * f >= 1 and -(-n * f // 1) < n})

    def everyone(mask, args, defaults):
        return tuple(jnp.where(mask, out, d) for out, d in zip(fn(mask, *args), defaults))

    if n < MIN_PARTICLES or not caps:
        return everyone(mask, args, defaults)

    def subset(cap):
        def run(mask, args, defaults):
            idx = jnp.nonzero(mask, size=cap, fill_value=n)[0]
            at = jnp.minimum(idx, n - 1)
            outs = fn(idx < n, *(a[at] for a in args))
            return tuple(d.at[idx].set(jnp.where(idx < n, out, d[at]), mode="drop")
                         for out, d in zip(outs, defaults))
        return run

    count = jnp.sum(mask, dtype=jnp.int32)
    which = sum((count > c).astype(jnp.int32) for c in caps)
    return jax.lax.switch(which, [subset(c) for c in caps] + [everyone], mask, tuple(args), tuple(defaults))
