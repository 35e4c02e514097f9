"""Cost of one PM gravity solve (jaxsph.gravity.pm_gravity) against mesh size and particle number.

Uniform random particles in a unit cube, TSC assignment, 4-point differences (periodic) or the zero-padded
isolated solve; one jit-compiled call (assignment, FFTs, forces, interpolation), timed after compilation as
the mean of ``--repeat`` calls.  Usage:

    python benchmarks/pm.py --grids 32 64 128 --particles 10000 100000 1000000 --precision float32

Prints a markdown table for benchmarks/RESULTS.md with the machine and versions.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.gravity import PMConfig, pm_gravity_jit


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--particles", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--precision", choices=["float32", "float64"], default="float32")
    ap.add_argument("--isolated", action="store_true", help="also time the isolated (zero-padded) solve")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    x64 = a.precision == "float64"
    dtype = jnp.float64 if x64 else jnp.float32
    rows = []
    with jax.enable_x64(x64):
        rng = np.random.default_rng(0)
        for periodic in ([True, False] if a.isolated else [True]):
            for grid in a.grids:
                for n in a.particles:
                    pos = jnp.asarray(rng.uniform(0.25 if not periodic else 0.0, 0.75 if not periodic else 1.0,
                                                  (n, 3)), dtype)
                    mass = jnp.full(n, 1.0 / n, dtype)
                    pm = PMConfig(grid=grid, periodic=periodic)
                    t = time.perf_counter()
                    jax.block_until_ready(pm_gravity_jit(pos, mass, box=(1.0, 1.0, 1.0), pm=pm))
                    t_compile = time.perf_counter() - t
                    t = time.perf_counter()
                    for _ in range(a.repeat):
                        out = pm_gravity_jit(pos, mass, box=(1.0, 1.0, 1.0), pm=pm)
                    jax.block_until_ready(out)
                    dt = (time.perf_counter() - t) / a.repeat
                    rows.append((("periodic" if periodic else "isolated"), grid, n, t_compile, dt))
                    print(rows[-1], flush=True)
    print(f"\nmachine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"jax {jax.__version__}, backend {jax.default_backend()}, {a.precision}, TSC, fd4")
    print("\n| boundary | mesh | particles | first call (s, compile) | per solve (s) |")
    print("| --- | --- | --- | --- | --- |")
    for kind, grid, n, tc, dt in rows:
        print(f"| {kind} | {grid}³ | {n:,} | {tc:.2f} | {dt:.4f} |")


if __name__ == "__main__":
    main()
