"""The output writer (jaxsph.output): what a run writes into log.txt and prints, the progress bar, the exit
codes, and that no file it opened stays open on any way out of a verb (numerical failure, interrupt,
max_steps, an input error after the folder exists, an exception)."""
import re
import sys

import h5py
import numpy as np
import pytest
from runs import (
    TUBE,
    assert_nothing_left_open,
    open_files_under,
    tube_run,
)

import jaxsph
from jaxsph import cli, output


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    return tube_run(tmp_path_factory)


def test_exit_codes():
    assert (output.EXIT_INPUT, output.EXIT_NUMERICAL, output.EXIT_INTERRUPTED) == (2, 3, 130)
    assert (cli.EXIT_INPUT, cli.EXIT_NUMERICAL, cli.EXIT_INTERRUPTED) == (2, 3, 130)


@pytest.mark.slow
def test_run_log_and_stdout(tmp_path, capsys):
    """log.txt of a run: the version line, one line per snapshot and checkpoint, the done line; stdout (not
    quiet) has the same lines; with --quiet only the first and the last."""
    cfg = tmp_path / "tube.toml"
    cfg.write_text(TUBE)
    out = tmp_path / "loud"
    assert cli.main(["run", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    log = (out / "log.txt").read_text().splitlines()
    assert printed == log
    with h5py.File(out / "snapshot_0000.hdf5") as f:
        n = f["PartType0"]["Masses"].shape[0]
    assert log[0] == (f"jaxsph {jaxsph.__version__}: {n} particles, dimension 1, float64, box (2.0,), output in "
                      f"{out.resolve()}")
    snaps = [line for line in log if " wrote " in line]
    steps = re.findall(r"step (\d+)  wrote", "\n".join(log))
    assert snaps == [f"t = {t}  step {s}  wrote {out / f'snapshot_{k:04d}.hdf5'}"
                     for k, (t, s) in enumerate(zip(["0", "0.05", "0.1"], steps))]
    assert snaps[0].startswith("t = 0  step 0  wrote ")
    checkpoints = [line for line in log if " checkpoint " in line]
    assert len(checkpoints) >= 2
    assert all(line.endswith(str(out / "restart" / "checkpoint.hdf5")) for line in checkpoints)
    assert re.fullmatch(r"done: \d+ steps \(\d+ in all\), \d+ neighbour rebuilds \(\d+ partial\), [0-9.]+ s wall, "
                        r"\S+ particle-updates/s \(stepping only\); since t = 0: relative energy change \S+, "
                        r"momentum change \S+ of sum m\|v\|; "
                        f"snapshots in {re.escape(str(out.resolve()))}", log[-1])
    assert len(log) == 1 + len(snaps) + len(checkpoints) + 1
    quiet = tmp_path / "quiet"
    assert cli.main(["run", str(cfg), "--out", str(quiet), "--quiet"]) == 0
    printed = capsys.readouterr().out.splitlines()
    log = (quiet / "log.txt").read_text().splitlines()
    assert len(printed) == 2 and printed[0] == log[0].replace(str(out.resolve()), str(quiet.resolve()))
    assert printed[1].startswith("done: ") and log[-1].startswith("done: ") and len(log) == 1 + 3 + len(checkpoints) + 1
    assert_nothing_left_open(tmp_path)


def test_output_closes_every_file_on_an_exception(tmp_path):
    """Output as a context manager: log.txt, statistics.csv and other files it opened are closed however
    the block ends; the log handler is removed."""
    spec = jaxsph.load_config("sod")
    with pytest.raises(RuntimeError):
        with output.Output(tmp_path / "o", spec, echo=None) as out:
            out.say("hello")
            out.open_csv("extra.csv")[0].writerow([1, 2])
            out.start_statistics({k: 0 for k in __import__("jaxsph.diagnostics").diagnostics.STATISTICS_COLUMNS})
            assert len(out.open_files) == 3 and len(open_files_under(tmp_path)) == 3
            raise RuntimeError("boom")
    assert out.open_files == []
    assert_nothing_left_open(tmp_path)
    assert (tmp_path / "o" / "log.txt").read_text() == "hello\n"
    assert (tmp_path / "o" / "params-used.toml").read_text().startswith(f"# jaxsph {jaxsph.__version__}, git ")
    assert (tmp_path / "o" / "extra.csv").read_bytes() == b"1,2\r\n"   # csv's own line ends


def test_run_closes_its_files_when_writing_a_snapshot_fails(tube, tmp_path, monkeypatch):
    """An unexpected error in the middle of a run (here: the first output snapshot cannot be written)
    propagates, and leaves no file open."""
    from jaxsph import io

    cfg, _ = tube
    real = io.write_snapshot

    def failing(path, *a, **k):
        if "snapshot_0001" in str(path):
            raise OSError("disk full")
        return real(path, *a, **k)

    monkeypatch.setattr(io, "write_snapshot", failing)
    with pytest.raises(OSError, match="disk full"):
        cli.main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    assert_nothing_left_open(tmp_path)


def test_sweep_input_error_after_its_folder_exists_leaves_nothing_open(tmp_path, monkeypatch, capsys):
    """A member whose initial state cannot be built (a neighbour error, exit 2) after the sweep's log.txt
    was started: the folder's files are closed."""
    from jaxsph import initial
    from jaxsph.neighbours import NeighbourError

    def fail(*a, **k):
        raise NeighbourError("too many neighbours")

    monkeypatch.setattr(initial, "initial_state_from_ic", fail)
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "couette", "--vary", "viscosity.eta=0.1,0.2", "--out", str(out), "--quiet"]) == 2
    assert "initial conditions: too many neighbours" in capsys.readouterr().err
    assert (out / "log.txt").exists()
    assert_nothing_left_open(tmp_path)


def test_fit_interrupted_leaves_nothing_open(tmp_path, monkeypatch):
    """Ctrl-C during a fit: exit 130, 'interrupted' in log.txt, fit.csv and log.txt closed."""
    from jaxsph import calibrate

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(calibrate, "fit", interrupted)
    cfg = tmp_path / "fit.toml"
    cfg.write_text("""
[run]
dimension = 2
precision = "float64"
t_end = 0.01
[initial_conditions]
problem = "couette"
params = { resolution = 25, length = 0.32, gap = 0.6, wall = 0.2 }
[viscosity]
model = "constant"
eta = 0.1
[output]
times = [0.01]
[fit]
parameters = ["viscosity.eta"]
initial = [0.3]
target = { analytic = "couette" }
""")
    out = tmp_path / "fit"
    assert cli.main(["fit", str(cfg), "--out", str(out)]) == 130
    assert (out / "log.txt").read_text().splitlines()[-1] == "interrupted"
    assert (out / "fit.csv").read_text().startswith("iteration,loss,viscosity.eta,grad_viscosity.eta")
    assert_nothing_left_open(tmp_path)


def test_negative_entropy_mid_run_exits_3_naming_step_and_particle(tube, monkeypatch, capsys):
    """A particle's entropy made negative inside the compiled step at step 40 (a stand-in for a numerical
    blow-up): the next step's check stops the run with exit 3, the diagnostic names the step, the time and the
    particle's ID, and the last good state (the start of the failed chunk) is written as a snapshot."""
    import jax.numpy as jnp

    from jaxsph import runner

    cfg, d = tube
    real = runner.make_step

    def poisoned(config, axis_name=None):
        step = real(config, axis_name)

        def wrapped(state, nbrs, params, t_stop):
            new, nb, info = step(state, nbrs, params, t_stop)
            hit = (state.step == 40) & (jnp.arange(new.n) == 7)
            return new.replace(entropy=jnp.where(hit, -1.0, new.entropy)), nb, info
        return wrapped

    runner._advance_fn.cache_clear()
    monkeypatch.setattr(runner, "make_step", poisoned)
    out = d / "poisoned"
    try:
        assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 3
    finally:
        monkeypatch.undo()
        runner._advance_fn.cache_clear()
    assert_nothing_left_open(out)
    text = capsys.readouterr().out
    with h5py.File(out / "snapshot_0000.hdf5") as f:
        pid = int(f["PartType0"]["ParticleIDs"][7])
    assert "negative entropy" in text and "at step 42, t = " in text
    ids = [int(x) for x in text.split("particle IDs [", 1)[1].split("]", 1)[0].split(",")]
    assert pid in ids and len(ids) <= 20   # the particle (and the neighbours its pressure reached)
    last = sorted(out.glob("snapshot_*.hdf5"))[-1]
    with h5py.File(last) as f:
        assert int(f["Header"].attrs["Time"] > 0) and np.all(f["PartType0"]["Entropy"][()] > 0)


def test_progress_bar_only_on_a_terminal(capsys):
    class Tty:
        def __init__(self):
            self.text = ""

        def isatty(self):
            return True

        def write(self, s):
            self.text += s

        def flush(self):
            pass

    tty = Tty()
    real, sys.stderr = sys.stderr, tty
    try:
        bar = output.ProgressBar(0.0, 2.0, quiet=False, mininterval=0.0)
        bar.update(1.0, 123.0)
        bar.close()
        quiet = output.ProgressBar(0.0, 2.0, quiet=True)
    finally:
        sys.stderr = real
    assert "t = 1 / 2" in tty.text and "123 steps/s" in tty.text and quiet.bar is None
    assert output.ProgressBar(0.0, 2.0, quiet=False).bar is None     # pytest's stderr is not a terminal
