"""The cost of TreePM gravity against clustering (issue 25's performance item): one gravity evaluation of a
cosmological box's particles (gas + dark matter) at its first snapshot (z = 50, a perturbed lattice) and at
its last (z = 0, clustered), timed by pieces -- the long-range mesh, the short-range pairs, a full rebuild of
the gravity list -- with the list's pairs per particle.  The snapshots come from a run of
``benchmarks/cosmology.py --treepm --keep DIR``.

    python benchmarks/cosmology.py --n 16 --treepm --keep /tmp/box16
    python benchmarks/treepm.py /tmp/box16 [--record]

Float32, as the run.  Best of 3 after a warm-up call, in one sitting.
"""
from __future__ import annotations

import argparse
import pathlib
import platform
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def best(fn, *args, repeat=3):
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=pathlib.Path, help="a run directory of benchmarks/cosmology.py --treepm --keep")
    ap.add_argument("--record", action="store_true", help="append the table to benchmarks/RESULTS.md")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxsph import config as config_mod
    from jaxsph import gravity, io, neighbours, stepping, treepm

    spec = config_mod.load(args.run / "params-used.toml")
    snaps = sorted(args.run.glob("snapshot_*.hdf5"))
    rows = []
    for path in (snaps[0], snaps[-1]):
        snap = io.read_snapshot(path)
        hdr = snap["Header"]
        box = (float(np.atleast_1d(hdr["BoxSize"])[0]),) * 3
        pos = np.concatenate([snap["Coordinates"], snap["PartType1"]["Coordinates"]]).astype(np.float32)
        mass = np.concatenate([snap["Masses"], snap["PartType1"]["Masses"]]).astype(np.float32)
        cfg = spec.make_config(box, True, dark_matter=True)
        pm = cfg.pm
        x, m = jnp.asarray(pos), jnp.asarray(mass)
        nb = stepping.allocate_gravity_pairs(cfg, x, None, 1.3)
        n_pairs = int(nb.n_pairs)
        reach = nb.ref_h
        i, j = nb.i, nb.j
        long_range = jax.jit(lambda x, m: gravity.pm_gravity(x, m, box, pm))
        short = jax.jit(lambda x, m, i, j: treepm.short_range_pairs(x, m, i, j, box, True, pm))
        rebuild = jax.jit(lambda nb, x, h: neighbours.rebuild(nb, x, h))
        t_long = best(long_range, x, m)
        t_short = best(short, x, m, i, j)
        t_rebuild = best(rebuild, nb, x, reach)
        cut = pm.short_range_cutoff(box)
        from scipy.spatial import cKDTree
        inside = len(cKDTree(pos, boxsize=box[0]).query_pairs(cut, output_type="ndarray"))
        z = float(hdr["Redshift"])
        rows.append(f"| {len(pos)} | {z:.3g} | {2 * inside / len(pos):.0f} | {2 * n_pairs / len(pos):.0f} | "
                    f"{t_long * 1e3:.0f} ms | {t_short * 1e3:.0f} ms | {t_short / n_pairs * 1e9:.1f} ns | "
                    f"{t_rebuild * 1e3:.0f} ms |")
    head = ("| particles | z | neighbours within rcut r_s (per particle) | listed (with the skin) | "
            "mesh (long range) | pairs (short range) | per listed pair | list rebuild |\n"
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print(f"{args.run}: mesh {pm.grid}^3, softening {pm.softening:g}, r_s = {pm.split_scale(box):g}, "
          f"rcut r_s = {cut:g}")
    print(head)
    for r in rows:
        print(r)
    if args.record:
        with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
            for r in rows:
                f.write(f"{r}  <!-- mesh {pm.grid}^3, {platform.machine()}, Python {platform.python_version()}, "
                        f"jax {jax.__version__}, {time.strftime('%Y-%m-%d')} -->\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
