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

import numpy as np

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


def particle_count(n_gas: int, n_dm: int = 0) -> str:
    """'N particles', or 'N gas + M dark-matter particles' with dark matter."""
    return f"{n_gas} gas + {n_dm} dark-matter particles" if n_dm else f"{n_gas} particles"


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
            if k not in sig or k == "halo":
                raise ConfigError(f"unknown key initial_conditions.params.{k} for problem {spec.problem!r}; "
                                  f"allowed: {', '.join(p for p in sig if p not in ('dimension', 'halo'))}")
        kw.setdefault("dimension", spec.dimension)
        if "gamma" in sig:
            kw.setdefault("gamma", spec.hydro.gamma)
        if "neighbours" in sig:
            kw.setdefault("neighbours", spec.hydro.neighbours)
        if "halo" in sig:   # the equilibrium is built in the configured halo (gravity.external)
            kw.setdefault("halo", spec.nfw_halo())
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


def _truncate_statistics(path: Path, last_step: int) -> None:
    """Drop the rows of statistics.csv written after ``last_step`` (by a run that went on past its last
    checkpoint) and any half-written last line, atomically."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = lines[:1]
    for line in lines[1:]:
        if not line.endswith("\n"):
            break
        try:
            if int(line.split(",", 1)[0]) > last_step:
                break
        except ValueError:
            break
        keep.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(keep))
    import os

    os.replace(tmp, path)


class _sigterm_as_interrupt:
    """Within the block SIGTERM raises KeyboardInterrupt (so it takes the Ctrl-C path: checkpoint, exit 130);
    the previous handler is restored after.  Outside the main thread (no signal handlers there) it does nothing."""

    def __enter__(self):
        import signal

        def on_term(signum, frame):
            raise KeyboardInterrupt

        try:
            self.old = signal.signal(signal.SIGTERM, on_term)
        except ValueError:
            self.old = None
        return self

    def __exit__(self, *exc):
        import signal

        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)
        return False


class _Progress:
    """A progress bar on stderr (simulated time, steps/s, ETA) when stderr is a terminal and not --quiet."""

    def __init__(self, t0: float, t_end: float, quiet: bool, mininterval: float = 0.2):
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=t_end, initial=t0, file=sys.stderr, unit="t", dynamic_ncols=True, leave=False,
                            mininterval=mininterval,
                            bar_format="{l_bar}{bar}| t = {n:.4g} / {total:.4g} [{elapsed} < {remaining}{postfix}]")
        self.t = t0

    def update(self, t: float, steps_per_s: float):
        if self.bar is not None:
            self.bar.set_postfix_str(f"{steps_per_s:.3g} steps/s", refresh=False)
            self.bar.update(t - self.t)
        self.t = t

    def write(self, msg: str):
        (self.bar.write if self.bar is not None else print)(msg)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def cmd_run(args) -> int:
    from .config import ConfigError, checkpoint_interval, load
    from .io import InitialConditionsError, units_cgs
    from .neighbours import NeighbourError
    from .restart import CheckpointError

    ck = None
    try:
        spec = load(args.config, args.set or [])
        units = units_cgs(spec.values["units"])
        every = checkpoint_interval(spec.values["output"]["checkpoint_every"])
        if args.restart:
            from . import restart

            out = Path(args.restart)
            if args.out and Path(args.out).resolve() != out.resolve():
                raise ConfigError(f"--out {args.out} and --restart {args.restart}: a restart continues in the "
                                  "folder it restarts from; leave --out out")
            ck = restart.read(out / "restart")
            diffs = restart.config_differences(ck.config_toml, spec.values)
            if diffs:
                raise ConfigError("--restart: the configuration differs from the checkpoint's in "
                                  + "; ".join(diffs) + "; a restart may change only run.t_end, run.max_steps "
                                  "and [output]")
            box, periodic = ck.progress["box"], ck.progress["periodic"]
            dark_matter = "dm_pos" in ck.state
        else:
            ic = build_initial_conditions(spec)
            out = Path(args.out or spec.values["output"]["dir"])
            box, periodic = ic.box, ic.periodic
            dark_matter = ic.dm_pos is not None
    except (ConfigError, InitialConditionsError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    spec.values["output"]["dir"] = str(out)
    try:
        config = spec.make_config(box, periodic, dark_matter)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    if args.dry_run:
        print(spec.to_toml())
        if ck is not None:
            print(f"# restart from {ck.path} at t = {ck.progress['time']:.6g}, step {ck.progress['step']}")
        else:
            print(f"# {particle_count(ic.pos.shape[0], ic.n_total - ic.pos.shape[0])}, box {ic.box}, dimension {config.dimension}")
        return 0

    import signal

    from . import __version__, diagnostics, integrate, io, restart, simulate

    with config.precision_scope():
        if ck is None:
            try:
                state, nbrs = integrate.initial_state_from_ic(config, spec.params, ic)
            except NeighbourError as e:
                print(f"error: initial conditions: {e}", file=sys.stderr)
                return EXIT_INPUT
        else:
            state, nbrs = restart.restore(ck, config.hydro.capacity_factor)
        header, params_toml, log, say_log = _open_output(out, spec)
        bar = _Progress(float(state.time), spec.t_end, args.quiet)

        def say(msg, loud=True):
            log.write(msg + "\n")
            log.flush()
            if loud or not args.quiet:
                bar.write(msg)

        gamma = config.hydro.gamma
        stats_path = out / "statistics.csv"
        if ck is None:
            prog = {"snapshot": 0, "last_output_time": 0.0, "box": list(config.box), "periodic": config.periodic,
                    "E0": diagnostics.totals(state, gamma)}
            stats = simulate.RunStats()
            say(f"jaxsph {__version__}: {particle_count(state.n, state.n_dm)}, dimension {config.dimension}, "
                f"{config.precision.value}, box {config.box}, output in {out.resolve()}")
        else:
            prog = dict(ck.progress)
            stats = simulate.RunStats(steps=prog["steps"], rebuilds=prog["rebuilds"],
                                      reallocations=prog["reallocations"])
            for path, why in ck.skipped:
                say(f"warning: restart checkpoint {path} unusable ({why}); using {ck.path.name}")
            say(f"jaxsph {__version__}: restart from {ck.path} at t = {float(state.time):.6g}, step "
                f"{int(state.step)}; {particle_count(state.n, state.n_dm)}, output in {out.resolve()}")
            _truncate_statistics(stats_path, int(state.step))
        times = [t for t in spec.output_times if t > prog["last_output_time"]]

        def progress(st):
            return dict(prog, time=float(st.time), step=int(st.step), steps=stats.steps, rebuilds=stats.rebuilds,
                        reallocations=stats.reallocations)

        def write(st, nb=None):
            path = io.write_snapshot(out / f"snapshot_{prog['snapshot']:04d}.hdf5", st, config, header + params_toml,
                                     units)
            say(f"t = {float(st.time):.6g}  step {int(st.step)}  wrote {path}", loud=False)
            prog["snapshot"] += 1
            if nb is not None:
                prog["last_output_time"] = times[prog["snapshot"] - 1 - first_snapshot]
                last[:] = [st, nb, progress(st)]

        ck_dir = out / "restart"

        def save_checkpoint(st, nb, pr):
            blocked = {signal.SIGINT, signal.SIGTERM}
            signal.pthread_sigmask(signal.SIG_BLOCK, blocked)   # a checkpoint is never left half-written
            try:
                path = restart.write(ck_dir, st, nb, pr, params_toml)
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, blocked)
            say(f"t = {pr['time']:.6g}  step {pr['step']}  checkpoint {path}", loud=False)
            since[:] = [time.perf_counter(), pr["steps"]]

        if ck is None:
            write(state)
            stats_file = open(stats_path, "w", newline="")
            writer = csv.DictWriter(stats_file, fieldnames=diagnostics.STATISTICS_COLUMNS)
            writer.writeheader()
            writer.writerow(diagnostics.statistics_row(state, gamma, 0))
        else:
            stats_file = open(stats_path, "a", newline="")
            writer = csv.DictWriter(stats_file, fieldnames=diagnostics.STATISTICS_COLUMNS)
        stats_file.flush()
        first_snapshot = prog["snapshot"]
        last = [state, nbrs, progress(state)]   # the newest consistent point: what an interrupt checkpoints
        since = [time.perf_counter(), stats.steps]
        t_start = time.perf_counter()

        def on_chunk(st, stats_, nb):
            writer.writerow(diagnostics.statistics_row(st, gamma, stats_.rebuilds))
            stats_file.flush()
            last[:] = [st, nb, progress(st)]
            bar.update(float(st.time), (stats_.steps - steps0) / max(stats_.wall - wall0, 1e-9))
            if every is not None and ((every[0] == "steps" and stats_.steps - since[1] >= every[1])
                                      or (every[0] == "seconds" and time.perf_counter() - since[0] >= every[1])):
                save_checkpoint(*last)

        steps0, wall0 = stats.steps, stats.wall
        try:
            with _sigterm_as_interrupt():
                state, nbrs, stats = simulate.run(
                    config, spec.params, state, nbrs, times, max_steps=spec.values["run"]["max_steps"],
                    chunk=spec.values["output"]["statistics_every"], on_output=write, on_chunk=on_chunk,
                    stats=stats)
        except simulate.NumericalError as e:
            bar.close()
            if e.last_good is not None:
                write(e.last_good)
            say(f"numerical failure: {e}; last good state written to snapshot_{prog['snapshot'] - 1:04d}.hdf5")
            return EXIT_NUMERICAL
        except KeyboardInterrupt:
            bar.close()
            save_checkpoint(*last)
            say(f"interrupted at t = {last[2]['time']:.6g}, step {last[2]['step']}: restart checkpoint in {ck_dir}; "
                f"continue with: python -m jaxsph run {args.config} --restart {out}")
            return EXIT_INTERRUPTED
        finally:
            stats_file.close()
        bar.close()
        if stats.max_steps_reached:
            save_checkpoint(*last)
            say(f"stopped: run.max_steps = {spec.values['run']['max_steps']} steps taken at t = "
                f"{float(state.time):.6g} < t_end = {spec.t_end:g} (a runaway time step?); restart checkpoint in "
                f"{ck_dir}: continue with a larger --set run.max_steps=... --restart {out}")
            return EXIT_NUMERICAL
        if every is not None:
            save_checkpoint(*last)   # the final state: `--restart` with a later t_end extends the run
        wall = time.perf_counter() - t_start
        e0, e1 = prog["E0"], diagnostics.totals(state, gamma)
        de = abs(e1["E_total"] - e0["E_total"]) / abs(e0["E_total"])
        p_scale = max(diagnostics.momentum_scale(state), 1e-300)
        dp = float(np.linalg.norm([e1[k] - e0[k] for k in ("px", "py", "pz")])) / p_scale
        n_steps = stats.steps - steps0
        say(f"done: {n_steps} steps ({stats.steps} in all), {stats.rebuilds} neighbour rebuilds, {wall:.1f} s wall, "
            f"{(state.n + state.n_dm) * n_steps / max(stats.wall - wall0, 1e-9):.3g} particle-updates/s (stepping only); "
            f"since t = 0: relative energy change {de:.2e}, momentum change {dp:.2e} of sum m|v|; "
            f"snapshots in {out.resolve()}")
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
    try:
        config = spec.make_config(ic.box, ic.periodic, ic.dm_pos is not None)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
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
        state, nbrs = integrate.initial_state_from_ic(config, start, ic)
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


def _verb(module: str, name: str):
    """A verb implemented in another module, imported when it runs (keeps ``--help`` fast)."""
    def run(args):
        import importlib

        return getattr(importlib.import_module(f".{module}", __package__), name)(args)
    return run


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxsph", description="Differentiable viscous SPH (SS06).")
    sub = parser.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("run", help="run one simulation")
    p.add_argument("config", help="a TOML configuration file or the name of a built-in problem (e.g. sod)")
    p.add_argument("--out", help="output folder (default: output.dir of the config)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a configuration key")
    p.add_argument("--dry-run", action="store_true", help="validate, print the resolved parameters and exit")
    p.add_argument("--restart", metavar="DIR", help="continue the run in output folder DIR from its newest "
                   "restart checkpoint (DIR/restart/); the result equals the uninterrupted run bit for bit")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no per-snapshot lines on stdout")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("fit", help="fit physical coefficients to a target by gradient descent ([fit] table)")
    p.add_argument("config", help="a TOML configuration file with a [fit] table")
    p.add_argument("--out", help="output folder (default: output.dir of the config)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a configuration key")
    p.add_argument("--dry-run", action="store_true", help="validate, print the resolved parameters and exit")
    p.set_defaults(func=cmd_fit)
    p = sub.add_parser("sweep", help="a batch of runs over a grid of parameter values (vmap, all devices)")
    p.add_argument("config", help="a TOML configuration file or the name of a built-in problem")
    p.add_argument("--vary", action="append", required=True, metavar="SECTION.KEY=V1,V2,...",
                   help="values of one key (repeat for a grid: the members are all combinations)")
    p.add_argument("--out", help="output folder (default: output.dir of the config); one sub-folder per member")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a configuration key")
    p.add_argument("--dry-run", action="store_true", help="validate every member, print the batches and exit")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stdout")
    p.set_defaults(func=_verb("sweep", "cmd_sweep"))
    p = sub.add_parser("info", help="a short summary of a snapshot (time, counts, box, totals, parameters)")
    p.add_argument("snapshot", help="a snapshot_NNNN.hdf5 file")
    p.set_defaults(func=_verb("info", "cmd_info"))
    p = sub.add_parser("problems", help="list the built-in problems")
    p.set_defaults(func=cmd_problems)
    args = parser.parse_args(argv)
    return args.func(args)
