"""Memory and wall time of the gradient of a whole 3-D Couette run (issue 5), per reverse-mode strategy.

A 3-D Couette channel (lattice, jitter 0.3, 8 x 18 x 8 = 1152 particles, walls moving at -+1, eta = 0.3,
constant model, AV off, float64) runs exactly n steps in ``jaxsph.differentiable.DifferentiableRun``; the
loss is the fluid's mean v_x^2 at the end, differentiated with respect to eta.  For each adjoint
("checkpoint": jax.checkpoint over chunks of sqrt(n)/2 steps of a scan; "recursive": equinox's checkpointed
while loop, the mechanism of diffrax's RecursiveCheckpointAdjoint, with sqrt(n) checkpoints; "none": a
plain scan) and each n it reports

- XLA's buffer assignment for the compiled gradient: temporaries + arguments + outputs (exact peak of the
  program's own buffers, from ``compiled.memory_analysis()``; available without running it);
- the peak resident memory of a fresh process that compiles and runs the gradient once (``ru_maxrss``; it
  includes the ~0.5 GB of the Python/JAX runtime);
- wall time of the forward run and of the gradient (both compiled beforehand; timed forward, gradient,
  forward, the ratio against the mean of the two forward runs, both of which are printed).

Each case runs in its own process.  Usage:

    python benchmarks/gradient_memory.py --steps 250 1000 4000 --adjoints checkpoint recursive
    python benchmarks/gradient_memory.py --steps 250 1000 4000 --adjoints none --no-run   # memory analysis only

(``none`` cannot run here: its gradient of 250 steps asks for more than the machine's 24 GB.)
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time


def case(adjoint: str, steps: int, execute: bool, k: int = 0) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, initial_state, problems
    from jaxsph.differentiable import DifferentiableRun
    from jaxsph.state import ViscosityConfig, ViscosityModel

    ic = problems.couette(dimension=3, resolution=16, length=0.5, depth=0.5, gap=0.5, wall=0.3125,
                          sound_speed=2.0, jitter=0.3)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS), balsara=False,
                 viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT))
    params = Params(alpha=0.0, eta=0.3)
    out = dict(adjoint=adjoint, steps=steps, particles=int(ic.pos.shape[0]))
    with cfg.precision_scope():
        state, nbrs = initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h,
                                              boundary=ic.boundary, ids=ic.ids)
        # a time never reached: exactly ``steps`` steps
        # a neighbour list sized for these n steps (jitter and the moving walls change the cell occupancy):
        # forward run with reallocation, its final list rebuilt at the initial positions
        from jaxsph import neighbours as nb_mod
        from jaxsph.runner import run as forward_run

        _, nb_end, _ = forward_run(cfg, params, state, nbrs, [1e6], max_steps=steps)
        nbrs = jax.jit(nb_mod.rebuild)(nb_end, state.pos, state.h)
        # chunk length / checkpoints: the divisor of n nearest the run's default (CHUNK_PER_SQRT_N sqrt(n)
        # chunk steps, sqrt(n) checkpoints), so the scan runs exactly n steps
        from jaxsph.differentiable import CHUNK_PER_SQRT_N

        aim = CHUNK_PER_SQRT_N * steps**0.5 if adjoint == "checkpoint" else steps**0.5
        k = k or min((d for d in range(1, steps + 1) if steps % d == 0), key=lambda d: abs(d - aim))
        out["checkpoint_every"] = k
        run = DifferentiableRun(cfg, state, nbrs, [1e6], steps=[steps], adjoint=adjoint, checkpoint_every=k)
        fluid = ~state.boundary

        def loss(eta):
            states, info = run.raw(Params(alpha=0.0, eta=eta))
            v = states[-1].vel[:, 0]
            return jnp.sum(jnp.where(fluid, v**2, 0.0)) / jnp.sum(fluid), info

        eta = jnp.asarray(0.3)
        t = time.perf_counter()
        grad_c = jax.jit(jax.value_and_grad(loss, has_aux=True)).lower(eta).compile()
        out["compile_grad_s"] = time.perf_counter() - t
        mem = grad_c.memory_analysis()
        out["xla_bytes"] = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
        if execute:
            fwd_c = jax.jit(loss).lower(eta).compile()
            jax.block_until_ready(fwd_c(eta))   # warm
            # forward, gradient, forward again: the ratio is taken against the mean of the two forward runs, so
            # a drift in the machine's speed (large on this shared machine) shows as their difference
            fwd = []
            for rep in range(2):
                t = time.perf_counter()
                (value, info) = fwd_c(eta)
                jax.block_until_ready(value)
                fwd.append(time.perf_counter() - t)
                if rep == 0:
                    t = time.perf_counter()
                    (value2, info2), g = grad_c(eta)
                    jax.block_until_ready(g)
                    out["grad_s"] = time.perf_counter() - t
            out["forward_runs_s"] = fwd
            out["forward_s"] = sum(fwd) / 2
            assert int(info.steps[0]) == steps, (int(info.steps[0]), steps)
            assert not bool(info.invalid), "neighbour list overflow"
            out["grad"] = float(g)
        out["maxrss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[250, 1000, 4000])
    ap.add_argument("--adjoints", nargs="+", default=["checkpoint", "recursive"])
    ap.add_argument("--no-run", action="store_true", help="compile and analyse only")
    ap.add_argument("--checkpoint-every", type=int, default=0,
                    help="chunk length / checkpoints (default: the divisor of n nearest sqrt(n) / 2, resp. sqrt(n))")
    ap.add_argument("--case", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(case(args.case[0], int(args.case[1]), not args.no_run, args.checkpoint_every)))
        return
    import jax

    print(f"# {platform.node()}: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
          f"python {platform.python_version()}, jax {jax.__version__}; float64")
    print("# forward: mean of the runs just before and just after the gradient (the two in brackets)")
    print("| adjoint | steps | k | particles | XLA buffers (MB) | peak RSS (MB) | compile grad (s) | forward (s) "
          "| gradient (s) | gradient / forward |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for adjoint in args.adjoints:
        for n in args.steps:
            cmd = ([sys.executable, __file__, "--case", adjoint, str(n),
                    "--checkpoint-every", str(args.checkpoint_every)]
                   + (["--no-run"] if args.no_run else []))
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                print(f"| {adjoint} | {n} | failed: {res.stderr.strip().splitlines()[-1][:80]} |||||||")
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            fwd, grad = r.get("forward_s"), r.get("grad_s")
            fmt = (lambda x: f"{x:.2f}" if x is not None else "-")
            fwd_txt = (f"{fwd:.2f} ({' / '.join(f'{x:.1f}' for x in r['forward_runs_s'])})" if fwd else "-")
            print(f"| {adjoint} | {n} | {r['checkpoint_every']} | {r['particles']} | {r['xla_bytes'] / 1e6:.1f} | "
                  f"{r['maxrss_bytes'] / 1e6:.0f} | {r['compile_grad_s']:.1f} | {fwd_txt} | {fmt(grad)} | "
                  f"{fmt(grad / fwd) if fwd else '-'} |", flush=True)


if __name__ == "__main__":
    main()
