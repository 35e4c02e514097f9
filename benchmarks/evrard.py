"""Energy conservation of the Evrard (1988) collapse: isolated PM self-gravity + SPH together (issue 6).

Runs the built-in ``evrard`` preset (G = M = R = 1, u = 0.05, float64, isolated PM, the ``auto`` neighbour
backend: ``cells``) through the command line, to ``--t-end`` (default 1.2: maximum compression, the peak of
the thermal energy, is near t = 0.8-1.0), then reads its statistics.csv and prints a table of E_kin,
E_therm, E_pot and E_total against time with |E(t) - E(0)| / |E(0)|, the time of maximum compression and the
worst energy error up to it and up to the end.  Usage:

    python benchmarks/evrard.py --n 10000 --grid 64            # the issue's size (long on 2 cores)
    python benchmarks/evrard.py --n 2000 --grid 32 --t-end 1.2  # a few minutes

Prints markdown for benchmarks/RESULTS.md with the machine and versions.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import tempfile
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10000, help="gas particles (default 10000)")
    ap.add_argument("--grid", type=int, default=64, help="PM mesh per side (default 64)")
    ap.add_argument("--t-end", type=float, default=1.2)
    ap.add_argument("--every", type=int, default=10, help="steps between rows of statistics.csv")
    ap.add_argument("--out", default=None, help="run directory (default: a temporary one)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="further config overrides, as for `python -m jaxsph run --set` (repeatable)")
    a = ap.parse_args()

    import jax

    from jaxsph import cli

    out = Path(a.out or tempfile.mkdtemp(prefix="evrard-"))
    args = ["run", "evrard", "--out", str(out),
            "--set", f"initial_conditions.params.n_gas={a.n}", "--set", f"gravity.pm.grid={a.grid}",
            "--set", f"run.t_end={a.t_end}", "--set", f"output.times=[{a.t_end}]",
            "--set", f"output.statistics_every={a.every}"]
    for kv in a.set:
        args += ["--set", kv]
    t0 = time.perf_counter()
    rc = cli.main(args)
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"the run failed (exit {rc}); see {out}/log.txt")
    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(out / "statistics.csv"))]
    e0 = rows[0]["E_total"]
    err = [abs(r["E_total"] - e0) / abs(e0) for r in rows]
    k_max = max(range(len(rows)), key=lambda k: rows[k]["E_therm"])
    steps = int(rows[-1]["step"])
    print(f"\nmachine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"jax {jax.__version__}, backend {jax.default_backend()}; evrard preset, float64, n_gas = {a.n} requested, "
          f"isolated PM {a.grid}^3{''.join('; ' + kv for kv in a.set)}; {steps} steps, {wall:.0f} s wall "
          "(compilation included)")
    print(f"maximum compression (peak E_therm = {rows[k_max]['E_therm']:.4f}) at t = {rows[k_max]['time']:.3f}; "
          f"max |dE|/|E0| up to it {max(err[:k_max + 1]):.2e}, up to t = {rows[-1]['time']:.3f} {max(err):.2e}")
    print("\n| t | step | E_kin | E_therm | E_pot | E_total | \\|E - E0\\| / \\|E0\\| |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    stride = max(1, len(rows) // 12)
    for k in sorted(set(range(0, len(rows), stride)) | {k_max, len(rows) - 1}):
        r = rows[k]
        print(f"| {r['time']:.3f} | {int(r['step'])} | {r['E_kin']:.4f} | {r['E_therm']:.4f} | {r['E_pot']:.4f} | "
              f"{r['E_total']:.5f} | {err[k]:.1e} |")


if __name__ == "__main__":
    main()
