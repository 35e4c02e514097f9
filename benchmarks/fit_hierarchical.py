"""``fit`` through hierarchical time steps (issue 22, item 6): recover the artificial-viscosity alpha = 1.0 of
a 1-D Sod tube (100 particles per unit length, float64, h solved to 1e-10, ``cells``, t = 0.1) from the
velocities of a run at alpha = 1.0, starting the fit from alpha = 0.5 (L-BFGS on log alpha).  Prints the
run's sub-steps and particle updates (the particles sit on several bins), each iteration, the fitted alpha
with its standard error, and the wall times.  Usage:

    python benchmarks/fit_hierarchical.py
"""
from __future__ import annotations

import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxsph import (  # noqa: E402
    Config,
    DifferentiableRun,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    TimeStepping,
    initial_state,
    problems,
)
from jaxsph.calibrate import fit, snapshot_target  # noqa: E402
from jaxsph.runner import simulate  # noqa: E402


def main():
    ic = problems.sod(dimension=1, resolution=100, half_length=1.0, gamma=1.4)
    cfg = Config(dimension=1, box=ic.box, periodic=True, precision=Precision.FLOAT64, balsara=False,
                 hydro=HydroConfig(gamma=1.4, neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-10,
                                   time_stepping=TimeStepping.HIERARCHICAL))
    t0 = time.time()
    with cfg.precision_scope():
        truth = Params(alpha=1.0)
        state, nb = initial_state(cfg, truth, ic.pos, ic.mass, ic.u, h=ic.h)
        _, stats = simulate(cfg, truth, ic, [0.1])
        print(f"sub-steps {stats.steps}, particle updates {stats.updates:.0f} of {stats.steps * ic.pos.shape[0]}")
        (target_state,) = DifferentiableRun(cfg, state, nb, [0.1], params=truth)(truth)
        snap = {"ParticleIDs": np.asarray(state.ids), "Velocities": np.asarray(target_state.vel)}
        target = snapshot_target(state, [snap], fields=("Velocities",))
        start = Params(alpha=0.5)
        run = DifferentiableRun(cfg, state, nb, [0.1], params=start)
        res = fit(run, target, start, names=("alpha",), callback=lambda r: print(r, flush=True))
    print(f"alpha = {res.values['alpha']:.7f} +- {res.stderr['alpha']:.2g} (truth 1.0), loss {res.loss:.3g}, "
          f"converged {res.converged} in {res.iterations} iterations; fit {res.wall:.1f} s, "
          f"all {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
