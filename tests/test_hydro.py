"""Hydro accelerations and entropy sources (Springel 2005 eq. 7, SS06 eqs. 28-30): rest, symmetry,
conservation.  float64."""
import dataclasses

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
    density,
    hydro,
    initial_state,
    integrate,
    kernels,
    problems,
)
from jaxsph.pairwise import geometry


@pytest.fixture(autouse=True, scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def build(dim, jitter, velocity=0.0, balsara=True, seed=0):
    n_side = {1: 64, 2: 20, 3: 10}[dim]
    ic = problems.uniform_lattice(arrangement="cubic",
                                  dimension=dim, n_side=n_side, jitter=jitter, velocity_amplitude=velocity,
                                  seed=seed)
    cfg = Config(dimension=dim, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS), balsara=balsara)
    # a non-uniform entropy makes the pressure forces non-trivial
    rng = np.random.default_rng(seed + 1)
    u = ic.u * (1 + 0.3 * rng.uniform(size=ic.u.shape)) if jitter else ic.u
    state, nb = initial_state(cfg, Params(alpha=1.0), ic.pos, ic.mass, u, vel=ic.vel, h=ic.h)
    return cfg, state, nb


@pytest.mark.parametrize("dim", [pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow), 3])
def test_lattice_at_rest_stays_at_rest(dim):
    cfg, state, nb = build(dim, jitter=0.0)
    p = state.pressure(cfg.hydro.gamma)
    scale = float(jnp.max(p / (state.rho * state.h)))  # pressure-gradient acceleration scale P / (rho h)
    assert float(jnp.max(jnp.abs(state.accel))) <= 1e-10 * scale
    step = jax.jit(integrate.make_step(cfg))
    params = Params(alpha=1.0)
    for _ in range(5):
        state, nb, info = step(state, nb, params)
    assert float(jnp.max(jnp.abs(state.vel))) <= 1e-10 * scale * float(state.time)
    np.testing.assert_allclose(state.entropy, state.entropy[0], rtol=1e-12)


@pytest.mark.parametrize("dim", [pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow), 3])
def test_momentum_conservation_and_entropy_source(dim):
    """Random positions, velocities and entropies: sum m a = 0 to round-off (the pair force is written once,
    antisymmetrically) and dA/dt >= 0 for every particle (SS06 eq. 29 with Pi_ij >= 0)."""
    cfg, state, nb = build(dim, jitter=0.6, velocity=0.5)
    ma = jnp.sum(state.mass[:, None] * state.accel, axis=0)
    scale = jnp.sum(state.mass[:, None] * jnp.abs(state.accel), axis=0)
    assert np.all(np.abs(np.asarray(ma)) <= 1e-13 * np.asarray(scale))
    assert bool(jnp.all(state.entropy_rate >= 0))
    assert float(jnp.max(state.entropy_rate)) > 0
    # energy: with the exact rates, d/dt (E_kin + E_therm) = sum m v.a + sum m dA/dt rho^(g-1)/(g-1) + grad-h
    # terms; its pressure part cancels -- checked over a whole run in the shock-tube validation.


def test_pair_term_is_antisymmetric():
    """The contribution of each pair to i is minus that to j (swap i and j in the list: accelerations equal)."""
    cfg, state, nb = build(3, jitter=0.6, velocity=0.5)
    swapped = dataclasses.replace(nb, i=nb.j, j=nb.i)
    n_ngb = kernels.equivalent_neighbours(50, 3)
    out = []
    for lst in (nb, swapped):
        geom = geometry(lst, state.pos)
        dens = density.density_pass(geom, state.h, state.mass, state.vel, 3, n_ngb)
        f = hydro.forces(cfg, geom, state.vel, state.mass, state.entropy, state.h, dens, Params(alpha=1.0),
                         state.boundary)
        out.append(f)
    np.testing.assert_allclose(out[0].accel, out[1].accel, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out[0].entropy_rate, out[1].entropy_rate, rtol=1e-10, atol=1e-14)


def test_balsara_switch_suppresses_av_in_shear():
    """A pure shear flow v_x = U sin(2 pi y): with the Balsara switch the AV heating is strongly reduced."""
    ic = problems.uniform_lattice(arrangement="cubic", dimension=2, n_side=24, jitter=0.0)
    vel = np.zeros_like(ic.pos)
    vel[:, 0] = 0.3 * np.sin(2 * np.pi * ic.pos[:, 1])
    rates = {}
    for bal in (False, True):
        cfg = Config(dimension=2, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                     hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS), balsara=bal)
        state, _ = initial_state(cfg, Params(alpha=1.0), ic.pos, ic.mass, ic.u, vel=vel, h=ic.h)
        rates[bal] = float(jnp.sum(state.entropy_rate))
    assert rates[False] > 0
    assert rates[True] < 0.05 * rates[False]


@pytest.mark.parametrize("visc", [False, True])
def test_passes_by_blocks_equal_whole_list_passes(visc, monkeypatch):
    """The h solve's sums, the density pass (div/curl, or the velocity-gradient tensor with physical
    viscosity) and the force pass taken by blocks of 1000 pairs (pairwise.reduce_pairs, as for lists of
    millions of pairs) equal the same passes over the whole list of a 10^3 particle set (~7e4 pairs in a
    random order; random positions, velocities and entropies) to round-off, and so does the derivative of the
    accelerations in the velocities (reverse mode through the loop over blocks)."""
    from jaxsph import pairwise
    from jaxsph.state import ViscosityConfig, ViscosityModel

    cfg, state, nb = build(3, jitter=0.6, velocity=0.5)
    if visc:
        cfg = dataclasses.replace(cfg, viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT))
    params = Params(alpha=1.0, eta=0.02 if visc else 0.0, zeta=0.01 if visc else 0.0)
    # the list's pairs in a random order, so that its padding is not all in the last block, whose start is
    # shifted back over pairs the previous block took (the sums do not depend on the order)
    perm = jnp.asarray(np.random.default_rng(2).permutation(nb.i.shape[0]))
    geom = geometry(dataclasses.replace(nb, i=nb.i[perm], j=nb.j[perm]), state.pos)
    assert geom.r.shape[0] > 20 * 1000 and geom.r.shape[0] % 1000
    n_ngb = kernels.equivalent_neighbours(50, 3)

    def passes(vel):
        sums = density.density_sums(geom, state.h, state.mass, 3)
        dens = density.density_pass(geom, state.h, state.mass, vel, 3, n_ngb, visc)
        f = hydro.forces(cfg, geom, vel, state.mass, state.entropy, state.h, dens, params, state.boundary)
        return sums, dens, f

    def loss(vel):
        return jnp.sum(passes(vel)[2].accel * jnp.cos(state.pos))

    def run():   # (fresh functions each time: jit would reuse a trace of the same function object)
        return jax.jit(lambda v: passes(v))(state.vel), jax.jit(jax.grad(lambda v: loss(v)))(state.vel)

    whole = run()
    monkeypatch.setattr(pairwise, "PAIR_BLOCK", 1000)
    monkeypatch.setattr(pairwise, "BLOCKED_ABOVE", 1000)
    blocks = run()
    leaves_w, leaves_b = jax.tree_util.tree_leaves_with_path(whole), jax.tree_util.tree_leaves(blocks)
    assert len(leaves_w) == len(leaves_b) >= 10
    for (path, a), b in zip(leaves_w, leaves_b):
        name = jax.tree_util.keystr(path)
        # (the h condition's residual is V h^3 rho / (N m) - 1: round-off of O(1) numbers)
        scale = 1.0 if name.endswith("residual") else float(jnp.max(jnp.abs(a)))
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-12 * scale,
                                   err_msg=name)
    assert float(jnp.max(jnp.abs(whole[1]))) > 0
