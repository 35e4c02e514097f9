"""A 4-member sweep batched with vmap against 4 sequential runs, total wall time, compile included.

The members are 2-D Couette flows (float64) with viscosities 0.05 ... 0.2: shapes agree, so the sweep runs
them in one vmapped program (split over all local devices).  Three ways, each in fresh processes:

- ``sweep``: ``python -m jaxsph sweep couette --vary viscosity.eta=...`` (one process, one compile);
- ``4 runs``: ``python -m jaxsph run couette --set viscosity.eta=...`` four times (what a user would type:
  four imports and four compiles);
- ``4 runs, one process``: the four runs in one Python process through ``jaxsph.cli.main`` (the step
  compiles once, its jit cache serves the other three -- the best sequential case).

Usage: ``python benchmarks/sweep.py [--resolution 40] [--t-end 0.3] [--devices 1]``; ``--devices N`` forces N
host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) for the sweep.  Prints a markdown
table for benchmarks/RESULTS.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

ETAS = (0.05, 0.1, 0.15, 0.2)


def common(resolution: int, t_end: float) -> list[str]:
    return ["--set", "run.dimension=2", "--set", "run.precision='float64'", "--set", f"run.t_end={t_end}",
            "--set", f"output.times=[{t_end}]", "--set", "output.checkpoint_every='never'",
            "--set", f"initial_conditions.params={{resolution = {resolution}, wall = 0.25, length = 0.4}}"]


def timed(cmd, env=None) -> float:
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}")
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=40, help="particles per unit length (spacing 1/res)")
    ap.add_argument("--t-end", type=float, default=0.3)
    ap.add_argument("--devices", type=int, default=1, help="host devices forced for the sweep")
    a = ap.parse_args()
    base = common(a.resolution, a.t_end)
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        if a.devices > 1:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices}"
        t_sweep = timed([py, "-m", "jaxsph", "sweep", "couette", "--quiet", "--out", f"{tmp}/sweep", "--vary",
                         "viscosity.eta=" + ",".join(map(str, ETAS))] + base, env)
        t_seq = sum(timed([py, "-m", "jaxsph", "run", "couette", "--quiet", "--out", f"{tmp}/run{k}",
                           "--set", f"viscosity.eta={eta}"] + base) for k, eta in enumerate(ETAS))
        script = ("import sys; from jaxsph import cli\n"
                  f"base = {base!r}\n"
                  f"for k, eta in enumerate({ETAS!r}):\n"
                  f"    assert cli.main(['run', 'couette', '--quiet', '--out', '{tmp}/one%d' % k,"
                  " '--set', 'viscosity.eta=%r' % eta] + base) == 0\n")
        t_one = timed([py, "-c", script])
        with open(f"{tmp}/sweep/sweep.csv") as f:
            rows = f.read().splitlines()[1:]
        steps = [int(r.rsplit(",", 1)[1]) for r in rows]
    import jax

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}, jax {jax.__version__}"
          f", backend {jax.default_backend()}; 2-D Couette, resolution {a.resolution}, t_end {a.t_end}, "
          f"float64, steps per member {steps}, sweep on {a.devices} device(s)")
    print("\n| 4 members | wall (s, compile + imports included) | sweep speed-up |")
    print("| --- | --- | --- |")
    print(f"| sweep (one vmapped program) | {t_sweep:.1f} | 1 |")
    print(f"| 4 runs (4 processes) | {t_seq:.1f} | {t_seq / t_sweep:.2f} |")
    print(f"| 4 runs, one process (compile shared) | {t_one:.1f} | {t_one / t_sweep:.2f} |")


if __name__ == "__main__":
    main()
