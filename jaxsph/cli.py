"""Command line: ``python -m jaxsph VERB``.  The only module (with ``io``/``config``) that touches files and
argv.  Heavy imports (jax, jax-md) happen inside the verbs, so ``--help`` answers at once.

Exit codes (contracts.md): 0 success, 2 invalid input (nothing written), 3 numerical failure (last good state
written), 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import sweep
from .info import cmd_info
from .output import (
    EXIT_INPUT,
    EXIT_INTERRUPTED,
    EXIT_NUMERICAL,
    FollowerOutput,
    Output,
    ProgressBar,
    input_error,
    sigterm_as_interrupt,
)

__all__ = ["EXIT_INPUT", "EXIT_INTERRUPTED", "EXIT_NUMERICAL", "cmd_fit", "cmd_glass", "cmd_info",
           "cmd_problems", "cmd_run", "cmd_sweep", "main", "particle_count"]


def particle_count(n_gas: int, n_dm: int = 0, n_stars: int | None = None) -> str:
    """'N particles', or 'N gas + M dark-matter particles' with dark matter, '... + S stars' with star
    formation (``n_stars`` given)."""
    if n_stars is not None:
        return f"{n_gas} gas + {n_dm} dark-matter particles + {n_stars} stars"
    return f"{n_gas} gas + {n_dm} dark-matter particles" if n_dm else f"{n_gas} particles"


def _state_count(state) -> str:
    """``particle_count`` of a state; with star formation its live gas, dark matter and stars (not the free
    star slots and the gas turned wholly into stars)."""
    if state.dm_type is None:
        return particle_count(state.n, state.n_dm)
    t = np.asarray(state.dm_type)
    return particle_count(int(np.sum(np.asarray(state.mass) > 0)), int(np.sum(t == 1)), int(np.sum(t == 4)))


def cmd_problems(args) -> int:
    from .problems import PROBLEMS

    for p in PROBLEMS.values():
        print(f"{p.name:12s} {p.section:28s} {p.description}")
    return 0


@dataclass
class _RunSetup:
    """What ``run`` starts from: the configuration, the output folder and a checkpoint or initial conditions."""
    spec: object
    config: object
    out: Path
    units: dict
    every: tuple | None
    ck: object = None
    ic: object = None
    startup: tuple = ()   # (seconds since main, seconds of the initial state, its compilation.Counts, cache)


def _read_checkpoint(args, spec):
    """The checkpoint ``--restart DIR`` continues from; the configuration may change only what a restart may."""
    from . import restart
    from .config import ConfigError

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
    return ck


def _load_run(args) -> _RunSetup:
    """The configuration with its overrides, and the checkpoint or the initial conditions (input errors raise
    ConfigError, InitialConditionsError or CheckpointError)."""
    from .config import checkpoint_interval, load

    spec = load(args.config, args.set or [])
    units = spec.units
    every = checkpoint_interval(spec.values["output"]["checkpoint_every"])
    ck = ic = None
    if args.restart:
        ck = _read_checkpoint(args, spec)
        out, box, periodic = Path(args.restart), ck.progress["box"], ck.progress["periodic"]
        # (with star formation the collisionless slots may hold stars only: dark matter is dm_type 1)
        dark_matter = "dm_pos" in ck.state and ("dm_type" not in ck.state
                                                or bool(np.any(np.asarray(ck.state["dm_type"]) == 1)))
    else:
        ic = spec.make_initial_conditions()
        out, box, periodic = Path(args.out or spec.values["output"]["dir"]), ic.box, ic.periodic
        dark_matter = ic.dm_pos is not None
    spec.values["output"]["dir"] = str(out)
    particles = (ic.pos, ic.boundary) if ic is not None else (ck.state["pos"], ck.state["boundary"])
    config = spec.make_config(box, periodic, dark_matter, particles)
    if spec.values["run"]["devices"] > 1:   # (what a decomposed run cannot do yet: an input error, exit 2)
        from .config import ConfigError
        from .domains import DomainError, check
        try:
            check(config, spec.values["run"]["devices"], particles[0].shape[0])
        except DomainError as e:
            raise ConfigError(str(e)) from None
    if config.cosmology is not None and ic is not None:
        _check_scale_factors(spec, ic)
    return _RunSetup(spec, config, out, units, every, ck, ic)


def _check_scale_factors(spec, ic) -> None:
    """A cosmological run's end and output scale factors must follow its initial one."""
    from .config import ConfigError

    a0 = ic.meta.get("scale_factor")
    if not a0:
        raise ConfigError("a cosmological run needs initial conditions that give their scale factor (a file's "
                          "Header/Time, or a cosmological problem's a_start)")
    out = spec.values["output"]
    given = [1.0 / (1.0 + z) for z in out["redshifts"] or []] + list(out["times"] or [])
    early = [a for a in given + [spec.values["run"]["t_end"]] if a <= a0]
    if early:
        raise ConfigError(f"run.t_end / output times: scale factor(s) {', '.join(f'{a:.6g}' for a in early)} not "
                          f"after the initial conditions' a = {a0:.6g} (z = {1.0 / a0 - 1.0:.4g})")


def _dry_run(s: _RunSetup) -> int:
    """--dry-run: the resolved parameters and what the run would start from; nothing written."""
    print(s.spec.to_toml())
    if s.ck is not None:
        print(f"# restart from {s.ck.path} at t = {s.ck.progress['time']:.6g}, step {s.ck.progress['step']}")
    else:
        print(f"# {particle_count(s.ic.pos.shape[0], s.ic.n_total - s.ic.pos.shape[0])}, box {s.ic.box}, "
              f"dimension {s.config.dimension}")
    return 0


def cmd_run(args) -> int:
    """``run``: load and check the input, start (or restart) the state, run it into the output folder."""
    from . import initial, restart
    from .config import ConfigError
    from .io import InitialConditionsError
    from .neighbours import NeighbourError
    from .restart import CheckpointError

    if args.distributed:   # (before anything else uses JAX)
        from .hosts import HostsError, initialize
        try:
            initialize()
        except HostsError as e:
            return input_error(e)
    try:
        s = _load_run(args)
    except (ConfigError, InitialConditionsError, CheckpointError) as e:
        return input_error(e)
    if args.dry_run:
        return _dry_run(s)
    from . import compilation

    cache = compilation.enable()
    t0, c0 = time.perf_counter(), compilation.counts()
    with s.config.precision_scope():
        if s.ck is None:
            try:
                state, nbrs = initial.initial_state_from_ic(s.config, s.spec.params, s.ic)
            except NeighbourError as e:
                return input_error(f"initial conditions: {e}")
        else:
            state, nbrs = restart.restore(s.ck, s.config.hydro.capacity_factor)
        s.startup = (time.perf_counter() - _STARTED, time.perf_counter() - t0, compilation.counts() - c0, cache)
        from .hosts import is_main
        main = is_main()
        # (over several processes only process 0 writes files and prints; the others run the same loop)
        bar = ProgressBar(float(state.time), s.spec.t_end, args.quiet or not main)
        try:
            with (Output if main else FollowerOutput)(s.out, s.spec, echo=bar.write, quiet=args.quiet,
                                                      config=s.config, units=s.units) as out:
                return _Run(args, s, out, bar).run(state, nbrs)
        finally:
            bar.close()


class _Run:
    """The run verb once its state and output folder exist: the first lines and files, the run loop's
    callbacks (snapshots, statistics, checkpoints, the progress bar), and how the run ended."""

    def __init__(self, args, setup: _RunSetup, out: Output, bar: ProgressBar):
        self.args, self.s, self.out, self.bar = args, setup, out, bar
        self.gamma = setup.config.hydro.gamma

    def start(self, state):
        """The first log line, the progress record, snapshot 0 and statistics.csv (or their restart)."""
        from . import __version__, diagnostics, runner

        s, out = self.s, self.out
        if s.ck is None:
            out.new_record(diagnostics.totals(state, self.gamma))
            self.stats = runner.RunStats()
            out.say(f"jaxsph {__version__}: {_state_count(state)}, dimension {s.config.dimension}, "
                    f"{s.config.precision.value}, box {s.config.box}, output in {s.out.resolve()}")
            devices = s.spec.values["run"]["devices"]
            if devices > 1:
                import jax
                out.say(f"one run over {devices} devices ({jax.devices()[0].platform}): slabs along x, "
                        "re-cut every chunk (docs/devices.md)")
            sf = s.config.star_formation
            if sf.on:
                free = int(np.sum(np.asarray(state.dm_type) < 0))
                out.say(f"star formation (SH03): threshold n_H = {sf.threshold * s.config.cooling.nh_per_rho:.4g} "
                        f"cm^-3, {sf.generations} generations, {free} free star slots")
        else:
            out.record = prog = dict(s.ck.progress)
            self.stats = runner.RunStats(steps=prog["steps"], rebuilds=prog["rebuilds"],
                                         partial_rebuilds=prog.get("partial_rebuilds", 0),
                                         reallocations=prog["reallocations"])
            for path, why in s.ck.skipped:
                out.say(f"warning: restart checkpoint {path} unusable ({why}); using {s.ck.path.name}")
            out.say(f"jaxsph {__version__}: restart from {s.ck.path} at t = {float(state.time):.6g}, step "
                    f"{int(state.step)}; {_state_count(state)}, output in {s.out.resolve()}")
        if self.args.verbose:
            since, seconds, made, cache = s.startup
            out.say(f"start-up: ready {since:.1f} s after the command started (initial state {seconds:.1f} s: "
                    f"{made.describe()}); compilation cache: {cache or 'off'}")
        self.times = [t for t in s.spec.output_times if t > out.record["last_output_time"]]
        if s.ck is None:
            out.snapshot(state)
            out.start_statistics(diagnostics.statistics_row(state, self.gamma, 0))
        else:
            out.start_statistics(after_step=int(state.step))

    def progress(self, state) -> dict:
        return self.out.progress(state, self.stats.steps, self.stats.rebuilds, self.stats.reallocations,
                                 self.stats.partial_rebuilds)

    def run(self, state, nbrs) -> int:
        from . import runner

        self.start(state)
        self.n_out = 0                                  # output times reached by this process
        self.last = [state, nbrs, self.progress(state)]  # the newest consistent point: what an interrupt saves
        self.since = [time.perf_counter(), self.stats.steps]
        t_start = time.perf_counter()
        self.steps0, self.wall0, self.updates0 = self.stats.steps, self.stats.wall, self.stats.updates
        try:
            with sigterm_as_interrupt():
                state, nbrs, self.stats = runner.run(
                    self.s.config, self.s.spec.params, state, nbrs, self.times,
                    max_steps=self.s.spec.values["run"]["max_steps"],
                    chunk=self.s.spec.values["output"]["statistics_every"], on_output=self.on_output,
                    on_chunk=self.on_chunk, stats=self.stats, on_event=self.on_event,
                    devices=self.s.spec.values["run"]["devices"])
        except runner.NumericalError as e:
            return self.failed(e)
        except KeyboardInterrupt:
            return self.interrupted()
        finally:
            self.out.close_statistics()
        self.bar.close()
        if self.stats.max_steps_reached:
            return self.stopped(state)
        if self.s.every is not None:
            self.checkpoint(*self.last)   # the final state: `--restart` with a later t_end extends the run
        return self.done(state, time.perf_counter() - t_start)

    def on_output(self, state, nbrs):
        self.out.snapshot(state, output_time=self.times[self.n_out])
        self.n_out += 1
        self.last = [state, nbrs, self.progress(state)]

    def on_event(self, state, nbrs, event):
        """An AGN bubble was injected (``feedback``): logged; an interrupt from here on saves the new state."""
        where = ", ".join(f"{c:.6g}" for c in event.centre)
        if event.particles:
            self.out.say(f"bubble {event.index + 1} at t = {event.time:.6g}: {event.energy:.6g} into "
                         f"{event.particles} gas particles (mass {event.mass:.6g}) around ({where})")
        else:
            self.out.say(f"warning: bubble {event.index + 1} at t = {event.time:.6g}: no gas within the bubble "
                         f"radius of ({where}); nothing injected")
        self.last = [state, nbrs, self.progress(state)]

    def on_chunk(self, state, stats, nbrs):
        from . import diagnostics

        if not stats.cut:
            # (a run.max_steps stop between two chunk boundaries of the uninterrupted run writes no row:
            # continued, the run writes the rows that run does; the checkpoint holds the state it stopped at)
            self.out.statistics(diagnostics.statistics_row(state, self.gamma, stats.rebuilds))
        self.last = [state, nbrs, self.progress(state)]
        self.bar.update(float(state.time), (stats.steps - self.steps0) / max(stats.wall - self.wall0, 1e-9))
        every = self.s.every
        if every is not None and ((every[0] == "steps" and stats.steps - self.since[1] >= every[1])
                                  or (every[0] == "seconds" and time.perf_counter() - self.since[0] >= every[1])):
            self.checkpoint(*self.last)

    def checkpoint(self, state, nbrs, progress):
        self.out.checkpoint(state, nbrs, progress)
        self.since = [time.perf_counter(), progress["steps"]]

    def failed(self, e) -> int:
        self.bar.close()
        if e.last_good is not None:
            self.out.snapshot(e.last_good)
        self.out.say(f"numerical failure: {e}; last good state written to {self.out.last_snapshot}")
        return EXIT_NUMERICAL

    def interrupted(self) -> int:
        self.bar.close()
        self.checkpoint(*self.last)
        pr = self.last[2]
        self.out.say(f"interrupted at t = {pr['time']:.6g}, step {pr['step']}: restart checkpoint in "
                     f"{self.out.checkpoint_dir}; continue with: python -m jaxsph run {self.args.config} "
                     f"--restart {self.s.out}")
        return EXIT_INTERRUPTED

    def stopped(self, state) -> int:
        self.checkpoint(*self.last)
        from .output import clock

        end = (f"t_end = {self.s.spec.t_end:g}" if self.s.config.cosmology is None
               else f"run.t_end = {self.s.spec.values['run']['t_end']:g}")
        self.out.say(f"stopped: run.max_steps = {self.s.spec.values['run']['max_steps']} steps taken at "
                     f"{clock(self.s.config, state.time)} < {end} (a runaway time step?); restart "
                     f"checkpoint in {self.out.checkpoint_dir}: continue with a larger --set run.max_steps=... "
                     f"--restart {self.s.out}")
        return EXIT_NUMERICAL

    def done(self, state, wall: float) -> int:
        from . import diagnostics

        stats = self.stats
        e0, e1 = self.out.record["E0"], diagnostics.totals(state, self.gamma)
        de = abs(_conserved(e1) - _conserved(e0)) / abs(_conserved(e0))
        p_scale = max(diagnostics.momentum_scale(state), 1e-300)
        dp = float(np.linalg.norm([e1[k] - e0[k] for k in ("px", "py", "pz")])) / p_scale
        n_steps = stats.steps - self.steps0
        # (gas updates as the steps counted them: the active particles of hierarchical sub-steps)
        updates = stats.updates - self.updates0 + state.n_dm * n_steps
        self.out.say(
            f"done: {n_steps} steps ({stats.steps} in all), {stats.rebuilds} neighbour rebuilds "
            f"({stats.partial_rebuilds} partial), "
            + (f"{stats.gravity_rebuilds} of the gravity list in these {n_steps} steps, "
               if self.s.config.pm is not None and self.s.config.pm.short_range else "")
            + f"{wall:.1f} s wall, "
            f"{updates / max(stats.wall - self.wall0, 1e-9):.3g} particle-updates/s "
            f"(stepping only); "
            + ("since the start: " if self.s.config.cosmology is not None
               else f"since t = 0: relative energy change {de:.2e}, ")
            # (comoving integration: the canonical kinetic and the peculiar potential energy are not conserved)
            + f"momentum change {dp:.2e} of sum m|v|; snapshots in {self.s.out.resolve()}")
        if self.args.verbose:
            from . import compilation

            self.out.say(f"compilations over the whole run: {compilation.counts().describe()}")
        return 0


@dataclass
class _FitSetup:
    """What ``fit`` starts from: the configuration, initial conditions, target and the fitted keys."""
    spec: object
    config: object
    ic: object
    out: Path
    snaps: list
    times: list
    keys: list     # the fitted config keys ("viscosity.eta")
    names: list    # their Params fields
    start: object  # Params at the start values


def _fit_snapshots(target_spec) -> list:
    from .config import ConfigError
    from .io import read_snapshot

    snaps = []
    files = target_spec["snapshot"]
    for name in files if isinstance(files, list) else [files]:
        try:
            snaps.append(read_snapshot(name))
        except Exception as e:  # unreadable HDF5
            raise ConfigError(f"fit.target.snapshot: cannot read {name!r}: {e}") from None
    return snaps


def _load_fit(args) -> _FitSetup:
    """The configuration and its [fit] table, the initial conditions and the target's snapshots (input
    errors raise ConfigError or InitialConditionsError)."""
    import dataclasses

    from .config import ConfigError, load
    from .state import PARAMETERS

    spec = load(args.config, args.set or [])
    if spec.values["fit"]["parameters"] is None:
        raise ConfigError("the fit verb needs a [fit] table (parameters, initial, target); see the README")
    if spec.values["feedback"]["bubbles"] is not None:
        raise ConfigError("feedback.bubbles (events at given times) is not supported in fits yet")
    if spec.values["run"]["devices"] != 1:
        raise ConfigError("run.devices: fits run on one device (a decomposed differentiable run is "
                          "jaxsph.domains.DecomposedSteps, from Python); set run.devices = 1")
    if spec.values["star_formation"]["model"] != "none":
        raise ConfigError("star_formation (stochastic star particles) is not supported in fits: its star "
                          "particles are drawn at random and have no derivative")
    ic = spec.make_initial_conditions()
    fit_cfg = spec.values["fit"]
    target_spec = fit_cfg["target"]
    if "analytic" in target_spec and ic.meta.get("problem") != target_spec["analytic"]:
        raise ConfigError(f"fit.target.analytic = {target_spec['analytic']!r} needs initial conditions from "
                          f"the built-in problem {target_spec['analytic']!r} (got "
                          f"{ic.meta.get('problem') or 'a file'})")
    snaps = _fit_snapshots(target_spec) if "snapshot" in target_spec else []
    out = Path(args.out or spec.values["output"]["dir"])
    spec.values["output"]["dir"] = str(out)
    config = spec.make_config(ic.box, ic.periodic, ic.dm_pos is not None, (ic.pos, ic.boundary))
    keys = fit_cfg["parameters"]
    names = [PARAMETERS[k].field for k in keys]
    start = dataclasses.replace(spec.params, **dict(zip(names, fit_cfg["initial"])))
    if snaps:
        times = [float(s["Header"]["Time"]) for s in snaps]
        if any(b <= a for a, b in zip([0.0] + times, times)):
            raise ConfigError(f"fit.target.snapshot: snapshot times {times} must be > 0 and increasing")
    else:
        times = spec.output_times
    return _FitSetup(spec, config, ic, out, snaps, times, keys, names, start)


def _fit_target(s: _FitSetup, state):
    """The loss target: snapshots' fields, or an analytic profile (ValueError when it cannot be built)."""
    from . import calibrate

    target_spec = s.spec.values["fit"]["target"]
    if s.snaps:
        return calibrate.snapshot_target(state, s.snaps, target_spec.get("fields", ["Velocities"]))
    eta_obs = target_spec.get("eta", s.spec.values["viscosity"]["eta"])
    return calibrate.profile_target(target_spec["analytic"], state, s.ic.meta, eta=eta_obs,
                                    gravity=s.spec.values["gravity"]["constant"][0],
                                    wall_offset=target_spec.get("wall_offset"),
                                    walls=s.config.boundaries.treatment.value)


def cmd_fit(args) -> int:
    """Calibration from the config's [fit] table (contracts.md): fit.csv, fit-result.toml, params-used.toml,
    log.txt in the output folder."""
    from . import initial
    from .config import ConfigError
    from .io import InitialConditionsError

    try:
        s = _load_fit(args)
    except (ConfigError, InitialConditionsError) as e:
        return input_error(e)
    if args.dry_run:
        print(s.spec.to_toml())
        print(f"# fit {', '.join(s.keys)} from {s.spec.values['fit']['initial']} at times {s.times}; "
              f"{s.ic.pos.shape[0]} particles")
        return 0
    with s.config.precision_scope():
        state, nbrs = initial.initial_state_from_ic(s.config, s.start, s.ic)
        try:
            target = _fit_target(s, state)
        except ValueError as e:
            return input_error(f"fit.target: {e}")
        with Output(s.out, s.spec) as out:
            return _fit(s, out, state, nbrs, target)


def _fit(s: _FitSetup, out: Output, state, nbrs, target) -> int:
    """The optimisation, fit.csv row by row, and fit-result.toml."""
    from . import __version__, calibrate

    fit_cfg, keys, names = s.spec.values["fit"], s.keys, s.names
    out.say(f"jaxsph {__version__} fit: {', '.join(keys)} from {fit_cfg['initial']}, {state.n} particles, "
            f"{s.config.precision.value}, target times {s.times}, output in {s.out.resolve()}")
    run = calibrate.DifferentiableRun(s.config, state, nbrs, s.times, params=s.start, adjoint=fit_cfg["adjoint"],
                                      checkpoint_every=fit_cfg["checkpoint_every"] or None)
    writer, csv_file = out.open_csv("fit.csv")
    writer.writerow(["iteration", "loss"] + keys + [f"grad_{k}" for k in keys])

    def on_record(rec):
        writer.writerow([rec["iteration"], repr(rec["loss"])] + [repr(rec["values"][n]) for n in names]
                        + [repr(rec["gradients"][n]) for n in names])
        csv_file.flush()
        out.say(f"iteration {rec['iteration']:3d}  loss {rec['loss']:.6e}  "
                + "  ".join(f"{k} = {rec['values'][n]:.6g}" for k, n in zip(keys, names)))

    try:
        res = calibrate.fit(run, target, s.start, names, optimizer=fit_cfg["optimizer"],
                            learning_rate=fit_cfg["learning_rate"], iterations=fit_cfg["iterations"],
                            tol=fit_cfg["tolerance"], callback=on_record)
    except calibrate.CalibrationError as e:
        out.say(f"numerical failure: {e}")
        return EXIT_NUMERICAL
    except KeyboardInterrupt:
        out.say("interrupted")
        return EXIT_INTERRUPTED
    finally:
        csv_file.close()
    _write_fit_result(s, out, res)
    out.say(f"done: {', '.join(f'{k} = {res.values[n]:.6g} +- {res.stderr[n]:.2g}' for k, n in zip(keys, names))}"
            f", loss {res.loss:.3e} after {res.iterations} iterations "
            f"({'converged' if res.converged else 'not converged'}), {res.wall:.1f} s; wrote "
            f"{s.out / 'fit.csv'} and {s.out / 'fit-result.toml'}")
    return 0


def _write_fit_result(s: _FitSetup, out: Output, res) -> None:
    """fit-result.toml: the best values, their errors and the losses; the values also as config keys."""
    from .config import dumps_toml

    keys, names = s.keys, s.names
    result = {"fit": {"parameters": keys, "values": [res.values[n] for n in names],
                      "stderr": [res.stderr[n] for n in names], "loss": res.loss,
                      "initial_loss": res.history[0]["loss"], "iterations": res.iterations,
                      "converged": res.converged, "wall_seconds": round(res.wall, 3)}}
    for k, n in zip(keys, names):  # the best values as config keys, ready to merge into a run config
        section, key = k.split(".")
        result.setdefault(section, {})[key] = res.values[n]
    (s.out / "fit-result.toml").write_text(dumps_toml(result, out.header.strip()))


def cmd_glass(args) -> int:
    """``glass``: relax a periodic glass (``jaxsph.glass``) and write it as an initial-conditions file at
    uniform density and entropy (Flag_Entropy_ICs = 1), ready for ``[initial_conditions] file``."""
    from . import arrangements, glass, io, problems
    from .ics import InitialConditions

    out = Path(args.out)
    box = tuple(args.box)
    checks = [(not 1 <= len(box) <= 3, f"--box takes 1 to 3 sides, got {len(box)}"),
              (any(not b > 0 for b in box), f"--box sides must be > 0, got {list(box)}"),
              (not args.spacing > 0, f"--spacing must be > 0, got {args.spacing}"),
              (not args.rho > 0, f"--rho must be > 0, got {args.rho}"),
              (not args.pressure > 0, f"--pressure must be > 0, got {args.pressure}"),
              (not args.gamma > 1, f"--gamma must be > 1, got {args.gamma}"),
              (not args.neighbours > 0, f"--neighbours must be > 0, got {args.neighbours}"),
              (out.is_dir(), f"--out {str(out)!r} is a folder; give the file to write"),
              (not out.parent.is_dir(), f"--out: the folder {str(out.parent)!r} does not exist")]
    for bad, message in checks:
        if bad:
            return input_error(message)
    try:
        arrangements.cubic_counts(box, args.spacing)
    except ValueError as e:
        return input_error(f"--box / --spacing: {e}")
    try:
        g = glass.periodic(box, args.spacing, seed=args.seed, neighbours=args.neighbours, gamma=args.gamma,
                           tolerance=args.tolerance, max_iterations=args.max_iterations,
                           cache=not args.no_cache, verbose=not args.quiet)
    except glass.GlassError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NUMERICAL
    except ValueError as e:     # (a box too narrow for the pair search)
        return input_error(f"--box / --spacing / --neighbours: {e}")
    n, dim = g.pos.shape
    volume = float(np.prod(box)) / n
    h = problems.lattice_h(volume, dim, args.neighbours)
    ic = InitialConditions(pos=g.pos, vel=np.zeros_like(g.pos), mass=np.full(n, args.rho * volume),
                           u=np.full(n, args.pressure / ((args.gamma - 1.0) * args.rho)), h=np.full(n, h),
                           box=box, periodic=True, ids=np.arange(1, n + 1, dtype=np.int64),
                           entropy=np.full(n, args.pressure / args.rho**args.gamma))
    io.write_initial_conditions(out, ic)
    how = "read from the cache" if g.cached else f"relaxed in {g.iterations} FIRE steps"
    print(f"{out}: a {dim}-D glass of {n} particles ({how}; largest acceleration {g.max_accel:.2g} c^2/spacing, "
          f"SPH density scatter {100 * g.density_scatter:.2f} %), N_ngb = {args.neighbours:g}, "
          f"gamma = {args.gamma:.6g}, seed {args.seed}")
    return 0


def cmd_sweep(args) -> int:
    """``sweep`` (``jaxsph.sweep``)."""
    return sweep.cmd_sweep(args)


def parser() -> argparse.ArgumentParser:
    """The command line's parser: one sub-command per verb."""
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
    p.add_argument("--verbose", action="store_true", help="also log the start-up time and the XLA compilations "
                   "(compiled, and loaded from the persistent compilation cache)")
    p.add_argument("--distributed", action="store_true", help="one run over several processes (hosts, or one "
                   "per GPU), each started with this command: jax.distributed from JAX_COORDINATOR_ADDRESS, "
                   "JAX_NUM_PROCESSES, JAX_PROCESS_ID or srun / mpirun; run.devices = all their devices; "
                   "process 0 writes the files (docs/devices.md)")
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
    p = sub.add_parser("glass", help="relax a periodic SPH glass and write it as an initial-conditions file",
                       description="Relax a periodic glass with this code's SPH forces (jaxsph.glass: FIRE at "
                       "uniform entropy, float64; cached by shape and seed) and write it as GADGET-layout "
                       "initial conditions at uniform density and entropy (Flag_Entropy_ICs = 1). Run with "
                       "the same hydro.neighbours and hydro.gamma, or the glass is not in equilibrium.")
    p.add_argument("--box", type=float, nargs="+", required=True, metavar="SIDE",
                   help="the box sides (1 to 3: the dimension), each a multiple of --spacing")
    p.add_argument("--spacing", type=float, required=True, help="mean spacing: one particle per spacing^D")
    p.add_argument("--out", required=True, help="the HDF5 file to write")
    p.add_argument("--seed", type=int, default=0, help="random start (default 0)")
    p.add_argument("--neighbours", type=float, default=50.0, help="hydro.neighbours of the runs (default 50)")
    p.add_argument("--gamma", type=float, default=5.0 / 3.0, help="hydro.gamma of the runs (default 5/3)")
    p.add_argument("--rho", type=float, default=1.0, help="density (default 1)")
    p.add_argument("--pressure", type=float, default=1.0, help="pressure (default 1)")
    p.add_argument("--tolerance", type=float, default=1e-8,
                   help="largest acceleration left, in c^2/spacing (default 1e-8)")
    p.add_argument("--max-iterations", type=int, default=50_000, help="FIRE steps at most (default 50000)")
    p.add_argument("--no-cache", action="store_true", help="relax even if the cache has this glass")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_glass)
    return parser


def main(argv=None) -> int:
    global _STARTED
    _STARTED = time.perf_counter()
    args = parser().parse_args(argv)
    return args.func(args)


#: when ``main`` was called (the start-up that ``run --verbose`` reports counts from here)
_STARTED = time.perf_counter()


def _conserved(totals: dict) -> float:
    """E_total + E_radiated - E_injected: the energy the dynamics conserves (the radiated energy counted back
    in, the energy of AGN bubbles out)."""
    return (totals["E_total"] + totals.get("E_radiated", 0.0) + totals.get("E_starformation", 0.0)
            - totals.get("E_injected", 0.0))
