"""One run decomposed over several devices (``jaxsph.domains``; ``[run] devices``).

The decomposed runs are CPU "devices" (``XLA_FLAGS=--xla_force_host_platform_device_count``), each in its own
process (``tests/domains_run.py``: the device count is fixed when JAX starts).  Float64 throughout.  The
reference is the same run on one device: the decomposition changes only the order of the sums, so the states
after 50 steps agree to round-off; 1e-10 of each field's largest value leaves four orders of magnitude for
the growth of round-off differences over 50 steps (measured: ~5e-14).
"""
import os
import subprocess
import sys

import numpy as np
import pytest
from domains_problems import FIELDS, HERE, assert_same, run_domains

from jaxsph import domains, initial, problems
from jaxsph.state import Config, HydroConfig, Params, PMConfig


def test_a_decomposed_run_refuses_what_it_cannot_do_yet():
    ic = problems.sod(dimension=3, resolution=16, width=1.0)
    n = ic.pos.shape[0]
    # periodic PM is accepted: the only objection left is this process's single device
    with pytest.raises(domains.DomainError, match="but JAX sees 1 device"):
        domains.check(Config(dimension=3, box=ic.box, periodic=True, pm=PMConfig(grid=16, periodic=True)), 4, n)
    treepm = PMConfig(grid=16, periodic=True, short_range=True, softening=0.01)
    with pytest.raises(domains.DomainError, match="TreePM's short-range pairs"):
        domains.check(Config(dimension=3, box=(4.0, 4.0, 4.0), periodic=True, pm=treepm), 2, n)
    with pytest.raises(domains.DomainError, match="PM mesh of 16 cells a side that 3 devices do not divide"):
        domains.check(Config(dimension=3, box=ic.box, periodic=True, pm=PMConfig(grid=16)), 3, n)
    with pytest.raises(domains.DomainError, match="PM slabs of 2 planes, fewer than the 4"):
        domains.check(Config(dimension=3, box=ic.box, periodic=True, pm=PMConfig(grid=16)), 8, n)
    with pytest.raises(domains.DomainError, match="PM gravity in 1 D"):
        domains.check(Config(dimension=1, box=(1.0,), periodic=True, pm=PMConfig(grid=16)), 2, 100)
    with pytest.raises(domains.DomainError, match="xla_force_host_platform_device_count=64"):
        domains.check(Config(dimension=3, box=ic.box), 64, ic.pos.shape[0])


def test_split_and_merge_give_back_the_state_and_balance_the_counts():
    ic = problems.sod(dimension=3, resolution=16, width=1.0)
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"))
    with config.precision_scope():
        state, _ = initial.initial_state_from_ic(config, Params(), ic)
    n = state.pos.shape[0]
    blocks, gidx, dm_gidx, centres = domains.split(state, 4, n // 4 + 10)
    owned = gidx.reshape(4, -1) >= 0
    assert owned.sum(axis=1).max() - owned.sum(axis=1).min() <= 1            # equal counts
    assert np.array_equal(np.sort(gidx[gidx >= 0]), np.arange(n))            # every particle once
    x = np.asarray(state.pos[:, 0])
    slabs = [x[gidx.reshape(4, -1)[d][owned[d]]] for d in range(4)]
    assert all(slabs[d].max() <= slabs[d + 1].min() for d in range(3))        # slabs along x, in order
    assert np.all(np.diff(centres) > 0)
    back = domains.merge(state, blocks, gidx, dm_gidx)
    for k in FIELDS + ("mass", "ids", "boundary"):
        assert np.array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(state, k))), k
    free = np.asarray(blocks.mass)[gidx < 0]
    assert free.size and np.all(free == 0) and np.all(np.asarray(blocks.boundary)[gidx < 0])
    with pytest.raises(OverflowError):
        domains.split(state, 4, n // 4 - 1)


@pytest.mark.slow
def test_the_sod_tube_on_four_and_eight_devices_is_the_one_device_run(tmp_path):
    ref = run_domains(tmp_path, "sod", 1, 50)
    assert ref["steps"] == 50
    for devices in (4, 8):
        assert_same(ref, run_domains(tmp_path, "sod", devices, 50))


@pytest.mark.slow
def test_a_viscous_flow_through_the_domains_and_its_overflows_recovered(tmp_path):
    ref = run_domains(tmp_path, "shear", 1, 50)
    box_x = 12 / 16
    # the flow carried every particle across the box (and so across every domain boundary) at least once
    assert 2.0 * ref["time"] > 1.5 * box_x
    # from too small a layout: the run enlarges it, redoes its chunks, and is still the one-device run
    tight = run_domains(tmp_path, "shear", 4, 50, "tight")
    assert tight["grown"] >= 2                 # buckets / ghost slots / domains enlarged, chunks redone
    assert_same(ref, tight)


@pytest.mark.slow
def test_a_gradient_through_four_devices_is_the_one_device_gradient(tmp_path):
    got = run_domains(tmp_path, "grad", 4, 20)   # d (kinetic energy after 20 steps) / d (eta, zeta), both ways
    assert got["ok"] and not got["one_invalid"]
    assert abs(got["e_many"] - got["e_one"]) < 1e-12 * got["e_one"]
    assert np.all(got["g_one"] != 0)
    assert np.all(np.abs(got["g_many"] - got["g_one"]) < 1e-10 * np.abs(got["g_one"]))


def _cli(args, devices):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    return subprocess.run([sys.executable, "-m", "jaxsph", *args], capture_output=True, text=True, env=env,
                          cwd=HERE.parent, timeout=1200)


def _two_processes(args):
    """``python -m jaxsph ARGS`` as two processes of two CPU devices each, connected by jax.distributed."""
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    procs = []
    for pid in range(2):
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
                   JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
        procs.append(subprocess.Popen([sys.executable, "-m", "jaxsph", *args], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, env=env, cwd=HERE.parent))
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=1200)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


def test_distributed_without_a_coordinator_is_an_input_error_that_says_what_to_set(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM_", "OMPI_", "PMI_"))}
    proc = subprocess.run([sys.executable, "-m", "jaxsph", "run", "sod", "--out", str(tmp_path / "x"),
                           "--distributed"], capture_output=True, text=True, env=env, cwd=HERE.parent, timeout=300)
    assert proc.returncode == 2
    assert "JAX_COORDINATOR_ADDRESS" in proc.stderr and "srun or mpirun" in proc.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_a_four_device_run_restarts_bit_for_bit_through_the_command_line(tmp_path):
    from runs import TUBE, assert_same_run

    cfg = tmp_path / "tube.toml"
    cfg.write_text(TUBE.replace("[run]\n", "[run]\ndevices = 4\n"))
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    proc = _cli(["run", str(cfg), "--out", str(whole), "--quiet"], 4)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = _cli(["run", str(cfg), "--out", str(cut), "--quiet", "--set", "run.max_steps=60"], 4)
    assert proc.returncode == 3, proc.stderr[-3000:]
    proc = _cli(["run", str(cfg), "--restart", str(cut), "--quiet"], 4)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_run(whole, cut)
    # and the decomposed run is the one-device run to round-off
    one = tmp_path / "one"
    proc = _cli(["run", str(cfg), "--out", str(one), "--quiet", "--set", "run.devices=1"], 1)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from runs import snapshot_arrays
    a, ta = snapshot_arrays(one / "snapshot_0002.hdf5")
    b, tb = snapshot_arrays(whole / "snapshot_0002.hdf5")
    assert ta == tb
    for k in ("Coordinates", "Velocities", "Density"):
        assert np.abs(a[k] - b[k]).max() < 1e-10 * np.abs(a[k]).max(), k
    # over two processes of two devices each (jax.distributed, as on two hosts): process 0 writes the files,
    # and the run, stopped and restarted, is bit for bit the one-process 4-device run
    two = tmp_path / "two"
    procs = _two_processes(["run", str(cfg), "--out", str(two), "--quiet", "--distributed",
                            "--set", "run.max_steps=60"])
    assert [p.returncode for p in procs] == [3, 3], procs[0].stderr[-3000:] + procs[1].stderr[-3000:]
    procs = _two_processes(["run", str(cfg), "--restart", str(two), "--quiet", "--distributed"])
    assert [p.returncode for p in procs] == [0, 0], procs[0].stderr[-3000:] + procs[1].stderr[-3000:]
    # (process 1 prints nothing of its own; gloo, the CPU collectives, reports its connections on stdout)
    assert "done:" in procs[0].stdout
    assert [line for line in procs[1].stdout.splitlines() if not line.startswith("[Gloo]")] == []
    assert_same_run(whole, two)
    # a configuration the decomposition cannot run yet is an input error (exit 2) that names it
    proc = _cli(["run", str(cfg), "--out", str(tmp_path / "pm"), "--set", "run.devices=2",
                 "--set", "run.precision=\"float32\"", "--set", "hydro.time_stepping=\"hierarchical\""], 2)
    assert proc.returncode == 2 and "hierarchical time steps" in proc.stderr + proc.stdout
