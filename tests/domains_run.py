"""A run of ``tests/test_domains.py`` in its own process (the device count is fixed at JAX's start):
``python tests/domains_run.py PROBLEM DEVICES STEPS OUT.npz [tight] [perturb]``.

PROBLEM:

- ``sod``: the periodic 3-D Sod tube, 4608 particles;
- ``shear``: a 3-D viscous shear wave on a jittered lattice carried through the box along x at twice the
  sound speed, so that particles cross the domains' boundaries many times (``grad``: d(kinetic
  energy)/d(eta, zeta) of it, unjittered);
- ``gravity``: 3456 gas and 3456 dark-matter particles on jittered lattices in a periodic box, a density
  wave along x growing under their PM self-gravity and an NFW halo's pull while both flow through the box
  along x (``gradgrav``: d(kinetic energy)/d(M200, c) of it; ``cooling``: with radiative cooling);
- ``cluster``: 3000 gas particles in hydrostatic equilibrium in a static NFW halo with their own isolated PM
  gravity, rotating, in an open box (``problems.hydrostatic_nfw`` as the ``ss06_cluster`` preset sets it up,
  in G = 1 units with R200 = 1).

``pairs``: no steps; the pairs that interact at the initial state (``neighbours.interacting_mask``: r < (1 +
margin) max(h_i, h_j)) as particle-id pairs, on one device and, over DEVICES domains, those of each
domain's local list with an owned end at its first selection; writes both sets.  ``perturb``: the initial
positions multiplied by 1 + 1e-15 N(0, 1) (the run's own sensitivity to round-off,
the floor a decomposed run is held to in a chaotic problem).  ``tight``: the first layout with 16-slot
buckets and ghost buffers and a domain capacity of 1.02 x the mean count, so the selection and the domains
overflow and the run recovers.  Float64.  Writes the final state's fields (by particle index) and the run's
statistics.
"""
import os
import sys

problem, devices, steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
tight = "tight" in sys.argv[5:]
perturb = "perturb" in sys.argv[5:]
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"

import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from domains_problems import gravity_problem  # noqa: E402

from jaxsph import domains, initial, problems, runner  # noqa: E402
from jaxsph import neighbours as nb_mod  # noqa: E402
from jaxsph.gravity import NFWConfig  # noqa: E402
from jaxsph.state import (  # noqa: E402
    Config,
    CoolingConfig,
    CoolingModel,
    HydroConfig,
    Params,
    PMConfig,
    ViscosityConfig,
    ViscosityModel,
)

if problem in ("gravity", "gradgrav", "cooling"):
    ic = gravity_problem()
    # ("cooling": with KWH96 cooling at T = 1.3e5 K mu u / 0.225 and n_H = rho cm^-3, the gas's cooling time
    # about the run's length)
    cool = (CoolingConfig(model=CoolingModel.KWH96, kelvin_per_u=1e6, nh_per_rho=1.0, rate_per_rho=0.02)
            if problem == "cooling" else CoolingConfig())
    config = Config(dimension=3, box=ic.box, periodic=True, hydro=HydroConfig(neighbour_backend="cells"),
                    pm=PMConfig(grid=32, periodic=True, softening=0.02),
                    nfw=NFWConfig(centre=(0.75, 0.375, 0.375), rho_crit=0.0022, G=1.0), cooling=cool)
    params = Params(nfw_m200=0.05, nfw_concentration=2.0)   # (R200 = 0.3)
elif problem == "cluster":
    pm = PMConfig(grid=16, periodic=False, softening=0.1)
    halo = dict(m200=1.0, concentration=5.0, rho_crit=3.0 / (800.0 * np.pi), G=1.0)
    ic = problems.hydrostatic_nfw(n_gas=3000, halo=halo, gas_fraction=0.04 / 0.3, self_gravity=True,
                                  edge="vacuum", spin=0.05, pm=pm)
    config = Config(dimension=3, box=ic.box, periodic=False, hydro=HydroConfig(neighbour_backend="cells"), pm=pm,
                    nfw=NFWConfig(centre=tuple(0.5 * b for b in ic.box), rho_crit=halo["rho_crit"], G=1.0))
    params = Params(nfw_m200=1.0, nfw_concentration=5.0)
elif problem == "sod":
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

if "pairs" in sys.argv[5:]:
    import jax.numpy as jnp  # noqa: E402

    from jaxsph.hosts import to_host  # noqa: E402
    from jaxsph.neighbours.base import interacting_mask  # noqa: E402

    def pair_ids(lst, pos, h, ids, owned):
        keep = np.asarray(interacting_mask(lst, jnp.asarray(pos), jnp.asarray(h)))
        i, j = np.asarray(lst.i)[keep], np.asarray(lst.j)[keep]
        ok = (ids[i] >= 0) & (ids[j] >= 0) & (owned(i) | owned(j)) & (i != j)
        a, b = ids[i[ok]], ids[j[ok]]
        return np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1), axis=0)

    with config.precision_scope():
        state, nbrs = initial.initial_state_from_ic(config, params, ic)
        one = pair_ids(nbrs, state.pos, state.h, np.asarray(state.ids), lambda i: np.ones(i.shape, bool))
        dec = domains.Decomposed(config, devices)
        lay = dec.layout = dec._layout(state, nbrs)
        blocks, _, _, centres = domains.split(state, devices, lay.capacity, lay.dm_capacity)
        blocks = dec._on_devices(blocks)
        centres = jnp.asarray(centres, blocks.pos.dtype)
        lists = jax.tree.map(to_host, dec._allocate_lists(lay, blocks, centres))
        pos, h, ids = (to_host(a) for a in domains._programs(config, lay, dec.mesh, "select_ids")(blocks, centres))
        nl = lay.local
        many = np.concatenate([
            pair_ids(jax.tree.map(lambda a, k=k: jnp.asarray(a[k]), lists), pos[k * nl:(k + 1) * nl],
                     h[k * nl:(k + 1) * nl], ids[k * nl:(k + 1) * nl], lambda i: i < lay.capacity)
            for k in range(devices)])
    np.savez(out, one=one, many=np.unique(many, axis=0))
    sys.exit(0)

if perturb:
    rng = np.random.default_rng(0)
    ic = dataclasses.replace(ic, pos=ic.pos * (1.0 + 1e-15 * rng.standard_normal(ic.pos.shape)))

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

if problem in ("grad", "gradgrav"):
    # d (kinetic energy after STEPS steps) / d (eta, zeta) or d (M200, c) of the NFW halo: DEVICES devices and one
    import jax.numpy as jnp  # noqa: E402

    with config.precision_scope():
        state, nbrs = initial.initial_state_from_ic(config, params, ic)
        # the one-device list sized for the whole run (as DifferentiableRun does: differentiable.count_steps)
        _, sized, _ = runner.run(config, params, state, nbrs, [10.0], max_steps=steps)
        nbrs = jax.jit(nb_mod.rebuild)(sized, state.pos, state.h)
    run = domains.DecomposedSteps(config, state, nbrs, params, steps, devices, checkpoint_every=5)

    names = ("eta", "zeta") if problem == "grad" else ("nfw_m200", "nfw_concentration")
    at = tuple(float(getattr(params, k)) for k in names)

    def energy(st):
        e = 0.5 * jnp.sum(st.mass * jnp.sum(st.vel**2, axis=1))
        return e if st.dm_pos is None else e + 0.5 * jnp.sum(st.dm_mass * jnp.sum(st.dm_vel**2, axis=1))

    def loss_many(a, b):
        end, ok = run(dataclasses.replace(params, **dict(zip(names, (a, b)))))
        return energy(end), ok

    def loss_one(a, b):
        p = dataclasses.replace(params, **dict(zip(names, (a, b))))
        end, _, infos = runner.run_steps(config, state, nbrs, p, steps, checkpoint_every=5)
        return energy(end), infos.invalid

    with config.precision_scope():
        (e_many, ok), g_many = jax.value_and_grad(loss_many, argnums=(0, 1), has_aux=True)(*at)
        (e_one, bad), g_one = jax.value_and_grad(loss_one, argnums=(0, 1), has_aux=True)(*at)
    np.savez(out, e_many=float(e_many), e_one=float(e_one), g_many=np.asarray(g_many), g_one=np.asarray(g_one),
             ok=bool(ok), one_invalid=bool(np.any(bad)))
    sys.exit(0)

with config.precision_scope():
    state, nbrs = initial.initial_state_from_ic(config, params, ic)
    end, _, stats = runner.run(config, params, state, nbrs, [10.0], max_steps=steps, chunk=16, devices=devices)
dm = {} if end.dm_pos is None else dict(dm_pos=np.asarray(end.dm_pos), dm_vel=np.asarray(end.dm_vel),
                                        dm_accel=np.asarray(end.dm_accel), potential=np.asarray(end.potential),
                                        dm_potential=np.asarray(end.dm_potential),
                                        potential_ext=np.asarray(end.potential_ext), start_dm=np.asarray(state.dm_pos))
np.savez(out, **dm, pos=np.asarray(end.pos), vel=np.asarray(end.vel), entropy=np.asarray(end.entropy),
         h=np.asarray(end.h), rho=np.asarray(end.rho), accel=np.asarray(end.accel), ids=np.asarray(end.ids),
         start_pos=np.asarray(state.pos), time=float(end.time), steps=stats.steps, rebuilds=stats.rebuilds,
         grown=len(grown) if tight else 0, radiated=float(end.radiated) if end.radiated is not None else 0.0)
