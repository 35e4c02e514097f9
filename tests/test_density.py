"""Smoothing-length solve and density (Springel 2005 eqs. 5-8 in D dimensions), float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import density, kernels, neighbours, problems
from jaxsph.pairwise import geometry


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def setup(dim, jitter=0.3, n_side=None, seed=1):
    n_side = n_side or {1: 64, 2: 20, 3: 9}[dim]
    ic = problems.uniform_lattice(arrangement="cubic", dimension=dim, n_side=n_side, jitter=jitter, seed=seed)
    pos, h0, mass = jnp.asarray(ic.pos), jnp.asarray(ic.h), jnp.asarray(ic.mass)
    nb = neighbours.allocate(ic.box, True, pos, h0 * 1.2, backend="cells")
    return ic, pos, h0, mass, nb


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_h_solve_converges_from_poor_guess(dim):
    ic, pos, h0, mass, nb = setup(dim)
    n_ngb = kernels.equivalent_neighbours(50, dim)
    geom = geometry(nb, pos)
    h = density.solve_h(geom, mass, h0 * 0.8, dim, n_ngb, 1e-10, 60)
    rho, _ = density.density_sums(geom, h, mass, dim)
    res = density.kernel_mass_residual(h, rho, mass, dim, n_ngb)
    assert float(jnp.max(jnp.abs(res))) < 1e-10
    assert bool(jnp.all(h < 1.2 * h0 * (1 + 0.25 * 0.3)))  # still served by the list


@pytest.mark.parametrize("dim,periodic", [(1, True), (2, False), (3, True)])
def test_host_smoothing_lengths_solve_the_kernel_mass_condition(dim, periodic):
    """The host solve (Newton in a bracket over k-d tree neighbours, no compilation) gives h with V_D h^D
    rho(h) = N_ngb m to 1e-3 (its ``rtol``) for a clustered cloud of unequal masses (h spanning a factor ~10):
    rho here by brute force over all pairs, the root of each particle by bisection to 1e-12 (numpy, in the
    test)."""
    rng = np.random.default_rng(dim)
    n = {1: 300, 2: 600, 3: 900}[dim]
    box = (1.0,) * dim
    # half uniform, half in a clump of 1/10 the size: densities differ by 10^D
    pos = np.where((np.arange(n) < n // 2)[:, None], rng.random((n, dim)), 0.45 + 0.1 * rng.random((n, dim)))
    mass = rng.uniform(0.5, 1.5, n) / n
    n_ngb = kernels.equivalent_neighbours(48, dim)
    h = density.host_smoothing_lengths(pos, mass, box, periodic, dim, n_ngb)
    d = pos[:, None, :] - pos[None, :, :]
    if periodic:
        d -= np.round(d)
    r = np.sqrt((d * d).sum(-1))
    norm, vol = kernels.CUBIC_NORM[dim], kernels.UNIT_BALL_VOLUME[dim]

    def excess(hh):   # V_D h^D rho(h) - N_ngb m, rho by brute force (increasing in h)
        q = r / hh[:, None]
        w = np.where(q <= 0.5, 1 - 6 * q**2 + 6 * q**3, np.where(q <= 1, 2 * (1 - q) ** 3, 0.0))
        return vol * norm * (w * mass[None, :]).sum(1) - n_ngb * mass

    lo, hi = np.full(n, 1e-9), np.full(n, 2.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = excess(mid) < 0
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    exact = 0.5 * (lo + hi)
    assert exact.max() / exact.min() > 5   # (the clump: h spans a decade)
    np.testing.assert_allclose(h, exact, rtol=1e-3)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_lattice_density_and_omega(dim):
    """On an unperturbed lattice rho = m / dx^D to the kernel's discretisation error (< 1 %), the same for
    every particle, and omega (grad-h factor) is close to 1."""
    ic, pos, h0, mass, nb = setup(dim, jitter=0.0)
    n_ngb = kernels.equivalent_neighbours(50, dim)
    geom = geometry(nb, pos)
    h = density.solve_h(geom, mass, h0, dim, n_ngb, 1e-12, 60)
    d = density.density_pass(geom, h, mass, jnp.zeros_like(pos), dim, n_ngb)
    rho_exact = float(mass[0]) / (ic.box[0] / {1: 64, 2: 20, 3: 9}[dim]) ** dim
    np.testing.assert_allclose(d.rho, rho_exact, rtol=0.01)
    assert float(jnp.std(d.rho) / jnp.mean(d.rho)) < 1e-10
    assert np.all(np.abs(np.asarray(d.omega) - 1) < 0.2)
    np.testing.assert_allclose(d.divv, 0.0, atol=1e-12)


def test_drho_dh_matches_finite_difference():
    ic, pos, h0, mass, nb = setup(3)
    geom = geometry(nb, pos)
    rho, drho = density.density_sums(geom, h0, mass, 3)
    eps = 1e-6 * h0
    rp, _ = density.density_sums(geom, h0 + eps, mass, 3)
    rm, _ = density.density_sums(geom, h0 - eps, mass, 3)
    np.testing.assert_allclose(drho, (rp - rm) / (2 * eps), rtol=1e-6)


def test_implicit_gradient_of_h_matches_finite_difference():
    """d(sum of h) / d(position of particle 0) through lax.custom_root vs central differences of the solve."""
    ic, pos, h0, mass, nb = setup(2)
    n_ngb = kernels.equivalent_neighbours(50, 2)

    def total_h(p):
        geom = geometry(nb, p)
        return jnp.sum(density.solve_h(geom, mass, h0, 2, n_ngb, 1e-13, 80) ** 2)

    g = jax.grad(total_h)(pos)[0]
    eps = 1e-6
    for axis in range(2):
        e = jnp.zeros_like(pos).at[0, axis].set(eps)
        fd = (total_h(pos + e) - total_h(pos - e)) / (2 * eps)
        assert float(g[axis]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_divergence_and_curl_of_linear_fields(dim):
    """SS06 eq. 19 and the curl estimate on v = A x in an open box, away from the edges: a uniform
    expansion (div = D a, curl = 0) and a rigid rotation about z (div = 0, |curl| = 2 Omega).  The plain
    SPH gradient is not exactly linear-consistent: on a lattice with 50 neighbours it is off by ~1.4 %
    (uniformly), so the tolerance is 2 %."""
    n_side = {2: 24, 3: 12}[dim]
    ic = problems.uniform_lattice(arrangement="cubic", dimension=dim, n_side=n_side, jitter=0.0)
    pos, h0, mass = jnp.asarray(ic.pos), jnp.asarray(ic.h), jnp.asarray(ic.mass)
    nb = neighbours.allocate(ic.box, False, pos, h0 * 1.2, backend="cells")
    n_ngb = kernels.equivalent_neighbours(50, dim)
    geom = geometry(nb, pos)
    h = density.solve_h(geom, mass, h0, dim, n_ngb, 1e-12, 60)
    interior = np.all(np.abs(np.asarray(pos) - 0.5) < 0.5 - 1.05 * float(jnp.max(h)), axis=1)
    assert interior.sum() > 10
    rot = np.zeros((dim, dim))
    rot[0, 1], rot[1, 0] = -0.5, 0.5
    for A, div, curl in ((0.3 * np.eye(dim), 0.3 * dim, 0.0), (rot, 0.0, 1.0)):
        vel = pos @ jnp.asarray(A).T
        d = density.density_pass(geom, h, mass, vel, dim, n_ngb)
        np.testing.assert_allclose(np.asarray(d.divv)[interior], div, rtol=0.02, atol=1e-9)
        np.testing.assert_allclose(np.asarray(d.curl)[interior], curl, rtol=0.02, atol=1e-9)
