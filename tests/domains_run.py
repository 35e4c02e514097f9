"""A run of ``tests/test_domains.py`` in its own process (the device count is fixed at JAX's start):
``python tests/domains_run.py PROBLEM DEVICES STEPS OUT.npz [tight]``.

PROBLEM: ``sod`` (the periodic 3-D Sod tube, 4608 particles) or ``shear`` (a 3-D viscous shear wave on a
jittered lattice carried through the box along x at twice the sound speed, so that particles cross the
domains' boundaries many times).  ``tight``: the first layout with 16-slot buckets and ghost buffers and a
domain capacity of 1.02 x the mean count, so the selection and the domains overflow and the run recovers.
Float64.  Writes the final state's fields (by particle index) and the run's statistics.
"""
import os
import sys

problem, devices, steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
tight = "tight" in sys.argv[5:]
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"

import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxsph import domains, initial, problems, runner  # noqa: E402
from jaxsph import neighbours as nb_mod  # noqa: E402
from jaxsph.state import Config, HydroConfig, Params, ViscosityConfig, ViscosityModel  # noqa: E402

if problem == "sod":
    ic = problems.sod(dimension=3, resolution=16, width=1.0)
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"))
    params = Params()
else:   # shear (and grad)
    ic = problems.shear_wave(dimension=3, resolution=16, width=12 / 16, amplitude=0.1)
    rng = np.random.default_rng(1)
    jitter = 0.0 if problem == "grad" else 0.1
    pos = np.mod(ic.pos + rng.uniform(-jitter, jitter, ic.pos.shape) / 16, np.asarray(ic.box))
    vel = ic.vel.copy()
    vel[:, 0] += 2.0          # carried along x at twice the sound speed
    ic = dataclasses.replace(ic, pos=pos, vel=vel)
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"),
                    viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT))
    params = Params(eta=0.02, zeta=0.01)

if tight:
    first = domains.Decomposed._layout

    def small(self, state, nbrs):
        lay = first(self, state, nbrs)
        n = state.pos.shape[0]
        return dataclasses.replace(lay, bucket=16, ghosts=16, capacity=int(1.02 * n / self.devices))

    domains.Decomposed._layout = small
    grown = []
    enlarge = domains.Decomposed._enlarge

    def counted(self, **changes):
        grown.append(sorted(changes))
        enlarge(self, **changes)

    domains.Decomposed._enlarge = counted

if problem == "grad":   # d (kinetic energy after STEPS steps) / d (eta, zeta): DEVICES devices and one
    import jax.numpy as jnp  # noqa: E402

    with config.precision_scope():
        state, nbrs = initial.initial_state_from_ic(config, params, ic)
        # the one-device list sized for the whole run (as DifferentiableRun does: differentiable.count_steps)
        _, sized, _ = runner.run(config, params, state, nbrs, [10.0], max_steps=steps)
        nbrs = jax.jit(nb_mod.rebuild)(sized, state.pos, state.h)
    run = domains.DecomposedSteps(config, state, nbrs, params, steps, devices, checkpoint_every=5)

    def energy(st):
        return 0.5 * jnp.sum(st.mass * jnp.sum(st.vel**2, axis=1))

    def loss_many(eta, zeta):
        end, ok = run(dataclasses.replace(params, eta=eta, zeta=zeta))
        return energy(end), ok

    def loss_one(eta, zeta):
        p = dataclasses.replace(params, eta=eta, zeta=zeta)
        end, _, infos = runner.run_steps(config, state, nbrs, p, steps, checkpoint_every=5)
        return energy(end), infos.invalid

    with config.precision_scope():
        (e_many, ok), g_many = jax.value_and_grad(loss_many, argnums=(0, 1), has_aux=True)(0.02, 0.01)
        (e_one, bad), g_one = jax.value_and_grad(loss_one, argnums=(0, 1), has_aux=True)(0.02, 0.01)
    np.savez(out, e_many=float(e_many), e_one=float(e_one), g_many=np.asarray(g_many), g_one=np.asarray(g_one),
             ok=bool(ok), one_invalid=bool(np.any(bad)))
    sys.exit(0)

with config.precision_scope():
    state, nbrs = initial.initial_state_from_ic(config, params, ic)
    end, _, stats = runner.run(config, params, state, nbrs, [10.0], max_steps=steps, chunk=16, devices=devices)
np.savez(out, pos=np.asarray(end.pos), vel=np.asarray(end.vel), entropy=np.asarray(end.entropy),
         h=np.asarray(end.h), rho=np.asarray(end.rho), accel=np.asarray(end.accel), ids=np.asarray(end.ids),
         start_pos=np.asarray(state.pos), time=float(end.time), steps=stats.steps, rebuilds=stats.rebuilds,
         grown=len(grown) if tight else 0)
