"""The slab PM of ``jaxsph.slab_pm`` against ``gravity.pm_gravity``, in its own process (the device count is
fixed at JAX's start): ``python tests/slab_pm_run.py DEVICES OUT.npz``.  Float64.

3000 particles (50 in a clump, 7 massless) at random in a (1, 0.8, 1.2) box, each variant of the method
(periodic and isolated, CIC and TSC, 4-point and spectral forces) on a 32^3 mesh; writes, per variant, the
largest acceleration and potential differences relative to the largest value, the most particles a device
routed to one slab, and the same with 16-slot buckets (the routing overflows: ``count`` says so).
"""
import os
import sys

devices, out = int(sys.argv[1]), sys.argv[2]
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxsph import gravity, slab_pm  # noqa: E402

VARIANTS = [(True, "tsc", "fd4"), (True, "cic", "spectral"), (True, "tsc", "spectral"), (False, "tsc", "fd4"),
            (False, "cic", "fd4")]
rng = np.random.default_rng(1)
n = 3000
box = (1.0, 0.8, 1.2)
mesh = Mesh(np.array(jax.devices()[:devices]), ("domains",))
results = {}
for periodic, order, diff in VARIANTS:
    pm = gravity.PMConfig(grid=32 if periodic else 16, periodic=periodic, softening=0.02,
                          assignment=gravity.Assignment(order), differencing=gravity.Differencing(diff))
    inner = 1.0 if periodic else 0.8          # (isolated: more than a cell inside the box)
    pos = (rng.random((n, 3)) * inner + 0.5 * (1.0 - inner)) * np.asarray(box)
    pos[:50] = 0.5 * np.asarray(box) + 0.02 * rng.standard_normal((50, 3))
    mass = rng.random(n) + 0.5
    mass[-7:] = 0.0
    ref_g, ref_phi = (np.asarray(a) for a in gravity.pm_gravity(jnp.asarray(pos), jnp.asarray(mass), box, pm))
    pad = (-n) % devices
    x = jnp.asarray(np.concatenate([pos, np.full((pad, 3), 0.5)]))
    m = jnp.asarray(np.concatenate([mass, np.zeros(pad)]))
    for bucket in (n // devices + 300, 16):
        sm = slab_pm.SlabMesh(devices=devices, bucket=bucket, box=box, pm=pm)
        consts = slab_pm.constants(sm, True, NamedSharding(mesh, P(None, "domains")))

        def local(c, xs, ms, sm=sm):
            a, phi, count = slab_pm.gravity_local(sm, c, xs, ms)
            return a, phi, count[None]

        fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P(None, "domains"), P("domains"), P("domains")),
                                   out_specs=(P("domains"), P("domains"), P("domains")), check_vma=False))
        g, phi, count = (np.asarray(a) for a in fn(consts, x, m))
        g, phi = g[:n], phi[:n]
        live = mass > 0
        key = f"{'periodic' if periodic else 'isolated'}-{order}-{diff}" + ("" if bucket > 16 else "-small")
        results[key] = np.array([np.abs(g - ref_g)[live].max() / np.abs(ref_g).max(),
                                 np.abs(phi - ref_phi)[live].max() / np.abs(ref_phi).max(),
                                 count.max(), bucket, np.abs(g[~live]).max(), np.abs(phi[~live]).max(),
                                 slab_pm.route_counts(np.asarray(x).reshape(devices, -1, 3),
                                                      np.asarray(m).reshape(devices, -1) > 0, box, pm, devices)])
np.savez(out, **results)
