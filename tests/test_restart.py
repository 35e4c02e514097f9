"""Restart checkpoints through the command line (jaxsph.restart, the run verb's --restart): a run stopped by
SIGTERM, Ctrl-C or run.max_steps continues from its checkpoint bit for bit as the uninterrupted run; a damaged
newest checkpoint falls back to the previous one; a restart must not change the physics.  All float64."""
import os
import shutil
import signal

import numpy as np
import pytest
from runs import (
    assert_nothing_left_open,
    assert_same_run,
    interrupt_at_chunk,
    snapshot_arrays,
    tube_run,
)

from jaxsph import cli


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    return tube_run(tmp_path_factory)


def test_sigterm_writes_a_checkpoint_and_the_restart_is_bitwise_the_uninterrupted_run(tube, monkeypatch, capsys):
    cfg, d = tube
    out = d / "cut"
    # SIGTERM to ourselves in the middle of the run: the handler turns it into an orderly stop
    interrupt_at_chunk(monkeypatch, 15, lambda: os.kill(os.getpid(), signal.SIGTERM))
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 130
    monkeypatch.undo()
    assert_nothing_left_open(out)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL   # handler restored
    assert "--restart" in capsys.readouterr().out
    assert (out / "restart" / "checkpoint.hdf5").exists() and (out / "restart" / "checkpoint.prev.hdf5").exists()
    assert not (out / "snapshot_0002.hdf5").exists()
    damaged = d / "damaged"
    shutil.copytree(out, damaged)
    assert cli.main(["run", str(cfg), "--restart", str(out), "--quiet"]) == 0
    assert_same_run(d / "whole", out)

    # a checkpoint truncated mid-write is detected (digest/HDF5 error) and the previous one is used
    ck = damaged / "restart" / "checkpoint.hdf5"
    with open(ck, "r+b") as f:
        f.truncate(ck.stat().st_size // 2)
    capsys.readouterr()
    assert cli.main(["run", str(cfg), "--restart", str(damaged), "--quiet"]) == 0
    assert "checkpoint.hdf5 unusable" in capsys.readouterr().out
    assert_same_run(d / "whole", damaged)

    # a finished run leaves a final checkpoint: a restart with a later t_end extends it
    assert cli.main(["run", str(cfg), "--restart", str(damaged), "--quiet", "--set", "run.t_end=0.11",
                     "--set", "output.times=[0.05, 0.1, 0.11]"]) == 0
    assert snapshot_arrays(damaged / "snapshot_0003.hdf5")[1] == 0.11
    (a, _) = snapshot_arrays(d / "whole" / "snapshot_0002.hdf5")
    (b, _) = snapshot_arrays(damaged / "snapshot_0002.hdf5")
    assert all(np.array_equal(a[k], b[k]) for k in a)   # the earlier outputs are not rewritten


def test_ctrl_c_and_max_steps_stop_with_checkpoints_that_continue_exactly(tube, monkeypatch, capsys):
    cfg, d = tube
    out = d / "steps"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--set", "run.max_steps=60"]) == 3
    assert "run.max_steps = 60" in capsys.readouterr().out
    assert_nothing_left_open(out)
    # a restart may raise max_steps; Ctrl-C (KeyboardInterrupt) then stops it again with a checkpoint
    interrupt_at_chunk(monkeypatch, 10, lambda: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["run", str(cfg), "--restart", str(out), "--quiet"]) == 130
    monkeypatch.undo()
    assert_nothing_left_open(out)
    assert cli.main(["run", str(cfg), "--restart", str(out), "--quiet"]) == 0
    assert_same_run(d / "whole", out)
    # a restart must not change the physics
    capsys.readouterr()
    assert cli.main(["run", str(cfg), "--restart", str(out), "--set", "hydro.courant=0.2"]) == 2
    assert "hydro.courant = 0.2 (checkpoint: 0.075)" in capsys.readouterr().err
    assert cli.main(["run", str(cfg), "--restart", str(d / "nowhere")]) == 2
    assert not (d / "nowhere").exists()
