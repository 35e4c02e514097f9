"""The output writer of ``run``, ``sweep`` (each member) and ``fit``: one ``Output`` per output folder.

It owns what a verb writes and how it stops (contracts.md, "Files in an output folder" and the exit codes):

- the folder and ``params-used.toml`` (the jaxsph version and git revision first);
- ``log.txt``, written through the standard ``logging`` module (one logger per folder, ``jaxsph.output.<folder>``,
  that does not propagate), each message optionally echoed to the terminal;
- ``statistics.csv`` (header, rows, and on a restart the rows after the checkpoint dropped);
- snapshot numbering and the progress record a restart needs (``record``);
- restart checkpoints, written with SIGINT/SIGTERM blocked so that none is left half-written;
- any other file a verb writes there (``open_csv``: ``fit.csv``, ``sweep.csv``).

``Output`` is a context manager: every file it opened is closed when the block ends, however it ends (an
error return, a numerical failure, an interrupt, an exception).  ``open_files`` lists those still open.

Also here: the exit codes and ``sigterm_as_interrupt``.  No jax at import (``--help`` stays fast).
"""
from __future__ import annotations

import csv
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

#: exit codes (contracts.md): invalid input (nothing written), numerical failure (last good state written),
#: interrupted (Ctrl-C/SIGTERM, after a restart checkpoint)
EXIT_INPUT, EXIT_NUMERICAL, EXIT_INTERRUPTED = 2, 3, 130

STATISTICS = "statistics.csv"
LOG = "log.txt"
PARAMS_USED = "params-used.toml"


def input_error(message) -> int:
    """Report an input error on stderr; the verb returns what this returns (``EXIT_INPUT``)."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_INPUT


def git_revision() -> str:
    """The git revision of the jaxsph source tree, or 'unknown'."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def version_header() -> str:
    """The first line of params-used.toml and of a snapshot's /Parameters: version and git revision."""
    from . import __version__

    return f"# jaxsph {__version__}, git {git_revision()}\n"


def truncate_statistics(path: Path, last_step: int) -> None:
    """Drop the rows of statistics.csv written after ``last_step`` (by a run that went on past its last
    checkpoint) and any half-written last line, atomically."""
    if not path.exists():
        return
    with open(path, newline="") as f:   # (as written: csv's \r\n line ends kept, not translated to \n)
        lines = f.read().splitlines(keepends=True)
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
    with open(tmp, "w", newline="") as f:
        f.write("".join(keep))
    os.replace(tmp, path)


class sigterm_as_interrupt:
    """Within the block SIGTERM raises KeyboardInterrupt (so it takes the Ctrl-C path: checkpoint, exit 130);
    the previous handler is restored after.  Outside the main thread (no signal handlers there) it does nothing."""

    def __enter__(self):
        def on_term(signum, frame):
            raise KeyboardInterrupt

        try:
            self.old = signal.signal(signal.SIGTERM, on_term)
        except ValueError:
            self.old = None
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)
        return False


class signals_blocked:
    """SIGINT and SIGTERM held back within the block (delivered after it): a file written there is never
    left half-written by Ctrl-C."""

    SIGNALS = {signal.SIGINT, signal.SIGTERM}

    def __enter__(self):
        signal.pthread_sigmask(signal.SIG_BLOCK, self.SIGNALS)
        return self

    def __exit__(self, *exc):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, self.SIGNALS)
        return False


class ProgressBar:
    """A progress bar on stderr (simulated time, steps/s, ETA) when stderr is a terminal and not quiet."""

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
        """Print a line on stdout without breaking the bar."""
        (self.bar.write if self.bar is not None else print)(msg)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class Output:
    """One output folder (see the module docstring).

    ``spec``: the run's ``RunSpec`` (written to params-used.toml; None for a folder without one, such as a
    sweep's top folder).  ``echo``: where ``say`` also prints (``print``, a progress bar's ``write``, or None
    for log.txt only); with ``quiet``, only the messages said with ``loud=True`` are echoed.  ``config`` and
    ``units`` are what ``snapshot`` writes with.
    """

    def __init__(self, path, spec=None, *, echo=print, quiet: bool = False, config=None, units=None):
        self.path = Path(path)
        self.spec, self.echo, self.quiet = spec, echo, quiet
        self.config, self.units = config, units
        self.header = self.params_toml = ""
        self.record: dict = {"snapshot": 0}
        self._files: list = []
        self._statistics = None
        self._handler = None
        self.logger = logging.getLogger(f"jaxsph.output.{self.path.resolve()}")

    # --- opening and closing ------------------------------------------------------------------------------

    def __enter__(self) -> Output:
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def open(self) -> None:
        """Create the folder, write params-used.toml (with a spec) and start log.txt."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.header = version_header()
        if self.spec is not None:
            self.params_toml = self.spec.to_toml()
            (self.path / PARAMS_USED).write_text(self.header + self.params_toml)
        self._handler = logging.FileHandler(self.path / LOG, mode="a")
        self._handler.setFormatter(logging.Formatter("%(message)s"))
        self.logger.addHandler(self._handler)
        self.logger.setLevel(logging.INFO)
        self.logger.propagate = False

    def close(self) -> None:
        """Close every file this writer opened (idempotent)."""
        for f in self._files:
            f.close()
        self._files = []
        self._statistics = None
        if self._handler is not None:
            self.logger.removeHandler(self._handler)
            self._handler.close()
            self._handler = None

    @property
    def open_files(self) -> list:
        """The files this writer holds open now (log.txt's handler stream included)."""
        files = [f for f in self._files if not f.closed]
        if self._handler is not None and self._handler.stream is not None:
            files.append(self._handler.stream)
        return files

    @property
    def toml(self) -> str:
        """What a snapshot's /Parameters holds: the version header and the configuration."""
        return self.header + self.params_toml

    # --- log.txt ------------------------------------------------------------------------------------------

    def say(self, msg: str, loud: bool = True) -> None:
        """Write ``msg`` as a line of log.txt and echo it (unless quiet and not ``loud``)."""
        self.logger.info(msg)
        if self.echo is not None and (loud or not self.quiet):
            self.echo(msg)

    def log(self, msg: str) -> None:
        """A line of log.txt only."""
        self.logger.info(msg)

    # --- files ---------------------------------------------------------------------------------------------

    def open_csv(self, name: str, mode: str = "w"):
        """A csv.writer on a file of the folder, closed with the writer."""
        f = open(self.path / name, mode, newline="")
        self._files.append(f)
        return csv.writer(f), f

    def start_statistics(self, row: dict | None = None, *, after_step: int | None = None) -> None:
        """Open statistics.csv: a new one (header and the first ``row``), or -- continuing a run from the
        checkpoint at ``after_step`` -- the existing one without the rows written after that step."""
        from .diagnostics import STATISTICS_COLUMNS

        path = self.path / STATISTICS
        columns = STATISTICS_COLUMNS
        if after_step is not None:
            truncate_statistics(path, after_step)
            with open(path, newline="") as old:   # (a file of an older version keeps its own columns)
                columns = next(csv.reader(old), None) or STATISTICS_COLUMNS
        f = open(path, "w" if after_step is None else "a", newline="")
        self._files.append(f)
        self._statistics = (csv.DictWriter(f, fieldnames=columns, extrasaction="ignore"), f)
        if after_step is None:
            self._statistics[0].writeheader()
            self._statistics[0].writerow(row)
        f.flush()

    def statistics(self, row: dict, flush: bool = True) -> None:
        """A row of statistics.csv."""
        writer, f = self._statistics
        writer.writerow(row)
        if flush:
            f.flush()

    def flush_statistics(self) -> None:
        if self._statistics is not None:
            self._statistics[1].flush()

    def close_statistics(self) -> None:
        if self._statistics is not None:
            self._statistics[1].close()

    # --- snapshots, progress record, checkpoints ---------------------------------------------------------

    def new_record(self, e0: dict) -> None:
        """The progress record of a new run: snapshot count, last output time, box, periodicity, E0."""
        self.record = {"snapshot": 0, "last_output_time": 0.0, "box": list(self.config.box),
                       "periodic": self.config.periodic, "E0": e0}

    def progress(self, state, steps: int, rebuilds: int, reallocations: int, partial_rebuilds: int = 0) -> dict:
        """The record a restart from ``state`` needs (what a checkpoint stores)."""
        return dict(self.record, time=float(state.time), step=int(state.step), steps=steps, rebuilds=rebuilds,
                    partial_rebuilds=partial_rebuilds, reallocations=reallocations)

    def snapshot(self, state, output_time: float | None = None):
        """Write the next snapshot_NNNN.hdf5 (logged; echoed unless quiet); ``output_time``: the output time it
        is written at (None for the initial state or a last good state), kept in the record."""
        from . import io

        # (the header's time is the output time asked for where the state landed on it: a float32 clock
        # holds it rounded, and a = 1 would read 0.99999999)
        landed = output_time is not None and float(np.asarray(state.time).astype(np.float32)) == float(
            np.float32(output_time))
        t = output_time if landed else float(state.time)
        path = io.write_snapshot(self.path / f"snapshot_{self.record['snapshot']:04d}.hdf5", state, self.config,
                                 self.toml, self.units, time=t)
        self.say(f"{clock(self.config, t)}  step {int(state.step)}  wrote {path}", loud=False)
        self.record["snapshot"] += 1
        if output_time is not None:
            self.record["last_output_time"] = output_time
        return path

    @property
    def last_snapshot(self) -> str:
        return f"snapshot_{self.record['snapshot'] - 1:04d}.hdf5"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "restart"

    def checkpoint(self, state, nbrs, progress: dict, *, announce: bool = True, with_header: bool = False):
        """A restart checkpoint of (state, nbrs, progress) in restart/, written with SIGINT/SIGTERM blocked;
        logged (echoed unless quiet) when ``announce``.  ``with_header``: the stored configuration keeps the
        version header (a sweep member's checkpoint does)."""
        from . import restart

        with signals_blocked():
            path = restart.write(self.checkpoint_dir, state, nbrs, progress,
                                 self.toml if with_header else self.params_toml)
        if announce:
            self.say(f"{clock(self.config, progress['time'])}  step {progress['step']}  checkpoint {path}", loud=False)
        return path


class FollowerOutput(Output):
    """The output of a process other than 0 in a run over several processes (``jaxsph.hosts``): it keeps the
    same record (snapshot count, output times: the progress a checkpoint stores) as process 0's ``Output``
    but writes, prints and logs nothing -- process 0 writes the folder."""

    def open(self) -> None:
        self.header = version_header()
        if self.spec is not None:
            self.params_toml = self.spec.to_toml()

    def close(self) -> None:
        pass

    @property
    def open_files(self) -> list:
        return []

    def say(self, msg: str, loud: bool = True) -> None:
        pass

    def log(self, msg: str) -> None:
        pass

    def open_csv(self, name: str, mode: str = "w"):
        raise RuntimeError("a follower process writes no files")

    def start_statistics(self, row: dict | None = None, *, after_step: int | None = None) -> None:
        pass

    def statistics(self, row: dict, flush: bool = True) -> None:
        pass

    def flush_statistics(self) -> None:
        pass

    def close_statistics(self) -> None:
        pass

    def snapshot(self, state, output_time: float | None = None):
        path = self.path / f"snapshot_{self.record['snapshot']:04d}.hdf5"
        self.record["snapshot"] += 1
        if output_time is not None:
            self.record["last_output_time"] = output_time
        return path

    def checkpoint(self, state, nbrs, progress: dict, *, announce: bool = True, with_header: bool = False):
        return self.checkpoint_dir


def clock(config, t) -> str:
    """"t = ..." of a run's log, or in a cosmological run "a = ... (z = ...)"."""
    if config.cosmology is None:
        return f"t = {float(t):.6g}"
    import numpy as np

    from .cosmology import scale_factor

    a = float(scale_factor(config.cosmology, float(t), np))
    return f"a = {a:.6g} (z = {1.0 / a - 1.0:.4g})"
