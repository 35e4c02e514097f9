"""PM gravity over several devices: the mesh in slabs along x, each particle routed to the slab its window
starts in, a slab-decomposed FFT built on ``all_to_all`` (``jaxsph.domains``; docs/devices.md).

The same method as ``gravity.pm_gravity`` (periodic and isolated, CIC and TSC, 4-point or spectral forces),
with the mesh -- M = ``grid`` cells a side periodic, 2 ``grid`` isolated (zero-padded) -- cut into D slabs of
S = M / D planes along x, device d holding planes [d S, (d + 1) S).  Inside ``jax.shard_map`` on the axis
``domains.AXIS``, every device calls ``gravity`` with its own particles (global positions) and:

1. **Routes** each live particle to the *owner* of the first x plane of its window (the plane i0 of
   ``gravity._window``): ``bucket`` slots per (sender, owner), one ``all_to_all`` of positions and masses.  A
   sender with more than ``bucket`` particles for one owner flags it (``count``; the caller enlarges and
   redoes, as every overflow here).
2. **Assigns** the received masses to the owner's planes plus ``order - 1`` halo planes above them (a window
   starting in the slab reaches at most that far); the halo goes to the next slab (``ppermute`` on the ring)
   and is added there.
3. **Solves** Poisson's equation with the slab FFT: 2-D FFTs of the owner's planes (y, z), an ``all_to_all``
   that leaves each device all x for M / D of the y columns, the FFT along x; the Green's function (or the
   isolated kernels) times rho_k -- those constants are passed in sharded the same way (``constants``:
   (M, M / D, M / 2 + 1) per device, never the whole mesh); then the way back.
4. **Differences and interpolates**: the 4-point difference along x takes 2 planes below and ``order + 1``
   above from the neighbouring slabs (``ppermute``), along y and z it is local; spectral forces and the
   isolated fields are their own inverse transforms, each with ``order - 1`` planes from above.  The owner
   interpolates at the particles it received and sends the results back (the reverse ``all_to_all``).

Memory per device: S M^2 mesh values (a few copies), D x ``bucket`` routed particles.  Communication per
evaluation: two particle ``all_to_all``s, four mesh transposes (2 periodic with 4-point differences: one
forward, one back; spectral and isolated: one back per field), three halo ``ppermute``s.  In a clustered
problem most particles may route to one owner (the mesh is cut in equal slabs, not by load): that owner then
assigns and interpolates most of them, and ``bucket`` grows to match.

Three-dimensional only (a 1-D or 2-D mesh is small enough for one device), without TreePM's short-range
pairs; M must be a multiple of D with S >= ``order`` + 1 planes (the halo comes from one neighbour).  The
results equal ``gravity.pm_gravity``'s up to the order of the sums (the FFT's and the halo's).  Massless
slots (the decomposition's free slots) are not routed and get zero.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import gravity
from .gravity import Differencing, PMConfig


@dataclass(frozen=True)
class SlabMesh:
    """The static shape of a slab PM: ``devices`` slabs, ``bucket`` routed particles per (sender, owner),
    the run's ``box`` and ``pm``; ``axis`` the mesh axis of ``shard_map``."""

    devices: int
    bucket: int
    box: tuple
    pm: PMConfig
    axis: str = "domains"

    @property
    def cells(self) -> int:
        """M: cells a side of the mesh the FFT sees (``grid`` periodic, 2 ``grid`` isolated)."""
        return mesh_cells(self.pm)

    @property
    def planes(self) -> int:
        """S: the x planes of one slab."""
        return self.cells // self.devices


def mesh_cells(pm: PMConfig) -> int:
    """M: cells a side of the mesh the FFT sees (``grid`` periodic, 2 ``grid`` isolated)."""
    return pm.grid if pm.periodic else 2 * pm.grid


def problems(pm: PMConfig, dim: int, devices: int) -> list[str]:
    """What keeps ``pm`` from running on ``devices`` slabs (empty: nothing)."""
    bad = []
    if dim != 3:
        bad.append(f"PM gravity in {dim} D (the slab mesh is three-dimensional; a {dim}-D mesh fits one device)")
    if pm.short_range:
        bad.append("TreePM's short-range pairs (gravity.pm.short_range)")
    m = mesh_cells(pm)
    if m % devices:
        bad.append(f"a PM mesh of {m} cells a side that {devices} devices do not divide (gravity.pm.grid)")
    elif m // devices < pm.assignment.order + 1:
        bad.append(f"PM slabs of {m // devices} planes, fewer than the {pm.assignment.order + 1} the halo needs "
                   "(a larger gravity.pm.grid or fewer devices)")
    return bad


def first_plane(pos, box, pm: PMConfig):
    """The x plane (mod M) each particle's window starts in: the first x cell of ``gravity._window``, the same
    computation the owner's assignment makes (a particle routed elsewhere would fall outside its slab)."""
    idx, _ = gravity._window(pos, tuple(float(x) for x in box), pm.grid, pm.assignment.order)
    return jnp.mod(idx[:, 0, 0], mesh_cells(pm))


def route_counts(pos, live, box, pm: PMConfig, devices: int):
    """Host: the most particles one of the blocks ``pos`` (D, C, 3) / ``live`` (D, C) sends one owner."""
    planes = mesh_cells(pm) // devices
    most = 0
    for k in range(pos.shape[0]):
        owner = np.asarray(first_plane(jnp.asarray(pos[k]), box, pm)) // planes
        counts = np.bincount(owner[np.asarray(live[k])], minlength=devices)
        most = max(most, int(counts.max()))
    return most


@functools.lru_cache(maxsize=8)
def _constants_host(pm: PMConfig, box: tuple, x64: bool):
    if pm.periodic:
        order = pm.assignment.order if pm.deconvolve else 0
        return (gravity._periodic_green(pm.grid, box, pm.softening, order, pm.G, x64),)
    kern, _ = gravity._isolated_kernels(pm.grid, box, pm.softening, pm.G, x64, 0.0, pm.assignment.order)
    return kern


def constants(sm: SlabMesh, x64: bool, sharding=None):
    """The k-space constants (periodic: the Green's function; isolated: the potential and three force
    kernels), each (M, M, M/2 + 1), placed with ``sharding`` (``NamedSharding(mesh, P(None, axis))``: device
    d keeps its M / D y columns; None: the host arrays, ``hosts.to_devices`` places them over processes)."""
    host = _constants_host(sm.pm, tuple(float(b) for b in sm.box), x64)
    if sharding is None:
        return host
    return tuple(jax.device_put(c, sharding) for c in host)


def gravity_local(sm: SlabMesh, consts, pos, mass):
    """Inside ``shard_map``: the PM acceleration (n, 3) and potential (n,) of this device's particles
    ``pos`` (global coordinates), ``mass`` (n,) (massless: not routed, zero), from everyone's, and the most
    particles this device had for one owner (> ``bucket``: the result is incomplete)."""
    d, b, s, m = sm.devices, sm.bucket, sm.planes, sm.cells
    pm, box = sm.pm, tuple(float(x) for x in sm.box)
    order = pm.assignment.order
    ax = sm.axis
    me = jax.lax.axis_index(ax)
    n = pos.shape[0]
    dtype = pos.dtype
    up = [(i, (i + 1) % d) for i in range(d)]      # slab d -> d + 1 (its halo is above)
    down = [(i, (i - 1) % d) for i in range(d)]

    # 1. routing
    live = mass > 0
    owner = first_plane(pos, box, pm) // s
    cand = (owner[None, :] == jnp.arange(d)[:, None]) & live[None, :]
    count = jnp.max(jnp.sum(cand, axis=1))
    rank = jnp.cumsum(cand, axis=1) - 1
    slot = jnp.where(cand & (rank < b), rank, b)
    table = jnp.full((d, b + 1), n, jnp.int32).at[jnp.arange(d)[:, None], slot].set(
        jnp.arange(n, dtype=jnp.int32)[None, :])[:, :b]
    ok = table < n
    t = jnp.minimum(table, n - 1)
    r_pos = jax.lax.all_to_all(pos[t], ax, 0, 0).reshape(d * b, 3)
    r_mass = jax.lax.all_to_all(jnp.where(ok, mass[t], 0.0), ax, 0, 0).reshape(d * b)
    r_ok = jax.lax.all_to_all(ok, ax, 0, 0).reshape(d * b)

    # 2. assignment to the slab and its halo
    idx, w = gravity._window(r_pos, box, pm.grid, order)
    local_x = jnp.mod(idx[:, 0, :] - me * s, m)
    idx = idx.at[:, 0, :].set(jnp.where(r_ok[:, None], local_x, 0))
    w = jnp.where(r_ok[:, None, None], w, 0.0)
    ext_shape = (s + order - 1, m, m)
    flat, weight = gravity._flat_weights(idx, w, ext_shape)
    rho = jnp.zeros(int(np.prod(ext_shape)), dtype).at[flat.reshape(-1)].add(
        (weight * r_mass[:, None]).reshape(-1)).reshape(ext_shape)
    halo = jax.lax.ppermute(rho[s:], ax, up)
    rho = rho[:s].at[:order - 1].add(halo)
    if pm.periodic:
        rho = rho / float(np.prod(np.asarray(box) / pm.grid))

    # 3. the slab FFT
    def forward(a):
        a = jnp.fft.rfftn(a, axes=(1, 2))
        a = jax.lax.all_to_all(a, ax, 1, 0, tiled=True)       # (M, M / D, M / 2 + 1)
        return jnp.fft.fft(a, axis=0)

    def inverse(a_k):
        a = jnp.fft.ifft(a_k, axis=0)
        a = jax.lax.all_to_all(a, ax, 0, 1, tiled=True)       # (S, M, M / 2 + 1)
        return jnp.fft.irfftn(a, s=(m, m), axes=(1, 2)).astype(dtype)

    def above(field, k):   # field's planes [0, S + k): k from the next slab
        return jnp.concatenate([field, jax.lax.ppermute(field[:k], ax, down)])

    rho_k = forward(rho)
    if pm.periodic:
        phi_k = consts[0].astype(dtype) * rho_k
        phi = inverse(phi_k)
        if pm.differencing is Differencing.FD4:
            lo = jax.lax.ppermute(phi[-2:], ax, up)            # the previous slab's last 2 planes
            ext = jnp.concatenate([lo, above(phi, order + 1)])   # planes [-2, S + order + 1)
            nx = s + order - 1
            dx = box[0] / pm.grid
            gx = -(8.0 * (ext[3:3 + nx] - ext[1:1 + nx]) - (ext[4:4 + nx] - ext[0:nx])) / (12.0 * dx)
            phis = ext[2:2 + nx]
            fields = [gx, gravity._fd4(phis, box[1] / pm.grid, 1), gravity._fd4(phis, box[2] / pm.grid, 2), phis]
        else:
            ks = gravity._odd_k(gravity._kvectors((m, m, m), box), (m, m, m))
            cols = m // d
            ky = jax.lax.dynamic_slice_in_dim(jnp.asarray(ks[1], dtype), me * cols, cols, axis=1)
            kvec = [jnp.asarray(ks[0], dtype), ky, jnp.asarray(ks[2], dtype)]
            fields = [above(inverse(-1j * k * phi_k), order - 1) for k in kvec] + [above(phi, order - 1)]
    else:
        kern = [c.astype(jnp.complex128 if dtype == jnp.float64 else jnp.complex64) for c in consts]
        fields = [above(inverse(k * rho_k), order - 1) for k in kern[1:]] + [above(inverse(kern[0] * rho_k),
                                                                                  order - 1)]

    # 4. interpolation at the owner, results back to the senders
    vals = [gravity._interpolate(f, flat, weight) for f in fields]
    res = jnp.stack(vals, axis=1).reshape(d, b, 4)
    back = jax.lax.all_to_all(res, ax, 0, 0).reshape(d * b, 4)
    out = jnp.zeros((n, 4), dtype).at[table.reshape(-1)].set(back, mode="drop")
    return out[:, :3], out[:, 3], count
