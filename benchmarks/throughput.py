"""Throughput of the full hydro step (3-D, ~50 neighbours): particle-updates per second.

Set-up: a periodic cubic lattice of n^3 particles jittered by 0.3 spacings, random velocities of rms 0.1 c,
gamma = 5/3, alpha = 0.8 with the Balsara switch.  For each size, precision and neighbour backend it reports
the compile time of the stepping loop and its rate over ``--steps`` steps (rebuilds included, as they
happen; the fastest of ``--repeat`` timings of the same chunk from the same state, and the slowest in
``step_ms_max``, as this shared machine's speed varies).  The loop is the one runs execute:
``runner.run``'s compiled chunk, a ``lax.while_loop`` of steps called once from Python.  (``--per-call``
also times the same steps called one by one from Python, ``per_call_step_ms``: each call then allocates the
step's buffers afresh, and on this machine the kernel's page faults on them cost a third to a half of the
step; see benchmarks/RESULTS.md.)  A breakdown times separately compiled pieces, each repeated inside one
compiled loop in the same way (the faster of two timings): one rebuild, the copy of the interacting pairs
into the step's short list (``pairwise.interacting``; ``compact_ms``), and, on that list, one h solve (from
a 0.1 % perturbed h), the density/div/curl pass and the force pass.  ``pairs_per_particle``: listed pairs
(skin included) per particle; ``interacting_per_particle``: pairs in the step's short list.  Usage:

    python benchmarks/throughput.py --sizes 16 32 --precisions float32 float64 --backends jax_md cells
    python benchmarks/throughput.py --sizes 32 --precisions float32 --backends cells \
        --viscosity none constant braginskii

``--viscosity``: physical viscosity off, constant (eta = zeta = 1e-3) or Braginskii (cgs constants,
f = 1, saturation on, zeta = 1e-3): the velocity-gradient tensor, stresses, entropy sources and viscous
time step join the step.  Prints a markdown table; paste it into benchmarks/RESULTS.md with the machine and
versions it prints.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import (
    Config,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    density,
    hydro,
    initial_state,
    integrate,
    kernels,
    neighbours,
    problems,
    runner,
)
from jaxsph.pairwise import interacting
from jaxsph.state import ViscosityConfig, ViscosityModel
from jaxsph.viscosity import braginskii_constants


def looped(fn, varying, *fixed, repeat=4):
    """Seconds per evaluation of ``fn(*varying, *fixed)`` repeated ``repeat`` times inside one jit-compiled
    loop, as the run loop evaluates the pieces of a step: the loop's buffers are allocated once per call, not
    once per evaluation.  Each evaluation's ``varying`` arguments (the per-particle float arrays: positions,
    h, masses, velocities, ...) are perturbed by 0 x a value of the previous evaluation's output, so that no
    part of an evaluation that depends on them can be hoisted out of the loop or skipped (every pair term
    gathers some of them); the outputs are the loop's carry, so they are materialised as in a step."""
    def first_float(tree):
        return next(x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))

    @jax.jit
    def many(varying, *fixed):
        def body(_, carry):
            var, prev = carry
            eps = 0.0 * first_float(prev).ravel()[0]
            var = tuple(v + eps.astype(v.dtype) for v in var)
            return var, fn(*var, *fixed)

        init = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *varying, *fixed))
        return jax.lax.fori_loop(0, repeat, body, (tuple(varying), init))[1]

    args = (tuple(varying),) + fixed
    jax.block_until_ready(many(*args))   # (compile)
    return timings(lambda: jax.block_until_ready(many(*args)), 2)[0] / repeat   # the faster of two calls


def timings(call, k):
    """(fastest, slowest) wall time in seconds of ``k`` calls of ``call()`` (which must block until done)."""
    walls = []
    for _ in range(k):
        t = time.perf_counter()
        call()
        walls.append(time.perf_counter() - t)
    return min(walls), max(walls)


def viscosity_config(model):
    if model == "none":
        return ViscosityConfig()
    if model == "constant":
        return ViscosityConfig(model=ViscosityModel.CONSTANT)
    c = braginskii_constants({"UnitLength_in_cm": 1.0, "UnitMass_in_g": 1.0, "UnitVelocity_in_cm_per_s": 1.0},
                             0.59, 37.8)
    return ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=c["eta_per_w52"],
                           mfp_coefficient=c["mfp_per_w2"])


def bench(n_side, precision, backend, steps, visc="none", per_call=False, repeat=3):
    ic = problems.uniform_lattice(arrangement="cubic", dimension=3, n_side=n_side, jitter=0.3, seed=1,
                                  velocity_amplitude=0.1 * np.sqrt(5 / 3 * (2 / 3)))
    vcfg = viscosity_config(visc)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision(precision),
                 hydro=HydroConfig(neighbour_backend=NeighbourBackend(backend)), balsara=True, viscosity=vcfg)
    with cfg.precision_scope():
        params = Params(alpha=0.8, eta=1e-3 if visc == "constant" else 0.0,
                        zeta=1e-3 if visc != "none" else 0.0).astype(cfg.dtype)
        state, nb = initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h)
        n = state.n
        # the stepping loop as runs execute it: runner.run's compiled chunk (a lax.while_loop of steps)
        advance = runner._advance_fn(cfg)
        t_inf = jnp.asarray(jnp.inf, cfg.dtype)
        t = time.perf_counter()
        compiled = advance.lower(state, nb, params, t_inf, jnp.int32(steps)).compile()
        compile_s = time.perf_counter() - t

        chunk_fn = [compiled]   # (the jitted ``advance`` once a reallocation has changed the list's shapes)

        def chunk(st, nbs, k):   # k steps; an overflowed list is enlarged and the chunk redone, as in runs
            while True:
                res = chunk_fn[0](st, nbs, params, t_inf, jnp.int32(k))
                jax.block_until_ready(res.state.pos)
                if not bool(res.invalid):
                    assert not (bool(res.bad) or bool(res.h_failed)) and int(res.steps) == k
                    return res
                print(f"warning: N = {n}: the neighbour list was reallocated; this chunk's time includes a "
                      "recompilation", file=sys.stderr)
                nbs, chunk_fn[0] = neighbours.reallocate(nbs, res.nbrs, cfg.hydro.capacity_factor), advance

        warm = chunk(state, nb, 2)
        done = []   # the same chunk from the same state, ``repeat`` times: the same work each time
        wall, wall_max = timings(lambda: done.append(chunk(warm.state, warm.nbrs, steps)), repeat)
        res = done[-1]
        rebuilds = int(res.rebuilds)
        per_call_ms = float("nan")
        if per_call:   # the same steps called one at a time from Python
            step = jax.jit(integrate.make_step(cfg))
            st, nbs, _ = step(warm.state, warm.nbrs, params)
            jax.block_until_ready(st.pos)
            t = time.perf_counter()
            for _ in range(steps):
                st, nbs, _ = step(st, nbs, params)
            jax.block_until_ready(st.pos)
            per_call_ms = 1e3 * (time.perf_counter() - t) / steps
        # breakdown: each piece repeated inside one compiled loop (``looped``)
        n_ngb = kernels.equivalent_neighbours(cfg.hydro.neighbours, 3)
        st = res.state
        nb = res.nbrs
        t_rebuild = looped(lambda x, h, nb_: neighbours.rebuild(nb_, x, h), (st.pos, st.h), nb)
        t_compact = looped(lambda x, h, nb_: interacting(nb_, x, h), (st.pos, st.h), nb)
        geom, active = jax.jit(interacting)(nb, st.pos, st.h)
        tol = integrate.h_tolerance(cfg)
        t_solve = looped(lambda h, m, g: density.solve_h(g, m, h, 3, n_ngb, tol, 40), (st.h * (1 + 1e-3), st.mass),
                         geom)
        full = vcfg.on
        t_dens = looped(lambda h, m, v, g: density.density_pass(g, h, m, v, 3, n_ngb, full), (st.h, st.mass, st.vel),
                        geom)
        dens = jax.jit(lambda g: density.density_pass(g, st.h, st.mass, st.vel, 3, n_ngb, full))(geom)
        t_force = looped(lambda h, m, v, a, g, d: hydro.forces(cfg, g, v, m, a, h, d, params, st.boundary),
                         (st.h, st.mass, st.vel, st.entropy), geom, dens)
        pairs = int(nb.n_pairs)
    return dict(N=n, precision=precision, backend=backend, viscosity=visc, pairs_per_particle=2 * pairs / n,
                interacting_per_particle=2 * int(active) / n, compact_ms=1e3 * t_compact,
                compile_s=compile_s, steps=steps, rebuilds=rebuilds, step_ms=1e3 * wall / steps,
                step_ms_max=1e3 * wall_max / steps,
                per_call_step_ms=per_call_ms,
                updates_per_s=n * steps / wall, rebuild_ms=1e3 * t_rebuild, solve_ms=1e3 * t_solve,
                density_ms=1e3 * t_dens, force_ms=1e3 * t_force)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--precisions", nargs="+", default=["float32", "float64"])
    ap.add_argument("--backends", nargs="+", default=["jax_md", "cells"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--viscosity", nargs="+", default=["none"], choices=["none", "constant", "braginskii"])
    ap.add_argument("--repeat", type=int, default=3,
                    help="time the stepping chunk this many times from the same state; report the fastest "
                         "(step_ms, updates_per_s) and the slowest (step_ms_max)")
    ap.add_argument("--per-call", action="store_true",
                    help="also time the same steps called one at a time from Python (per_call_step_ms)")
    args = ap.parse_args()
    import jaxlib

    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
          f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, python {platform.python_version()}")
    cols = (["N", "precision", "backend", "viscosity", "pairs_per_particle", "interacting_per_particle",
             "compile_s", "steps", "rebuilds", "step_ms", "step_ms_max", "updates_per_s"]
            + (["per_call_step_ms"] if args.per_call else [])
            + ["rebuild_ms", "compact_ms", "solve_ms", "density_ms", "force_ms"])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for n_side in args.sizes:
        for prec in args.precisions:
            for be in args.backends:
                for visc in args.viscosity:
                    r = bench(n_side, prec, be, args.steps, visc, args.per_call, args.repeat)
                    print("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c])
                                            for c in cols) + " |", flush=True)


if __name__ == "__main__":
    main()
