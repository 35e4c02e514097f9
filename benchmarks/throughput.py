"""Throughput of the full hydro step (3-D, ~50 neighbours): particle-updates per second.

Set-up: a periodic cubic lattice of n^3 particles jittered by 0.3 spacings, random velocities of rms 0.1 c,
gamma = 5/3, alpha = 0.8 with the Balsara switch.  For each size, precision and neighbour backend it reports
the compile time of the step, the stepping rate over ``--steps`` steps (rebuilds included, as they happen),
and a breakdown from separately jitted pieces: one rebuild, the copy of the interacting pairs into the
step's short list (``pairwise.interacting``; ``compact_ms``), and, on that list, one h solve (from the
previous h), the density/div/curl pass and the force pass.  ``pairs_per_particle``: listed pairs (skin
included) per particle; ``interacting_per_particle``: pairs in the step's short list.  Usage:

    python benchmarks/throughput.py --sizes 16 32 --precisions float32 float64 --backends jax_md cells
    python benchmarks/throughput.py --sizes 32 --precisions float32 --backends cells \
        --viscosity none constant braginskii

``--viscosity``: physical viscosity off, constant (eta = zeta = 1e-3) or Braginskii (cgs constants,
f = 1, saturation on, zeta = 1e-3): the velocity-gradient tensor, stresses, entropy sources and viscous
time step join the step.  Prints a markdown table; paste it into benchmarks/RESULTS.md with the machine and versions it prints.
"""
from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision
from jaxsph import density, hydro, integrate, kernels, neighbours, problems
from jaxsph.pairwise import interacting
from jaxsph.state import ViscosityConfig, ViscosityModel
from jaxsph.viscosity import braginskii_constants


def timed(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    for _ in range(repeat):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / repeat


def viscosity_config(model):
    if model == "none":
        return ViscosityConfig()
    if model == "constant":
        return ViscosityConfig(model=ViscosityModel.CONSTANT)
    c = braginskii_constants({"UnitLength_in_cm": 1.0, "UnitMass_in_g": 1.0, "UnitVelocity_in_cm_per_s": 1.0},
                             0.59, 37.8)
    return ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=c["eta_per_w52"],
                           mfp_coefficient=c["mfp_per_w2"])


def bench(n_side, precision, backend, steps, visc="none"):
    ic = problems.uniform_lattice(dimension=3, n_side=n_side, jitter=0.3, seed=1,
                                  velocity_amplitude=0.1 * np.sqrt(5 / 3 * (2 / 3)))
    vcfg = viscosity_config(visc)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision(precision),
                 hydro=HydroConfig(neighbour_backend=NeighbourBackend(backend)), balsara=True, viscosity=vcfg)
    with cfg.precision_scope():
        params = Params(alpha=0.8, eta=1e-3 if visc == "constant" else 0.0,
                        zeta=1e-3 if visc != "none" else 0.0).astype(cfg.dtype)
        state, nb = integrate.initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h)
        n = state.n
        step = jax.jit(integrate.make_step(cfg))
        t = time.perf_counter()
        compiled = step.lower(state, nb, params).compile()
        compile_s = time.perf_counter() - t
        st, nbs = state, nb
        st, nbs, _ = compiled(st, nbs, params)  # warm
        jax.block_until_ready(st.pos)
        r0 = int(nbs.rebuilds)
        t = time.perf_counter()
        for _ in range(steps):
            st, nbs, info = compiled(st, nbs, params)
        jax.block_until_ready(st.pos)
        wall = time.perf_counter() - t
        rebuilds = int(nbs.rebuilds) - r0
        # breakdown
        n_ngb = kernels.equivalent_neighbours(cfg.hydro.neighbours, 3)
        t_rebuild = timed(jax.jit(neighbours.rebuild), nb, state.pos, state.h)
        compact = jax.jit(interacting)
        t_compact = timed(compact, nb, state.pos, state.h)
        geom, active = compact(nb, state.pos, state.h)
        tol = integrate.h_tolerance(cfg)
        t_solve = timed(jax.jit(lambda g, h: density.solve_h(g, state.mass, h, 3, n_ngb, tol, 40)), geom,
                        state.h * (1 + 1e-3))
        full = vcfg.on
        t_dens = timed(jax.jit(lambda g, h: density.density_pass(g, h, state.mass, state.vel, 3, n_ngb, full)),
                       geom, state.h)
        dens = density.density_pass(geom, state.h, state.mass, state.vel, 3, n_ngb, full)
        t_force = timed(jax.jit(lambda g, d: hydro.forces(cfg, g, state.vel, state.mass, state.entropy, state.h, d,
                                                          params, state.boundary)), geom, dens)
        pairs = int(nb.n_pairs)
    return dict(N=n, precision=precision, backend=backend, viscosity=visc, pairs_per_particle=2 * pairs / n,
                interacting_per_particle=2 * int(active) / n, compact_ms=1e3 * t_compact,
                compile_s=compile_s, steps=steps, rebuilds=rebuilds, step_ms=1e3 * wall / steps,
                updates_per_s=n * steps / wall, rebuild_ms=1e3 * t_rebuild, solve_ms=1e3 * t_solve,
                density_ms=1e3 * t_dens, force_ms=1e3 * t_force)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--precisions", nargs="+", default=["float32", "float64"])
    ap.add_argument("--backends", nargs="+", default=["jax_md", "cells"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--viscosity", nargs="+", default=["none"], choices=["none", "constant", "braginskii"])
    args = ap.parse_args()
    import jaxlib

    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
          f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, python {platform.python_version()}")
    cols = ["N", "precision", "backend", "viscosity", "pairs_per_particle", "interacting_per_particle", "compile_s",
            "steps", "rebuilds", "step_ms", "updates_per_s", "rebuild_ms", "compact_ms", "solve_ms", "density_ms",
            "force_ms"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for n_side in args.sizes:
        for prec in args.precisions:
            for be in args.backends:
                for visc in args.viscosity:
                    r = bench(n_side, prec, be, args.steps, visc)
                    print("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c])
                                            for c in cols) + " |", flush=True)


if __name__ == "__main__":
    main()
