"""The C codes' own 3-D Sod tube, end to end through ``python -m jaxsph run`` (start-up, steps, rebuilds).

The problem (issue 21, as SWIFT and GADGET-2 were timed on it): a periodic 2 x 0.5 x 0.5 box, left half
(0 <= x < 1) rho = 1, P = 1 on a cubic lattice of spacing 1/72, right half rho = 0.125, P = 0.1 on 1/36, equal
masses, N = 104 976, gamma = 5/3, 48 neighbours, alpha = 0.8 with the Balsara switch, t_end = 0.2.  (Periodic
in x, so the tube has a second contact at x = 0 / 2; the shock of the x = 1 interface is measured.)

The script writes these initial conditions (GADGET layout, ``ics.hdf5``: the file SWIFT and GADGET-2 read
too) and a configuration, then runs jaxsph ``--repeat`` times in a row: the first run starts with an empty
compilation cache (cold), the later ones find its programs (warm).  For each run it reports the wall time
to t_end (of the whole process), the start-up (from the run's ``--verbose`` log: the command's start to its
initial state, plus compiling or loading the chunk of steps: the time before the first step), the steps and
rebuilds, the stepping rate, and the post-shock density plateau (median rho of 1.22 < x < 1.32 at t_end;
exact 0.2298).  ``--swift`` / ``--gadget`` take a command line for a peer built outside the repository
(``{ics}`` is replaced by the initial conditions file); they are timed alternately with jaxsph.

    python benchmarks/peers_sod3d.py                       # float32, cells, courant 0.1 (= GADGET-2's CourantFac 0.1)
    python benchmarks/peers_sod3d.py --courant 0.05 --repeat 2
    python benchmarks/peers_sod3d.py --scale 0.5           # twice the spacing: N / 8, for a quick look

Prints a markdown table; paste it into benchmarks/RESULTS.md with the machine and versions it prints.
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
from pathlib import Path

import h5py
import numpy as np

GAMMA = 5.0 / 3.0
LEFT = dict(rho=1.0, p=1.0, n=72)      # particles per unit length
RIGHT = dict(rho=0.125, p=0.1, n=36)
BOX = (2.0, 0.5, 0.5)
T_END = 0.2
PLATEAU = (1.22, 1.32)
EXACT_PLATEAU = 0.2298


def lattice(x0, x1, n, box):
    """Cubic lattice of spacing 1/n filling x0 <= x < x1 and the box's y, z (cell centres)."""
    d = 1.0 / n
    xs = x0 + d * (np.arange(int(round((x1 - x0) * n))) + 0.5)
    ys = d * (np.arange(int(round(box[1] * n))) + 0.5)
    zs = d * (np.arange(int(round(box[2] * n))) + 0.5)
    return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)


def write_ics(path: Path, scale: float = 1.0) -> int:
    """The tube's initial conditions in the GADGET layout (/Header, /PartType0); returns N."""
    nl, nr = LEFT["n"] * scale, RIGHT["n"] * scale
    if abs(nr - round(nr)) > 1e-9 or round(nr) % 2:
        raise SystemExit(f"--scale {scale}: the right lattice needs an even number of particles per unit length "
                         f"(36 x scale = {nr:g}); try 1, 0.5 or 1/3")
    nl, nr = int(round(nl)), int(round(nr))
    left, right = lattice(0.0, 1.0, nl, BOX), lattice(1.0, 2.0, nr, BOX)
    pos = np.concatenate([left, right])
    m_left = LEFT["rho"] * 1.0 * BOX[1] * BOX[2] / len(left)
    m_right = RIGHT["rho"] * 1.0 * BOX[1] * BOX[2] / len(right)
    assert abs(m_left / m_right - 1) < 1e-12, "the lattices must give equal masses"
    u = np.concatenate([np.full(len(left), LEFT["p"] / ((GAMMA - 1) * LEFT["rho"])),
                        np.full(len(right), RIGHT["p"] / ((GAMMA - 1) * RIGHT["rho"]))])
    n = len(pos)
    with h5py.File(path, "w") as f:
        hdr = f.create_group("Header")
        hdr.attrs["BoxSize"] = np.asarray(BOX)
        hdr.attrs["Dimension"] = 3
        hdr.attrs["NumPart_ThisFile"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
        hdr.attrs["NumPart_Total"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
        hdr.attrs["NumPart_Total_HighWord"] = np.zeros(6, np.uint32)
        hdr.attrs["MassTable"] = np.zeros(6)
        hdr.attrs["Time"] = 0.0
        hdr.attrs["Redshift"] = 0.0
        hdr.attrs["NumFilesPerSnapshot"] = 1
        hdr.attrs["Flag_Entropy_ICs"] = 0
        g = f.create_group("PartType0")
        g["Coordinates"] = pos
        g["Velocities"] = np.zeros_like(pos)
        g["Masses"] = np.full(n, m_left)
        g["InternalEnergy"] = u
        g["ParticleIDs"] = np.arange(1, n + 1, dtype=np.uint64)
        g["SmoothingLength"] = np.where(pos[:, 0] < 1.0, 1.0 / nl, 1.0 / nr) * 1.5
    return n


CONFIG = """
[run]
dimension = 3
precision = "{precision}"
t_end = {t_end}
[initial_conditions]
file = "{ics}"
[hydro]
gamma = {gamma!r}
neighbours = 48
courant = {courant}
neighbour_backend = "{backend}"
[artificial_viscosity]
alpha = 0.8
balsara = true
[output]
times = [{t_end}]
statistics_every = 8
"""


def plateau(snapshot: Path) -> float:
    with h5py.File(snapshot) as f:
        x = f["PartType0/Coordinates"][:, 0]
        rho = f["PartType0/Density"][()]
    sel = (x > PLATEAU[0]) & (x < PLATEAU[1])
    return float(np.median(rho[sel]))


def run_jaxsph(cfg: Path, out: Path, cache: Path) -> dict:
    env = dict(os.environ, JAXSPH_COMPILATION_CACHE=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxsph", "run", str(cfg), "--out", str(out), "--quiet",
                           "--verbose"], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"jaxsph failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    log = (out / "log.txt").read_text()
    done = re.search(r"done: (\d+) steps .*?, (\d+) neighbour rebuilds \((\d+) partial\), ([\d.]+) s wall, "
                     r"([\d.e+]+) particle-updates", log)
    start = re.search(r"start-up: ready ([\d.]+) s after the command started \(initial state ([\d.]+) s: "
                      r"(\d+) programs compiled, (\d+) loaded from the compilation cache \(([\d.]+) s\)", log)
    whole = re.search(r"compilations over the whole run: (\d+) programs compiled, (\d+) loaded from the "
                      r"compilation cache \(([\d.]+) s\)", log)
    steps, rebuilds, partial, rate = int(done[1]), int(done[2]), int(done[3]), float(done[5])
    # before the first step: the command's start-up plus the compilation of the chunk of steps (whatever
    # was compiled or loaded after the initial state; the steps themselves run after it)
    first_step = float(start[1]) + float(whole[3]) - float(start[5])
    return dict(wall=wall, startup=first_step, initial_state=float(start[2]), steps=steps, rebuilds=rebuilds,
                partial=partial, rate=rate, compiled=int(whole[1]), cached=int(whole[2]), compile_s=float(whole[3]),
                plateau=plateau(sorted(out.glob("snapshot_*.hdf5"))[-1]))


def run_peer(command: str, ics: Path, workdir: Path) -> dict:
    t = time.perf_counter()
    proc = subprocess.run(command.replace("{ics}", str(ics)), shell=True, cwd=workdir, capture_output=True,
                          text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{command!r} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return dict(wall=wall)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--courant", type=float, default=0.1)   # dt = 2 C h / v_sig, as GADGET-2
    ap.add_argument("--precision", default="float32", choices=["float32", "float64"])
    ap.add_argument("--backend", default="cells", choices=["auto", "cells", "jax_md", "levels"])
    ap.add_argument("--repeat", type=int, default=2, help="jaxsph runs in a row (the first cold, the rest warm)")
    ap.add_argument("--scale", type=float, default=1.0, help="lattice resolution x this (N x scale^3)")
    ap.add_argument("--t-end", type=float, default=T_END)
    ap.add_argument("--swift", help="command line of a SWIFT run on {ics} (timed alternately with jaxsph)")
    ap.add_argument("--gadget", help="command line of a GADGET-2 run on {ics}")
    ap.add_argument("--workdir", help="folder for the files (default: a temporary one)")
    args = ap.parse_args(argv)

    import jax

    work = Path(args.workdir or tempfile.mkdtemp(prefix="jaxsph-peers-sod3d-"))
    work.mkdir(parents=True, exist_ok=True)
    ics = work / "ics.hdf5"
    n = write_ics(ics, args.scale)
    cfg = work / "sod3d.toml"
    cfg.write_text(CONFIG.format(precision=args.precision, t_end=args.t_end, ics=ics, gamma=GAMMA,
                                 courant=args.courant, backend=args.backend))
    cache = work / "jax-cache"
    rows = []
    for k in range(args.repeat):
        r = run_jaxsph(cfg, work / f"out{k}", cache)
        rows.append((f"jaxsph {'cold' if k == 0 else 'warm'} ({args.backend}, {args.precision}, "
                     f"courant {args.courant})", r))
        print(f"# {rows[-1][0]}: {r}", flush=True)
        for name, command in (("SWIFT", args.swift), ("GADGET-2", args.gadget)):
            if command and k == 0:
                rows.append((name, run_peer(command, ics, work)))
                print(f"# {name}: {rows[-1][1]}", flush=True)
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{jax.devices()[0].device_kind}, jax {jax.__version__}, python {platform.python_version()}; "
          f"N = {n}, t_end = {args.t_end}")
    print("\n| code | wall to t_end (s) | before the first step (s) | initial state (s) | steps | rebuilds | updates/s "
          "(stepping) | programs compiled / from cache | plateau rho (exact 0.2298) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |")
    for name, r in rows:
        if "steps" in r:
            print(f"| {name} | {r['wall']:.1f} | {r['startup']:.1f} | {r['initial_state']:.1f} | {r['steps']} | "
                  f"{r['rebuilds']} ({r['partial']} partial) | {r['rate']:.3g} | {r['compiled']} / {r['cached']} | "
                  f"{r['plateau']:.4f} |")
        else:
            print(f"| {name} | {r['wall']:.1f} | | | | | | | |")


if __name__ == "__main__":
    main()
