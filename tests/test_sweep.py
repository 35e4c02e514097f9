"""The sweep verb (jaxsph.sweep): members batched with vmap over (forced host) devices equal their single runs,
an interrupted sweep checkpoints every member and a member continues alone, input errors and the dry run."""
import os
import subprocess
import sys

import h5py
import numpy as np
from runs import assert_nothing_left_open, interrupt_at_chunk, snapshot_arrays

from jaxsph import cli

COUETTE = ["--set", "run.dimension=2", "--set", "run.precision='float64'", "--set", "run.t_end=0.05",
           "--set", "output.times=[0.025, 0.05]",
           "--set", "initial_conditions.params={resolution = 20, wall = 0.25, length = 0.4}"]
ETAS = (0.05, 0.1, 0.15, 0.2)


def test_sweep_on_two_devices_equals_the_single_runs(tmp_path):
    """4 Couette viscosities in one vmapped program split over 2 forced host devices (a subprocess: the device
    count is fixed when jax starts): every member's snapshots and statistics equal its single run (in this
    process, one device) to round-off (1e-12 relative; on this machine they agree bit for bit)."""
    # (the suite's own XLA flags kept: tests/conftest.py)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                                      + " --xla_force_host_platform_device_count=2").strip())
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
    assert_nothing_left_open(out)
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
