"""The analysis module (``jaxsph.analysis``, issue 24 item 2): the SPH-kernel projection against yt's projection
of the same snapshot, its kernel table and mass, the Gaussian smoothing and unsharp mask against analytic
Gaussians, the sound-wave energy of SS06 eq. 35 on a wave of known amplitude, radial profiles against shell
sums done here, bubble tracking, and derivatives of a loss on a map.  float64."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import Config, HydroConfig, Params, Precision, analysis, io
from jaxsph.initial import initial_state


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def test_projected_kernel_is_the_column_of_the_cubic_spline(x64):
    """F(0) = 6 / pi (the line-of-sight integral of 8/pi w through the centre: 2 [int_0^1/2 (1 - 6z^2 + 6z^3)
    + int_1/2^1 2 (1 - z)^3] 8/pi = 2 (3/8) 8/pi); int F 2 pi q dq = 1 to the table's resolution (1e-5)."""
    q = np.linspace(0.0, 1.0, analysis.TABLE_POINTS)
    f = analysis._projected_table()
    assert f[0] == pytest.approx(6 / np.pi, rel=1e-12)
    assert np.trapezoid(f * 2 * np.pi * q, q) == pytest.approx(1.0, abs=1e-5)
    assert float(analysis.projected_kernel(jnp.asarray(1.2))) == 0.0


def _blob(n=4000, seed=1):
    rng = np.random.default_rng(seed)
    pos = np.clip(0.5 + 0.12 * rng.standard_normal((n, 3)), 0.01, 0.99)
    cfg = Config(dimension=3, box=(1.0, 1.0, 1.0), periodic=False, precision=Precision.FLOAT64,
                 hydro=HydroConfig(neighbours=48))
    state, _ = initial_state(cfg, Params(), pos, np.full(n, 1.0 / n), 1.0)
    return cfg, state


@pytest.mark.slow
def test_projection_agrees_with_yt(tmp_path, x64):
    """A Gaussian blob of 4000 particles (h from 2.3 to 26 pixels), projected along z on 64^2 pixels over 0.8 of
    the box, against yt 4's SPH projection (``ProjectionPlot`` of ("gas", "density"), its frb indexed [y, x])
    of the snapshot written by ``io.write_snapshot``: every pixel above 5 % of the peak within 1e-3 (measured
    1.7e-4 max, 1.2e-5 median: the kernel tables), and the mass within the map within 1e-3 of yt's (ours holds
    each particle's mass exactly, yt's the sum of its pixel-centre values)."""
    yt = pytest.importorskip("yt", reason="yt is in the test extra; without it this check cannot run")
    cfg, state = _blob()
    io.write_snapshot(tmp_path / "blob.hdf5", state, cfg)
    ds = yt.load(str(tmp_path / "blob.hdf5"))
    npix, width = 64, 0.8
    plot = yt.ProjectionPlot(ds, "z", ("gas", "density"), center=[0.5, 0.5, 0.5], width=(width, "code_length"),
                             buff_size=(npix, npix))
    ref = np.asarray(plot.frb[("gas", "density")].in_units("code_mass/code_length**2")).T
    pixel = width / npix
    k = analysis.stencil_for(state.h, pixel)
    ours = np.asarray(analysis.project(state.pos, state.h, state.mass, (0.1, 0.9, 0.1, 0.9), npix, 2, k))
    bright = ref > 0.05 * ref.max()
    assert bright.sum() > 500
    assert np.max(np.abs(ours[bright] / ref[bright] - 1)) < 1e-3
    assert abs(ours.sum() / ref.sum() - 1) < 1e-3


def test_projection_holds_the_mass_and_small_particles(x64):
    """Every particle wholly inside the map puts exactly its mass there (to 1e-12), at any resolution: also when
    its kernel misses every pixel centre (h < pixel / 2).  Along x the map is the transpose-free (y, z) plane."""
    pos = jnp.asarray([[0.5, 0.5, 0.5], [0.3, 0.61, 0.7], [0.52, 0.49, 0.2]])
    h = jnp.asarray([0.2, 0.01, 0.05])
    m = jnp.asarray([1.0, 2.0, 0.5])
    for npix in (8, 128):
        img = analysis.project(pos, h, m, (0.0, 1.0, 0.0, 1.0), npix, 2, stencil=analysis.stencil_for(h, 1 / npix))
        assert float(jnp.sum(img)) / npix**2 == pytest.approx(3.5, rel=1e-12)
    img = analysis.project(pos, h, m, (0.0, 1.0, 0.0, 1.0), 64, 0, stencil=16)
    i, j = np.unravel_index(int(jnp.argmax(img)), img.shape)
    assert (i, j) == (int(0.61 * 64), int(0.7 * 64))   # (the small heavy particle, at (y, z) = (0.61, 0.7))


def test_gaussian_smoothing_and_unsharp_mask_of_a_gaussian(x64):
    """A pixelised Gaussian of width s0 smoothed on sigma is the Gaussian of width sqrt(s0^2 + sigma^2) (to 1e-6
    of its peak), flux conserved to 1e-10 far from the edges; its unsharp mask is the difference of the two."""
    n, pixel, s0, sigma = 128, 1.0, 4.0, 6.0
    x = (np.arange(n) + 0.5 - n / 2) * pixel
    r2 = x[:, None] ** 2 + x[None, :] ** 2

    def gauss(s):
        return np.exp(-0.5 * r2 / s**2) / (2 * np.pi * s**2)

    img = jnp.asarray(gauss(s0))
    smooth = np.asarray(analysis.gaussian_smooth(img, pixel, sigma))
    ref = gauss(np.hypot(s0, sigma))
    assert np.max(np.abs(smooth - ref)) < 1e-6 * ref.max()
    assert smooth.sum() == pytest.approx(float(img.sum()), rel=1e-10)
    mask = np.asarray(analysis.unsharp_mask(img, pixel, sigma))
    assert np.max(np.abs(mask - (gauss(s0) - ref))) < 1e-6 * ref.max()
    # normalised: a uniform map stays uniform up to its edges (the plain smoothing halves it at an edge), and a
    # centred Gaussian far from the edges is smoothed as before
    flat = jnp.full((n, n), 2.5)
    import math

    edge = 2.5 * 0.5 * (1 + math.erf(0.5 * pixel / (sigma * math.sqrt(2))))   # (the first pixel's centre)
    assert float(analysis.gaussian_smooth(flat, pixel, sigma)[0, n // 2]) == pytest.approx(edge, rel=1e-2)
    np.testing.assert_allclose(np.asarray(analysis.gaussian_smooth(flat, pixel, sigma, normalise=True)), 2.5,
                               rtol=1e-10)
    assert float(jnp.max(jnp.abs(analysis.unsharp_mask(flat, pixel, sigma, normalise=True)))) < 1e-9
    norm = np.asarray(analysis.gaussian_smooth(img, pixel, sigma, normalise=True))
    assert np.max(np.abs(norm - ref)[32:96, 32:96]) < 1e-6 * ref.max()


def test_sound_wave_energy_of_a_wave_of_known_amplitude(x64):
    """rho = rho0 (1 + eps sin(2 pi x / lambda)) with lambda = 8 pixels and a smoothing on 20 pixels: rho_0 is
    rho0 to ~exp(-(2 pi 20 / 8)^2 / 2), so E_s = rho0 eps^2 sin^2 c^2 and its total rho0 eps^2 c^2 A / 2 to
    1e-3, over the central half and over the whole map (rho_0 is the normalised smoothing, the local mean up to
    the edges: there the wave's phase cut by the edge leaves it within ~eps / (2 pi 20 / 8) of rho0, 3 % of
    eps here, whence 1e-2 for the whole map); and a uniform column has no sound energy, edges included."""
    n, pixel, rho0, eps, c2 = 256, 1.0, 3.0, 0.05, 2.0
    x = (np.arange(n) + 0.5) * pixel
    col = rho0 * (1 + eps * np.sin(2 * np.pi * x / 8.0))[:, None] * np.ones(n)[None, :]
    es, total = analysis.sound_wave_energy(jnp.asarray(col), jnp.full((n, n), c2), pixel, 20.0)
    inner = np.asarray(es)[n // 4: 3 * n // 4, n // 4: 3 * n // 4]
    assert inner.mean() == pytest.approx(rho0 * eps**2 * c2 / 2, rel=1e-3)
    assert float(total) == pytest.approx(rho0 * eps**2 * c2 / 2 * (n * pixel) ** 2, rel=1e-2)
    flat, flat_total = analysis.sound_wave_energy(jnp.full((n, n), rho0), jnp.full((n, n), c2), pixel, 20.0)
    assert float(flat_total) < 1e-20 * rho0 * c2 * (n * pixel) ** 2


def test_radial_profiles_against_shell_sums(x64):
    """Shell masses, mass-weighted means and the density profile against numpy sums over the same shells."""
    rng = np.random.default_rng(3)
    pos = rng.uniform(-1, 1, (5000, 3))
    m = rng.uniform(0.5, 1.5, 5000)
    t = 1 + np.sum(pos**2, axis=1)
    edges = np.array([0.0, 0.2, 0.5, 0.8, 1.0])
    sw, mean = analysis.radial_profile(jnp.asarray(pos), jnp.asarray(t), jnp.asarray(m), (0, 0, 0), edges)
    r = np.linalg.norm(pos, axis=1)
    for k in range(4):
        sel = (r >= edges[k]) & (r < edges[k + 1])
        assert float(sw[k]) == pytest.approx(m[sel].sum(), rel=1e-12)
        assert float(mean[k]) == pytest.approx(np.sum(m[sel] * t[sel]) / m[sel].sum(), rel=1e-12)
    prof = analysis.cluster_profiles(jnp.asarray(pos), jnp.asarray(m), jnp.ones(5000), jnp.ones(5000), (0, 0, 0),
                                     edges, temperature=jnp.asarray(t))
    vol = 4 * np.pi / 3 * (edges[1:] ** 3 - edges[:-1] ** 3)
    assert np.allclose(np.asarray(prof["density"]), np.asarray(sw) / vol, rtol=1e-12)


def test_viscosity_profiles_and_xray_luminosity(x64):
    """sigma^2 of a pure shear v_x = s y is 2 s^2 (sigma_xy = sigma_yx = s), nu = eta / rho; the X-ray
    luminosity of gas at 10^7 K against n_H^2 Lambda V with the KWH96 reference of ``kwh96.py``."""
    from kwh96 import X, hand_lambda

    from jaxsph import cooling
    from jaxsph.state import CoolingConfig, CoolingModel

    n, s = 50, 0.3
    pos = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (n, 3)))
    grad = jnp.zeros((n, 3, 3)).at[:, 0, 1].set(s)
    eta, rho = jnp.full(n, 2.0), jnp.full(n, 4.0)
    prof = analysis.viscosity_profiles(pos, jnp.ones(n), rho, eta, grad, (0, 0, 0), [0.0, 2.0])
    assert float(prof["sigma2"][0]) == pytest.approx(2 * s**2, rel=1e-12)
    assert float(prof["nu"][0]) == pytest.approx(0.5, rel=1e-12) and float(prof["eta"][0]) == pytest.approx(2.0)
    units = {"UnitLength_in_cm": 3.085677581e21, "UnitMass_in_g": 1.98841e43, "UnitVelocity_in_cm_per_s": 1e5}
    cool = CoolingConfig(model=CoolingModel.KWH96, **cooling.constants(units, 5 / 3, X))
    u = cooling.u_of_temperature(cool, jnp.asarray([1e7]))
    lum = analysis.particle_xray(cool, jnp.asarray([1e-3]), jnp.asarray([1e-4]), u, units["UnitLength_in_cm"] ** 3)
    n_h = cool.nh_per_rho * 1e-4
    assert float(lum[0]) == pytest.approx(n_h**2 * hand_lambda(1e7) * 10 * units["UnitLength_in_cm"] ** 3, rel=1e-5)


def test_bubble_tracking():
    pos = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.0, 2.5], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tag = jnp.asarray([1, 1, 2, 0])
    r, n = analysis.bubble_extent(pos, tag, 0, (0, 0, 0))
    assert float(r) == pytest.approx(2.5) and int(n) == 2
    assert int(analysis.bubble_extent(pos, tag, 5, (0, 0, 0))[1]) == 0
    ent = jnp.asarray([10.0, 1.0, 10.0, 1.0])
    assert bool(analysis.bubble_survives(ent, tag, 0, jnp.ones(4), contrast=3.0, fraction=0.5))
    assert not bool(analysis.bubble_survives(ent, tag, 0, jnp.ones(4), contrast=3.0, fraction=0.6))


@pytest.mark.slow
def test_a_loss_on_an_unsharp_masked_map_is_differentiable(x64):
    """The derivative of sum(unsharp(project(m))^2) with respect to the particle positions and smoothing lengths
    against central differences, to 1e-5 (the kernel table is piecewise linear: the step is kept within one
    of its intervals' worth of change)."""
    cfg, state = _blob(n=300, seed=4)
    pos, h, m = state.pos, state.h, state.mass

    def loss(p, hh):
        img = analysis.project(p, hh, m, (0.1, 0.9, 0.1, 0.9), 24, 2, stencil=12, chunk=512)
        return jnp.sum(analysis.unsharp_mask(img, 0.8 / 24, 0.1) ** 2)

    gp, gh = jax.jit(jax.grad(loss, argnums=(0, 1)))(pos, h)
    loss = jax.jit(loss)
    d = 1e-7
    for i, axis in ((5, 0), (77, 1), (200, 0)):
        e = jnp.zeros_like(pos).at[i, axis].set(d)
        fd = (loss(pos + e, h) - loss(pos - e, h)) / (2 * d)
        assert float(gp[i, axis]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8 * abs(float(loss(pos, h))))
    i = 42
    e = jnp.zeros_like(h).at[i].set(d)
    fd = (loss(pos, h + e) - loss(pos, h - e)) / (2 * d)
    assert float(gh[i]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8 * abs(float(loss(pos, h))))



def test_an_xray_map_target(x64):
    """``xray_map_target``: its residuals vanish on the state it observed, equal (unsharp(project(L)) - observed)
    / scale on another (L: ``particle_xray`` of each particle, the maps in erg/s per pixel), and are
    differentiable in the entropies (the temperature's derivative included: central differences to 1e-7);
    bad extents and a run without cooling constants are refused with the reason."""
    from kwh96 import X

    from jaxsph import cooling, xray_map_target
    from jaxsph.state import CoolingConfig, CoolingModel

    cfg, state = _blob(n=300, seed=5)
    units = {"UnitLength_in_cm": 3.085677581e21, "UnitMass_in_g": 1.98841e43, "UnitVelocity_in_cm_per_s": 1e5}
    cool = CoolingConfig(model=CoolingModel.KWH96, **cooling.constants(units, 5 / 3, X))
    # a hot gas: u of ~1e7 K in these units
    state = state.replace(entropy=state.entropy * 2e9, rho=state.rho * 1e-6, mass=state.mass * 1e-6)
    ext = (0.1, 0.9, 0.1, 0.9)
    tgt = xray_map_target(cfg, [state], ext, 16, smooth=0.1, cooling=cool, unit_volume_cm3=2.9379989e64)
    assert tgt.count() == 256 and float(tgt.scale) > 0
    assert float(jnp.max(jnp.abs(tgt.residuals(cfg, [state])))) == 0.0
    warmer = state.replace(entropy=state.entropy * (1 + 0.1 * state.pos[:, 0]))
    u = warmer.entropy * warmer.rho ** (2 / 3) / (2 / 3)
    lum = analysis.particle_xray(cool, warmer.mass, warmer.rho, u, 2.9379989e64)
    img = analysis.unsharp_mask(analysis.project(warmer.pos, warmer.h, lum, ext, 16, 2, stencil=tgt.stencil),
                                0.05, 0.1)
    np.testing.assert_allclose(np.asarray(tgt.residuals(cfg, [warmer])),
                               np.asarray((img - tgt.observed[0]) / tgt.scale).reshape(-1), rtol=1e-10, atol=1e-12)

    @jax.jit
    def loss(a):
        return jnp.sum(tgt.residuals(cfg, [state.replace(entropy=a)]) ** 2)

    a = warmer.entropy
    d = np.random.default_rng(2).normal(size=a.shape) * a
    g = float(jnp.sum(jax.grad(loss)(a) * d))
    eps = 1e-6
    fd = (float(loss(a + eps * d)) - float(loss(a - eps * d))) / (2 * eps)
    assert g != 0 and fd == pytest.approx(g, rel=1e-7)
    with pytest.raises(ValueError, match="a square"):
        xray_map_target(cfg, [state], (0.1, 0.9, 0.1, 0.5), 16, smooth=0.1, cooling=cool)
    with pytest.raises(ValueError, match="cooling function's constants"):
        xray_map_target(cfg, [state], ext, 16, smooth=0.1)
