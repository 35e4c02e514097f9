"""One run over 1, 2, 4, ... devices (``run.devices``, ``jaxsph.domains``): time per step and the share of it
spent in exchanges (issue 28).

Set-up (as benchmarks/throughput.py): a periodic cubic lattice of n^3 particles jittered by 0.3 spacings,
random velocities of rms 0.1 c, gamma = 5/3, alpha = 0.8 with Balsara, the ``cells`` backend.  Each device
count runs in its own process (``XLA_FLAGS=--xla_force_host_platform_device_count=D``: on a CPU the "devices"
share its cores, so only the overhead is measurable).  Per row: one chunk of ``--steps`` steps through
``runner.run`` (compiled first, then timed from the same state: the faster of ``--repeat``), particle-updates
per second, the particles each domain evaluates (its own + ghosts) over its own, and ``exchange_ms``: the
step's collectives alone (the ghost assembly, seven syncs of a field and the time step's gather; a separate
program repeating them) and their share of the step.  ``--pm GRID``: with periodic PM self-gravity on a
GRID^3 mesh (``jaxsph.slab_pm`` on several devices: the mesh in slabs) and as many dark-matter particles as
gas, on a lattice offset by half a spacing.  Usage:

    python benchmarks/scaling.py --sizes 32 64 --devices 1 2 4 --precision float32
    python benchmarks/scaling.py --sizes 32 --devices 1 2 4 --pm 32

Prints a markdown table (and the machine and versions) for benchmarks/RESULTS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


def child(devices: int, n: int, steps: int, repeat: int, precision: str, pm_grid: int = 0) -> dict:
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxsph import Config, HydroConfig, Params, Precision, domains, initial_state, problems, runner
    from jaxsph.gravity import PMConfig

    prec = Precision(precision)
    if prec is Precision.FLOAT64:
        jax.config.update("jax_enable_x64", True)
    ic = problems.uniform_lattice(dimension=3, n_side=n, arrangement="cubic")
    rng = np.random.default_rng(0)
    dx = 1.0 / n
    pos = np.mod(ic.pos + rng.uniform(-0.3, 0.3, ic.pos.shape) * dx, 1.0)
    gamma = 5.0 / 3.0
    c = np.sqrt(gamma * (gamma - 1.0) * ic.u[0])
    vel = rng.normal(0.0, 0.1 * c / np.sqrt(3.0), pos.shape)
    pm = PMConfig(grid=pm_grid, periodic=True, softening=0.5 / n) if pm_grid else None
    config = Config(dimension=3, box=ic.box, periodic=True, precision=prec,
                    hydro=HydroConfig(gamma=gamma, neighbour_backend="cells"), pm=pm)
    params = Params()
    # (G = 1 and a unit mean density: a free-fall time of 1, against a sound crossing of the box of ~1.3)
    dm = None if pm is None else dict(pos=np.mod(pos + 0.5 * dx, 1.0), vel=vel.copy(), mass=ic.mass.copy(),
                                      ids=np.arange(n**3, 2 * n**3))
    with config.precision_scope():
        state, nbrs = initial_state(config, params, pos, ic.mass, ic.u, vel=vel, dm=dm)
        t_stop = jnp.asarray(1e9, config.dtype)
        if devices == 1:
            advance = runner._advance_fn(config)
            dec = None
        else:
            dec = domains.Decomposed(config, devices)
            def advance(*args):
                return runner.ChunkResult(**dec.advance(*args))
        k = jnp.asarray(steps, jnp.int32)
        res = advance(state, nbrs, params.astype(config.dtype), t_stop, k)   # compile (+ any enlargement)
        jax.block_until_ready(res.state.pos)
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = advance(state, nbrs, params.astype(config.dtype), t_stop, k)
            jax.block_until_ready(res.state.pos)
            best = min(best, time.perf_counter() - t0)
        row = dict(devices=devices, n=n ** 3, steps=int(res.steps), step_ms=1e3 * best / int(res.steps),
                   updates_per_s=n ** 3 * int(res.steps) / best, local_over_own=1.0, exchange_ms=0.0)
        if dec is not None:
            lay = dec.layout
            blocks, _, _, centres = domains.split(state, devices, lay.capacity, lay.dm_capacity)
            blocks = dec._on_devices(blocks)
            centres = jnp.asarray(centres, config.dtype)
            sel_fn = domains._programs(config, lay, dec.mesh, "select")
            _, loc_h = sel_fn(blocks, centres)
            live_local = int(np.sum(np.asarray(loc_h) > 1e-2 * float(np.median(np.asarray(state.h)))))
            row["local_over_own"] = live_local / n ** 3
            xfn = domains._programs(config, lay, dec.mesh, "exchange")
            reps = 20
            jax.block_until_ready(xfn(blocks, centres, reps))
            bx = float("inf")
            for _ in range(repeat):
                t0 = time.perf_counter()
                jax.block_until_ready(xfn(blocks, centres, reps))
                bx = min(bx, time.perf_counter() - t0)
            row["exchange_ms"] = 1e3 * bx / reps
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[32])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--precision", default="float32", choices=["float32", "float64"])
    p.add_argument("--pm", type=int, default=0, help="periodic PM gravity on this grid, with dark matter")
    p.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child[0], a.child[1], a.steps, a.repeat, a.precision, a.pm)))
        return 0
    rows = []
    for n in a.sizes:
        for d in a.devices:
            out = subprocess.run([sys.executable, __file__, "--child", str(d), str(n), "--steps", str(a.steps),
                                  "--repeat", str(a.repeat), "--precision", a.precision, "--pm", str(a.pm)],
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(rows[-1], file=sys.stderr, flush=True)
    import jax
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.platform()}; python "
          f"{platform.python_version()}, jax {jax.__version__}; {a.precision}; {a.steps} steps per chunk"
          + (f"; PM on {a.pm}^3 with as many dark-matter particles as gas" if a.pm else ""))
    print()
    print("| particles | devices | step ms | particle-updates/s | evaluated / own | exchange ms | exchange share |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        share = r["exchange_ms"] / r["step_ms"] if r["devices"] > 1 else 0.0
        print(f"| {r['n']} | {r['devices']} | {r['step_ms']:.1f} | {r['updates_per_s']:.3g} | "
              f"{r['local_over_own']:.2f} | {r['exchange_ms']:.2f} | {100 * share:.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
