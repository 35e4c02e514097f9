"""The ``sweep`` verb (``python -m jaxsph sweep``): a grid of runs over ``--vary`` values, members that differ
only in ``Params`` batched with vmap in one compiled program over all local devices (``runner.run_batch``),
each member writing its own sub-folder as ``run`` would, through ``output.Output``.  ``cli`` registers the verb
(this module does not import ``cli``)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .output import (
    EXIT_INTERRUPTED,
    EXIT_NUMERICAL,
    Output,
    input_error,
    sigterm_as_interrupt,
)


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


def _members(args) -> tuple[list, list]:
    """The varied keys and the members: every combination of the --vary values, each with its RunSpec and
    the name of its sub-folder (``viscosity.eta=0.1_hydro.courant=0.2``)."""
    import itertools

    from .config import ConfigError, _fmt, load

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
        if spec.values["run"]["devices"] != 1:
            raise ConfigError("run.devices: a sweep spreads its members over all local devices, each member on "
                              "one; set run.devices = 1")
        name = "_".join(f"{k}={_label(v)}" for k, v in zip(keys, combo))
        members.append({"name": name, "values": dict(zip(keys, combo)), "spec": spec})
    return keys, members


def _batches(members: list) -> list[list]:
    """Members that differ only in ``Params`` (the keys of ``state.PARAMETERS``) and [output], and agree in whether a
    constant gravity is on, run in one batch."""
    import copy
    import json

    from .state import PARAMETERS

    groups: dict[str, list] = {}
    for m in members:
        v = copy.deepcopy(m["spec"].values)
        for k in PARAMETERS:
            section, key = k.split(".")
            v[section].pop(key)
        v.pop("output")
        gravity_on = any(g != 0.0 for g in m["spec"].values["gravity"]["constant"])
        groups.setdefault(json.dumps(v, sort_keys=True, default=str) + str(gravity_on), []).append(m)
    return list(groups.values())


def _plan(args):
    """keys, members, batches, the top folder, and each batch's initial conditions and Config (input errors
    raise ConfigError or InitialConditionsError)."""
    keys, members = _members(args)
    base = Path(args.out or members[0]["spec"].values["output"]["dir"])
    batches = _batches(members)
    for m in members:
        m["units"] = m["spec"].units
    ics = [g[0]["spec"].make_initial_conditions() for g in batches]
    configs = [g[0]["spec"].make_config(ic.box, ic.periodic, ic.dm_pos is not None, (ic.pos, ic.boundary))
               for g, ic in zip(batches, ics)]
    for m in members:
        m["dir"] = base / m["name"]
        m["spec"].values["output"]["dir"] = str(m["dir"])
    return keys, members, base, batches, ics, configs


def cmd_sweep(args) -> int:
    """A grid of runs over the --vary values (contracts.md): members that differ only in ``Params`` share one
    vmapped, compiled program whose member axis is split over all local devices; each member writes its own
    sub-folder exactly as ``run`` would (snapshots, statistics.csv, params-used.toml, log.txt)."""
    from .config import ConfigError
    from .io import InitialConditionsError

    try:
        keys, members, base, batches, ics, configs = _plan(args)
        if any(c.feedback is not None for c in configs):
            raise ConfigError("feedback.bubbles (events at given times) is not supported in sweeps yet: run the "
                              "members one by one with `python -m jaxsph run`")
        if any(c.star_formation.on for c in configs):
            raise ConfigError("star_formation is not supported in sweeps yet: run the members one by one with "
                              "`python -m jaxsph run`")
    except (ConfigError, InitialConditionsError) as e:
        return input_error(e)
    if args.dry_run:
        for g, ic in zip(batches, ics):
            print(f"# batch of {len(g)} ({ic.pos.shape[0]} particles each): " + ", ".join(m["name"] for m in g))
        return 0

    import jax

    from . import __version__

    with Output(base, echo=print, quiet=args.quiet) as top:
        devices = jax.local_devices()
        top.say(f"jaxsph {__version__} sweep: {len(members)} members in {len(batches)} batch(es) over "
                f"{len(devices)} device(s) ({devices[0].platform}); output in {base.resolve()}", loud=False)
        status = {}
        t_sweep = time.perf_counter()
        for group, ic, config in zip(batches, ics, configs):
            with config.precision_scope():
                code = _run_batch(top, group, ic, config, status)
            if code is not None:
                return code
        _write_table(top, keys, members, status)
        n_bad = sum(s != "done" for s in status.values())
        top.say(f"done: {len(members) - n_bad} of {len(members)} members finished in "
                f"{time.perf_counter() - t_sweep:.1f} s; table in {base / 'sweep.csv'}", loud=False)
    return EXIT_NUMERICAL if n_bad else 0


def _write_table(top: Output, keys: list, members: list, status: dict) -> None:
    """sweep.csv: one row per member (name, folder, the varied values, status, steps)."""
    from .config import _fmt

    w, f = top.open_csv("sweep.csv")
    w.writerow(["member", "folder"] + keys + ["status", "steps"])
    for m in members:
        w.writerow([m["name"], str(m["dir"])] + [_fmt(m["values"][k]) for k in keys]
                   + [status[m["name"]], m["steps"]])
    f.close()


def _start_members(group: list, config, outs: list, states: list) -> None:
    """Each member's folder: params-used.toml, statistics.csv with its first row, the log's first line."""
    from . import __version__, diagnostics

    for m, out, st in zip(group, outs, states):
        out.open()
        out.new_record(diagnostics.totals(st, config.hydro.gamma))
        out.start_statistics(diagnostics.statistics_row(st, config.hydro.gamma, 0))
        out.log(f"jaxsph {__version__}: sweep member {m['name']} (batch of {len(group)}), "
                f"{st.n} particles, dimension {config.dimension}, {config.precision.value}")


def _run_batch(top: Output, group: list, ic, config, status: dict) -> int | None:
    """One batch: every member's start, one ``run_batch`` over all of them, each member's end.  Returns an
    exit code when the sweep stops here (input error, interrupt, the batch failing), else None."""
    import contextlib

    from . import diagnostics, initial, runner
    from .neighbours import NeighbourError

    spec0 = group[0]["spec"]
    states, lists = [], []
    for m in group:
        try:
            st, nb = initial.initial_state_from_ic(config, m["spec"].params, ic)
        except NeighbourError as e:
            return input_error(f"initial conditions: {e}")
        states.append(st)
        lists.append(nb)
    outs = [Output(m["dir"], m["spec"], echo=None, config=config, units=m["units"]) for m in group]
    with contextlib.ExitStack() as stack:
        for out in outs:
            stack.callback(out.close)
        _start_members(group, config, outs, states)
        top.say(f"batch of {len(group)}: {', '.join(m['name'] for m in group)}; {states[0].n} particles each",
                loud=False)
        times = spec0.output_times
        for out, st in zip(outs, states):
            out.snapshot(st)
        n_out = [0] * len(group)

        def on_output(k, st):
            outs[k].snapshot(st, output_time=times[n_out[k]])
            n_out[k] += 1

        def on_chunk(k, st, steps, rebuilds):
            outs[k].statistics(diagnostics.statistics_row(st, config.hydro.gamma, rebuilds), flush=False)

        def on_failure(k, err):
            if err.last_good is not None:
                outs[k].snapshot(err.last_good)
            outs[k].log(f"numerical failure: {err}")
            top.say(f"member {group[k]['name']}: numerical failure: {err}", loud=False)

        t0 = time.perf_counter()
        zeros = np.zeros(len(group), np.int64)
        last = [None, None, zeros, zeros]   # run_batch keeps it at the newest consistent point
        try:
            with sigterm_as_interrupt():
                finals, _, bstats = runner.run_batch(
                    config, [m["spec"].params for m in group], states, lists, times,
                    max_steps=spec0.values["run"]["max_steps"], chunk=spec0.values["output"]["statistics_every"],
                    on_output=on_output, on_chunk=on_chunk, on_failure=on_failure, last=last)
        except KeyboardInterrupt:
            return _interrupted(top, outs, states, lists, last)
        except (runner.NumericalError, NeighbourError) as e:
            top.say(f"numerical failure of the batch: {e}", loud=False)
            return EXIT_NUMERICAL
        finally:
            for out in outs:
                out.close_statistics()
        _finish_members(top, group, outs, finals, bstats, time.perf_counter() - t0, status)
    return None


def _interrupted(top: Output, outs: list, states: list, lists: list, last: list) -> int:
    """Ctrl-C or SIGTERM: every member gets the checkpoint a single run would write; continue one with
    ``python -m jaxsph run MEMBER/params-used.toml --restart MEMBER``."""
    from . import runner

    for k, out in enumerate(outs):
        if last[0] is None:   # before the first chunk ended
            st, nb = states[k], lists[k]
        else:
            st, nb = runner.member(last[0], k), runner.member(last[1], k)
        out.checkpoint(st, nb, out.progress(st, int(last[2][k]), int(last[3][k]), 0), announce=False,
                       with_header=True)
        out.flush_statistics()
    base = top.path
    top.say(f"interrupted: restart checkpoints in each member's restart/; continue a member with: "
            f"python -m jaxsph run {base}/MEMBER/params-used.toml --restart {base}/MEMBER", loud=False)
    return EXIT_INTERRUPTED


def _finish_members(top: Output, group: list, outs: list, finals: list, bstats, wall: float,
                    status: dict) -> None:
    """Each member's status and last log line, and the batch's line in the sweep's log."""
    from . import diagnostics

    for k, (m, out, st) in enumerate(zip(group, outs, finals)):
        if bstats.failed[k] is not None:
            status[m["name"]] = "failed"
        elif bstats.max_steps_reached[k]:
            status[m["name"]] = "max_steps"
            out.log(f"stopped: run.max_steps reached at t = {float(st.time):.6g}")
        else:
            status[m["name"]] = "done"
            e0, e1 = out.record["E0"], diagnostics.totals(st, out.config.hydro.gamma)
            de = abs(_conserved(e1) - _conserved(e0)) / abs(_conserved(e0))
            out.log(f"done: {int(bstats.steps[k])} steps, {int(bstats.rebuilds[k])} neighbour "
                    f"rebuilds, batch wall {wall:.1f} s, relative energy change {de:.2e}")
        m["steps"] = int(bstats.steps[k])
        out.close()
    top.say(f"batch done in {wall:.1f} s ({bstats.wall:.1f} s stepping): "
            + ", ".join(f"{m['name']} {status[m['name']]} ({m['steps']} steps)" for m in group), loud=False)


def _conserved(totals: dict) -> float:
    """E_total + E_radiated - E_injected: the energy the dynamics conserves (the radiated energy counted back
    in, the energy of AGN bubbles out)."""
    return (totals["E_total"] + totals.get("E_radiated", 0.0) + totals.get("E_starformation", 0.0)
            - totals.get("E_injected", 0.0))
