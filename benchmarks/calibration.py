"""Recovery of eta and of the Braginskii suppression f by ``jaxsph.calibrate.fit`` at larger sizes than the
test suite's (issue 5's "full-size numbers").

The test set-up (tests/test_calibrate.py) at a chosen dimension and resolution: a Couette channel (gap 0.6,
walls 0.2, jitter 0.3, sound speed 2, float64, h solved to round-off) observed at t = 0.05 and 0.1 at the
hidden value (eta = 0.1, constant model; or f = 0.25 with the Braginskii model on a channel whose
temperature doubles across the gap).  Fits start a factor 3 below and above (noise-free target) and a factor
3 below with 1 % Gaussian noise; sigma_expected = noise / |d model / d theta| (central differences).  Usage:

    python benchmarks/calibration.py --dimension 2 --resolution 50
    python benchmarks/calibration.py --dimension 3 --resolution 20 --length 0.4 --depth 0.4
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import time

import jax
import numpy as np

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, calibrate, initial_state, problems
from jaxsph.state import ViscosityConfig, ViscosityModel


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dimension", type=int, default=2)
    ap.add_argument("--resolution", type=int, default=50)
    ap.add_argument("--length", type=float, default=0.32)
    ap.add_argument("--depth", type=float, default=0.32)
    ap.add_argument("--which", nargs="+", default=["eta", "suppression"])
    args = ap.parse_args()
    print(f"# {platform.node()}: {platform.machine()}, python {platform.python_version()}, jax {jax.__version__}; "
          f"float64, dimension {args.dimension}, resolution {args.resolution}")
    print("| parameter | particles | steps (budget) | start | noise | fitted | error / truth | sigma expected | "
          "stderr (fit) | iterations | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.which:
        gap_wall = dict(gap=0.6, wall=0.2) if args.resolution <= 30 else dict(gap=0.6, wall=0.1)
        kw = dict(dimension=args.dimension, resolution=args.resolution, length=args.length, depth=args.depth,
                  jitter=0.3, sound_speed=2.0, **gap_wall)
        if name == "eta":
            ic = problems.couette(**kw)
            visc, truth = ViscosityConfig(model=ViscosityModel.CONSTANT), Params(alpha=0.0, eta=0.1)
        else:
            ic = problems.couette(temperature_ratio=2.0, **kw)
            w = 2.0**2 / (5 / 3)
            visc = ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=0.2 / w**2.5, saturation=False)
            truth = Params(alpha=0.0, suppression=0.25)
        cfg = Config(dimension=args.dimension, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                     hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-12),
                     balsara=False, viscosity=visc)
        value = float(getattr(truth, name))
        with cfg.precision_scope():
            state, nbrs = initial_state(cfg, truth, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h,
                                                  boundary=ic.boundary, ids=ic.ids)
            run = calibrate.DifferentiableRun(cfg, state, nbrs, [0.05, 0.1],
                                              params=dataclasses.replace(truth, **{name: 3 * value}))
            fwd = jax.jit(lambda x: run(dataclasses.replace(truth, **{name: x})))
            obs = fwd(value)
            snaps = [dict(ParticleIDs=np.asarray(s.ids), Velocities=np.asarray(s.vel)) for s in obs]
            clean = calibrate.snapshot_target(state, snaps)
            rng = np.random.default_rng(1)
            noisy_snaps = [dict(s, Velocities=s["Velocities"] + rng.normal(
                0, 0.01 * np.sqrt(np.mean(s["Velocities"] ** 2)), s["Velocities"].shape)) for s in snaps]
            noisy = calibrate.snapshot_target(state, noisy_snaps, scale=[float(t) for t in clean.scale])
            eps = 1e-4 * value
            fluid = ~np.asarray(state.boundary)
            dm = [(np.asarray(a.vel)[fluid] - np.asarray(b.vel)[fluid]) / (2 * eps)
                  for a, b in zip(fwd(value + eps), fwd(value - eps))]
            noise = np.sqrt(np.mean([(0.01 * np.sqrt(np.mean(s["Velocities"] ** 2))) ** 2 for s in snaps]))
            sigma = noise / np.sqrt(sum(np.sum(d**2) for d in dm))
            for start, target, label in ((value / 3, clean, "0"), (3 * value, clean, "0"), (value / 3, noisy, "1 %")):
                t = time.perf_counter()
                res = calibrate.fit(run, target, dataclasses.replace(truth, **{name: start}), [name])
                wall = time.perf_counter() - t
                v = res.values[name]
                print(f"| {name} | {state.n} | {sum(run.steps)} | {start:.4g} | {label} | {v:.6g} | "
                      f"{(v - value) / value:+.2e} | {sigma:.2e} | {res.stderr[name]:.2e} | {res.iterations} | "
                      f"{wall:.1f} |", flush=True)


if __name__ == "__main__":
    main()
