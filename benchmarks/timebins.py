"""Hierarchical time steps (jaxsph.timebins): what a sub-step costs against its active fraction, and the wall
time of whole runs with global against hierarchical steps.

1. Sub-step cost (``--n-side``, default 32^3; float32, cells, AV with Balsara off): a periodic lattice
   with random velocities (rms 0.1 c, so every pass has work), its bins set so that a random fraction f of
   the particles ends its step at the next tick (f = ``--fractions``).  One sub-step is timed (compiled
   once, the median of ``--repeat`` calls on the same input: no rebuild; the neighbour list donated, as a
   run's loop carries it), against one global step of the same state.
2. Whole runs (``--runs``, e.g. ``sedov:32`` or ``hydrostatic_nfw:20000``): ``python -m jaxsph run <problem>``
   with ``hydro.time_stepping`` global and hierarchical, alternately, ``--repeat-runs`` times each, with
   the wall time of the process, and from its ``--verbose`` log the stepping wall time (compiling the chunk
   program included), the time spent compiling, the (sub-)steps, rebuilds and particle updates.

    python benchmarks/timebins.py                        # sub-step cost at 32^3
    python benchmarks/timebins.py --runs sedov:32 --fractions

Prints markdown tables; paste them into benchmarks/RESULTS.md with the machine line it prints.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time

import numpy as np


def substep_costs(n_side: int, fractions, repeat: int):
    import jax
    import jax.numpy as jnp

    from jaxsph import (
        Config,
        HydroConfig,
        NeighbourBackend,
        Params,
        Precision,
        TimeStepping,
        initial_state,
        problems,
        timebins,
    )
    from jaxsph.integrate import make_step

    ic = problems.uniform_lattice(arrangement="cubic",
                                  dimension=3, n_side=n_side, velocity_amplitude=0.1 * np.sqrt(5 / 3))
    rows = []
    hydro = dict(neighbour_backend=NeighbourBackend.CELLS)
    cfg_g = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT32, balsara=False,
                   hydro=HydroConfig(**hydro))
    cfg_h = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT32, balsara=False,
                   hydro=HydroConfig(**hydro, time_stepping=TimeStepping.HIERARCHICAL))
    params = Params(alpha=0.8)
    state, nb = initial_state(cfg_g, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h)
    n = state.pos.shape[0]

    def fresh(tree):
        return jax.block_until_ready(jax.tree.map(lambda a: a.copy() if isinstance(a, jax.Array) else a, tree))

    def timed(fn, st):
        # the list is donated, as in a run, where a chunk's loop carries it and updates it in place (without
        # donation every call would copy its ~16 MB of pair indices into the output)
        out = jax.block_until_ready(fn(st, fresh(nb), params))
        ts = []
        for _ in range(repeat):
            lst = fresh(nb)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(st, lst, params))
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)), out

    t_global, _ = timed(jax.jit(make_step(cfg_g), donate_argnums=1), state)
    rows.append(("global step", n, t_global, 1.0))
    step_h = jax.jit(make_step(cfg_h), donate_argnums=1)
    rng = np.random.default_rng(0)
    quarter = timebins.FULL // 4
    for f in fractions:
        k = max(1, int(round(f * n)))
        active = np.zeros(n, bool)
        active[rng.choice(n, k, replace=False)] = True
        dt = float(jnp.min(2 * cfg_g.hydro.courant * state.h / state.vsig))
        st = timebins.with_bins(state).replace(
            bin_level=jnp.asarray(np.where(active, 2, 1), jnp.int32), bin_begin=jnp.zeros(n, jnp.int32),
            bin_end=jnp.asarray(np.where(active, quarter, 2 * quarter), jnp.int32),
            bin_tick=jnp.ones((), jnp.int32), cycle_start=state.time, cycle_end=state.time + 4 * dt)
        t, (_, _, info) = timed(step_h, st)
        assert int(info.updates) == k and bool(info.finite)
        rows.append((f"hierarchical, {100 * f:g} % active", k, t, t / t_global))
    return rows


def run_wall(problem: str, size: str, time_stepping: str, folder: str):
    key = {"sedov": "n_side", "hydrostatic_nfw": "n_gas", "evrard": "n_gas"}.get(problem, "resolution")
    cmd = [sys.executable, "-m", "jaxsph", "run", problem, "--out", folder, "--verbose",
           "--set", f"initial_conditions.params.{key}={size}", "--set", f"hydro.time_stepping={time_stepping!r}"
           .replace("'", '"')]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        return dict(wall=wall, error=(r.stderr or r.stdout).strip().splitlines()[-1])
    m = re.search(r"done: (\d+) steps .*?, (\d+) neighbour rebuilds \((\d+) partial\), ([\d.]+) s wall", r.stdout)
    u = re.search(r"([\d.e+]+) particle-updates", r.stdout)
    c = re.search(r"(\d+) programs compiled, (\d+) loaded from the compilation cache \(([\d.]+) s\)", r.stdout)
    stepping = float(m.group(4))
    return dict(wall=wall, steps=int(m.group(1)), rebuilds=int(m.group(2)), partial=int(m.group(3)), stepping=stepping,
                updates=float(u.group(1)) * stepping if u else float("nan"),
                compile=f"{c.group(3)} s ({c.group(2)} cached)" if c else "?")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-side", type=int, default=32)
    ap.add_argument("--fractions", type=float, nargs="*", default=[0.01, 0.1, 1.0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--runs", nargs="*", default=[])
    ap.add_argument("--repeat-runs", type=int, default=1)
    args = ap.parse_args()
    import jax

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; python "
          f"{platform.python_version()}, jax {jax.__version__}; float32")
    if args.fractions:
        rows = substep_costs(args.n_side, args.fractions, args.repeat)
        print(f"\n| {args.n_side}^3 | active particles | time | / global step |\n| --- | ---: | ---: | ---: |")
        for name, k, t, ratio in rows:
            print(f"| {name} | {k} | {1e3 * t:.1f} ms | {ratio:.3f} |")
    if args.runs:
        print("\n| problem | stepping | wall | stepping wall | compiling | (sub-)steps | rebuilds | updates |\n"
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        with tempfile.TemporaryDirectory() as tmp:
            for spec in args.runs:
                problem, size = spec.split(":")
                for rep in range(args.repeat_runs):
                    for ts in ("global", "hierarchical"):
                        r = run_wall(problem, size, ts, os.path.join(tmp, f"{problem}_{ts}_{rep}"))
                        if "error" in r:
                            print(f"| {spec} | {ts} | {r['wall']:.1f} s | failed: {r['error']} | | |")
                        else:
                            print(f"| {spec} | {ts} | {r['wall']:.1f} s | {r['stepping']:.1f} s | {r['compile']} | "
                                  f"{r['steps']} | {r['rebuilds']} ({r['partial']} partial) | {r['updates']:.3g} |",
                                  flush=True)


if __name__ == "__main__":
    main()
