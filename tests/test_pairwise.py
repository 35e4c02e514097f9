"""The pair geometry's attached derivative (pairwise.attach) against automatic differentiation of the geometry
computed directly from the positions, float64."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import kernels
from jaxsph.neighbours import pair_displacements
from jaxsph.pairwise import PairGeometry, attach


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
