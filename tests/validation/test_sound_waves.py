"""A travelling sound wave (amplitude 1e-3) on the particle arrangements of ``jaxsph.arrangements`` (issue 27),
3-D, float64, AV off, 32 particle spacings per wavelength, N_ngb = 50, sound speed 1 (period 1).

SS06's viscous operator and its kernel-gradient-corrected form (``viscosity.gradient_correction``).  The
reference is linear acoustics, written here: the wave keeps its amplitude without viscosity, and with shear
viscosity eta and bulk viscosity zeta its velocity amplitude decays as exp(-Gamma t),
Gamma = k^2 (4 eta / 3 + zeta) / (2 rho) (Landau & Lifshitz, Fluid Mechanics, sec. 79).  The amplitude is the
wave's Fourier component of v_x (``diagnostics.wave_mode``), whatever its phase.

On the simple cubic lattice the same wave does not survive: the lattice melts (velocity noise of several per
cent of the sound speed by t = 3, tens of times the wave), which ``wave_mode``'s noise detects.
"""
import numpy as np
import pytest

from jaxsph import Config, HydroConfig, NeighbourBackend, Params, Precision, diagnostics, problems, simulate
from jaxsph.state import ViscosityConfig, ViscosityModel

RESOLUTION = 32
AMPLITUDE = 1e-3


def run_wave(arrangement, t_end, eta=0.0, zeta=0.0, every=0.25, correction=False):
    ic = problems.sound_wave(resolution=RESOLUTION, amplitude=AMPLITUDE, arrangement=arrangement)
    viscous = eta > 0 or zeta > 0
    visc = ViscosityConfig(model=ViscosityModel.CONSTANT, gradient_correction=correction)
    config = Config(dimension=3, box=ic.box, periodic=True, precision=Precision.FLOAT64,
                    hydro=HydroConfig(neighbour_backend=NeighbourBackend.CELLS),
                    viscosity=visc if viscous else ViscosityConfig())
    times = list(np.arange(every, t_end + 1e-9, every))
    snaps, _ = simulate(config, Params(alpha=0.0, eta=eta, zeta=zeta), ic, times)
    t = np.array([float(s.time) for s in snaps])
    modes = [diagnostics.wave_mode(s.pos, s.vel, s.mass, ic.meta["k"]) for s in snaps]
    return t, np.array([abs(m["amplitude"]) for m in modes]), np.array([m["noise"] for m in modes])


def test_the_wave_keeps_its_amplitude_on_an_fcc_lattice_over_five_periods():
    t, amp, noise = run_wave("fcc", 5.0)
    assert amp[0] == pytest.approx(AMPLITUDE, rel=1e-6)     # (sound speed 1: velocity amplitude = A c)
    assert np.max(np.abs(amp / amp[0] - 1)) < 0.01            # measured: 1.6e-4 at t = 5
    # what is not the wave (its nonlinear harmonics, lattice noise) stays far below it: measured 1.3e-5
    assert np.max(noise) < 0.05 * AMPLITUDE


@pytest.mark.parametrize("correction, tolerance", [(False, 0.03), (True, 0.015)], ids=["ss06", "corrected"])
@pytest.mark.parametrize("eta, zeta", [(0.002, 0.0), (0.0, 0.003)], ids=["shear", "bulk"])
def test_viscosity_damps_the_wave_at_the_linear_acoustics_rate_on_an_fcc_lattice(eta, zeta, correction, tolerance):
    t, amp, _ = run_wave("fcc", 2.0, eta=eta, zeta=zeta, correction=correction)
    k, rho = 2 * np.pi, 1.0
    gamma_ref = k**2 * (4 * eta / 3 + zeta) / (2 * rho)
    rate = -np.polyfit(t, np.log(amp), 1)[0]
    # measured, SS06's operator: +2.6 % for both; +3.6 % at 64 per wavelength: twice the fcc lattice sum's
    # error of one gradient, which resolution does not remove.  With the kernel-gradient correction: -0.9 %
    # for both, +0.07 % at 64 per wavelength (the O((k h)^2) error) (docs/validation.md)
    assert rate == pytest.approx(gamma_ref, rel=tolerance)


def test_the_cubic_lattice_melts_under_the_same_wave():
    t, amp, noise = run_wave("cubic", 3.0, every=0.5)
    # measured: noise 1.6e-6 at t = 1, 7e-5 at t = 2, 6.1e-2 at t = 3 (61x the wave)
    assert noise[t <= 1.0].max() < 0.01 * AMPLITUDE
    assert noise[-1] > 10 * AMPLITUDE
