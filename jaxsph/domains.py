"""One run over several devices: slabs of particles, ghost layers, ``shard_map`` (``[run] devices``).

A run with ``run.devices = D > 1`` splits its particles over D devices (``jax.devices()``: one process's, or
with ``jaxsph.hosts`` every process's; on a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=D``
makes D of them).  docs/devices.md is the user's account; this docstring is the method.

Decomposition
-------------
Slabs along x (the first axis; the elongated axis of the tubes and channels, and for a cube as good as any):
at the start of every chunk of steps (``runner.run``'s chunks, the host's only visits) the particles are cut
into D slabs of equal counts by their x rank, each *domain* a block of ``capacity`` slots (a mask: the free
slots are massless boundary particles at rest).  Equal counts re-cut at each chunk are the load balance and
the migration: no domain drifts out of balance by more than one chunk's flow.  Slabs, not a 3-D grid or a
space-filling curve: one cut axis keeps every exchange a single ``all_to_all`` and the geometry of a domain
one interval; with D up to ~8 per host the slabs stay thicker than the ghost layer in the problems here.

Ghosts and the local evaluation
-------------------------------
Each domain evaluates the SPH passes (``integrate.evaluate``) on its own particles followed by *ghosts*:
copies of every particle image (x + k L_x, k in ``SHIFTS``) within ``L = (DEPTH (1 + s) + 3 s / 4) H x
headroom`` of the x-extent of its particles (H the largest h of the run at the selection, s the skin,
headroom 1.25): every particle that can interact with one of the domain's, with the margins for what the
particles and their h may do before the next rebuild.  Each step the ghosts get their owners' position,
velocity, entropy and predicted h (``assemble``); inside the evaluation (its ``exchange`` hook,
``Exchange.sync``) they get their owners' solved h after each Newton solve (and its derivative after the
differentiable one), their owners' density, grad-h factor, velocity gradient, div v and curl after the
density pass, before the force pass reads them; the decision to solve h again is taken by all domains
together.  So every owned particle's rates are those of the one-device run up to the order of the sums,
and a ghost's own (incomplete) sums are never used.  The selection (who is sent where, into which ghost
slot) is kept between neighbour rebuilds, so the local pair lists index stable arrays; a rebuild of any
domain's list (the skin criterion, checked for every particle by its owner) re-selects everywhere, and the
criterion also bounds how far particles and their h move in between, which the margins in L cover.

Local geometry: domain d's particles are unwrapped about its slab centre and shifted to x' in
[cut, E + cut] of a local box (X = ``LOCAL_BOX`` L_x, L_y, L_z), periodic in y and z as the run's box, with the
free slots parked in [E + 2 cut, X - cut] at tiny h (no pair reaches them).

Collectives: the time step is the minimum of an ``all_gather`` (``pmin`` has no derivative), the flags
``pmax``, the extents an ``all_gather``, the ghosts ``all_to_all``: the state is assembled each step under
the kept selection and under a fresh one (which is kept when a list must be rebuilt; no collective sits in
a branch), seven fields each, then one per synced field in the evaluation.

Every overflow is data, as in one-device runs: a domain over ``capacity``, a bucket (particles one domain
sends another) or the ghost slots over theirs, a local list over its capacities, a local box too short for
the layer, or an h beyond what the layer was cut for -- each flags the chunk, the host enlarges what
overflowed and redoes the chunk from its first state (the same result: capacities never change the pairs or
their order).

Gravity and dark matter
-----------------------
The SPH passes run on the local arrays with the run's config less its gravity; PM self-gravity
(``jaxsph.slab_pm``: the mesh in x slabs, the particles routed to them, a slab FFT) and the static NFW
halo then act on the owned particles in the run's coordinates (``stepping._gravity`` with the slab solve in
place of ``gravity.pm_gravity``).  Dark-matter particles have no neighbours: they are split by index into
equal blocks of ``dm_capacity`` slots (never re-cut: where a particle sits only decides which PM slab it is
routed to) and kicked and drifted where they are.  A routing bucket over its capacity flags the chunk like
the others.

Open boxes
----------
No periodic images (only the shift 0), x not unwrapped, and the local lists open in every axis (clamped
cells, as the run's own); the rest is the same.

Radiative cooling acts on the owned particles after the step (``stepping.apply_sources``), the energy
radiated summed over the domains.

Several processes (``jaxsph.hosts``, ``run --distributed``): the mesh is then every process's devices; the
host arrays are placed with ``hosts.to_devices`` and gathered with ``hosts.to_host``, so every process holds
the whole state between chunks and takes the same host decisions.

What it does not do yet (``check`` refuses them with exit status 2): TreePM's short-range pairs, PM in 1 and
2 D, stars, star formation, AGN bubbles, cosmology, hierarchical time steps, extrapolated walls,
sweeps and ``fit`` (``DecomposedSteps`` is the differentiable decomposed run, in one process).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import neighbours as nb_mod
from . import slab_pm, stepping
from .hosts import to_devices, to_host
from .integrate import (
    StepInfo,
    _finite,
    advance_clock,
    drift,
    evaluate,
    h_tolerance,
    kick,
    predict,
    timestep,
    with_evaluation,
)
from .state import Config, State, TimeStepping

AXIS = "domains"
#: search radii in the ghost layer (module docstring)
DEPTH = 1
#: headroom of the layer over the largest h at its selection (an h beyond flags the chunk)
H_HEADROOM = 1.25
#: local box along x, in units of the run's L_x
LOCAL_BOX = 3.0
#: the x shifts (in L_x) of the images a domain may send (a layer wider than the box needs the +-2)
SHIFTS = (-2, -1, 0, 1, 2)
#: stencil levels of the local cell lists (cells of a quarter of the cutoff: h spread up to 4 served)
LEVELS = 4


class DomainError(ValueError):
    """A run that cannot be decomposed as configured (the command line: an input error, exit 2)."""


def check(config: Config, devices: int, n_gas: int | None = None) -> None:
    """Raise ``DomainError`` naming what a run over ``devices`` devices does not support (module docstring)."""
    if jax.process_count() > 1 and devices != jax.device_count():
        raise DomainError(f"run.devices = {devices}: a run over {jax.process_count()} processes is decomposed over "
                          f"all their devices; set run.devices = {jax.device_count()}")
    if devices <= 1:
        return
    bad = []
    if config.pm is not None:
        bad.extend(slab_pm.problems(config.pm, config.dimension, devices))
    if config.star_formation.on:
        bad.append("star formation")
    if config.feedback is not None:
        bad.append("AGN bubbles")
    if config.cosmology is not None:
        bad.append("a cosmology")
    if config.hydro.time_stepping is TimeStepping.HIERARCHICAL:
        bad.append('hierarchical time steps (hydro.time_stepping = "hierarchical")')
    if config.boundaries.extrapolated:
        bad.append('extrapolated walls ([boundaries] treatment = "extrapolated")')
    if bad:
        raise DomainError(f"run.devices = {devices}: a run over several devices does not support "
                          + ", ".join(bad) + " yet (docs/devices.md); use run.devices = 1")
    have = len(jax.devices())
    if devices > have:
        raise DomainError(f"run.devices = {devices} but JAX sees {have} device(s) ({jax.devices()[0].platform}); "
                          "on a CPU set XLA_FLAGS=--xla_force_host_platform_device_count="
                          f"{devices} before starting Python")
    if n_gas is not None and n_gas < 2 * devices:
        raise DomainError(f"run.devices = {devices}: {n_gas} gas particles are too few to split")


@dataclass(frozen=True)
class Layout:
    """The static shapes of a decomposed run: ``devices`` domains of ``capacity`` slots, ``bucket`` slots per
    (sender, receiver), ``ghosts`` ghost slots per domain, the local box, the local lists' cutoff."""

    devices: int
    capacity: int
    bucket: int
    ghosts: int
    box: tuple
    cutoff: float
    headroom: float = H_HEADROOM
    #: collisionless slots per domain (dark matter: split by index, equal counts, never re-cut)
    dm_capacity: int = 0
    #: particles one domain routes to one PM slab (``jaxsph.slab_pm``)
    pm_bucket: int = 0

    @property
    def local(self) -> int:
        return self.capacity + self.ghosts


@jax.tree_util.register_dataclass
@dataclass
class Selection:
    """Who sends what where, kept between rebuilds (per domain): ``idx`` (D, G) the owned slots sent to each
    receiver, ``shift`` (D, G) the x shift of each image, ``ok`` (D, G) the live entries; ``slot`` (D G,) the
    ghost slot of each received entry (``ghosts``: none); ``origin`` the local x origin, ``extent`` E,
    ``h_sel`` the H the layer was cut for; ``short``: the selection overflowed (a bucket, the ghost slots, the
    local box)."""

    idx: jax.Array
    shift: jax.Array
    ok: jax.Array
    slot: jax.Array
    origin: jax.Array
    extent: jax.Array
    h_sel: jax.Array
    short: jax.Array


# -- host side -------------------------------------------------------------------------------------------------

def split(state: State, devices: int, capacity: int, dm_capacity: int = 0):
    """The owned blocks of ``state``: (blocks, gidx, dm_gidx, centres).  Gas particles go to domains by x rank
    (equal counts, ties by index), each block in increasing index order, padded to ``capacity`` with free
    slots; the dark matter by index (equal counts: it has no neighbours, and its PM routing is by position
    whichever domain holds it), padded to ``dm_capacity`` with massless slots at rest.  ``gidx`` (D C,) and
    ``dm_gidx`` (D C_dm,) the particle index of each slot (-1 free), ``centres`` (D,) each slab's centre."""
    n = state.pos.shape[0]
    x = np.asarray(state.pos[:, 0])
    order = np.argsort(x, kind="stable")
    owner = np.empty(n, np.int64)
    owner[order] = (np.arange(n) * devices) // n
    counts = np.bincount(owner, minlength=devices)
    if counts.max() > capacity:
        raise OverflowError(int(counts.max()))
    gidx = np.full((devices, capacity), -1, np.int64)
    centres = np.zeros(devices)
    for d in range(devices):
        members = np.nonzero(owner == d)[0]
        gidx[d, :members.size] = members
        xs = x[members]
        centres[d] = 0.5 * (xs.min() + xs.max())
    gidx = gidx.reshape(-1)
    m = state.n_dm
    dm_gidx = np.full((devices, dm_capacity), -1, np.int64)
    if m:
        dm_owner = (np.arange(m) * devices) // m
        for d in range(devices):
            members = np.nonzero(dm_owner == d)[0]
            dm_gidx[d, :members.size] = members
    dm_gidx = dm_gidx.reshape(-1)
    blocks = _gather_blocks(state, gidx, dm_gidx)
    return blocks, gidx, dm_gidx, centres


#: the State's collisionless fields (indexed like dm_pos, split by ``dm_gidx``)
DM_FIELDS = frozenset({"dm_pos", "dm_vel", "dm_mass", "dm_accel", "dm_ids", "dm_potential", "dm_potential_ext",
                       "dm_type", "star_time"})
#: what a free gas slot holds (a massless boundary particle at rest; h = 1 is replaced at the evaluation,
#: entropy 1 keeps the sound speed's derivative finite in reverse mode); everything else 0, a free dark-matter
#: slot all 0 (mass 0 marks it)
_GAS_FILL = {"boundary": True, "h": 1.0, "ids": -1, "rho": 1.0, "omega": 1.0, "entropy": 1.0}


def _kinds(state: State) -> dict:
    """{field name: "gas" | "dm"} of the per-particle fields of ``state`` (the rest are the run's scalars)."""
    n = state.pos.shape[0]
    out = {}
    for f in dataclasses.fields(state):
        a = getattr(state, f.name)
        if a is None or getattr(a, "ndim", 0) < 1:
            continue
        if f.name in DM_FIELDS:
            out[f.name] = "dm"
        elif a.shape[0] == n:
            out[f.name] = "gas"
    return out


def _slots(kind, gidx, dm_gidx):
    g = gidx if kind == "gas" else dm_gidx
    live = g >= 0
    return g, live, np.where(live, g, 0)


def _gather_blocks(state: State, gidx, dm_gidx):
    """``state``'s per-particle fields at the slots ``gidx`` / ``dm_gidx`` (free slots: ``_GAS_FILL``; scalars
    as they are)."""
    host = jax.device_get(state)
    new = {}
    for name, kind in _kinds(host).items():
        _, live, take = _slots(kind, gidx, dm_gidx)
        a = np.asarray(getattr(host, name))
        fill = _GAS_FILL.get(name, 0) if kind == "gas" else 0
        new[name] = np.where(live.reshape((-1,) + (1,) * (a.ndim - 1)), a[take], np.asarray(fill, a.dtype))
    return host.replace(**new)


def merge(state: State, blocks: State, gidx, dm_gidx) -> State:
    """``state`` with its per-particle fields taken from the owned ``blocks`` (slots ``gidx``, ``dm_gidx``),
    the scalars from the blocks."""
    host_blocks = jax.tree.map(to_host, blocks)
    kinds = _kinds(state)
    new = {}
    for f in dataclasses.fields(state):
        b = getattr(host_blocks, f.name)
        if f.name not in kinds:
            new[f.name] = b
            continue
        g, live, _ = _slots(kinds[f.name], gidx, dm_gidx)
        out = np.array(jax.device_get(getattr(state, f.name)))
        out[g[live]] = np.asarray(b)[live]
        new[f.name] = out
    return state.replace(**new)


# -- the device side: one domain's view --------------------------------------------------------------------------

def _halton(n: int, dim: int) -> np.ndarray:
    """n points of the Halton sequence (bases 2, 3, 5) in [0, 1)^dim."""
    out = np.zeros((n, dim))
    for a, base in enumerate((2, 3, 5)[:dim]):
        k = np.arange(1, n + 1)
        f, r = 1.0, np.zeros(n)
        while (k > 0).any():
            f /= base
            r += f * (k % base)
            k //= base
        out[:, a] = r
    return out


class Decomposed:
    """The chunk program of a decomposed run (``advance``: runner.run's contract on the global state) and the
    host loop around it (overflows)."""

    def __init__(self, config: Config, devices: int):
        self.config, self.devices = config, devices
        self.mesh = Mesh(np.array(jax.devices()[:devices]), (AXIS,))
        self.layout: Layout | None = None
        self.lists = None
        self.capacity_factor = config.hydro.capacity_factor
        self.reallocations = 0
        #: the least capacities of the local lists (``allocate``'s keywords), from the overflows so far
        self.list_sizes: dict = {}
        self._pm_consts = None

    # ---- static pieces ----
    def _layout(self, state: State, nbrs) -> Layout:
        """The first layout: slots from the particle counts, the local lists' cutoff from the run's list (so
        that a restart, whose list is the checkpoint's, gets the same local grids: the same sums in the same
        order)."""
        config, d = self.config, self.devices
        n = state.pos.shape[0]
        cf = self.capacity_factor
        capacity = int(math.ceil(n / d * cf)) + 16
        s = config.hydro.neighbour_skin
        layer = _layer(float(np.max(np.asarray(state.h))), s)
        lx = config.box[0]
        ghosts = min(5 * n, int(math.ceil(n * 2 * layer / lx * cf))) + 16
        bucket = min(len(SHIFTS) * capacity, int(math.ceil(n * layer / lx * cf))) + 16
        box = (LOCAL_BOX * lx,) + tuple(config.box[1:])
        return Layout(devices=d, capacity=capacity, bucket=bucket, ghosts=ghosts, box=box,
                      cutoff=float(nbrs.cutoff), headroom=H_HEADROOM, dm_capacity=-(-state.n_dm // d))

    def pm_constants(self):
        """The slab PM's k-space constants on the devices (``slab_pm.constants``; () without PM)."""
        if self.config.pm is None:
            return ()
        if self._pm_consts is None:
            sm = slab_pm.SlabMesh(self.devices, 0, self.config.box, self.config.pm, AXIS)
            sharding = NamedSharding(self.mesh, PartitionSpec(None, AXIS))
            self._pm_consts = tuple(to_devices(c, sharding)
                                    for c in slab_pm.constants(sm, self.config.dtype == jnp.float64))
        return self._pm_consts

    def _route(self, blocks) -> int:
        """The most particles of ``blocks`` (host arrays) one domain routes to one PM slab (0 without PM)."""
        cfg, d = self.config, self.devices
        if cfg.pm is None:
            return 0
        pos = np.asarray(blocks.pos).reshape(d, -1, cfg.dimension)
        live = np.asarray(blocks.mass).reshape(d, -1) > 0
        if blocks.dm_pos is not None:
            pos = np.concatenate([pos, np.asarray(blocks.dm_pos).reshape(d, -1, cfg.dimension)], axis=1)
            live = np.concatenate([live, np.asarray(blocks.dm_mass).reshape(d, -1) > 0], axis=1)
        return slab_pm.route_counts(pos, live, cfg.box, cfg.pm, d)

    # ---- lists ----
    def _allocate_lists(self, layout: Layout, blocks, centres):
        """Local lists for the local arrays of the first selection (sized on the host; common shapes: one
        program for every domain).  The free slots, parked at tiny h, hold no pairs."""
        sel_fn = _programs(self.config, layout, self.mesh, "select")
        loc_pos, loc_h = (to_host(a) for a in sel_fn(blocks, centres))
        cfg = self.config
        nl = layout.local
        lists = [nb_mod.allocate(layout.box, cfg.periodic, loc_pos[k * nl:(k + 1) * nl], loc_h[k * nl:(k + 1) * nl],
                                 skin=cfg.hydro.neighbour_skin, capacity_factor=self.capacity_factor,
                                 cutoff=layout.cutoff, backend="cells", levels=LEVELS, **self.list_sizes)
                 for k in range(self.devices)]
        lists = nb_mod.harmonize(lists, self.capacity_factor)
        split = NamedSharding(self.mesh, PartitionSpec(AXIS))
        return jax.tree.map(lambda *a: to_devices(np.stack([np.asarray(x) for x in a]), split), *lists)

    # ---- the chunk ----
    def advance(self, state: State, nbrs, params, t_stop, chunk):
        """``runner.run``'s chunk on the global ``state``: split, advance on the devices, merge back.  Returns the
        fields of a ``runner.ChunkResult`` (a dict: runner wraps it; this module does not import the loop)."""
        while True:
            if self.layout is None:
                self.layout = self._layout(state, nbrs)
            layout = self.layout
            try:
                blocks, gidx, dm_gidx, centres = split(state, self.devices, layout.capacity, layout.dm_capacity)
            except OverflowError as e:
                self._enlarge(capacity=int(math.ceil(e.args[0] * self.capacity_factor)) + 16)
                continue
            routed = self._route(blocks)
            if routed > layout.pm_bucket:   # (sized from the cut itself: no chunk is redone for it)
                self.layout = layout = dataclasses.replace(
                    layout, pm_bucket=int(math.ceil(routed * self.capacity_factor)) + 16)
            blocks = self._on_devices(blocks)
            centres = jnp.asarray(centres, blocks.pos.dtype)
            if self.lists is None:
                self.lists = self._allocate_lists(layout, blocks, centres)
            run = _programs(self.config, layout, self.mesh, "chunk")
            out, (lists, counts), k, nreb, flags, upd = run(blocks, centres, self.lists, params, t_stop, chunk,
                                                            self.pm_constants())
            flags = np.asarray(jax.device_get(flags))
            # flags: a local list invalid, the selection short (bucket, ghosts, box, an h beyond the layer,
            # the PM routing), the state bad, the h solve failed
            if flags[0]:
                self._relist(lists)
                continue
            if flags[1]:
                self._widen(to_host(counts))
                continue
            self.lists = lists
            new = merge(state, out, gidx, dm_gidx)
            new = jax.tree.map(lambda a: None if a is None else jnp.asarray(a), new, is_leaf=lambda a: a is None)
            return dict(state=new, nbrs=nbrs, steps=k, rebuilds=nreb, invalid=jnp.asarray(False),
                        bad=jnp.asarray(bool(flags[2])), h_failed=jnp.asarray(bool(flags[3])), updates=upd,
                        star_overflow=jnp.asarray(False))

    def _on_devices(self, blocks):
        """The blocks' per-particle fields split over the devices, the scalars replicated."""
        sharding = NamedSharding(self.mesh, PartitionSpec(AXIS))
        kinds = _kinds(blocks)
        return blocks.replace(**{f.name: (None if getattr(blocks, f.name) is None else
                                          to_devices(getattr(blocks, f.name), sharding) if f.name in kinds
                                          else jnp.asarray(getattr(blocks, f.name)))
                                 for f in dataclasses.fields(blocks)})

    def _enlarge(self, **changes):
        self.reallocations += 1
        if self.reallocations > 50:
            raise DomainError("the decomposition was enlarged 50 times; smoothing lengths run away")
        self.layout = dataclasses.replace(self.layout, **changes)
        self.lists = None

    def _relist(self, failed):
        """A local list overflowed, or its cutoff was exceeded: as ``neighbours.reallocate`` does for one list,
        capacities for capacity_factor^2 x what the fullest domain's list saw (kept for every later
        allocation), or (cutoff alone: with an overflow the flag may be an artefact of the corrupted h) the
        cutoff x 1.25, at most half the shortest periodic side."""
        host = jax.tree.map(to_host, failed)
        if not np.any(host.overflow) and np.any(host.cutoff_exceeded):
            half = 0.5 * min(self.config.box[1:] + (self.layout.box[0],)) if self.config.periodic else np.inf
            if self.layout.cutoff >= half:
                raise DomainError("the smoothing lengths outgrew the periodic box: the neighbour cutoff would have "
                                  f"to exceed half the shortest side ({half:g}); use more particles or a larger box")
            self._enlarge(cutoff=min(half, self.layout.cutoff * 1.25))
            return
        f = self.config.hydro.capacity_factor ** 2
        old = jax.tree.map(to_host, self.lists)
        grown = {}
        for k in range(self.devices):
            one, before = (jax.tree.map(functools.partial(_row, k=k), t) for t in (host, old))
            for key, caps in old.backend.grown(before, one, f).items():
                grown[key] = tuple(max(a, b) for a, b in zip(grown.get(key, caps), caps))
        grown["min_capacity"] = max(int(math.ceil(int(np.max(host.n_pairs)) * f)) + 16, old.i.shape[-1])
        grown["min_active_capacity"] = max(int(math.ceil(int(np.max(host.n_active)) * f)) + 16,
                                           old.active_capacity)
        self.list_sizes = grown
        self._enlarge()

    def _widen(self, counts):
        """The selection was short: counts (D, 5) = (largest bucket, ghosts received, box too short, an h
        beyond the layer, the most particles routed to one PM slab) per domain."""
        lay, f = self.layout, self.config.hydro.capacity_factor
        self._enlarge(bucket=max(lay.bucket, int(math.ceil(counts[:, 0].max() * f)) + 16),
                      pm_bucket=max(lay.pm_bucket, int(math.ceil(counts[:, 4].max() * f)) + 16),
                      ghosts=max(lay.ghosts, int(math.ceil(counts[:, 1].max() * f)) + 16),
                      box=(lay.box[0] * (1.5 if counts[:, 2].max() > 0 else 1.0),) + lay.box[1:],
                      headroom=lay.headroom * (1.25 if counts[:, 3].max() > 0 else 1.0))


class DecomposedSteps:
    """``runner.run_steps`` decomposed over ``devices`` devices: ``run(params, state=None) -> (state, ok)``,
    exactly ``n_steps`` global steps, differentiable in ``params`` and in the floating-point fields of ``state``
    (reverse mode through the exchanges; chunks of ``checkpoint_every`` steps rematerialised, default
    ~sqrt(n)).  Built on the host: the layout and the local lists are sized by a forward run of the same steps
    at ``params`` (``Decomposed.advance``, overflows handled there), so the differentiated program, which
    keeps them fixed, does not overflow at nearby parameters.  The decomposition is cut once, from
    ``state``: there is no re-cut in the program (the particles keep their domains; the ghost selection
    follows them).  ``ok`` is False when a list or the selection overflowed, the state went bad or an h solve
    failed: the result is then not to be used (the one-device ``run_steps`` reports the same through its
    infos)."""

    def __init__(self, config: Config, state: State, nbrs, params, n_steps: int, devices: int,
                 checkpoint_every: int | None = None):
        check(config, devices, state.pos.shape[0])
        if jax.process_count() > 1:
            raise DomainError("DecomposedSteps runs in one process (its devices); over several processes, "
                              "use the run verb (jaxsph.hosts)")
        every = checkpoint_every or max(1, int(round(math.sqrt(n_steps))))
        if n_steps % every:
            raise ValueError(f"n_steps ({n_steps}) must be a multiple of checkpoint_every ({every})")
        self.config, self.state, self.n_steps, self.every = config, state, n_steps, every
        dec = Decomposed(config, devices)
        with config.precision_scope():
            dec.advance(state, nbrs, params.astype(config.dtype), jnp.asarray(jnp.inf, config.dtype),
                        jnp.asarray(n_steps, jnp.int32))
        self.decomposed = dec
        _, self.gidx, self.dm_gidx, self.centres = split(state, devices, dec.layout.capacity,
                                                         dec.layout.dm_capacity)
        self.template = _gather_blocks(state, self.gidx, self.dm_gidx)
        self.program = jax.jit(_programs(config, dec.layout, dec.mesh, (n_steps, every), True))

    def __call__(self, params, state: State | None = None):
        state = self.state if state is None else state
        kinds = _kinds(state)
        # differentiable: gathers at static slots (the free slots keep the template's fill)
        new = {}
        for name, kind in kinds.items():
            _, live, take = _slots(kind, self.gidx, self.dm_gidx)
            a = getattr(state, name)
            new[name] = jnp.where(live.reshape((-1,) + (1,) * (a.ndim - 1)), a[take], getattr(self.template, name))
        blocks = state.replace(**new)
        with self.config.precision_scope():
            out, bad = self.program(blocks, jnp.asarray(self.centres, state.pos.dtype), self.decomposed.lists,
                                    params.astype(self.config.dtype), self.decomposed.pm_constants())
        end = {}
        for f in dataclasses.fields(state):
            b = getattr(out, f.name)
            if f.name in kinds:
                g, live, _ = _slots(kinds[f.name], self.gidx, self.dm_gidx)
                b = getattr(state, f.name).at[g[live]].set(b[live])
            end[f.name] = b
        return state.replace(**end), ~jnp.any(bad)


def _layer(hmax, skin, headroom=H_HEADROOM):
    """The ghost layer's thickness for a largest h ``hmax`` (module docstring)."""
    return (DEPTH * (1.0 + skin) + 0.75 * skin) * hmax * headroom


def _row(a, k):
    return a[k]


def _largest(x):
    """The largest entry of ``x`` over all domains (no derivative: it sizes the ghost layer)."""
    return jnp.max(jax.lax.all_gather(jnp.max(jax.lax.stop_gradient(x)), AXIS))


def _live(st: State):
    """The slots that hold a particle (free slots: massless boundary particles)."""
    return (st.mass > 0) | ~st.boundary


@functools.lru_cache(maxsize=8)
def _programs(config: Config, layout: Layout, mesh: Mesh, kind, remat: bool = False):
    """The jitted programs of a layout: ``kind`` "select" (the first selection's local arrays; "select_ids": with
    the ids, for the pair-set check of the tests), "chunk" (runner.run's
    chunk), or (n_steps, checkpoint_every): exactly n steps, differentiable (``run_steps``)."""
    d, cap, g, ng = layout.devices, layout.capacity, layout.bucket, layout.ghosts
    nl = layout.local
    dim = config.dimension
    lx = config.box[0]
    s = config.hydro.neighbour_skin
    cut = layout.cutoff
    big_x = layout.box[0]
    dtype = config.dtype
    park_u = jnp.asarray(_halton(nl, dim), dtype)
    periodic = config.periodic
    shift_global = nb_mod.make_space(config.box, periodic)[1]
    images = SHIFTS if periodic else (0,)   # (an open box: no periodic images)
    per = PartitionSpec(AXIS)
    rep = PartitionSpec()
    cols = PartitionSpec(None, AXIS)   # the slab PM's k-space constants
    NS = len(images)
    # the SPH passes on the local arrays; gravity, on the owned particles in the run's coordinates
    sph = dataclasses.replace(config, pm=None, nfw=None)
    slab = (None if config.pm is None else
            slab_pm.SlabMesh(d, layout.pm_bucket, tuple(config.box), config.pm, AXIS))

    def unwrap(x, c):   # x about the centre c, continuous while |x - c| < L_x / 2 (an open box: x)
        return c + jnp.mod(x - c + 0.5 * lx, lx) - 0.5 * lx if periodic else x

    def me():
        return jax.lax.axis_index(AXIS)

    def select(own: State, centres, h_sel):
        """The selection for ``own`` at its positions (module docstring)."""
        live = _live(own)
        xu = unwrap(own.pos[:, 0], centres[me()])
        lo = jnp.min(jnp.where(live, xu, jnp.inf))
        hi = jnp.max(jnp.where(live, xu, -jnp.inf))
        los, his = jax.lax.all_gather(lo, AXIS), jax.lax.all_gather(hi, AXIS)
        layer = _layer(h_sel, s, layout.headroom)
        shifts = jnp.asarray([k * lx for k in images], dtype)
        # (D receivers, the shifts, C slots)
        xs = xu[None, None, :] + shifts[None, :, None]
        inside = (xs >= (los - layer)[:, None, None]) & (xs <= (his + layer)[:, None, None])
        not_self = ~((jnp.arange(d)[:, None, None] == me()) & (shifts[None, :, None] == 0))
        cand = (inside & not_self & live[None, None, :]).reshape(d, NS * cap)
        count = jnp.sum(cand, axis=1)
        rank = jnp.cumsum(cand, axis=1) - 1
        pos_in = jnp.where(cand & (rank < g), rank, g)
        src = jnp.arange(NS * cap, dtype=jnp.int32)
        flat = jnp.full((d, g + 1), NS * cap, jnp.int32).at[jnp.arange(d)[:, None], pos_in].set(src[None, :])[:, :g]
        ok = flat < NS * cap
        flat = jnp.minimum(flat, NS * cap - 1)
        idx = (flat % cap).astype(jnp.int32)
        shift = shifts[flat // cap]
        recv_ok = jax.lax.all_to_all(ok, AXIS, 0, 0).reshape(-1)
        n_recv = jnp.sum(recv_ok)
        rrank = jnp.cumsum(recv_ok) - 1
        slot = jnp.where(recv_ok & (rrank < ng), rrank, ng).astype(jnp.int32)
        origin = lo - layer - cut
        extent = (hi - lo) + 2 * layer
        too_long = extent + 4 * cut > big_x
        z = jnp.zeros_like(n_recv)
        counts = jnp.stack([jnp.max(count), n_recv, too_long.astype(count.dtype), z, z])
        short = jnp.any(count > g) | (n_recv > ng) | too_long
        return Selection(idx=idx, shift=shift, ok=ok, slot=slot, origin=origin, extent=extent, h_sel=h_sel,
                         short=short), counts

    def assemble(st: State, sel: Selection, centres, ids: bool = False):
        """The local arrays (pos, vel, mass, entropy, h, boundary, live; ``ids``: and the ids) of the owned
        particles and ghosts."""
        live = _live(st)
        x = st.pos.at[:, 0].set(unwrap(st.pos[:, 0], centres[me()]))
        fields = dict(pos=x, vel=st.vel, mass=st.mass, entropy=st.entropy, h=st.h, boundary=st.boundary,
                      live=live, **({"ids": st.ids} if ids else {}))
        sent = {}
        for k, a in fields.items():
            v = a[sel.idx]                                   # (D, G, ...)
            if k == "pos":
                v = v.at[..., 0].add(sel.shift)
            if k == "live":
                v = v & sel.ok
            sent[k] = v
        recv = {k: jax.lax.all_to_all(v, AXIS, 0, 0).reshape((d * g,) + v.shape[2:]) for k, v in sent.items()}
        ghost = {}
        for k, v in recv.items():
            base = jnp.zeros((ng,) + v.shape[1:], v.dtype)
            ghost[k] = base.at[sel.slot].set(v, mode="drop")
        loc = {k: jnp.concatenate([fields[k], ghost[k]]) for k in fields}
        lv = loc["live"]
        xl = loc["pos"].at[:, 0].add(-sel.origin)
        # free slots parked beyond the layer, at tiny h (no pair reaches them)
        zone = jnp.maximum(big_x - sel.extent - 3 * cut, 0.0)
        park = park_u * jnp.asarray((1.0,) + tuple(config.box[1:]), dtype)
        park = park.at[:, 0].set(sel.extent + 2 * cut + park_u[:, 0] * zone)
        # (a local box too short leaves no zone: the chunk is flagged and redone; h stays finite meanwhile)
        spacing = (jnp.maximum(zone, cut) * float(np.prod(config.box[1:])) / nl) ** (1.0 / dim)
        h_pad = 1e-3 * spacing
        w = lv[:, None]
        return dict(pos=jnp.where(w, xl, park), vel=jnp.where(w, loc["vel"], 0.0),
                    mass=jnp.where(lv, loc["mass"], 0.0), entropy=jnp.where(lv, loc["entropy"], 1.0),
                    h=jnp.where(lv, loc["h"], h_pad), boundary=jnp.where(lv, loc["boundary"], True), live=lv,
                    **({"ids": jnp.where(lv, loc["ids"], -1)} if ids else {}))

    def first_selection(own: State, centres, ids: bool = False):
        h_sel = _largest(jnp.where(_live(own), own.h, 0.0))
        sel, _ = select(own, centres, h_sel)
        loc = assemble(own, sel, centres, ids)
        return (loc["pos"], loc["h"]) + ((loc["ids"],) if ids else ())

    class Exchange:
        """The ghosts' fields from their owners (``integrate.evaluate``'s ``exchange``)."""

        def __init__(self, sel: Selection):
            self.sel = sel

        def sync(self, a):
            """``a`` (local size, ...) with the ghost slots' entries replaced by their owners'."""
            own = a[:cap]
            r = jax.lax.all_to_all(own[self.sel.idx], AXIS, 0, 0).reshape((d * g,) + a.shape[1:])
            return jnp.concatenate([own, a[cap:].at[self.sel.slot].set(r, mode="drop")])

        def any(self, pred):
            return jax.lax.pmax(pred.astype(jnp.int32), AXIS) > 0

    def take(a):
        return a[:cap] if (a is not None and getattr(a, "ndim", 0) >= 1 and a.shape[0] == nl) else a

    def gravity(params, frc, st: State, pmc):
        """PM (``slab_pm``) and the NFW halo on the owned particles ``st``: (Forces, the most particles this
        domain routed to one slab)."""
        if config.pm is None and config.nfw is None:
            return frc, jnp.zeros((), jnp.int32)
        routed = {}

        def pm_fn(x, m):
            acc, phi, routed["count"] = slab_pm.gravity_local(slab, pmc, x, m)
            return acc, phi

        frc = stepping._gravity(config, params, frc, st.pos, st.mass, st.boundary, st.dm_pos, st.dm_mass,
                                pm_fn=pm_fn)
        if st.dm_pos is not None:   # (the free collisionless slots stay at rest and set no time step)
            frc = dataclasses.replace(frc, dm_accel=jnp.where((st.dm_mass > 0)[:, None], frc.dm_accel, 0.0))
        return frc, routed.get("count", jnp.zeros((), jnp.int32)).astype(jnp.int32)

    def step(own: State, sel: Selection, nb, params, t_stop, centres, force, pmc):
        # (the smallest step of all domains: a min over the gathered ones, which reverse mode differentiates)
        dt = jnp.min(jax.lax.all_gather(timestep(config, own, t_stop), AXIS))
        half = 0.5 * dt
        mid = drift(kick(own, half), dt, shift_global, shift_global)
        pred = predict(mid, half, dt, dim)
        live = _live(pred)
        loc = assemble(pred, sel, centres)
        need = force | nb_mod.needs_rebuild(nb, loc["pos"], loc["h"])
        need = jax.lax.pmax(need.astype(jnp.int32), AXIS) > 0
        h_new = _largest(jnp.where(live, pred.h, 0.0))
        sel_new, counts = select(pred, centres, h_new)
        loc_new = assemble(pred, sel_new, centres)
        sel = jax.tree.map(lambda a, b: jnp.where(need, a, b), sel_new, sel)
        loc = jax.tree.map(lambda a, b: jnp.where(need, a, b), loc_new, loc)
        nb = jax.lax.cond(need, lambda q: nb_mod.rebuild(q, loc["pos"], loc["h"]), lambda q: q, nb)
        rebuilds = nb.rebuilds
        nb, h, dens, frc = evaluate(sph, nb, loc["pos"], loc["vel"], loc["mass"], loc["entropy"], loc["h"],
                                    loc["boundary"], params, None, remat=remat, exchange=Exchange(sel))
        h, dens, frc = jax.tree.map(take, (h, dens, frc))
        frc, routed = gravity(params, frc, pred, pmc)
        new = advance_clock(kick(with_evaluation(mid, h, dens, frc), half), dt, t_stop)
        if config.cooling.on:   # (operator split, per particle; the energy radiated summed over the domains)
            before = new.radiated
            new, _ = stepping.apply_sources(config, new, dt)
            new = new.replace(radiated=before + jax.lax.psum(new.radiated - before, AXIS))
        # an h beyond what the layer was cut for (the list's own rebuild inside the evaluation): the chunk
        # is redone with a wider layer
        beyond = jnp.any(live & (h > layout.headroom * sel.h_sel))
        finite = jax.lax.pmin(_finite(config, new, dt).astype(jnp.int32), AXIS) > 0
        # (the one-device step's test, integrate.make_step, over the owned particles)
        conv = jnp.all(jnp.where(live, jnp.abs(dens.residual), 0.0) < 10 * h_tolerance(config))
        conv = jax.lax.pmin(conv.astype(jnp.int32), AXIS) > 0
        invalid = jax.lax.pmax(nb.invalid.astype(jnp.int32), AXIS) > 0
        pm_short = routed > layout.pm_bucket
        short = jax.lax.pmax((sel.short | beyond | pm_short).astype(jnp.int32), AXIS) > 0
        counts = counts.at[3].set(beyond.astype(counts.dtype)).at[4].set(routed.astype(counts.dtype))
        rebuilt = jax.lax.pmax((need | (nb.rebuilds > rebuilds)).astype(jnp.int32), AXIS) > 0
        info = StepInfo(dt=dt, rebuilt=rebuilt, invalid=invalid, h_converged=conv,
                        finite=finite, updates=jax.lax.psum(jnp.sum(live, dtype=jnp.int32), AXIS))
        return new, sel, nb, info, short, counts

    def advance(own, centres, nb, params, t_stop, chunk, pmc):
        nb = jax.tree.map(lambda a: a[0], nb)
        h0 = _largest(jnp.where(_live(own), own.h, 0.0))
        sel0, counts0 = select(own, centres, h0)

        def cond(c):
            st, sel, nbl, k, nreb, flags, upd, counts, force = c
            return (st.time < t_stop) & (k < chunk) & ~jnp.any(flags)

        def body(c):
            st, sel, nbl, k, nreb, flags, upd, counts, force = c
            st2, sel2, nb2, info, short, cnt = step(st, sel, nbl, params, t_stop, centres, force, pmc)
            flags = jnp.stack([info.invalid, short, ~info.finite, ~info.h_converged])
            return (st2, sel2, nb2, k + 1, nreb + info.rebuilt.astype(jnp.int32), flags,
                    upd + info.updates.astype(jnp.float32), jnp.maximum(counts, cnt), jnp.asarray(False))

        z = jnp.zeros((), jnp.int32)
        st, sel, nbl, k, nreb, flags, upd, counts, _ = jax.lax.while_loop(
            cond, body, (own, sel0, nb, z, z, jnp.zeros((4,), bool), jnp.zeros((), jnp.float32),
                         jnp.zeros_like(counts0), jnp.asarray(True)))
        return st, jax.tree.map(lambda a: a[None], (nbl, counts)), k, nreb, flags, upd

    def own_specs(own):
        kinds = _kinds(own)
        return own.replace(**{f.name: (None if getattr(own, f.name) is None else per if f.name in kinds else rep)
                              for f in dataclasses.fields(own)})

    if kind in ("select", "select_ids"):   # ("select_ids": with each local slot's particle id, -1 free)
        def sel_only(own, centres):
            ids = kind == "select_ids"
            return jax.shard_map(functools.partial(first_selection, ids=ids), mesh=mesh,
                                 in_specs=(own_specs(own), rep), out_specs=(per, per) + ((per,) if ids else ()),
                                 check_vma=False)(own, centres)
        return jax.jit(sel_only)

    if kind == "exchange":   # the collectives of a step alone, repeated (benchmarks/scaling.py)
        def exchanges(own, centres, reps):
            h0 = _largest(jnp.where(_live(own), own.h, 0.0))
            sel, _ = select(own, centres, h0)

            def body(_, acc):
                loc = assemble(own, sel, centres)
                ex = Exchange(sel)
                dt = jnp.min(jax.lax.all_gather(jnp.min(loc["h"]), AXIS))
                # the evaluation's: h (solve and root), rho, omega, residual, divv, curl
                fields = [ex.sync(loc["h"] + acc) for _ in range(7)]
                return acc + dt * 1e-30 + sum(jnp.sum(f) for f in fields) * 1e-30

            return jax.lax.fori_loop(0, reps, body, jnp.zeros((), own.pos.dtype))[None]

        def run_x(own, centres, reps):
            return jax.shard_map(exchanges, mesh=mesh, in_specs=(own_specs(own), rep, rep), out_specs=per,
                                 check_vma=False)(own, centres, reps)

        return jax.jit(run_x)

    if kind != "chunk":
        n_steps, every = kind

        def steps(own, centres, nb, params, pmc):
            nb = jax.tree.map(lambda a: a[0], nb)
            h0 = _largest(jnp.where(_live(own), own.h, 0.0))
            sel0, _ = select(own, centres, h0)

            def body(c, _):
                st, sel, nbl, force, bad = c
                st2, sel2, nb2, info, short, _ = step(st, sel, nbl, params, jnp.inf, centres, force, pmc)
                bad = bad | jnp.stack([info.invalid, short, ~info.finite, ~info.h_converged])
                return (st2, sel2, nb2, jnp.asarray(False), bad), None

            def inner(c, _):
                return jax.lax.scan(body, c, None, length=every)

            carry = (own, sel0, nb, jnp.asarray(True), jnp.zeros((4,), bool))
            carry, _ = jax.lax.scan(jax.checkpoint(inner), carry, None, length=n_steps // every)
            st, _, nbl, _, bad = carry
            return st, bad

        def run_n(own, centres, nb, params, pmc):
            fn = jax.shard_map(steps, mesh=mesh, in_specs=(own_specs(own), rep, jax.tree.map(lambda a: per, nb), rep,
                                                           jax.tree.map(lambda a: cols, pmc)),
                               out_specs=(own_specs(own), rep), check_vma=False)
            return fn(own, centres, nb, params, pmc)

        return run_n

    def run(own, centres, nb, params, t_stop, chunk, pmc):
        own_spec = own_specs(own)
        nb_spec = jax.tree.map(lambda a: per, nb)
        fn = jax.shard_map(advance, mesh=mesh,
                           in_specs=(own_spec, rep, nb_spec, rep, rep, rep, jax.tree.map(lambda a: cols, pmc)),
                           out_specs=(own_spec, (nb_spec, per), rep, rep, rep, rep), check_vma=False)
        return fn(own, centres, nb, params, t_stop, chunk, pmc)

    return jax.jit(run)
