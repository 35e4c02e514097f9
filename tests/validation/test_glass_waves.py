"""A travelling sound wave (amplitude 1e-3) on a relaxed glass (``jaxsph.glass``, issue 27): 3-D, float64, AV off,
32 spacings per wavelength, 8 across (2048 particles), N_ngb = 50, sound speed 1 (period 1), the glass of seed 0.

The reference is linear acoustics (as in test_sound_waves.py): without viscosity the wave keeps its amplitude,
with shear viscosity eta and bulk viscosity zeta its velocity amplitude decays as exp(-Gamma t),
Gamma = k^2 (4 eta / 3 + zeta) / (2 rho).

What a glass does to the wave (docs/validation.md, "Glasses"), measured with ``diagnostics.travelling_waves``
(the mode amplitude split into a forward and a backward wave, one period at a time): the wave travels 3.4 %
faster than c (an SPH glass is slightly rigid: fcc's wave is 0.1 % slow), its disorder scatters it back (a
backward wave growing to 9 % of it in five periods) and into particle noise, and the forward wave loses 2.9 %
from the first period to the fifth -- the issue's 1 % is not met on a glass at this resolution.  The
scattering is linear and the same with and without viscosity, so the viscous damping rate is measured against
the inviscid run on the same glass, a(t; eta) / a(t; 0), as well as on its own.
"""
import numpy as np
import pytest

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, diagnostics, problems, simulate
from jaxsph.state import ViscosityConfig, ViscosityModel

RESOLUTION = 32
AMPLITUDE = 1e-3
EVERY = 0.125


def run_wave(t_end, eta=0.0, zeta=0.0):
    ic = problems.sound_wave(resolution=RESOLUTION, amplitude=AMPLITUDE, arrangement="glass")
    viscous = eta > 0 or zeta > 0
    config = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS),
                    viscosity=ViscosityConfig(model=ViscosityModel.CONSTANT) if viscous else ViscosityConfig())
    snaps, _ = simulate(config, Params(alpha=0.0, eta=eta, zeta=zeta), ic,
                        list(np.arange(EVERY, t_end + 1e-9, EVERY)))
    t = np.array([float(s.time) for s in snaps])
    modes = [diagnostics.wave_mode(s.pos, s.vel, s.mass, ic.meta["k"]) for s in snaps]
    return t, np.array([m["amplitude"] for m in modes]), np.array([m["noise"] for m in modes])


@pytest.fixture(scope="module")
def inviscid():
    return run_wave(5.0)


def test_on_a_glass_the_wave_travels_scatters_and_keeps_most_of_its_amplitude(inviscid):
    t, a, noise = inviscid
    # (the Fourier sum of A cos k x over a glass's positions is A to 3e-5, not exactly as over lattice layers)
    assert abs(a[0]) == pytest.approx(AMPLITUDE, rel=1e-4)
    waves = diagnostics.travelling_waves(t, a, 1.0)
    k = 2 * np.pi
    # the glass's sound speed: measured +3.4 % (fcc: -0.1 %)
    assert waves["omega"] / k == pytest.approx(1.0, abs=0.05)
    forward, backward = waves["forward"], waves["backward"]
    # the forward wave, period by period: measured 1.0134, 1.0068, 0.9995, 0.9920, 0.9844 x 1e-3 (-2.9 %)
    assert np.all(np.diff(forward) < 0)
    assert forward[-1] / forward[0] == pytest.approx(1.0, abs=0.05)
    # scattered back: measured 1.1 %, 2.4 %, 4.6 %, 6.9 %, 9.2 % of the wave (growing: a coherent scattering)
    assert backward[0] < 0.03 * AMPLITUDE and 0.03 * AMPLITUDE < backward[-1] < 0.15 * AMPLITUDE
    # the two waves explain the mode: residual measured 1.6e-5 (1.6 %)
    assert waves["residual"].max() < 0.05 * AMPLITUDE
    # scattered into noise: measured 1.9e-4 c at t = 5 (a fifth of the wave); 0 at t = 0 (the glass is still)
    assert noise[0] < 1e-3 * AMPLITUDE
    assert np.max(noise) < 0.3 * AMPLITUDE


@pytest.mark.parametrize("eta, zeta", [(0.002, 0.0), (0.0, 0.003)], ids=["shear", "bulk"])
def test_viscosity_damps_the_wave_on_a_glass_at_the_linear_acoustics_rate(inviscid, eta, zeta):
    t, amp, _ = run_wave(2.0, eta=eta, zeta=zeta)
    t0, amp0, _ = inviscid
    amp, amp0 = np.abs(amp), np.abs(amp0)
    k, rho = 2 * np.pi, 1.0
    gamma_ref = k**2 * (4 * eta / 3 + zeta) / (2 * rho)
    n = len(t)
    assert np.allclose(t, t0[:n])
    # against the inviscid run on the same glass: measured +0.6 % (shear), +1.3 % (bulk) -- an isotropic
    # glass has no lattice-sum bias (fcc: +2.6 %)
    rate = -np.polyfit(t, np.log(amp / amp0[:n]), 1)[0]
    assert rate == pytest.approx(gamma_ref, rel=0.03)
    # on its own the glass's scattering adds to it: measured +12.8 % and +12.2 %
    raw = -np.polyfit(t, np.log(amp), 1)[0]
    assert raw == pytest.approx(gamma_ref, rel=0.2)
