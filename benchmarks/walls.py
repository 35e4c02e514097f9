"""The per-step cost of the extrapolated walls (issue 27): a 3-D Couette channel stepped with
``boundaries.treatment = "prescribed"`` and ``"extrapolated"``, timed alternately in one sitting.

Set-up: ``problems.couette`` at resolution 40 (16 x 42 x 8 = 5376 particles, 5 wall rows each side, gap 0.8,
sound speed 3), constant eta = 0.3, AV off, the cells backend.  Each row is the fastest and the slowest of
``--repeat`` timings of the same ``--steps``-step chunk of ``runner.run``'s compiled loop from the same
(warmed) state; the treatments alternate, so the machine's drifts hit both.  The time per step is what a
step costs; the steps to a given time differ too (the extrapolated walls' stiffer viscous step, 2.9x as many
where viscosity sets the step: docs/validation.md), which this does not time.  Prints a markdown table.

    python benchmarks/walls.py --precisions float32 float64
"""
from __future__ import annotations

import argparse
import platform
import time


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--precisions", nargs="+", default=["float32", "float64"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from jaxsph import (
        BoundaryConfig,
        Config,
        HydroConfig,
        NeighbourBackend,
        Params,
        Precision,
        WallTreatment,
        initial_state_from_ic,
        problems,
        runner,
        walls,
    )
    from jaxsph.state import ViscosityConfig, ViscosityModel

    ic = problems.couette(resolution=40, length=0.4, depth=0.2, gap=0.8, wall=0.125)
    faces = walls.infer_faces(ic.pos, ic.boundary, ic.box, True, 3)
    print(f"jax {jax.__version__}, {platform.machine()}, {jax.devices()[0].device_kind}; N = {len(ic.pos)} "
          f"({int(ic.boundary.sum())} boundary)")
    setups = {}
    for precision in args.precisions:
        for treatment in ("prescribed", "extrapolated"):
            b = (BoundaryConfig(treatment=WallTreatment.EXTRAPOLATED, faces=faces) if treatment == "extrapolated"
                 else BoundaryConfig())
            cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision(precision),
                         hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS), boundaries=b,
                         viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT))
            with cfg.precision_scope():
                params = Params(alpha=0.0, eta=0.3).astype(cfg.dtype)
                state, nb = initial_state_from_ic(cfg, params, ic)
                advance = runner._advance_fn(cfg)
                t_inf = jnp.asarray(jnp.inf, cfg.dtype)
                t = time.perf_counter()
                compiled = advance.lower(state, nb, params, t_inf, jnp.int32(args.steps)).compile()
                compile_s = time.perf_counter() - t
                warm = compiled(state, nb, params, t_inf, jnp.int32(2))
                assert not bool(warm.invalid)
                setups[precision, treatment] = (cfg, compiled, warm, params, t_inf, compile_s, [])
    for _ in range(args.repeat):          # alternate: every setup once per round
        for cfg, compiled, warm, params, t_inf, _, times in setups.values():
            with cfg.precision_scope():
                t = time.perf_counter()
                res = compiled(warm.state, warm.nbrs, params, t_inf, jnp.int32(args.steps))
                jax.block_until_ready(res.state.pos)
                times.append(time.perf_counter() - t)
                assert not bool(res.invalid) and int(res.steps) == args.steps
    print("| precision | treatment | compile (s) | step (ms, fastest) | step (ms, slowest) | vs prescribed |")
    print("|---|---|---|---|---|---|")
    for precision in args.precisions:
        base = min(setups[precision, "prescribed"][6])
        for treatment in ("prescribed", "extrapolated"):
            _, _, _, _, _, compile_s, times = setups[precision, treatment]
            print(f"| {precision} | {treatment} | {compile_s:.1f} | {1e3 * min(times) / args.steps:.1f} | "
                  f"{1e3 * max(times) / args.steps:.1f} | {min(times) / base:.2f} |")


if __name__ == "__main__":
    main()
