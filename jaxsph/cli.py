"""Command line: ``python -m jaxsph VERB``.  The only module (with ``io``/``config``) that touches files and
argv.  Heavy imports (jax, jax-md) happen inside the verbs, so ``--help`` answers at once.

Exit codes (contracts.md): 0 success, 2 invalid input (nothing written), 3 numerical failure (last good state
written), 130 interrupted.
"""
from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from pathlib import Path

EXIT_INPUT, EXIT_NUMERICAL, EXIT_INTERRUPTED = 2, 3, 130


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def build_initial_conditions(spec):
    """The ICs of a RunSpec: a built-in generator (with run.dimension, hydro.gamma and hydro.neighbours
    passed on) or a GADGET-layout file."""
    import inspect

    from . import io, problems
    from .config import ConfigError

    if spec.problem is not None:
        prob = problems.PROBLEMS[spec.problem]
        sig = inspect.signature(prob.generator).parameters
        kw = dict(spec.ic_params)
        for k in kw:
            if k not in sig:
                raise ConfigError(f"unknown key initial_conditions.params.{k} for problem {spec.problem!r}; "
                                  f"allowed: {', '.join(p for p in sig if p not in ('dimension',))}")
        kw.setdefault("dimension", spec.dimension)
        if "gamma" in sig:
            kw.setdefault("gamma", spec.hydro.gamma)
        if "neighbours" in sig:
            kw.setdefault("neighbours", spec.hydro.neighbours)
        try:
            return prob.generator(**kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"initial_conditions.params for {spec.problem!r}: {e}") from None
    return io.read_initial_conditions(spec.ic_file, spec.dimension)


def cmd_problems(args) -> int:
    from .problems import PROBLEMS

    for p in PROBLEMS.values():
        print(f"{p.name:12s} {p.section:28s} {p.description}")
    return 0


def cmd_run(args) -> int:
    from .config import ConfigError, load
    from .io import InitialConditionsError, units_cgs
    from .neighbours import NeighbourError

    try:
        spec = load(args.config, args.set or [])
        units = units_cgs(spec.values["units"])
        ic = build_initial_conditions(spec)
    except (ConfigError, InitialConditionsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out = Path(args.out or spec.values["output"]["dir"])
    spec.values["output"]["dir"] = str(out)
    config = spec.make_config(ic.box, ic.periodic)
    if args.dry_run:
        print(spec.to_toml())
        print(f"# {ic.pos.shape[0]} particles, box {ic.box}, dimension {config.dimension}")
        return 0

    from . import __version__, diagnostics, integrate, io, simulate

    with config.precision_scope():
        try:
            state, nbrs = integrate.initial_state(config, spec.params, ic.pos, ic.mass, ic.u, vel=ic.vel,
                                                  h=ic.h, boundary=ic.boundary, ids=ic.ids)
        except NeighbourError as e:
            print(f"error: initial conditions: {e}", file=sys.stderr)
            return EXIT_INPUT
        out.mkdir(parents=True, exist_ok=True)
        header = f"# jaxsph {__version__}, git {_git_revision()}\n"
        params_toml = spec.to_toml()
        (out / "params-used.toml").write_text(header + params_toml)
        log = open(out / "log.txt", "a")

        def say(msg):
            print(msg)
            log.write(msg + "\n")
            log.flush()

        say(f"jaxsph {__version__}: {state.n} particles, dimension {config.dimension}, "
            f"{config.precision.value}, box {config.box}, output in {out.resolve()}")
        snap_no = [0]

        def write(st, nb=None):
            path = io.write_snapshot(out / f"snapshot_{snap_no[0]:04d}.hdf5", st, config, params_toml, units)
            say(f"t = {float(st.time):.6g}  step {int(st.step)}  wrote {path}")
            snap_no[0] += 1

        write(state)
        stats_file = open(out / "statistics.csv", "w", newline="")
        writer = csv.DictWriter(stats_file, fieldnames=diagnostics.STATISTICS_COLUMNS)
        writer.writeheader()
        e0 = diagnostics.totals(state, config.hydro.gamma)

        def on_chunk(st, stats):
            writer.writerow(diagnostics.statistics_row(st, config.hydro.gamma, stats.rebuilds))
            stats_file.flush()

        on_chunk(state, simulate.RunStats())
        t0 = time.perf_counter()
        stats = simulate.RunStats()
        try:
            state, nbrs, stats = simulate.run(
                config, spec.params, state, nbrs, spec.output_times, max_steps=spec.values["run"]["max_steps"],
                chunk=spec.values["output"]["statistics_every"], on_output=write, on_chunk=on_chunk,
                stats=stats)
        except simulate.NumericalError as e:
            if e.last_good is not None:
                write(e.last_good)
            say(f"numerical failure: {e}")
            return EXIT_NUMERICAL
        except KeyboardInterrupt:
            say("interrupted")
            return EXIT_INTERRUPTED
        finally:
            stats_file.close()
        wall = time.perf_counter() - t0
        e1 = diagnostics.totals(state, config.hydro.gamma)
        de = abs(e1["E_total"] - e0["E_total"]) / abs(e0["E_total"])
        say(f"done: {stats.steps} steps, {stats.rebuilds} neighbour rebuilds, {wall:.1f} s wall, "
            f"{state.n * stats.steps / max(stats.wall, 1e-9):.3g} particle-updates/s (stepping only), "
            f"relative energy change {de:.2e}; snapshots in {out.resolve()}")
        log.close()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxsph", description="Differentiable viscous SPH (SS06).")
    sub = parser.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("run", help="run one simulation")
    p.add_argument("config", help="a TOML configuration file or the name of a built-in problem (e.g. sod)")
    p.add_argument("--out", help="output folder (default: output.dir of the config)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a configuration key")
    p.add_argument("--dry-run", action="store_true", help="validate, print the resolved parameters and exit")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("problems", help="list the built-in problems")
    p.set_defaults(func=cmd_problems)
    args = parser.parse_args(argv)
    return args.func(args)
