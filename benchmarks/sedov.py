"""The Sedov-Taylor blast (``problems.sedov``) with global or hierarchical steps, with or without the limiter:
the shock radius against xi (E t^2 / rho)^(1/5) and the energy at two times (the reference and the measures
are tests/sedov.py's), the (sub-)steps, particle updates, rebuilds, reallocations and the wall time.

    python benchmarks/sedov.py --n-side 32 --stepping hierarchical --limiter 4
    python benchmarks/sedov.py --n-side 32 --stepping hierarchical --limiter 0
    python benchmarks/sedov.py --n-side 32 --stepping global

float32, cells, alpha = 0.8, Balsara off, t = 0.03 and 0.06.  Prints one markdown row per run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from sedov import Sedov, blast_energy, shock_radius  # noqa: E402

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, TimeStepping, problems  # noqa: E402
from jaxsph.runner import simulate  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-side", type=int, default=32)
    ap.add_argument("--stepping", choices=("global", "hierarchical"), default="hierarchical")
    ap.add_argument("--limiter", type=float, default=4.0)
    args = ap.parse_args()
    g = 5.0 / 3.0
    ic = problems.sedov(n_side=args.n_side, gamma=g)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT32, balsara=False,
                 hydro=HydroConfig(gamma=g, neighbour_backend=NeighbourBackend.CELLS,
                                   time_stepping=TimeStepping(args.stepping), timestep_limiter=args.limiter))
    t0 = time.perf_counter()
    snaps, stats = simulate(cfg, Params(alpha=0.8), ic, [0.03, 0.06])
    wall = time.perf_counter() - t0
    ref, e0, n = Sedov(g), float(np.sum(ic.mass * ic.u)), ic.pos.shape[0]
    cells = []
    for s in snaps[1:]:
        t = float(s.time)
        r = shock_radius(s, ic.meta["centre"], ic.meta["spacing"]) / ref.radius(t) - 1
        cells.append(f"t = {t:.2f}: R {100 * r:+.1f} %, E {100 * (blast_energy(s, g) / e0 - 1):+.2f} %, "
                     f"peak rho {float(np.max(s.rho)):.2f}")
    print(f"| {args.n_side}^3 {args.stepping}, limiter {args.limiter:g} | {stats.steps} | {stats.updates / n:.1f} | "
          f"{stats.rebuilds} | {stats.reallocations} | {wall:.0f} s | {'; '.join(cells)} |")


if __name__ == "__main__":
    main()
