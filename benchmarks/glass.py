"""What a relaxed glass costs to make (``jaxsph.glass``, issue 27): FIRE steps and wall time to the default
tolerance (1e-8 c^2 / spacing) for periodic glasses of a few sizes, float64 (the relaxation always is),
N_ngb = 50, gamma = 5/3, the cache off.  Prints a markdown table to paste into RESULTS.md.

    python benchmarks/glass.py                        # 2-D 32^2, 3-D 32 x 8 x 8 and 16^3
    python benchmarks/glass.py --shapes 64x8x8 --seeds 0 1
"""
from __future__ import annotations

import argparse
import platform
import time


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["32x32", "32x8x8", "16x16x16"],
                        help="counts per side, e.g. 32x8x8 (one particle per unit cell)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    args = parser.parse_args(argv)

    import jax

    from jaxsph import glass

    print(f"jax {jax.__version__}, {platform.machine()}, {jax.devices()[0].device_kind}")
    print("| shape | N | seed | FIRE steps | wall (s) | steps/s | particle-steps/s | largest accel (c²/Δx) | "
          "SPH density scatter |")
    print("|---|---|---|---|---|---|---|---|---|")
    for shape in args.shapes:
        counts = [int(c) for c in shape.split("x")]
        n = 1
        for c in counts:
            n *= c
        for seed in args.seeds:
            t0 = time.perf_counter()
            g = glass.periodic(tuple(float(c) for c in counts), 1.0, seed=seed, cache=False)
            wall = time.perf_counter() - t0
            print(f"| {shape} | {n} | {seed} | {g.iterations} | {wall:.1f} | {g.iterations / wall:.0f} | "
                  f"{n * g.iterations / wall:.3g} | {g.max_accel:.2g} | {100 * g.density_scatter:.2f} % |",
                  flush=True)


if __name__ == "__main__":
    main()
