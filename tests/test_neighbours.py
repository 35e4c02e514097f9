"""Pair sets against brute force (every backend, periodic/open, 1-3 D, elongated boxes), the rebuild
criterion, a forced overflow that must not change a run's result, and checkpoint arrays (round trip, and
lists written by the code before the neighbours package).  Every test goes through the interface
(``jaxsph.neighbours``) and runs for each backend.  float64."""
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import (
    Config,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    initial_state,
    neighbours,
    problems,
)
from jaxsph.neighbours.cells import host_statistics

SKIN = 0.3
BACKENDS = [b.value for b in NeighbourBackend if b is not NeighbourBackend.AUTO]   # (auto picks one of them)
#: lists' checkpoint arrays written by the code before the neighbours package (commit 9cd774d): a 3-D
#: periodic random cloud for jax_md and cells, a clustered one for levels, and the empty list of a run
#: without gas
OLD_LISTS = pathlib.Path(__file__).parent / "data" / "neighbour_lists_9cd774d.npz"


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def brute_force(pos, h, box, periodic, skin=SKIN):
    d = pos[:, None, :] - pos[None, :, :]
    if periodic:
        d -= np.asarray(box) * np.round(d / np.asarray(box))
    r = np.sqrt((d**2).sum(-1))
    need = r < (1 + skin) * np.maximum(h[:, None], h[None, :])
    i, j = np.nonzero(np.triu(need, 1))
    return set(zip(i.tolist(), j.tolist()))


def listed(nb):
    i, j = np.asarray(nb.i), np.asarray(nb.j)
    n = nb.ref_pos.shape[0]
    keep = i < n
    pairs = [(min(a, b), max(a, b)) for a, b in zip(i[keep].tolist(), j[keep].tolist())]
    assert len(pairs) == len(set(pairs)), "a pair is listed twice"
    return set(pairs)


def random_particles(dim, seed, n=None):
    rng = np.random.default_rng(seed)
    box = (2.0,) + (1.0,) * (dim - 1)  # elongated
    n = n or 250 * dim
    pos = rng.uniform(0, 1, (n, dim)) * np.asarray(box)
    h = rng.uniform(0.04, 0.14, n) * {1: 3.0, 2: 1.0, 3: 1.6}[dim]  # factor ~3.5 spread of h
    return box, pos, h


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_pair_set_equals_brute_force(dim, periodic, backend):
    box, pos, h = random_particles(dim, seed=dim + 10 * periodic)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend=backend)
    assert not bool(nb.overflow)
    assert listed(nb) == brute_force(pos, h, box, periodic)
    assert int(nb.n_pairs) == len(brute_force(pos, h, box, periodic))
    if backend == "cells":
        # the list was sized by the host statistics: they must be what the device search then saw
        occ, sizes, rows = (tuple(int(x) for x in a) for a in (nb.data.occupancy, nb.data.sizes, nb.data.rows))
        host = host_statistics(pos, (1 + SKIN) * h, box, periodic, nb.grid, len(nb.data.group_capacity))
        assert host == (occ, sizes, rows, int(nb.n_pairs))


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("dim", [pytest.param(1, marks=pytest.mark.slow), 3])
def test_cells_reads_runs_fuller_than_its_capacity_in_trips(dim, periodic):
    """A ``cells`` list whose sequence capacities are far below the candidate sequences it meets (2 slots,
    as when a flow fills the cells beyond what allocation saw) reads each sequence in several trips: still
    exactly the brute-force pairs, each once, in the order of the list read in one trip, and no overflow (no
    sequence is too long to read; only the pair and row capacities can overflow)."""
    import dataclasses

    box, pos, h = random_particles(dim, seed=20 + dim + periodic)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend="cells")
    cell, *scans = nb.data.cell_capacity
    assert min(scans) > 4   # the sequences hold many particles, so 2 slots means several trips per block
    tight = dataclasses.replace(nb, data=dataclasses.replace(nb.data, cell_capacity=(cell,) + (2,) * len(scans)))
    rebuilt = jax.jit(neighbours.rebuild)(tight, jnp.asarray(pos), jnp.asarray(h))
    assert not bool(rebuilt.overflow)
    want = brute_force(pos, h, box, periodic)
    assert listed(rebuilt) == want and int(rebuilt.n_pairs) == len(want)
    # and in the same order as one read of each run (the pair passes sum in list order)
    np.testing.assert_array_equal(np.asarray(rebuilt.i), np.asarray(nb.i))
    np.testing.assert_array_equal(np.asarray(rebuilt.j), np.asarray(nb.j))


@pytest.mark.parametrize("periodic", [True, pytest.param(False, marks=pytest.mark.slow)])
@pytest.mark.parametrize("dim", [pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow), 3])
def test_cells_active_pairs_equal_brute_force(dim, periodic):
    """The ``cells`` search of the active particles' pairs (hierarchical sub-steps): for a random fifth of the
    particles, after every particle has moved beyond the list's skin (the search bins the positions it is
    given, so it needs no valid list), exactly the pairs with an active member and r < max(R_i, R_j), each
    once -- including those whose only reach is that of a wider inactive partner (h spreads by 3.5 here).
    A row capacity too small for them is flagged, never truncated silently."""
    from jaxsph.neighbours.cells import active_pairs

    box, pos, h = random_particles(dim, seed=40 + dim + periodic)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend="cells")
    rng = np.random.default_rng(dim)
    n = pos.shape[0]
    moved = pos + rng.normal(0, 0.5 * SKIN * h.min(), pos.shape)
    if periodic:
        moved = np.mod(moved, box)
    reach = 1.02 * h
    active = rng.random(n) < 0.2
    k = int(active.sum()) + 7   # (padding slots too)
    scanners = jnp.asarray(np.concatenate([np.nonzero(active)[0], np.full(k - active.sum(), n)]), jnp.int32)
    i, j, count, flag = nb.backend.active_pairs(nb, jnp.asarray(moved), jnp.asarray(reach), scanners, n * k)
    assert not bool(flag)
    d = moved[:, None, :] - moved[None, :, :]
    if periodic:
        d -= np.asarray(box) * np.round(d / np.asarray(box))
    r = np.sqrt((d**2).sum(-1))
    need = (r < np.maximum(reach[:, None], reach[None, :])) & (active[:, None] | active[None, :])
    a, b = np.nonzero(np.triu(need, 1))
    want = set(zip(a.tolist(), b.tolist()))
    i, j = np.asarray(i), np.asarray(j)
    got = [(min(x, y), max(x, y)) for x, y in zip(i[i < n].tolist(), j[i < n].tolist())]
    assert len(got) == len(set(got)) == int(count), "a pair is found twice"
    assert set(got) == want
    d = nb.data
    *_, flag = active_pairs(jnp.asarray(moved), jnp.asarray(reach), scanners, box, periodic, d.grid,
                            len(d.group_capacity), tuple(d.cell_capacity[1:]), 2, n * k)
    assert bool(flag)


@pytest.mark.parametrize("periodic", [pytest.param(True, marks=pytest.mark.slow), False])
def test_levels_pair_set_equals_brute_force_for_clustered_particles(periodic):
    """The multi-level grids (``levels``) on a centrally concentrated cloud whose h spans a factor ~40 (h from
    the local density, as in a cluster), in an open and a periodic box: exactly the brute-force pairs."""
    rng = np.random.default_rng(3 + periodic)
    n = 1200
    r = 0.02 + 0.45 * rng.random(n) ** 2.5            # dense core, sparse outskirts
    u = rng.normal(size=(n, 3))
    pos = 0.5 + r[:, None] * u / np.linalg.norm(u, axis=1)[:, None]
    h = 0.012 * (r / 0.02) ** 0.75
    box = (1.0, 1.0, 1.0)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend="levels")
    assert len(nb.grid) >= 5 and not bool(nb.overflow)
    want = brute_force(pos, h, box, periodic)
    assert listed(nb) == want and int(nb.n_pairs) == len(want)


@pytest.mark.parametrize("backend", BACKENDS)
def test_list_stays_exact_until_rebuild(backend):
    """Move particles and grow h within the budget of the rebuild criterion: every pair that now interacts
    (r < max(h_i, h_j)) is still listed; beyond the budget ``needs_rebuild`` fires."""
    box, pos, h = random_particles(3, seed=3)
    nb = neighbours.allocate(box, True, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend=backend)
    rng = np.random.default_rng(0)
    direction = rng.normal(size=pos.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    moved = np.mod(pos + 0.99 * 0.375 * SKIN * h[:, None] * direction, np.asarray(box))
    grown = h * (1 + 0.99 * 0.25 * SKIN)
    assert not bool(neighbours.needs_rebuild(nb, jnp.asarray(moved), jnp.asarray(grown)))
    interacting = brute_force(moved, grown, box, True, skin=0.0)
    assert interacting <= listed(nb)
    far = np.mod(pos + 0.4 * SKIN * h[:, None] * direction, np.asarray(box))
    assert bool(neighbours.needs_rebuild(nb, jnp.asarray(far), jnp.asarray(h)))
    rebuilt = jax.jit(neighbours.rebuild)(nb, jnp.asarray(far), jnp.asarray(h))
    assert listed(rebuilt) == brute_force(far, h, box, True)


@pytest.mark.parametrize("dim,periodic", [(3, True), (2, False), pytest.param(3, False, marks=pytest.mark.slow),
                                          pytest.param(2, True, marks=pytest.mark.slow),
                                          pytest.param(1, True, marks=pytest.mark.slow),
                                          pytest.param(1, False, marks=pytest.mark.slow)])
def test_partial_rebuild_lists_the_pairs_of_a_search_at_its_refs(dim, periodic, monkeypatch):
    """A rebuild with few stale particles re-searches only them (``partial_rebuild``): each particle's ref is
    then its own last re-search's, and the list is exactly the pairs with |x_i^ref - x_j^ref| < (1 + s)
    max(h_i^ref, h_j^ref) (brute force at the refs), so every pair that interacts now is listed.  Five
    rounds, each moving a tenth of the particles by up to twice the criterion's bound and growing some h;
    with more stale particles than ``partial_capacity`` the rebuild is a full one."""
    monkeypatch.setattr(neighbours.base, "PARTIAL_MIN_PARTICLES", 0)   # (these lists are small)
    box, pos, h = random_particles(dim, seed=7)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend="cells")
    update = jax.jit(lambda *a: neighbours.update(*a))
    rng = np.random.default_rng(dim)
    x, hh = pos, h
    for k in range(5):
        ref_pos, ref_h = np.asarray(nb.ref_pos), np.asarray(nb.ref_h)
        moving = rng.random(len(x)) < 0.1
        step = rng.normal(size=x.shape)
        step *= (2 * 0.375 * SKIN * ref_h * rng.random(len(x)))[:, None] / np.linalg.norm(step, axis=1, keepdims=True)
        x = np.where(moving[:, None], ref_pos + step, x)
        x = np.mod(x, np.asarray(box)) if periodic else np.clip(x, 0.0, np.asarray(box))
        hh = np.where(moving & (rng.random(len(x)) < 0.3), ref_h * (1 + 0.2 * SKIN), hh)
        stale = np.asarray(neighbours.stale(nb, jnp.asarray(x), jnp.asarray(hh)))
        assert 0 < stale.sum() <= neighbours.partial_capacity(len(x))
        before = int(nb.partial_rebuilds)
        nb = update(nb, jnp.asarray(x), jnp.asarray(hh))
        assert not bool(nb.invalid) and int(nb.partial_rebuilds) == before + 1, k
        # the stale particles' refs are where they are now, the others' where they were
        np.testing.assert_array_equal(np.asarray(nb.ref_pos), np.where(stale[:, None], x, ref_pos))
        assert listed(nb) == brute_force(np.asarray(nb.ref_pos), np.asarray(nb.ref_h), box, periodic), k
        assert brute_force(x, hh, box, periodic, skin=0.0) <= listed(nb)
    # most particles stale: a full rebuild at (x, h)
    x = np.mod(x + 0.5 * SKIN * hh[:, None], np.asarray(box)) if periodic else x + 0.5 * SKIN * hh[:, None]
    full = update(nb, jnp.asarray(x), jnp.asarray(hh))
    assert int(full.partial_rebuilds) == int(nb.partial_rebuilds) and int(full.rebuilds) == int(nb.rebuilds) + 1
    np.testing.assert_array_equal(np.asarray(full.ref_pos), x)
    assert listed(full) == brute_force(x, hh, box, periodic)


@pytest.mark.slow
def test_reallocating_a_merged_list_keeps_its_pair_order(monkeypatch):
    """A list merged by partial rebuilds is reallocated (after an overflow later in its chunk) with its own
    pairs in its own order, padded to the new capacity: the redone chunk then sums exactly as the failed
    one did (a fresh search at its refs would list the same pairs in another order)."""
    import dataclasses

    monkeypatch.setattr(neighbours.base, "PARTIAL_MIN_PARTICLES", 0)   # (this list is small)
    box, pos, h = random_particles(3, seed=8)
    nb = neighbours.allocate(box, True, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend="cells")
    x = pos.copy()
    x[:40] += 0.3 * SKIN * h[:40, None]
    nb = jax.jit(lambda *a: neighbours.update(*a))(nb, jnp.asarray(np.mod(x, np.asarray(box))), jnp.asarray(h))
    assert int(nb.partial_rebuilds) == 1
    failed = dataclasses.replace(nb, overflow=jnp.asarray(True))
    new = neighbours.reallocate(nb, failed)
    count = int(nb.n_pairs)
    assert new.capacity > count and not bool(new.invalid) and int(new.partial_rebuilds) == 1
    np.testing.assert_array_equal(np.asarray(new.i[:count]), np.asarray(nb.i[:count]))
    np.testing.assert_array_equal(np.asarray(new.j[:count]), np.asarray(nb.j[:count]))
    assert not np.any(np.asarray(new.valid)[count:])
    fresh = jax.jit(neighbours.rebuild)(new, nb.ref_pos, nb.ref_h)
    assert listed(fresh) == listed(new) and not np.array_equal(np.asarray(fresh.i[:count]), np.asarray(nb.i[:count]))


def test_periodic_box_too_small_is_an_error():
    with pytest.raises(neighbours.NeighbourError, match="shorter than twice"):
        neighbours.allocate((1.0, 0.1), True, jnp.ones((4, 2)) * 0.05, jnp.full(4, 0.2))


# (``levels`` passes too -- run by hand once: one reallocation, the same result -- but compiling its search for
# this 1-D tube at three capacities costs minutes on 2 cores, so it is left out of the suite)
@pytest.mark.slow
@pytest.mark.parametrize("backend", [NeighbourBackend.CELLS, NeighbourBackend.JAX_MD])
def test_forced_overflow_gives_same_result(backend):
    """A list squeezed to fewer slots than pairs overflows at its first rebuild, and a step's list of interacting
    pairs squeezed below their number at its first step; the run loop reallocates and redoes the chunk, and
    the result equals, bit for bit, that of a run with enough capacity."""
    import dataclasses

    from jaxsph import runner as sim

    ic = problems.sod(dimension=1, resolution=100, half_length=1.0, gamma=1.4)
    cfg = Config(dimension=1, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(gamma=1.4, neighbour_backend=backend), balsara=False)
    params = Params(alpha=0.8)
    state, nb = initial_state(cfg, params, ic.pos, ic.mass, ic.u, h=ic.h)
    keep = int(nb.n_pairs) - 5  # valid pairs come first: the squeezed list loses none until it rebuilds
    squeezed = dataclasses.replace(nb, i=nb.i[:keep], j=nb.j[:keep], n_pairs=jnp.asarray(keep, jnp.int32))
    assert squeezed.capacity < int(nb.n_pairs)
    short = dataclasses.replace(nb, active_capacity=int(nb.n_active) - 5)
    final = {}
    for name, start in (("enough", nb), ("squeezed", squeezed), ("short", short)):
        st, nb_end, stats = sim.run(cfg, params, state, start, [0.05], chunk=16)
        final[name] = (st, stats, nb_end)
    (a, sa, _) = final["enough"]
    assert sa.reallocations == 0
    for name in ("squeezed", "short"):
        b, sb, nb_end = final[name]
        assert sb.reallocations >= 1, name
        assert int(a.step) == int(b.step)
        np.testing.assert_array_equal(np.asarray(a.pos), np.asarray(b.pos))
        np.testing.assert_array_equal(np.asarray(a.entropy), np.asarray(b.entropy))
    assert final["short"][2].active_capacity > short.active_capacity


@pytest.mark.slow
def test_float32_then_float64_in_one_process():
    """jax-md's space closures hold the box in the dtype current when made: they are cached per precision
    mode, so a float32 run followed by a float64 one in the same box works (a regression test).  Only the
    ``jax_md`` backend caches anything by precision (``_neighbor_fn_cached``); ``cells`` and ``levels`` are
    plain jitted functions, keyed by their inputs' dtypes, so compiling them three more times here (50 s of
    the suite) would test nothing more."""
    box, pos, h = random_particles(2, seed=5, n=200)
    sets = []
    for x64 in (False, True, False):
        with jax.enable_x64(x64):
            for backend in ["jax_md"]:
                nb = neighbours.allocate(box, True, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend=backend)
                nb = jax.jit(neighbours.rebuild)(nb, jnp.asarray(pos), jnp.asarray(h))
                sets.append(listed(nb))
    assert all(s == sets[0] for s in sets)


@pytest.mark.parametrize("guess", [pytest.param(1.0, marks=pytest.mark.slow), 0.95,
                                   pytest.param(1.05, marks=pytest.mark.slow)])
def test_step_on_interacting_pairs_equals_the_whole_list(guess):
    """The pair passes of a step run on the interacting pairs at the predicted h (neighbours, "The pairs of a
    step"); h, density and forces must equal those over the whole list -- also when the solved h outgrows the
    margin (guess 0.95: the pairs are taken again at it and h solved again) and when it shrinks (1.05).  A tight
    h tolerance (1e-12) makes both solve to the same root; 3-D jittered lattice, moving, float64."""
    import dataclasses

    from jaxsph import integrate
    from jaxsph.neighbours import count_interacting

    ic = problems.uniform_lattice(arrangement="cubic",
                                  dimension=3, n_side=10, jitter=0.3, seed=2, velocity_amplitude=0.3)
    cfg = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-12), balsara=True)
    params = Params(alpha=0.8)
    state, nb = initial_state(cfg, params, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h)
    # (room for the rebuilds at the guesses: the cells backend sizes its rows tightly)
    nb = neighbours.allocate(ic.box, True, state.pos, state.h, backend="cells", min_capacity=2 * nb.capacity,
                             min_row_capacity=tuple(2 * r for r in nb.data.row_capacity))
    assert nb.active_capacity > 0
    h_guess = guess * state.h
    if guess < 1:   # the pairs at the guess miss some of the solved h's
        assert int(count_interacting(nb, state.pos, h_guess)) < int(count_interacting(nb, state.pos, state.h))
    ev = jax.jit(lambda n_, hg: integrate.evaluate(cfg, n_, state.pos, state.vel, state.mass, state.entropy,
                                                   hg, state.boundary, params))
    short = nb
    if guess > 1:   # 1.05^3 x the pairs: more than the slots, which is reported (and a run reallocates)
        assert bool(ev(nb, h_guess)[0].overflow)
        short = dataclasses.replace(nb, active_capacity=int(1.5 * nb.active_capacity))
    out = {}
    for name, lst in (("short", short), ("whole", dataclasses.replace(nb, active_capacity=0))):
        nb_out, h, dens, frc = ev(lst, h_guess)
        assert not bool(nb_out.invalid)
        out[name] = (h, dens.rho, dens.divv, frc.accel, frc.entropy_rate, frc.vsig)
    for a, b in zip(out["short"], out["whole"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
    np.testing.assert_allclose(np.asarray(out["short"][0]), np.asarray(state.h), rtol=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_list_round_trips_through_checkpoint_arrays(backend):
    """to_arrays / from_arrays rebuild the same list (pairs, capacities, the interacting list's capacity and
    count); a checkpoint written before partial rebuilds (no partial_rebuilds leaf) or before the interacting
    list existed (no ``active_capacity``, no n_active leaf either) still loads, with the capacity a fresh
    allocation gives."""
    import dataclasses

    box, pos, h = random_particles(3, seed=4, n=400)
    nb = neighbours.allocate(box, True, jnp.asarray(pos), jnp.asarray(h), skin=SKIN, backend=backend)
    nb = dataclasses.replace(nb, n_active=jnp.asarray(1234, jnp.int32), active_capacity=nb.active_capacity + 7)
    leaves, meta = neighbours.to_arrays(nb)
    back = neighbours.from_arrays(leaves, meta)
    assert back.active_capacity == nb.active_capacity and int(back.n_active) == 1234
    assert back.capacity == nb.capacity and listed(back) == listed(nb)
    # (written before partial rebuilds: no partial_rebuilds leaf, the last)
    later = neighbours.from_arrays(leaves[:-1], {k: v for k, v in meta.items() if k != "partial_rebuilds"})
    assert int(later.n_active) == 1234 and int(later.partial_rebuilds) == 0 and listed(later) == listed(nb)
    # (before the interacting list as well: neither n_active nor partial_rebuilds)
    old_meta = {k: v for k, v in meta.items() if k not in ("active_capacity", "partial_rebuilds")}
    old = neighbours.from_arrays(leaves[:-2], old_meta)
    assert old.active_capacity == nb.active_capacity - 7 and int(old.n_active) == 0
    assert listed(old) == listed(nb)
    with pytest.raises(ValueError, match="does not match"):
        neighbours.from_arrays(leaves[:-2], meta)


@pytest.mark.parametrize("backend", BACKENDS + ["none"])
def test_lists_written_before_the_package_still_load(backend):
    """Checkpoint arrays written by the code before the neighbours package load into the same list: the
    same leaves and description come back out (so its checkpoints are written as they were, plus the count
    of partial rebuilds, 0, added since), the pairs are the brute-force pairs at the list's reference state,
    and a rebuild there gives them again."""
    saved = np.load(OLD_LISTS)
    # (each description is the JSON string a checkpoint stores, ``restart.write``'s "neighbours" attribute)
    meta = json.loads(json.loads(str(saved["meta"]))[backend])
    leaves = [saved[k] for k in sorted(k for k in saved.files if k.startswith(backend + "/"))]
    nb = neighbours.from_arrays(leaves, meta)
    again, meta_again = neighbours.to_arrays(nb)
    meta_again = json.loads(json.dumps(meta_again))
    # (written in today's layout: the count of partial rebuilds, 0, is a leaf after those of the old layout)
    assert len(again) == len(leaves) + 1 and int(again[-1]) == 0 and meta_again.pop("partial_rebuilds") is True
    again = again[:-1]
    if backend == "cells":
        # since the per-group candidate sequences (cell_capacity = (cell, K_1..K_W)) the old (cell, run)
        # capacity and occupancy cannot serve: the fullest cell is kept, the sequence entries are those of
        # a list allocated at the same reference state; everything else comes back as written
        levels = len(meta["group_capacity"])
        assert len(meta_again["cell_capacity"]) == 1 + levels and meta_again["cell_capacity"][0] >= 1
        assert {k: v for k, v in meta_again.items() if k != "cell_capacity"} == \
            {k: v for k, v in meta.items() if k != "cell_capacity"}
        occupancy = np.asarray(nb.data.occupancy)
        assert occupancy.shape == (1 + levels,) and occupancy[0] == leaves[8][0]
        again, leaves = again[:8] + again[9:], leaves[:8] + leaves[9:]
    else:
        assert meta_again == meta
    for a, b in zip(again, leaves):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if backend == "none":
        assert nb.capacity == 1 and not bool(nb.invalid) and not np.any(np.asarray(nb.valid))
        return
    pos, h = np.asarray(nb.ref_pos), np.asarray(nb.ref_h)
    box = tuple(meta["box"])
    assert listed(nb) == brute_force(pos, h, box, True)
    rebuilt = jax.jit(neighbours.rebuild)(nb, nb.ref_pos, nb.ref_h)
    assert not bool(rebuilt.invalid) and listed(rebuilt) == listed(nb)
    np.testing.assert_array_equal(np.asarray(rebuilt.i), np.asarray(nb.i))


def test_auto_takes_cells_and_levels_where_h_spreads():
    """``auto`` (the default backend) is ``cells`` for h spread by up to ``LEVELS_SPREAD`` and ``levels``
    beyond, and a run's list is made by the backend it names."""
    h = np.full(100, 0.01)
    assert neighbours.choose_backend("auto", h) == "cells"
    h[:3] = 0.01 * (neighbours.LEVELS_SPREAD + 0.5)
    assert neighbours.choose_backend(NeighbourBackend.AUTO, h) == "levels"
    assert neighbours.choose_backend("jax_md", h) == "jax_md"
    with pytest.raises(ValueError, match="unknown neighbour backend"):
        neighbours.choose_backend("cell", h)
    ic = problems.uniform_lattice(arrangement="cubic", dimension=2, n_side=12, jitter=0.2, seed=1)
    cfg = Config(dimension=2, box=ic.box, periodic=True, precision=Precision.FLOAT64)
    assert cfg.hydro.neighbour_backend is NeighbourBackend.AUTO
    _, nb = initial_state(cfg, Params(alpha=1.0), ic.pos, ic.mass, ic.u)
    assert nb.backend.name == "cells"
