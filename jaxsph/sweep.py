"""The ``sweep`` verb (``python -m jaxsph sweep``): a grid of runs over ``--vary`` values, members that differ
only in ``Params`` batched with vmap in one compiled program over all local devices (``simulate.run_batch``),
each member writing its own sub-folder as ``run`` would.  Split from ``cli`` (which registers the verb)."""
from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np

from .cli import (EXIT_INPUT, EXIT_INTERRUPTED, EXIT_NUMERICAL, _open_output, _sigterm_as_interrupt,
                  build_initial_conditions)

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
        group_configs = [g[0]["spec"].make_config(ic.box, ic.periodic, ic.dm_pos is not None) for g, ic in zip(groups.values(), group_ics)]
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
                    st, nb = integrate.initial_state_from_ic(config, m["spec"].params, ic)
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

            try:
                with _sigterm_as_interrupt():
                    finals, _, bstats = simulate.run_batch(
                        config, [m["spec"].params for m in group], states, lists, times,
                        max_steps=spec0.values["run"]["max_steps"],
                        chunk=spec0.values["output"]["statistics_every"],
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
