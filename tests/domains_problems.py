"""Helpers of the decomposed-run tests (``tests/test_domains.py``, ``tests/test_domains_gravity.py``): their
initial conditions and their runs in a process of their own (``tests/domains_run.py``)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jaxsph import problems
from jaxsph.ics import InitialConditions

HERE = Path(__file__).parent
FIELDS = ("pos", "vel", "entropy", "h", "rho", "accel")


def run_domains(tmp_path, problem, devices, steps, *extra):
    """``tests/domains_run.py PROBLEM DEVICES STEPS OUT EXTRA...`` in its own process: its npz as a dict."""
    out = tmp_path / f"{problem}-{devices}{'-'.join(('',) + extra)}.npz"
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, str(HERE / "domains_run.py"), problem, str(devices), str(steps), str(out),
                           *extra], capture_output=True, text=True, env=env, cwd=HERE.parent, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(out))


def assert_same(ref, got, tol=1e-10):
    """The same number of steps and time, and every field of ``FIELDS`` within ``tol`` of its largest value."""
    assert got["steps"] == ref["steps"] and abs(got["time"] - ref["time"]) < tol * ref["time"]
    for k in FIELDS:
        scale = np.abs(ref[k]).max()
        err = np.abs(got[k] - ref[k]).max() / scale
        assert err < tol, f"{k}: {err:.3g} of its largest value"


def gravity_problem():
    """Gas and dark matter (equal masses, rho = 1 each) on 24 x 12 x 12 jittered lattices in a (1.5, 0.75, 0.75)
    box, a 10 % density wave along x, sound speed 0.5 (the wave is Jeans-unstable: G = 1), a bulk flow of
    1 along x; PM on 32^3 (TSC, 4-point forces, softening 0.02) and an NFW halo at the centre."""
    box = np.array([1.5, 0.75, 0.75])
    counts = (24, 12, 12)
    grid = np.stack(np.meshgrid(*[(np.arange(c) + 0.5) / c for c in counts], indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    n = grid.shape[0]
    spacing = box[0] / counts[0]

    def lattice(offset):
        x = grid * box + offset + rng.uniform(-0.1, 0.1, grid.shape) * spacing
        x[:, 0] += 0.1 * box[0] / (2 * np.pi) * np.sin(2 * np.pi * x[:, 0] / box[0])
        return np.mod(x, box)

    vel = np.zeros((n, 3))
    vel[:, 0] = 1.0
    mass = np.full(n, np.prod(box) / n)
    gamma = 5.0 / 3.0
    u = np.full(n, 0.25 / (gamma * (gamma - 1.0)))
    h = np.full(n, problems.lattice_h(np.prod(box) / n, 3, 50.0))
    return InitialConditions(pos=lattice(0.0), vel=vel, mass=mass, u=u, h=h, box=tuple(box), periodic=True,
                             ids=np.arange(n), dm_pos=lattice(0.5 * spacing), dm_vel=vel.copy(), dm_mass=mass.copy(),
                             dm_ids=np.arange(n, 2 * n))
