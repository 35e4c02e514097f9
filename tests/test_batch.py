"""Batch use of the command line (contracts.md): restarts equal to uninterrupted runs bit for bit, atomic
checkpoints, exit codes 3 and 130, sweeps batched with vmap over two (forced host) devices equal to their
single runs, `info`, bad initial-condition files, snapshots readable by yt.  All float64 unless noted."""
import os
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from jaxsph import cli, diagnostics

# a 1-D Sod tube of ~160 steps in ~34 chunks: long enough to interrupt in the middle
TUBE = """
[run]
dimension = 1
precision = "float64"
t_end = 0.1
[initial_conditions]
problem = "sod"
params = { resolution = 200, half_length = 1.0, right_length = 1.0 }
[hydro]
gamma = 1.4
neighbour_backend = "cells"
[artificial_viscosity]
alpha = 0.8
balsara = false
[output]
times = [0.05, 0.1]
statistics_every = 5
checkpoint_every = "40 steps"
"""


def snapshot_arrays(path):
    with h5py.File(path) as f:
        return {k: f["PartType0"][k][()] for k in f["PartType0"]}, float(f["Header"].attrs["Time"])


def assert_same_run(a, b):
    """Bit-for-bit: every dataset of every snapshot and statistics.csv."""
    snaps = sorted(p.name for p in a.glob("snapshot_*.hdf5"))
    assert snaps == sorted(p.name for p in b.glob("snapshot_*.hdf5"))
    for name in snaps:
        (da, ta), (db, tb) = snapshot_arrays(a / name), snapshot_arrays(b / name)
        assert ta == tb, name
        for k in da:
            assert np.array_equal(da[k], db[k]), (name, k)
    assert (a / "statistics.csv").read_text() == (b / "statistics.csv").read_text()


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    d = tmp_path_factory.mktemp("tube")
    cfg = d / "tube.toml"
    cfg.write_text(TUBE)
    assert cli.main(["run", str(cfg), "--out", str(d / "whole"), "--quiet"]) == 0
    return cfg, d


def interrupt_at_chunk(monkeypatch, n, action):
    """Call ``action()`` from the run loop when the n-th statistics row is written (deterministic)."""
    real = diagnostics.statistics_row
    calls = [0]

    def row(*a, **k):
        calls[0] += 1
        if calls[0] == n:
            action()
        return real(*a, **k)

    monkeypatch.setattr(diagnostics, "statistics_row", row)


def test_sigterm_writes_a_checkpoint_and_the_restart_is_bitwise_the_uninterrupted_run(tube, monkeypatch, capsys):
    cfg, d = tube
    out = d / "cut"
    # SIGTERM to ourselves in the middle of the run: the handler turns it into an orderly stop
    interrupt_at_chunk(monkeypatch, 15, lambda: os.kill(os.getpid(), signal.SIGTERM))
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 130
    monkeypatch.undo()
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
    (a, _), (b, _) = snapshot_arrays(d / "whole" / "snapshot_0002.hdf5"), snapshot_arrays(damaged / "snapshot_0002.hdf5")
    assert all(np.array_equal(a[k], b[k]) for k in a)   # the earlier outputs are not rewritten


def test_ctrl_c_and_max_steps_stop_with_checkpoints_that_continue_exactly(tube, monkeypatch, capsys):
    cfg, d = tube
    out = d / "steps"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--set", "run.max_steps=60"]) == 3
    assert "run.max_steps = 60" in capsys.readouterr().out
    # a restart may raise max_steps; Ctrl-C (KeyboardInterrupt) then stops it again with a checkpoint
    interrupt_at_chunk(monkeypatch, 10, lambda: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["run", str(cfg), "--restart", str(out), "--quiet"]) == 130
    monkeypatch.undo()
    assert cli.main(["run", str(cfg), "--restart", str(out), "--quiet"]) == 0
    assert_same_run(d / "whole", out)
    # a restart must not change the physics
    capsys.readouterr()
    assert cli.main(["run", str(cfg), "--restart", str(out), "--set", "hydro.courant=0.2"]) == 2
    assert "hydro.courant = 0.2 (checkpoint: 0.15)" in capsys.readouterr().err
    assert cli.main(["run", str(cfg), "--restart", str(d / "nowhere")]) == 2
    assert not (d / "nowhere").exists()


def test_negative_entropy_mid_run_exits_3_naming_step_and_particle(tube, monkeypatch, capsys):
    """A particle's entropy made negative inside the compiled step at step 40 (a stand-in for a numerical
    blow-up): the next step's check stops the run with exit 3, the diagnostic names the step, the time and the
    particle's ID, and the last good state (the start of the failed chunk) is written as a snapshot."""
    import jax.numpy as jnp

    from jaxsph import simulate

    cfg, d = tube
    real = simulate.make_step

    def poisoned(config, axis_name=None):
        step = real(config, axis_name)

        def wrapped(state, nbrs, params, t_stop):
            new, nb, info = step(state, nbrs, params, t_stop)
            hit = (state.step == 40) & (jnp.arange(new.n) == 7)
            return new.replace(entropy=jnp.where(hit, -1.0, new.entropy)), nb, info
        return wrapped

    simulate._advance_fn.cache_clear()
    monkeypatch.setattr(simulate, "make_step", poisoned)
    out = d / "poisoned"
    try:
        assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 3
    finally:
        monkeypatch.undo()
        simulate._advance_fn.cache_clear()
    text = capsys.readouterr().out
    with h5py.File(out / "snapshot_0000.hdf5") as f:
        pid = int(f["PartType0"]["ParticleIDs"][7])
    assert "negative entropy" in text and "at step 42, t = " in text
    ids = [int(x) for x in text.split("particle IDs [", 1)[1].split("]", 1)[0].split(",")]
    assert pid in ids and len(ids) <= 20   # the particle (and the neighbours its pressure reached)
    last = sorted(out.glob("snapshot_*.hdf5"))[-1]
    with h5py.File(last) as f:
        assert int(f["Header"].attrs["Time"] > 0) and np.all(f["PartType0"]["Entropy"][()] > 0)


@pytest.mark.parametrize("value", ["'10 kg'", "'0 steps'", "'-5 min'", "'often'"])
def test_bad_checkpoint_interval_is_an_input_error(tmp_path, capsys, value):
    assert cli.main(["run", "sod", "--out", str(tmp_path / "o"), "--set", f"output.checkpoint_every={value}"]) == 2
    assert "output.checkpoint_every" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_info_summarises_a_snapshot(tube, capsys):
    _, d = tube
    capsys.readouterr()
    assert cli.main(["info", str(d / "whole" / "snapshot_0002.hdf5")]) == 0
    text = capsys.readouterr().out
    with h5py.File(d / "whole" / "snapshot_0002.hdf5") as f:
        m = f["PartType0"]["Masses"][()]
        n = m.size
    assert "t = 0.1" in text and f"{n} gas, 0 dark matter" in text and "dimension 1" in text
    assert f"mass {m.sum():.8g}" in text and "jaxsph" in text and "[hydro] gamma = 1.4" in text
    assert cli.main(["info", str(d / "missing.hdf5")]) == 2
    (d / "junk.hdf5").write_text("not hdf5")
    assert cli.main(["info", str(d / "junk.hdf5")]) == 2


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
        bar = cli._Progress(0.0, 2.0, quiet=False, mininterval=0.0)
        bar.update(1.0, 123.0)
        bar.close()
        quiet = cli._Progress(0.0, 2.0, quiet=True)
    finally:
        sys.stderr = real
    assert "t = 1 / 2" in tty.text and "123 steps/s" in tty.text and quiet.bar is None
    assert cli._Progress(0.0, 2.0, quiet=False).bar is None     # pytest's stderr is not a terminal


# --- initial-condition files -------------------------------------------------------------------------------

def write_ics(path, n=64, dim=3, box=1.0, **change):
    rng = np.random.default_rng(1)
    boxv = np.broadcast_to(np.asarray(box, float), (3,))
    pos = np.zeros((n, 3))
    pos[:, :dim] = rng.random((n, dim)) * boxv[:dim]
    data = {"Coordinates": pos, "Velocities": np.zeros((n, 3)), "Masses": np.full(n, 1.0 / n),
            "InternalEnergy": np.ones(n), "ParticleIDs": np.arange(1, n + 1, dtype=np.uint64)}
    header = {"BoxSize": box, "Dimension": dim}
    for k, v in change.items():
        if k in header:
            header[k] = v
        elif v is None:
            data.pop(k)
        else:
            data[k] = v
    with h5py.File(path, "w") as f:
        g = f.create_group("PartType0")
        for k, v in data.items():
            g[k] = v
        h = f.create_group("Header")
        for k, v in header.items():
            h.attrs[k] = v
    return path


def _bad(n=64):
    m = np.full(n, 1.0 / n)
    m[5] = 0.0
    u = np.ones(n)
    u[7] = -1.0
    x = np.random.default_rng(1).random((n, 3))
    x[9, 0] = 1.5
    vnan = np.zeros((n, 3))
    vnan[3, 1] = np.nan
    ids = np.arange(1, n + 1, dtype=np.uint64)
    ids[10] = ids[11]
    return [({"Masses": m}, "Masses <= 0 for particle IDs [6]"),
            ({"InternalEnergy": u}, "InternalEnergy < 0 for particle IDs [8]"),
            ({"Coordinates": x}, "outside the box"),
            ({"Velocities": vnan}, "Velocities is not finite for particle IDs [4]"),
            ({"ParticleIDs": ids}, "ParticleIDs are not unique"),
            ({"InternalEnergy": None}, "/PartType0/InternalEnergy is missing"),
            ({"Masses": np.ones(n - 1)}, "Masses has shape (63,), expected (64,)"),
            ({"Coordinates": np.zeros((n, 2))}, "Coordinates has shape (64, 2), expected (N, 3)"),
            ({"Dimension": 2}, "Header/Dimension = 2 but run.dimension = 3")]


@pytest.mark.parametrize("change, culprit", _bad())
def test_bad_initial_conditions_exit_2_naming_the_dataset(tmp_path, capsys, change, culprit):
    ics = write_ics(tmp_path / "ics.hdf5", **change)
    out = tmp_path / "never"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\nt_end = 0.1\n[initial_conditions]\nfile = "{ics}"\n')
    assert cli.main(["run", str(cfg), "--out", str(out)]) == 2
    assert culprit in capsys.readouterr().err
    assert not out.exists()
    assert cli.main(["run", str(tmp_path / "absent.toml")]) == 2


def test_elongated_2d_box_from_file_dry_run(tmp_path, capsys):
    """A 3-vector BoxSize and Dimension 2 are read; --dry-run validates them and writes nothing."""
    ics = write_ics(tmp_path / "ics.hdf5", n=400, dim=2, box=np.array([2.0, 1.0, 0.0]))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\ndimension = 2\nt_end = 0.1\n[initial_conditions]\nfile = "{ics}"\n')
    assert cli.main(["run", str(cfg), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    assert "400 particles, box (2.0, 1.0), dimension 2" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()


# --- sweeps ------------------------------------------------------------------------------------------------

COUETTE = ["--set", "run.dimension=2", "--set", "run.precision='float64'", "--set", "run.t_end=0.05",
           "--set", "output.times=[0.025, 0.05]",
           "--set", "initial_conditions.params={resolution = 20, wall = 0.25, length = 0.4}"]
ETAS = (0.05, 0.1, 0.15, 0.2)


def test_sweep_on_two_devices_equals_the_single_runs(tmp_path):
    """4 Couette viscosities in one vmapped program split over 2 forced host devices (a subprocess: the device
    count is fixed when jax starts): every member's snapshots and statistics equal its single run (in this
    process, one device) to round-off (1e-12 relative; on this machine they agree bit for bit)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = tmp_path / "sweep"
    r = subprocess.run([sys.executable, "-m", "jaxsph", "sweep", "couette", "--vary",
                        "viscosity.eta=" + ",".join(map(str, ETAS)), "--out", str(out)] + COUETTE,
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 members in 1 batch(es) over 2 device(s)" in r.stdout
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 5 and all(",done," in row for row in rows[1:])
    for eta in ETAS:
        single = tmp_path / f"single_{eta}"
        assert cli.main(["run", "couette", "--out", str(single), "--quiet", "--set", f"viscosity.eta={eta}"]
                        + COUETTE) == 0
        member = out / f"viscosity.eta={eta:g}"
        for k in (1, 2):
            (a, ta), (b, tb) = (snapshot_arrays(p / f"snapshot_000{k}.hdf5") for p in (single, member))
            assert ta == tb
            for name in a:
                np.testing.assert_allclose(b[name], a[name], rtol=1e-12, atol=1e-12 * np.abs(a[name]).max(),
                                           err_msg=f"eta={eta} {name}")
        sa = np.loadtxt(single / "statistics.csv", delimiter=",", skiprows=1)
        sb = np.loadtxt(member / "statistics.csv", delimiter=",", skiprows=1)
        np.testing.assert_allclose(sb, sa, rtol=1e-12, atol=1e-14)
        with h5py.File(member / "snapshot_0002.hdf5") as f:
            assert f"eta = {eta}" in f["Parameters"].attrs["toml"]


def test_interrupted_sweep_checkpoints_every_member_and_a_member_continues_alone(tmp_path, monkeypatch, capsys):
    """Ctrl-C in a sweep (one device, in this process) writes each member the checkpoint a single run would;
    `run MEMBER/params-used.toml --restart MEMBER` then finishes that member exactly as its single run."""
    out = tmp_path / "sweep"
    short = COUETTE + ["--set", "output.statistics_every=2"]   # ~10 chunks per member
    interrupt_at_chunk(monkeypatch, 9, lambda: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["sweep", "couette", "--quiet", "--vary", "viscosity.eta=0.05,0.2", "--out", str(out)]
                    + short) == 130
    monkeypatch.undo()
    member = out / "viscosity.eta=0.2"
    assert (member / "restart" / "checkpoint.hdf5").exists() and not (member / "snapshot_0002.hdf5").exists()
    assert cli.main(["run", str(member / "params-used.toml"), "--restart", str(member), "--quiet"]) == 0
    single = tmp_path / "single"
    assert cli.main(["run", "couette", "--out", str(single), "--quiet", "--set", "viscosity.eta=0.2"] + short) == 0
    for k in (1, 2):
        (a, ta), (b, tb) = (snapshot_arrays(p / f"snapshot_000{k}.hdf5") for p in (single, member))
        assert ta == tb
        for name in a:
            np.testing.assert_allclose(b[name], a[name], rtol=1e-12, atol=1e-12 * np.abs(a[name]).max(),
                                       err_msg=name)
    np.testing.assert_allclose(np.loadtxt(member / "statistics.csv", delimiter=",", skiprows=1),
                               np.loadtxt(single / "statistics.csv", delimiter=",", skiprows=1), rtol=1e-12,
                               atol=1e-14)


def test_sweep_input_errors_and_dry_run(tmp_path, capsys):
    out = tmp_path / "never"
    for vary, culprit in (("viscosity.eta", "expected section.key=v1,v2"),
                          ("viscosity.eta=0.1,0.1", "appears twice"),
                          ("viscosity.eta=0.1,-1", "viscosity.eta = -1: must be >= 0"),
                          ("hydro.gama=1.4", "did you mean 'gamma'")):
        assert cli.main(["sweep", "couette", "--vary", vary, "--out", str(out)] + COUETTE) == 2
        assert culprit in capsys.readouterr().err
    assert not out.exists()
    # Params keys batch together; a key of the static configuration (courant) makes separate batches
    assert cli.main(["sweep", "couette", "--vary", "viscosity.eta=0.1,0.2", "--vary", "hydro.courant=0.1,0.2",
                     "--dry-run", "--out", str(out)] + COUETTE) == 0
    text = capsys.readouterr().out
    assert text.count("# batch of 2") == 2 and not out.exists()


def _write_state(path, box, n=512):
    """A snapshot of a random 3-D particle set straight from numpy (no run needed)."""
    from jaxsph import io
    from jaxsph.state import Config, State

    rng = np.random.default_rng(2)
    pos = rng.random((n, 3)) * np.asarray(box)
    z = np.zeros(n)
    st = State(pos=pos, vel=rng.normal(size=(n, 3)), mass=np.full(n, 1.0 / n), entropy=np.ones(n),
               h=np.full(n, 0.2), rho=1.0 + rng.random(n), omega=np.ones(n), divv=z, curl=z, accel=np.zeros((n, 3)),
               entropy_rate=z, vsig=z, boundary=np.zeros(n, bool), ids=np.arange(n), time=np.float64(0.25),
               dt=np.float64(0.01), step=np.int64(3))
    io.write_snapshot(path, st, Config(dimension=3, box=tuple(box)), "[hydro]\ngamma = 1.6666666666666667\n",
                      {"UnitLength_in_cm": 3.0857e21, "UnitMass_in_g": 1.989e43, "UnitVelocity_in_cm_per_s": 1e5})
    return st


def test_snapshots_load_in_yt(tmp_path):
    """yt's Gadget front end reads a cubic-box snapshot with no extra arguments (positions, densities, time
    and units); an elongated box (3-vector BoxSize, which yt's header parser does not take) needs yt's
    ``bounding_box`` argument, as the README says."""
    yt = pytest.importorskip("yt", reason="yt is in the test extra; without it this check cannot run")
    st = _write_state(tmp_path / "cube.hdf5", (1.0, 1.0, 1.0))
    ds = yt.load(str(tmp_path / "cube.hdf5"))
    ad = ds.all_data()
    assert ad["PartType0", "Masses"].size == st.pos.shape[0]
    np.testing.assert_allclose(np.sort(ad["PartType0", "Density"].d), np.sort(st.rho), rtol=1e-12)
    np.testing.assert_allclose(np.sort(ad["PartType0", "particle_position_x"].d), np.sort(st.pos[:, 0]),
                               rtol=1e-12)
    assert float(ds.current_time.in_units("code_time")) == pytest.approx(0.25)
    assert float(ds.length_unit.in_units("kpc")) == pytest.approx(1.0, rel=1e-3)
    st = _write_state(tmp_path / "long.hdf5", (2.0, 1.0, 1.0))
    ds = yt.load(str(tmp_path / "long.hdf5"), bounding_box=[[0, 2.0], [0, 1.0], [0, 1.0]])
    assert ds.all_data()["PartType0", "Masses"].size == st.pos.shape[0]
