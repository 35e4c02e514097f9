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
        else:
            ic = build_initial_conditions(spec)
            out = Path(args.out or spec.values["output"]["dir"])
            box, periodic = ic.box, ic.periodic
    except (ConfigError, InitialConditionsError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    spec.values["output"]["dir"] = str(out)
    try:
        config = spec.make_config(box, periodic)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    if args.dry_run:
        print(spec.to_toml())
        if ck is not None:
            print(f"# restart from {ck.path} at t = {ck.progress['time']:.6g}, step {ck.progress['step']}")
        else:
            print(f"# {ic.pos.shape[0]} particles, box {ic.box}, dimension {config.dimension}")
        return 0

    import signal

    from . import __version__, diagnostics, integrate, io, restart, simulate

    with config.precision_scope():
        if ck is None:
            try:
                state, nbrs = integrate.initial_state(config, spec.params, ic.pos, ic.mass, ic.u, vel=ic.vel,
                                                      h=ic.h, boundary=ic.boundary, ids=ic.ids)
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
            say(f"jaxsph {__version__}: {state.n} particles, dimension {config.dimension}, "
                f"{config.precision.value}, box {config.box}, output in {out.resolve()}")
        else:
            prog = dict(ck.progress)
            stats = simulate.RunStats(steps=prog["steps"], rebuilds=prog["rebuilds"],
                                      reallocations=prog["reallocations"])
            for path, why in ck.skipped:
                say(f"warning: restart checkpoint {path} unusable ({why}); using {ck.path.name}")
            say(f"jaxsph {__version__}: restart from {ck.path} at t = {float(state.time):.6g}, step "
                f"{int(state.step)}; {state.n} particles, output in {out.resolve()}")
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

        def on_term(signum, frame):
            raise KeyboardInterrupt

        steps0, wall0 = stats.steps, stats.wall
        try:
            old_handler = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread (e.g. called from a worker): no SIGTERM handling
            old_handler = None
        try:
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
            if old_handler is not None:
                signal.signal(signal.SIGTERM, old_handler)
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
        p_scale = max(float(np.sum(np.asarray(state.mass) * np.linalg.norm(np.asarray(state.vel), axis=1))), 1e-300)
        dp = float(np.linalg.norm([e1[k] - e0[k] for k in ("px", "py", "pz")])) / p_scale
        n_steps = stats.steps - steps0
        say(f"done: {n_steps} steps ({stats.steps} in all), {stats.rebuilds} neighbour rebuilds, {wall:.1f} s wall, "
            f"{state.n * n_steps / max(stats.wall - wall0, 1e-9):.3g} particle-updates/s (stepping only); "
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
        config = spec.make_config(ic.box, ic.periodic)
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


#: config keys a sweep batches in one program (they are ``Params``); any other varied key starts a new group
SWEEP_PARAM_KEYS = {"viscosity.eta": "eta", "viscosity.zeta": "zeta", "viscosity.suppression": "suppression",
                    "artificial_viscosity.alpha": "alpha", "gravity.constant": "gravity"}


def _parse_vary(text: str):
    """``section.key=v1,v2,...`` (or a TOML array ``section.key=[v1, v2]``) -> (key, [values])."""
    from .config import ConfigError, parse_value

    if "=" not in text:
        raise ConfigError(f"--vary {text!r}: expected section.key=v1,v2,...")
    key, vals = (x.strip() for x in text.split("=", 1))
    if key.count(".") < 1:
        raise ConfigError(f"--vary {text!r}: expected section.key=v1,v2,...")
    if vals.startswith("["):
        values = parse_value(vals)
        if not isinstance(values, list):
            raise ConfigError(f"--vary {text!r}: {vals!r} is not a TOML array")
    else:
        values = [parse_value(v.strip()) for v in vals.split(",")]
    if not values or any(v == "" for v in values):
        raise ConfigError(f"--vary {text!r}: give at least one value, separated by commas")
    if len(set(map(repr, values))) != len(values):
        raise ConfigError(f"--vary {text!r}: a value appears twice")
    return key, values


def _label(v) -> str:
    if isinstance(v, list):
        return ",".join(_label(x) for x in v)
    return f"{v:g}" if isinstance(v, float) else str(v)


def cmd_sweep(args) -> int:
    """A grid of runs over the --vary values (contracts.md): members that differ only in ``Params`` share one
    vmapped, compiled program whose member axis is split over all local devices; each member writes its own
    sub-folder exactly as ``run`` would (snapshots, statistics.csv, params-used.toml, log.txt)."""
    import copy
    import itertools
    import json

    from .config import ConfigError, _fmt, load
    from .io import InitialConditionsError, units_cgs

    try:
        varies = [_parse_vary(v) for v in args.vary]
        keys = [k for k, _ in varies]
        if len(set(keys)) != len(keys):
            raise ConfigError(f"--vary: each key once (got {', '.join(keys)})")
        members = []
        for combo in itertools.product(*(vals for _, vals in varies)):
            overrides = list(args.set or []) + [f"{k}={_fmt(v)}" for k, v in zip(keys, combo)]
            try:
                spec = load(args.config, overrides)
            except ConfigError as e:
                raise ConfigError(f"sweep member {dict(zip(keys, combo))}: {e}") from None
            name = "_".join(f"{k}={_label(v)}" for k, v in zip(keys, combo))
            members.append({"name": name, "values": dict(zip(keys, combo)), "spec": spec})
        base = Path(args.out or members[0]["spec"].values["output"]["dir"])
        groups: dict[str, list] = {}
        for m in members:
            v = copy.deepcopy(m["spec"].values)
            for k in SWEEP_PARAM_KEYS:
                section, key = k.split(".")
                v[section].pop(key)
            v.pop("output")
            gravity_on = any(g != 0.0 for g in m["spec"].values["gravity"]["constant"])
            groups.setdefault(json.dumps(v, sort_keys=True, default=str) + str(gravity_on), []).append(m)
        for m in members:
            m["units"] = units_cgs(m["spec"].values["units"])
        group_ics = [build_initial_conditions(g[0]["spec"]) for g in groups.values()]
        group_configs = [g[0]["spec"].make_config(ic.box, ic.periodic) for g, ic in zip(groups.values(), group_ics)]
    except (ConfigError, InitialConditionsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    for m in members:
        m["dir"] = base / m["name"]
        m["spec"].values["output"]["dir"] = str(m["dir"])
    if args.dry_run:
        for g, ic in zip(groups.values(), group_ics):
            print(f"# batch of {len(g)} ({ic.pos.shape[0]} particles each): " + ", ".join(m["name"] for m in g))
        return 0

    import signal

    import jax

    from . import __version__, diagnostics, integrate, io, restart, simulate
    from .neighbours import NeighbourError

    base.mkdir(parents=True, exist_ok=True)
    sweep_log = open(base / "log.txt", "a")

    def say(msg):
        if not args.quiet:
            print(msg)
        sweep_log.write(msg + "\n")
        sweep_log.flush()

    devices = jax.local_devices()
    say(f"jaxsph {__version__} sweep: {len(members)} members in {len(groups)} batch(es) over {len(devices)} "
        f"device(s) ({devices[0].platform}); output in {base.resolve()}")
    status = {}
    t_sweep = time.perf_counter()
    for group, ic, config in zip(groups.values(), group_ics, group_configs):
        spec0 = group[0]["spec"]
        with config.precision_scope():
            states, lists = [], []
            for m in group:
                try:
                    st, nb = integrate.initial_state(config, m["spec"].params, ic.pos, ic.mass, ic.u, vel=ic.vel,
                                                     h=ic.h, boundary=ic.boundary, ids=ic.ids)
                except NeighbourError as e:
                    print(f"error: initial conditions: {e}", file=sys.stderr)
                    return EXIT_INPUT
                states.append(st)
                lists.append(nb)
            for m, st in zip(group, states):
                header, params_toml, log, msay = _open_output(m["dir"], m["spec"])
                m.update(header=header, toml=header + params_toml, log=log, snap=0,
                         e0=diagnostics.totals(st, config.hydro.gamma))
                m["stats_file"] = open(m["dir"] / "statistics.csv", "w", newline="")
                m["writer"] = csv.DictWriter(m["stats_file"], fieldnames=diagnostics.STATISTICS_COLUMNS)
                m["writer"].writeheader()
                m["writer"].writerow(diagnostics.statistics_row(st, config.hydro.gamma, 0))
                m["log"].write(f"jaxsph {__version__}: sweep member {m['name']} (batch of {len(group)}), "
                               f"{st.n} particles, dimension {config.dimension}, {config.precision.value}\n")
            say(f"batch of {len(group)}: {', '.join(m['name'] for m in group)}; {states[0].n} particles each")

            times = spec0.output_times

            def write(m, st, output=None):
                path = io.write_snapshot(m["dir"] / f"snapshot_{m['snap']:04d}.hdf5", st, config, m["toml"],
                                         m["units"])
                m["log"].write(f"t = {float(st.time):.6g}  step {int(st.step)}  wrote {path}\n")
                m["log"].flush()
                m["snap"] += 1
                if output is not None:
                    m["last_out"] = times[m["snap"] - 2]

            for m, st in zip(group, states):
                write(m, st)
                m["last_out"] = 0.0

            def on_chunk(k, st, steps, rebuilds):
                group[k]["writer"].writerow(diagnostics.statistics_row(st, config.hydro.gamma, rebuilds))

            def on_failure(k, err):
                m = group[k]
                if err.last_good is not None:
                    write(m, err.last_good)
                m["log"].write(f"numerical failure: {err}\n")
                say(f"member {m['name']}: numerical failure: {err}")

            t0 = time.perf_counter()
            zeros = np.zeros(len(group), np.int64)
            last = [None, None, zeros, zeros]   # run_batch keeps it at the newest consistent point

            def on_term(signum, frame):
                raise KeyboardInterrupt

            try:
                old_handler = signal.signal(signal.SIGTERM, on_term)
            except ValueError:  # not the main thread
                old_handler = None
            try:
                finals, _, bstats = simulate.run_batch(
                    config, [m["spec"].params for m in group], states, lists, times,
                    max_steps=spec0.values["run"]["max_steps"], chunk=spec0.values["output"]["statistics_every"],
                    on_output=lambda k, st: write(group[k], st, output=True), on_chunk=on_chunk,
                    on_failure=on_failure, last=last)
            except KeyboardInterrupt:
                # every member gets the checkpoint a single run would write: continue one with
                # python -m jaxsph run MEMBER/params-used.toml --restart MEMBER
                for k, m in enumerate(group):
                    if last[0] is None:   # before the first chunk ended
                        st, nb = states[k], lists[k]
                    else:
                        st, nb = simulate.member(last[0], k), simulate.member(last[1], k)
                    prog = {"snapshot": m["snap"], "last_output_time": m["last_out"], "box": list(config.box),
                            "periodic": config.periodic, "E0": m["e0"], "time": float(st.time),
                            "step": int(st.step), "steps": int(last[2][k]), "rebuilds": int(last[3][k]),
                            "reallocations": 0}
                    restart.write(m["dir"] / "restart", st, nb, prog, m["toml"])
                    m["stats_file"].flush()
                say(f"interrupted: restart checkpoints in each member's restart/; continue a member with: "
                    f"python -m jaxsph run {base}/MEMBER/params-used.toml --restart {base}/MEMBER")
                return EXIT_INTERRUPTED
            except (simulate.NumericalError, NeighbourError) as e:
                say(f"numerical failure of the batch: {e}")
                return EXIT_NUMERICAL
            finally:
                if old_handler is not None:
                    signal.signal(signal.SIGTERM, old_handler)
                for m in group:
                    m["stats_file"].close()
            wall = time.perf_counter() - t0
            for k, (m, st) in enumerate(zip(group, finals)):
                if bstats.failed[k] is not None:
                    status[m["name"]] = "failed"
                elif bstats.max_steps_reached[k]:
                    status[m["name"]] = "max_steps"
                    m["log"].write(f"stopped: run.max_steps reached at t = {float(st.time):.6g}\n")
                else:
                    status[m["name"]] = "done"
                    e1 = diagnostics.totals(st, config.hydro.gamma)
                    de = abs(e1["E_total"] - m["e0"]["E_total"]) / abs(m["e0"]["E_total"])
                    m["log"].write(f"done: {int(bstats.steps[k])} steps, {int(bstats.rebuilds[k])} neighbour "
                                   f"rebuilds, batch wall {wall:.1f} s, relative energy change {de:.2e}\n")
                m["steps"] = int(bstats.steps[k])
                m["log"].close()
            say(f"batch done in {wall:.1f} s ({bstats.wall:.1f} s stepping): "
                + ", ".join(f"{m['name']} {status[m['name']]} ({m['steps']} steps)" for m in group))
    with open(base / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["member", "folder"] + keys + ["status", "steps"])
        for m in members:
            w.writerow([m["name"], str(m["dir"])] + [_fmt(m["values"][k]) for k in keys]
                       + [status[m["name"]], m["steps"]])
    n_bad = sum(s != "done" for s in status.values())
    say(f"done: {len(members) - n_bad} of {len(members)} members finished in {time.perf_counter() - t_sweep:.1f} s; "
        f"table in {base / 'sweep.csv'}")
    sweep_log.close()
    return EXIT_NUMERICAL if n_bad else 0


def _physical(value: float, unit_cgs: float, cgs: str, show: str) -> str:
    """value (code units) in ``show`` units, or '' for dimensionless (1 cgs unit) runs."""
    if unit_cgs == 1.0:
        return ""
    from astropy import units as u

    return f" = {(value * unit_cgs * u.Unit(cgs)).to_value(u.Unit(show)):.6g} {show}"


def cmd_info(args) -> int:
    """A short summary of a snapshot: time, counts, box, conserved totals, the parameters it was made with."""
    import tomllib

    import h5py

    path = Path(args.snapshot)
    if not path.is_file():
        print(f"error: snapshot {str(path)!r} not found", file=sys.stderr)
        return EXIT_INPUT
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        print(f"error: {path}: not a readable HDF5 file ({e})", file=sys.stderr)
        return EXIT_INPUT
    with f:
        if "Header" not in f:
            print(f"error: {path}: no /Header group (not a GADGET-layout snapshot)", file=sys.stderr)
            return EXIT_INPUT
        hdr = dict(f["Header"].attrs)
        ul = float(hdr.get("UnitLength_in_cm", 1.0))
        um = float(hdr.get("UnitMass_in_g", 1.0))
        uv = float(hdr.get("UnitVelocity_in_cm_per_s", 1.0))
        t = float(hdr.get("Time", 0.0))
        print(f"{path}: t = {t:.6g}{_physical(t, ul / uv, 's', 'Myr')}, redshift {float(hdr.get('Redshift', 0)):g}")
        counts = [int(x) for x in hdr.get("NumPart_Total", [0] * 6)]
        print(f"  particles: {counts[0]} gas, {counts[1]} dark matter"
              + (f", {sum(counts[2:])} other" if sum(counts[2:]) else ""))
        dim = int(hdr.get("Dimension", 3))
        box = np.atleast_1d(np.asarray(hdr.get("BoxSize", 0.0), np.float64))
        box = np.full(dim, box[0]) if box.size == 1 else box[:dim]
        print(f"  box {' x '.join(f'{b:g}' for b in box)}{_physical(float(box.max()), ul, 'cm', 'kpc')}, "
              f"dimension {dim}, periodic {bool(hdr.get('Periodic', 1))}")
        print(f"  units: length {ul:g} cm, mass {um:g} g, velocity {uv:g} cm/s")
        m_tot = e_kin = e_th = e_pot = 0.0
        p = np.zeros(3)
        for kind in ("PartType0", "PartType1"):
            if kind not in f:
                continue
            g = f[kind]
            m = np.asarray(g["Masses"], np.float64)
            v = np.asarray(g["Velocities"], np.float64)
            keep = ~np.asarray(g["BoundaryFlag"], bool) if "BoundaryFlag" in g else np.ones(m.size, bool)
            m_tot += float(m.sum())
            e_kin += 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
            p += (m[:, None] * v).sum(axis=0)
            if kind == "PartType0" and "InternalEnergy" in g:
                e_th += float(np.sum(m * np.asarray(g["InternalEnergy"], np.float64)))
            if "Potential" in g:
                e_pot += 0.5 * float(np.sum(m * np.asarray(g["Potential"], np.float64)))
            if kind == "PartType0" and "Density" in g and keep.any():
                rho = np.asarray(g["Density"], np.float64)[keep]
                h = np.asarray(g["SmoothingLength"], np.float64)[keep]
                print(f"  gas: density {rho.min():.4g} .. {rho.max():.4g}, smoothing length {h.min():.4g} .. "
                      f"{h.max():.4g}" + (f", {int((~keep).sum())} boundary particles" if (~keep).any() else ""))
        e_unit = um * uv * uv
        e_tot = e_kin + e_th + e_pot
        print(f"  totals: mass {m_tot:.8g}{_physical(m_tot, um, 'g', 'solMass')}, E_kin {e_kin:.8g}, "
              f"E_therm {e_th:.8g}, E_pot {e_pot:.8g}, E_total {e_tot:.8g}{_physical(e_tot, e_unit, 'erg', 'erg')}, "
              f"momentum ({p[0]:.6g}, {p[1]:.6g}, {p[2]:.6g})")
        if "Parameters" in f:
            text = str(f["Parameters"].attrs.get("toml", ""))
            try:
                params = tomllib.loads(text)
            except tomllib.TOMLDecodeError:
                params = {}
            first = text.splitlines()[0] if text.startswith("#") else ""
            print("  made with" + (f" {first.lstrip('# ')}" if first else "") + ":")
            for section in ("run", "initial_conditions", "hydro", "artificial_viscosity", "viscosity", "gravity"):
                if section in params:
                    items = ", ".join(f"{k} = {v}" for k, v in params[section].items())
                    print(f"    [{section}] {items}")
    return 0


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
    p.set_defaults(func=cmd_sweep)
    p = sub.add_parser("info", help="a short summary of a snapshot (time, counts, box, totals, parameters)")
    p.add_argument("snapshot", help="a snapshot_NNNN.hdf5 file")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("problems", help="list the built-in problems")
    p.set_defaults(func=cmd_problems)
    args = parser.parse_args(argv)
    return args.func(args)
