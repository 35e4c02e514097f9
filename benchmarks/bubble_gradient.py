"""The gradient of a bubble run in the Braginskii suppression f against central differences (issue 24 item 4;
docs/calibration.md, "AGN bubbles").  A periodic 10^3 box of 3e7 K gas (n_H = 1e-2, 100 kpc), Braginskii shear
viscosity with f = 0.3, AV off, a bubble of 0.1 of the box's thermal energy at t = 0.2 (an output time of the
DifferentiableRun), to t = 1; float64.  Prints d loss / df by reverse mode and central differences at several
steps, for two losses: sum m A and sum(unsharp(X-ray map)^2).

    python benchmarks/bubble_gradient.py [bubble time, default 0.2; 5 = no bubble] [h tolerance, default 1e-12]
"""
from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import Config, DifferentiableRun, HydroConfig, Params, Precision, analysis, cooling, problems
from jaxsph.initial import initial_state_from_ic
from jaxsph.state import CoolingConfig, CoolingModel, FeedbackConfig, NeighbourBackend, ViscosityConfig, ViscosityModel
from jaxsph.viscosity import braginskii_constants

UNITS = {"UnitLength_in_cm": 3.085677581e21, "UnitMass_in_g": 1.98841e43, "UnitVelocity_in_cm_per_s": 1e5}


def main(first: float, tol: float) -> None:
    cool = CoolingConfig(model=CoolingModel.KWH96, **cooling.constants(UNITS, 5 / 3, 0.76))
    rho0 = 1e-2 / cool.nh_per_rho
    u0 = float(cooling.u_of_temperature(cool, np.float64(3e7), np))
    ic = problems.uniform_lattice(arrangement="cubic",
                                  dimension=3, n_side=10, box_side=100.0, rho=rho0, pressure=(2 / 3) * rho0 * u0,
                                  jitter=0.1)
    b = braginskii_constants(UNITS, 0.59, 37.8)
    config = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(neighbours=48, neighbour_backend=NeighbourBackend.CELLS, h_tolerance=tol),
                    viscosity=ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=b["eta_per_w52"],
                                              mfp_coefficient=b["mfp_per_w2"]),
                    feedback=FeedbackConfig(energy=0.1 * float(np.sum(ic.mass)) * u0, radius=25.0, distance=0.0,
                                            interval=100.0, first=first, centre=(50.0, 50.0, 50.0)))
    params = Params(alpha=0.0, suppression=0.3)
    state, nbrs = initial_state_from_ic(config, params, ic)
    run = DifferentiableRun(config, state, nbrs, (0.2, 1.0), params=params)
    print(f"step budgets {run.steps}, events {run._events}, h tolerance {tol:g}")

    def loss(f, what):
        s = run(Params(alpha=0.0, suppression=f))[-1]
        if what == "entropy":
            return jnp.sum(s.mass * s.entropy)
        u = s.entropy * s.rho ** (2 / 3) / (2 / 3)
        lum = analysis.particle_xray(cool, s.mass, s.rho, u, 1.0)
        img = analysis.project(s.pos, s.h, lum, (0.0, 100.0, 0.0, 100.0), 16, 2, stencil=8, chunk=512)
        return jnp.sum(analysis.unsharp_mask(img / 1e40, 100.0 / 16, 15.0) ** 2)

    for what in ("entropy", "map"):
        g = float(jax.jit(jax.grad(lambda f: loss(f, what)))(0.3))   # noqa: B023 (used at once)
        lf = jax.jit(lambda f: loss(f, what))   # noqa: B023
        fds = {d: (float(lf(0.3 + d)) - float(lf(0.3 - d))) / (2 * d) for d in (1e-3, 1e-4, 1e-5, 1e-6)}
        print(f"{what}: reverse mode {g:.6e}; central differences " +
              ", ".join(f"{v:.6e} (step {d:g})" for d, v in fds.items()))


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 0.2, float(sys.argv[2]) if len(sys.argv) > 2 else 1e-12)
