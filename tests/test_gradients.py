"""jax.grad through a whole run with respect to the artificial-viscosity alpha, against central finite
differences (float64)."""
import jax
import jax.numpy as jnp
import pytest

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, initial_state, problems
from jaxsph.runner import run_steps


def test_grad_alpha_through_60_step_run():
    ic = problems.sod(dimension=1, resolution=100, half_length=1.0, gamma=1.4)
    cfg = Config(dimension=1, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(gamma=1.4, neighbour_backend=NeighbourBackend.CELLS), balsara=False)
    with cfg.precision_scope():
        state, nb = initial_state(cfg, Params(alpha=0.8), ic.pos, ic.mass, ic.u, h=ic.h)

        def loss(alpha):
            st, _, info = run_steps(cfg, state, nb, Params(alpha=alpha), 60, checkpoint_every=20)
            # total thermal energy generated + kinetic energy: both depend on alpha through the shock
            return jnp.sum(st.mass * st.entropy) + jnp.sum(st.mass * st.vel[:, 0] ** 2), info

        vg = jax.jit(jax.value_and_grad(loss, has_aux=True))   # finite differences from its values too
        alpha = jnp.asarray(0.8)
        (value, info), grad = vg(alpha)
        assert not bool(jnp.any(info.invalid))
        assert int(jnp.sum(info.rebuilt)) >= 1  # the gradient crosses neighbour rebuilds
        eps = 1e-5
        fd = (vg(alpha + eps)[0][0] - vg(alpha - eps)[0][0]) / (2 * eps)
        assert jnp.isfinite(grad) and float(grad) != 0.0
        assert float(grad) == pytest.approx(float(fd), rel=1e-4)


def test_grad_viscosity_coefficients_through_a_run():
    """d(loss)/d eta, d zeta (constant model) and d f (Braginskii) through a 40-step 2-D run of a shear wave
    with a compressive part, against central finite differences (float64, relative 1e-4)."""
    from jaxsph.state import ViscosityConfig, ViscosityModel

    ic = problems.shear_wave(dimension=2, resolution=16, amplitude=0.1, compressive_amplitude=0.05,
                             sound_speed=0.5)
    # scale the Braginskii constant so that eta ~ 0.05 at this gas's w = P/rho (a unit system where it is)
    w = 0.5**2 / (5 / 3)
    brag = ViscosityConfig(model=ViscosityModel.BRAGINSKII, braginskii_eta=0.05 / w**2.5,
                           mfp_coefficient=0.02 / w**2, saturation=True)  # lambda_i ~ 0.02 rho^-1
    # eta and zeta in one compiled gradient; finite differences from the same compiled function's values
    cases = [(ViscosityConfig(model=ViscosityModel.CONSTANT), ("eta", "zeta"), Params(alpha=0.0, eta=0.05, zeta=0.03)),
             (brag, ("suppression",), Params(alpha=0.0, suppression=0.7, zeta=0.0))]
    for visc, names, p0 in cases:
        cfg = Config(dimension=2, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                     hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS), balsara=False, viscosity=visc)
        with cfg.precision_scope():
            state, nb = initial_state(cfg, p0, ic.pos, ic.mass, ic.u, vel=ic.vel, h=ic.h)

            def loss(x):
                params = Params(**{**vars(p0), **dict(zip(names, x))})
                st, _, info = run_steps(cfg, state, nb, params, 40, checkpoint_every=20)
                return jnp.sum(st.mass * st.vel[:, 0] ** 2) + jnp.sum(st.mass * st.entropy), info

            vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
            x0 = jnp.asarray([float(getattr(p0, n)) for n in names])
            (value, info), grad = vg(x0)
            assert not bool(jnp.any(info.invalid))
            for k, name in enumerate(names):
                eps = 1e-5 * float(x0[k])
                fd = (vg(x0.at[k].add(eps))[0][0] - vg(x0.at[k].add(-eps))[0][0]) / (2 * eps)
                assert jnp.isfinite(grad[k]) and float(grad[k]) != 0.0
                assert float(grad[k]) == pytest.approx(float(fd), rel=1e-4), name


def test_adjoints_agree():
    """The three reverse-mode strategies of DifferentiableRun ("checkpoint": chunks with the step's pair
    passes rematerialised; "recursive": equinox's checkpointed loop without; "none": every step stored) give
    the same gradient in alpha and in a perturbation of the initial positions and velocities, to round-off,
    and central differences give it too (float64, 1-D shock tube, 24 steps across neighbour rebuilds).

    The tube's lattice is jittered and its gas given random velocities: at a lattice at rest the loss is not
    differentiable in the positions and velocities -- every pair of a uniform region ties for the signal
    velocity's maximum (the time step), and min(w_ij, 0) has its kink at w = 0 -- so there the adjoints
    (JAX's rule averages over tied maxima) and central differences (the mean of the one-sided slopes)
    disagree by up to tens of per cent.  The h solve is converged to 1e-12 so that central differences are
    not limited by its tolerance (at 1e-6 they scatter by ~7 % in the position derivative; the adjoints
    still agree with each other to round-off)."""
    import numpy as np

    from jaxsph.differentiable import DifferentiableRun

    ic = problems.sod(dimension=1, resolution=100, half_length=1.0, gamma=1.4)
    cfg = Config(dimension=1, box=ic.box, periodic=True, precision=Precision.FLOAT64, balsara=False,
                 hydro=HydroConfig(gamma=1.4, neighbour_backend=NeighbourBackend.CELLS, h_tolerance=1e-12))
    rng = np.random.default_rng(1)
    spacing = float(np.diff(np.sort(ic.pos[:, 0])).min())
    pos0 = ic.pos + 0.05 * spacing * rng.uniform(-1.0, 1.0, ic.pos.shape)
    vel0 = 0.05 * rng.normal(size=ic.pos.shape)
    with cfg.precision_scope():
        state, nb = initial_state(cfg, Params(alpha=0.8), pos0, ic.mass, ic.u, vel=vel0)
        dx = jnp.asarray(1e-3 * rng.normal(size=state.pos.shape))
        dv = jnp.asarray(0.1 * rng.normal(size=state.vel.shape))
        grads = {}
        for adjoint, k in (("checkpoint", 8), ("recursive", 5), ("none", None)):
            run = DifferentiableRun(cfg, state, nb, [1e6], steps=[24], adjoint=adjoint, checkpoint_every=k)

            def loss(alpha, e):
                st = state.replace(pos=state.pos + e * dx, vel=state.vel + e * dv)
                states, info = run.raw(Params(alpha=alpha), st)
                fin = states[-1]
                return jnp.sum(fin.mass * fin.entropy) + jnp.sum(fin.mass * fin.vel[:, 0] ** 2), info

            vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
            (value, info), g = vg(jnp.asarray(0.8), jnp.asarray(0.0))
            # (the output time 1e6 is never reached: exactly 24 steps)
            assert not bool(info.invalid) and bool(info.finite)
            assert int(info.steps[0]) == 24 and int(info.nbrs.rebuilds) > int(nb.rebuilds)
            grads[adjoint] = (float(value), float(g[0]), float(g[1]))
        assert all(np.isfinite(grads["none"])) and grads["none"][1] != 0.0 and grads["none"][2] != 0.0
        for adjoint in ("checkpoint", "recursive"):
            np.testing.assert_allclose(grads[adjoint], grads["none"], rtol=1e-9, err_msg=adjoint)
        # central differences of the "none" run's loss (its compiled value): step 1e-5 (round-off of the
        # difference ~1e-16 / 1e-5 relative, truncation ~1e-10 at this curvature)
        eps = 1e-5
        value = lambda a, e: float(vg(jnp.asarray(a), jnp.asarray(e))[0][0])
        fd_alpha = (value(0.8 + eps, 0.0) - value(0.8 - eps, 0.0)) / (2 * eps)
        fd_e = (value(0.8, eps) - value(0.8, -eps)) / (2 * eps)
        print(f"alpha: AD {grads['none'][1]:.10g}, FD {fd_alpha:.10g}; e: AD {grads['none'][2]:.10g}, FD {fd_e:.10g}")
        assert grads["none"][1] == pytest.approx(fd_alpha, rel=1e-6)
        assert grads["none"][2] == pytest.approx(fd_e, rel=1e-6)
