"""The pair geometry's attached derivative (pairwise.attach) against automatic differentiation of the geometry
computed directly from the positions, float64."""
import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import kernels
from jaxsph.pairwise import PairGeometry, attach
from jaxsph.space import pair_displacements


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("periodic", [True, False])
def test_attach_matches_autodiff_to_second_order(periodic):
    """A scalar of kernel values over all pairs of 12 particles in a 2-D box (pairs across the periodic
    boundary included, two padding pairs): value, gradient and Hessian in the positions with the geometry
    built at stop_gradient(pos) and attached, equal those of the geometry differentiated directly."""
    rng = np.random.default_rng(3)
    n, box = 12, (1.0, 0.8)
    pos = jnp.asarray(rng.uniform(0.0, 1.0, (n, 2)) * np.asarray(box))
    pairs = np.asarray(list(itertools.combinations(range(n), 2)) + [(n, n), (n, n)], np.int32)
    i, j = jnp.asarray(pairs[:, 0]), jnp.asarray(pairs[:, 1])
    valid = i < n
    h = 0.45

    def geom_of(p):
        dx = pair_displacements(box, periodic, p, jnp.minimum(i, n - 1), jnp.minimum(j, n - 1))
        dx = jnp.where(valid[:, None], dx, 0.0)
        r = jnp.sqrt(jnp.where(valid, jnp.sum(dx * dx, axis=-1), 4.0))
        return PairGeometry.of(i, j, dx, r, valid, n)

    def scalar(g):
        # nonlinear in dx and r: kernel values and a direction-dependent weight
        return jnp.sum(kernels.w(g.r, h, 2) * (1.0 + g.dx[:, 0] ** 2) + jnp.where(g.valid, g.r**3, 0.0))

    direct = lambda p: scalar(geom_of(p))
    attached = lambda p: scalar(attach(geom_of(jax.lax.stop_gradient(p)), p))
    if periodic:   # some pairs use the periodic image
        raw = np.asarray(pos)[pairs[:-2, 0]] - np.asarray(pos)[pairs[:-2, 1]]
        assert np.any(np.abs(raw) > 0.5 * np.asarray(box))
    assert float(attached(pos)) == float(direct(pos))
    np.testing.assert_allclose(jax.grad(attached)(pos), jax.grad(direct)(pos), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.hessian(attached)(pos), jax.hessian(direct)(pos), rtol=1e-10, atol=1e-10)
    assert float(jnp.max(jnp.abs(jax.grad(direct)(pos)))) > 1.0   # not a vanishing comparison


def test_running_count_equals_cumsum():
    """The running count from 32-bit words (population counts within a word, cumsum over words) against
    numpy's cumsum, for lengths around the word size and densities from empty to full."""
    from jaxsph.pairwise import running_count

    rng = np.random.default_rng(7)
    for p in (1, 31, 32, 33, 1023, 1025, 5000):
        for frac in (0.0, 0.1, 0.7, 1.0):
            keep = rng.uniform(size=p) < frac
            np.testing.assert_array_equal(np.asarray(running_count(jnp.asarray(keep))), np.cumsum(keep))


@pytest.mark.parametrize("periodic", [True, False])
def test_interacting_pairs_are_those_inside_the_margin_in_list_order(periodic):
    """pairwise.interacting copies exactly the listed pairs with r < (1 + ACTIVE_MARGIN) max(h_i, h_j) (brute
    force over all pairs, at an h 5 % above the list's) into its slots, in the list's order, and pads the rest;
    its count is theirs; the allocation gave room for those at its own h."""
    from jaxsph import neighbours
    from jaxsph.pairwise import interacting

    rng = np.random.default_rng(11)
    n, box = 700, (1.6, 1.0, 1.0)
    pos = rng.uniform(0, 1, (n, 3)) * np.asarray(box)
    h = rng.uniform(0.08, 0.2, n)
    nb = neighbours.allocate(box, periodic, jnp.asarray(pos), jnp.asarray(h), backend="cells")
    assert int(neighbours.count_interacting(nb, jnp.asarray(pos), jnp.asarray(h))) <= nb.active_capacity
    h2 = 1.05 * h
    nb = dataclasses.replace(nb, active_capacity=2 * nb.active_capacity)   # (room for h2's pairs)
    geom, count = jax.jit(interacting)(nb, jnp.asarray(pos), jnp.asarray(h2))
    gi, gj = np.asarray(geom.i), np.asarray(geom.j)
    d = pos[:, None, :] - pos[None, :, :]
    if periodic:
        d -= np.asarray(box) * np.round(d / np.asarray(box))
    r = np.sqrt((d**2).sum(-1))
    inside = np.triu(r < (1 + neighbours.ACTIVE_MARGIN) * np.maximum(h2[:, None], h2[None, :]), 1)
    want = set(zip(*(x.tolist() for x in np.nonzero(inside))))
    k = int(count)
    assert 0 < k == len(want) <= nb.active_capacity == gi.shape[0]
    got = [(min(a, b), max(a, b)) for a, b in zip(gi[:k].tolist(), gj[:k].tolist())]
    assert set(got) == want and len(got) == k
    assert np.all(gi[k:] == n) and not np.any(np.asarray(geom.valid)[k:])
    where = {(min(a, b), max(a, b)): s for s, (a, b) in enumerate(zip(np.asarray(nb.i).tolist(),
                                                                      np.asarray(nb.j).tolist()))}
    assert np.all(np.diff([where[p] for p in got]) > 0)   # the list's order
    np.testing.assert_allclose(np.asarray(geom.r)[:k], r[gi[:k], gj[:k]], rtol=1e-12)
    assert k < 0.8 * int(nb.n_pairs)   # (the skin: the short list is the point)


@pytest.mark.parametrize("block_size", [None, 64, 1000, 2000])
def test_reduce_pairs_by_blocks_equals_numpy(block_size):
    """reduce_pairs over 1000 random pairs (and 9 padding ones) of 50 particles, in one pass (None, 1000,
    2000) and by blocks of 64 (the last one shifted back over pairs the previous block took): sums and maxima
    equal numpy's np.add.at / np.maximum.at onto i and j to round-off, and the derivative of a scalar of them
    equals that of the single pass."""
    from jaxsph.pairwise import gather, reduce_pairs

    rng = np.random.default_rng(5)
    n, p = 50, 1000
    i = np.concatenate([rng.integers(0, n, p), np.full(9, n)]).astype(np.int32)
    j = np.concatenate([rng.integers(0, n, p), np.full(9, n)]).astype(np.int32)
    valid = i < n
    dx = np.where(valid[:, None], rng.normal(size=(p + 9, 3)), 0.0)
    r = np.where(valid, np.linalg.norm(dx, axis=1), 10.0)
    geom = PairGeometry.of(jnp.asarray(i), jnp.asarray(j), jnp.asarray(dx), jnp.asarray(r), jnp.asarray(valid), n)
    h = rng.uniform(0.5, 2.0, n)
    m = rng.uniform(1.0, 3.0, n)

    def reduce(h, block):
        def terms(g):
            h_i, h_j = gather(g, h)
            m_i, m_j = gather(g, jnp.asarray(m))
            return ((m_j * kernels.w(g.r, h_i, 3), m_i * kernels.w(g.r, h_j, 3)),
                    (g.dxc[0] * h_i, -g.dxc[0] * h_j), (g.r * h_j, g.r * h_i))
        z = jnp.zeros(n)
        return reduce_pairs(geom, n, terms, (z + 1.0, z, z), maxima=(2,), block_size=block)

    got = jax.jit(lambda h: reduce(h, block_size))(jnp.asarray(h))
    iv, jv = i[:p], j[:p]
    wi, wj = np.asarray(kernels.w(jnp.asarray(r[:p]), jnp.asarray(h[iv]), 3)), np.asarray(
        kernels.w(jnp.asarray(r[:p]), jnp.asarray(h[jv]), 3))
    want = [np.ones(n), np.zeros(n), np.zeros(n)]
    np.add.at(want[0], iv, m[jv] * wi)
    np.add.at(want[0], jv, m[iv] * wj)
    np.add.at(want[1], iv, dx[:p, 0] * h[iv])
    np.add.at(want[1], jv, -dx[:p, 0] * h[jv])
    np.maximum.at(want[2], iv, r[:p] * h[jv])
    np.maximum.at(want[2], jv, r[:p] * h[iv])
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-12, atol=1e-14)
    assert np.count_nonzero(want[0] != 1.0) > 40 and np.all(want[2] > 0)   # (most particles have pairs)

    def scalar(h, block):
        a, b, c = reduce(h, block)
        return jnp.sum(a * jnp.sin(h)) + jnp.sum(b**2) + jnp.sum(c)

    np.testing.assert_allclose(jax.grad(scalar)(jnp.asarray(h), block_size),
                               jax.grad(scalar)(jnp.asarray(h), None), rtol=1e-11, atol=1e-13)
