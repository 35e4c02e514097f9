"""The wall treatments against SS06 eqs. 32 and 34 at the nominal gap (issue 27): stationary Couette flows
(3-D, five eta over a factor 10, 16 and 32 spacings across the gap), Poiseuille flows (sound speeds 1.5 and 3)
and a Couette flow with unequal wall speeds, with ``[boundaries] treatment = "extrapolated"`` and, for
contrast, today's ``"prescribed"``.  Float64, AV off, N_ngb = 50, the kernel-gradient correction on.  Writes
the table to docs/figures/walls_numbers.md (and prints it).  About an hour on two cores:

    python docs/walls_validation.py            # everything
    python docs/walls_validation.py --quick    # 16 spacings only (~15 minutes)
    python docs/walls_validation.py --part unequal --out walls_unequal.md    # one part
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, initial_state, problems, walls
from jaxsph.runner import run
from jaxsph.state import BoundaryConfig, ViscosityConfig, ViscosityModel, WallTreatment

GAP, WALL = 0.64, 0.2
ETAS = (0.1, 0.18, 0.32, 0.56, 1.0)


def config_for(ic, treatment: str, gravity: bool = False) -> Config:
    faces = walls.infer_faces(ic.pos, ic.boundary, ic.box, True, ic.dimension)
    return Config(dimension=ic.dimension, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                  hydro=HydroConfig(neighbours=50.0, neighbour_backend=NeighbourBackend.CELLS), balsara=False,
                  viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT, gradient_correction=True),
                  constant_gravity=gravity,
                  boundaries=BoundaryConfig(treatment=WallTreatment(treatment), faces=faces))


def stationary(ic, cfg, params, eta, samples: int = 11):
    """States at ``samples`` times from five to seven e-folding times of the slowest transient,
    gap^2 / (pi^2 nu) (the stationary flow carries velocity noise of a few per cent of the wall speed, a
    property of SPH particles in shear, with or without walls: the means are over these states), and the
    number of steps."""
    tau = GAP**2 / (np.pi**2 * eta / ic.meta["rho"])
    times = list(np.linspace(5.0 * tau, 7.0 * tau, samples))
    out = []
    with cfg.precision_scope():
        state, nb = initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h, boundary=ic.boundary)
        state, nb, stats = run(cfg, params, state, nb, times,
                               on_output=lambda st, _: out.append(jax.tree_util.tree_map(np.asarray, st)))
        return out, stats.steps


def couette(resolution, eta, treatment, u1=-1.0, u2=1.0, sound_speed=2.0):
    """(max |row-pair mean - eq. 32| / (u2 - u1), <sigma_xy> / (eta (u2 - u1) / gap) - 1, fluid momentum /
    (M (u1 + u2) / 2) - 1 (or the mean velocity where u1 + u2 = 0), steps): the nominal gap throughout."""
    ic = problems.couette(dimension=3, resolution=resolution, length=0.32, depth=0.32,
                          gap=GAP, wall=WALL, sound_speed=sound_speed, u_bottom=u1, u_top=u2)
    m = ic.meta
    states, steps = stationary(ic, config_for(ic, treatment), Params(alpha=0.0, eta=eta), eta)
    dx = m["spacing"]
    devs, sxys, moms, lines = [], [], [], []
    for last in states:
        fl = ~last.boundary
        y, vx = last.pos[fl, 1], last.vel[fl, 0]
        rows = int(round(GAP / dx))
        # pairs of rows from the bottom face (the lattice's zigzag mode cancels in each)
        pair = np.clip(np.floor((y - m["y_bottom"]) / dx), 0, rows - 1).astype(int) // 2
        devs.append([vx[pair == p].mean() - (u1 + (u2 - u1) * (y[pair == p].mean() - m["y_bottom"]) / GAP)
                     for p in range(rows // 2)])
        gv = last.grad_v[fl]
        sxys.append((last.eta[fl] * (gv[:, 0, 1] + gv[:, 1, 0])).mean())
        moms.append((last.mass[fl] * vx).sum() / last.mass[fl].sum())
        lines.append((last.mass[fl] * (u1 + (u2 - u1) * (y - m["y_bottom"]) / GAP)).sum() / last.mass[fl].sum())
    dev = np.mean(devs, axis=0)
    mean_v = np.mean(moms)
    mom = mean_v / (0.5 * (u1 + u2)) - 1.0 if u1 + u2 != 0 else mean_v
    # (the momentum of eq. 32's profile over the particles' masses where they are: viscous heating in the
    # start-up, stronger at the faster wall, leaves the gas's density uneven across the gap)
    line = mean_v / np.mean(lines) - 1.0
    return np.abs(dev).max() / (u2 - u1), np.mean(sxys) / (eta * (u2 - u1) / GAP) - 1.0, (mom, line), steps


def poiseuille(resolution, sound_speed, treatment, eta=0.5, g=4.0):
    """(peak / (rho g gap^2 / (8 eta)) - 1, rms of the 8 binned means against eq. 34 / peak, steps)."""
    ic = problems.poiseuille(dimension=3, resolution=resolution, length=0.32, depth=0.32, gap=GAP, wall=WALL,
                             sound_speed=sound_speed, jitter=0.3)
    m = ic.meta
    states, steps = stationary(ic, config_for(ic, treatment, gravity=True),
                               Params(alpha=0.0, eta=eta, gravity=(g, 0.0, 0.0)), eta)
    y0, y1 = m["y_bottom"], m["y_top"]
    edges = np.linspace(y0, y1, 9)
    rhos, bins = [], []
    for last in states:
        fl = ~last.boundary
        rhos.append(last.rho[fl].mean())
        y, vx = last.pos[fl, 1], last.vel[fl, 0]
        idx = np.digitize(y, edges) - 1
        bins.append([vx[idx == k].mean() for k in range(8)])
    rho, binned = np.mean(rhos), np.mean(bins, axis=0)
    peak = rho * g * GAP**2 / (8 * eta)
    exact = np.array([np.mean(rho * g / (2 * eta) * (f - y0) * (y1 - f))
                      for f in (np.linspace(edges[k], edges[k + 1], 201) for k in range(8))])
    return binned[3:5].mean() / exact[3:5].mean() - 1.0, np.sqrt(np.mean((binned - exact) ** 2)) / peak, steps


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="16 spacings across the gap only")
    ap.add_argument("--part", action="append", choices=("poiseuille", "unequal", "couette"),
                    help="run only these parts (repeatable; default: all)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "figures" / "walls_numbers.md"))
    args = ap.parse_args()
    rows = []

    def row(*cells):
        rows.append("| " + " | ".join(cells) + " |")
        print(rows[-1], flush=True)

    t0 = time.time()
    row("flow", "treatment", "spacings across the gap", "eta / sound speed", "result", "steps")
    row(*["---"] * 6)
    parts = args.part or ["poiseuille", "unequal", "couette"]
    for cs in ((1.5, 3.0) if "poiseuille" in parts else ()):
        for treatment in ("extrapolated", "prescribed"):
            peak, rms, steps = poiseuille(25, cs, treatment)
            row("Poiseuille, jitter 0.3", treatment, "16", f"c = {cs}",
                f"peak {100 * peak:+.2f} %; rms {100 * rms:.2f} % of the peak", str(steps))
    for cs in ((1.0, 4.0, 8.0) if "unequal" in parts else ()):
        for treatment in ("extrapolated", "prescribed"):
            prof, stress, (mom, line), steps = couette(25, 0.32, treatment, u1=-0.5, u2=1.5, sound_speed=cs)
            row("Couette (-0.5, +1.5)", treatment, "16", f"eta = 0.32, c = {cs}",
                f"momentum {100 * mom:+.2f} % of M (u1 + u2)/2, {100 * line:+.2f} % of sum m v_32(y); "
                f"profile {100 * prof:.2f} % of u2 - u1", str(steps))
    for res in (() if "couette" not in parts else (25,) if args.quick else (25, 50)):
        n = int(round(GAP * res))
        for eta in (ETAS if res == 25 else (0.1, 0.32, 1.0)):
            for treatment in (("extrapolated", "prescribed") if eta == 0.32 else ("extrapolated",)):
                try:
                    prof, stress, _, steps = couette(res, eta, treatment)
                except Exception as e:   # (recorded, not hidden)
                    row("Couette (-1, +1), c = 2", treatment, str(n), f"eta = {eta}", f"failed: {e}", "")
                    continue
                row("Couette (-1, +1), c = 2", treatment, str(n), f"eta = {eta}",
                    f"profile {100 * prof:.2f} % of u2 - u1; <sigma_xy> {100 * stress:+.2f} %", str(steps))
    text = ("# Wall treatments at the nominal gap (docs/walls_validation.py)\n\n"
            f"jax {jax.__version__}, float64, {time.time() - t0:.0f} s.  Errors against SS06 eqs. 32 and 34 "
            "with the gap between the wall faces, of means over 11 states from 5 to 7 e-folding times of the slowest "
            "transient; Couette profile: the largest deviation of a pair of rows.\n\n"
            + "\n".join(rows) + "\n")
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
