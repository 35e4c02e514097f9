"""The cost of one neighbour-list rebuild (search + compaction into the list, ``neighbours.rebuild`` jitted
alone) on the peers' 3-D Sod tube (``peers_sod3d.py``'s initial conditions, N = 104 976: a dense lattice
next to a sparse one, so the search's width groups differ) and a 32^3 lattice jittered by 0.05 spacings,
float32, at the host-solved smoothing lengths (48 neighbours) and skin 0.1.  Reports the listed pairs, the
``cells`` capacities (fullest cell, then the candidates read per trip by each width group), the host
allocation time and the fastest and slowest of ``--repeat`` rebuilds.  To compare two versions of the code,
run it alternately with ``PYTHONPATH`` pointing at each checkout in one sitting (this machine's speed
varies).  Usage:

    python benchmarks/rebuild.py --backends cells levels --repeat 3
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import density, neighbours

sys.path.insert(0, str(Path(__file__).parent))
import peers_sod3d as peers  # noqa: E402


def problems():
    """(name, positions, box, masses) of the two lists timed."""
    left, right = peers.lattice(0.0, 1.0, peers.LEFT["n"], peers.BOX), peers.lattice(1.0, 2.0, peers.RIGHT["n"],
                                                                                       peers.BOX)
    pos = np.concatenate([left, right])
    yield "peers' 3-D Sod", pos, peers.BOX, np.full(len(pos), peers.LEFT["rho"] * 0.25 / len(left))
    rng = np.random.default_rng(0)
    g = (np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / 32
    g = np.mod(g + rng.normal(0, 0.05 / 32, g.shape), 1.0)
    yield "32^3 lattice", g, (1.0, 1.0, 1.0), np.full(len(g), 1.0 / len(g))


def bench(name, pos, box, mass, backend, repeat):
    h = density.host_smoothing_lengths(pos, mass, box, True, 3, 48)
    x, hh = jnp.asarray(pos, jnp.float32), jnp.asarray(h, jnp.float32)
    t = time.perf_counter()
    nb = neighbours.allocate(box, True, x, hh, skin=0.1, backend=backend)
    alloc = time.perf_counter() - t
    rebuild = jax.jit(neighbours.rebuild)
    jax.block_until_ready(rebuild(nb, x, hh).i)   # (compile)
    walls = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(rebuild(nb, x, hh).i)
        walls.append(time.perf_counter() - t)
    caps = getattr(nb.data, "cell_capacity", "")
    return dict(list=name, N=pos.shape[0], backend=backend, pairs=int(nb.n_pairs), capacities=str(caps),
                allocate_s=alloc, rebuild_ms=1e3 * min(walls), rebuild_ms_max=1e3 * max(walls))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", nargs="+", default=["cells"])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    import jaxlib

    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
          f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, python {platform.python_version()}")
    cols = ["list", "N", "backend", "pairs", "capacities", "allocate_s", "rebuild_ms", "rebuild_ms_max"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for name, pos, box, mass in problems():
        for backend in args.backends:
            r = bench(name, pos, box, mass, backend, args.repeat)
            print("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |",
                  flush=True)


if __name__ == "__main__":
    main()
