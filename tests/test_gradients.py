"""jax.grad through a whole run with respect to the artificial-viscosity alpha, against central finite
differences (float64)."""
import jax
import jax.numpy as jnp
import pytest

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, integrate, problems
from jaxsph.simulate import run_steps


def test_grad_alpha_through_60_step_run():
    ic = problems.sod(dimension=1, resolution=100, half_length=1.0, gamma=1.4)
    cfg = Config(dimension=1, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                 hydro=HydroConfig(gamma=1.4, neighbour_backend=NeighbourBackend.CELLS), balsara=False)
    with cfg.precision_scope():
        state, nb = integrate.initial_state(cfg, Params(alpha=0.8), ic.pos, ic.mass, ic.u, h=ic.h)

        @jax.jit
        def loss(alpha):
            st, _, info = run_steps(cfg, state, nb, Params(alpha=alpha), 60, checkpoint_every=20)
            # total thermal energy generated + kinetic energy: both depend on alpha through the shock
            return jnp.sum(st.mass * st.entropy) + jnp.sum(st.mass * st.vel[:, 0] ** 2), info

        alpha = jnp.asarray(0.8)
        (value, info), grad = jax.value_and_grad(loss, has_aux=True)(alpha)
        assert not bool(jnp.any(info.invalid))
        assert int(jnp.sum(info.rebuilt)) >= 1  # the gradient crosses neighbour rebuilds
        eps = 1e-5
        fd = (loss(alpha + eps)[0] - loss(alpha - eps)[0]) / (2 * eps)
        assert jnp.isfinite(grad) and float(grad) != 0.0
        assert float(grad) == pytest.approx(float(fd), rel=1e-4)
