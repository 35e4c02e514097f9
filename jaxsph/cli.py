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


def _open_output(out: Path, spec):
    """Create the output folder with params-used.toml (version and git revision first) and open log.txt.
    Returns (header line, the config as TOML, the log file, say(msg): print and log)."""
    from . import __version__

    out.mkdir(parents=True, exist_ok=True)
    header = f"# jaxsph {__version__}, git {_git_revision()}\n"
    params_toml = spec.to_toml()
    (out / "params-used.toml").write_text(header + params_toml)
    log = open(out / "log.txt", "a")

    def say(msg):
        print(msg)
        log.write(msg + "\n")
        log.flush()

    return header, params_toml, log, say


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
        header, params_toml, log, say = _open_output(out, spec)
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


def cmd_fit(args) -> int:
    """Calibration from the config's [fit] table (contracts.md): fit.csv, fit-result.toml, params-used.toml,
    log.txt in the output folder."""
    from .config import FIT_KEYS, ConfigError, dumps_toml, load
    from .io import InitialConditionsError

    try:
        spec = load(args.config, args.set or [])
        if spec.values["fit"]["parameters"] is None:
            raise ConfigError("the fit verb needs a [fit] table (parameters, initial, target); see the README")
        ic = build_initial_conditions(spec)
        fit_cfg = spec.values["fit"]
        target_spec = fit_cfg["target"]
        if "analytic" in target_spec and ic.meta.get("problem") != target_spec["analytic"]:
            raise ConfigError(f"fit.target.analytic = {target_spec['analytic']!r} needs initial conditions from "
                              f"the built-in problem {target_spec['analytic']!r} (got "
                              f"{ic.meta.get('problem') or 'a file'})")
        snaps = []
        if "snapshot" in target_spec:
            from .io import read_snapshot

            files = target_spec["snapshot"]
            for name in files if isinstance(files, list) else [files]:
                try:
                    snaps.append(read_snapshot(name))
                except Exception as e:  # unreadable HDF5
                    raise ConfigError(f"fit.target.snapshot: cannot read {name!r}: {e}") from None
    except (ConfigError, InitialConditionsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out = Path(args.out or spec.values["output"]["dir"])
    spec.values["output"]["dir"] = str(out)
    config = spec.make_config(ic.box, ic.periodic)
    keys = fit_cfg["parameters"]
    names = [FIT_KEYS[k][0] for k in keys]
    import dataclasses

    start = dataclasses.replace(spec.params, **dict(zip(names, fit_cfg["initial"])))
    if snaps:
        times = [float(s["Header"]["Time"]) for s in snaps]
        if any(b <= a for a, b in zip([0.0] + times, times)):
            print(f"error: fit.target.snapshot: snapshot times {times} must be > 0 and increasing", file=sys.stderr)
            return EXIT_INPUT
    else:
        times = spec.output_times
    if args.dry_run:
        print(spec.to_toml())
        print(f"# fit {', '.join(keys)} from {fit_cfg['initial']} at times {times}; "
              f"{ic.pos.shape[0]} particles")
        return 0

    from . import __version__, calibrate, integrate

    with config.precision_scope():
        state, nbrs = integrate.initial_state(config, start, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h,
                                              boundary=ic.boundary, ids=ic.ids)
        try:
            if snaps:
                target = calibrate.snapshot_target(state, snaps, target_spec.get("fields", ["Velocities"]))
            else:
                eta_obs = target_spec.get("eta", spec.values["viscosity"]["eta"])
                target = calibrate.profile_target(target_spec["analytic"], state, ic.meta, eta=eta_obs,
                                                  gravity=spec.values["gravity"]["constant"][0],
                                                  wall_offset=target_spec.get("wall_offset"))
        except ValueError as e:
            print(f"error: fit.target: {e}", file=sys.stderr)
            return EXIT_INPUT
        header, _, log, say = _open_output(out, spec)
        say(f"jaxsph {__version__} fit: {', '.join(keys)} from {fit_cfg['initial']}, {state.n} particles, "
            f"{config.precision.value}, target times {times}, output in {out.resolve()}")
        run = calibrate.DifferentiableRun(config, state, nbrs, times, params=start, adjoint=fit_cfg["adjoint"],
                                          checkpoint_every=fit_cfg["checkpoint_every"] or None)
        csv_file = open(out / "fit.csv", "w", newline="")
        writer = csv.writer(csv_file)
        writer.writerow(["iteration", "loss"] + keys + [f"grad_{k}" for k in keys])

        def on_record(rec):
            writer.writerow([rec["iteration"], repr(rec["loss"])] + [repr(rec["values"][n]) for n in names]
                            + [repr(rec["gradients"][n]) for n in names])
            csv_file.flush()
            say(f"iteration {rec['iteration']:3d}  loss {rec['loss']:.6e}  "
                + "  ".join(f"{k} = {rec['values'][n]:.6g}" for k, n in zip(keys, names)))

        try:
            res = calibrate.fit(run, target, start, names, optimizer=fit_cfg["optimizer"],
                                learning_rate=fit_cfg["learning_rate"], iterations=fit_cfg["iterations"],
                                tol=fit_cfg["tolerance"], callback=on_record)
        except calibrate.CalibrationError as e:
            say(f"numerical failure: {e}")
            return EXIT_NUMERICAL
        except KeyboardInterrupt:
            say("interrupted")
            return EXIT_INTERRUPTED
        finally:
            csv_file.close()
        result = {"fit": {"parameters": keys, "values": [res.values[n] for n in names],
                          "stderr": [res.stderr[n] for n in names], "loss": res.loss,
                          "initial_loss": res.history[0]["loss"], "iterations": res.iterations,
                          "converged": res.converged, "wall_seconds": round(res.wall, 3)}}
        for k, n in zip(keys, names):  # the best values as config keys, ready to merge into a run config
            section, key = k.split(".")
            result.setdefault(section, {})[key] = res.values[n]
        (out / "fit-result.toml").write_text(dumps_toml(result, header.strip()))
        say(f"done: {', '.join(f'{k} = {res.values[n]:.6g} +- {res.stderr[n]:.2g}' for k, n in zip(keys, names))}"
            f", loss {res.loss:.3e} after {res.iterations} iterations "
            f"({'converged' if res.converged else 'not converged'}), {res.wall:.1f} s; wrote "
            f"{out / 'fit.csv'} and {out / 'fit-result.toml'}")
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
    p = sub.add_parser("fit", help="fit physical coefficients to a target by gradient descent ([fit] table)")
    p.add_argument("config", help="a TOML configuration file with a [fit] table")
    p.add_argument("--out", help="output folder (default: output.dir of the config)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a configuration key")
    p.add_argument("--dry-run", action="store_true", help="validate, print the resolved parameters and exit")
    p.set_defaults(func=cmd_fit)
    p = sub.add_parser("problems", help="list the built-in problems")
    p.set_defaults(func=cmd_problems)
    args = parser.parse_args(argv)
    return args.func(args)
