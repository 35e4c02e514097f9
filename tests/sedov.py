"""The Sedov-Taylor point explosion in 3 D, independent of jaxsph: the self-similar ODEs integrated inward
from the strong-shock jump conditions, and the energy integral that fixes xi(gamma).

With lambda = r / R(t), R = xi (E t^2 / rho0)^(1/5), U = dR/dt = 2 R / (5 t): v = U phi(lambda),
rho = rho0 psi(lambda), p = rho0 U^2 pi(lambda).  The Euler equations become (phi - lambda) psi' + psi phi' =
-2 psi phi / lambda, (phi - lambda) phi' + pi' / psi = 3/2 phi, (phi - lambda) (pi' - gamma pi psi' / psi) = 3 pi,
with psi(1) = (gamma+1)/(gamma-1), phi(1) = pi(1) = 2/(gamma+1) behind a strong shock, and
E = (16 pi / 25) rho0 R^5 / t^2 I, I = int_0^1 lambda^2 (psi phi^2 / 2 + pi / (gamma - 1)) dlambda, so
xi = (16 pi I / 25)^(-1/5).  Known values (Sedov 1959; Kamm & Timmes 2007): xi(1.4) = 1.0328, xi(5/3) = 1.1517.
"""
import numpy as np
from scipy.integrate import solve_ivp


def _rhs(lam, y, gamma):
    psi, phi, pi = y
    d = phi - lam
    a = np.array([[d, psi, 0.0], [0.0, d, 1.0 / psi], [-gamma * pi * d / psi, 0.0, d]])
    b = np.array([-2.0 * psi * phi / lam, 1.5 * phi, 3.0 * pi])
    return np.linalg.solve(a, b)


class Sedov:
    """xi(gamma) and the self-similar profiles (density, velocity, pressure) at time t for energy E in a
    uniform medium of density rho0 (3 D, zero counter-pressure)."""

    def __init__(self, gamma: float, lam_min: float = 1e-4):
        self.gamma = gamma
        y1 = [(gamma + 1) / (gamma - 1), 2 / (gamma + 1), 2 / (gamma + 1)]
        sol = solve_ivp(_rhs, (1.0, lam_min), y1, args=(gamma,), rtol=1e-10, atol=1e-13, dense_output=True)
        self._sol = sol
        lam = np.linspace(lam_min, 1.0, 20001)
        psi, phi, pi = sol.sol(lam)
        integrand = lam**2 * (0.5 * psi * phi**2 + pi / (gamma - 1))
        self.energy_integral = float(np.trapezoid(integrand, lam))
        self.xi = (16 * np.pi * self.energy_integral / 25) ** -0.2

    def radius(self, t, energy=1.0, rho0=1.0):
        return self.xi * (energy * t**2 / rho0) ** 0.2

    def profiles(self, r, t, energy=1.0, rho0=1.0):
        """(rho, v_r, p) at radii r (behind the shock: the self-similar solution; outside: rho0, 0, 0)."""
        r = np.asarray(r, float)
        big_r = self.radius(t, energy, rho0)
        u = 0.4 * big_r / t
        lam = r / big_r
        inside = (lam < 1.0) & (lam > self._sol.t[-1])
        psi, phi, pi = self._sol.sol(np.clip(lam, self._sol.t[-1], 1.0))
        rho = np.where(inside, rho0 * psi, rho0)
        v = np.where(inside, u * phi, 0.0)
        p = np.where(inside, rho0 * u**2 * pi, 0.0)
        return rho, v, p


# --- measures of an SPH blast (used by tests/test_timebins.py and benchmarks/sedov.py) ------------------------

def shock_radius(state, centre, spacing):
    """The outermost radius where the radially binned density (bins of half a spacing) falls through the
    midpoint of its peak and the ambient density: the shock's middle, where SPH smears it symmetrically."""
    r = np.linalg.norm(np.asarray(state.pos, np.float64) - np.asarray(centre), axis=1)
    rho = np.asarray(state.rho, np.float64)
    edges = np.arange(0.0, r.max(), 0.5 * spacing)
    k = np.digitize(r, edges) - 1
    count = np.bincount(k, minlength=edges.size)
    prof = np.bincount(k, weights=rho, minlength=edges.size) / np.maximum(count, 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    prof = prof[:mid.size]
    top = int(np.argmax(prof))
    half = 0.5 * (prof[top] + 1.0)
    j = top + int(np.nonzero(prof[top:] < half)[0][0])
    return mid[j - 1] + (half - prof[j - 1]) * (mid[j] - mid[j - 1]) / (prof[j] - prof[j - 1])


def blast_energy(state, gamma):
    rho, a, m = (np.asarray(x, np.float64) for x in (state.rho, state.entropy, state.mass))
    v = np.asarray(state.vel, np.float64)
    return float(np.sum(m * (0.5 * np.sum(v * v, axis=1) + a * rho ** (gamma - 1) / (gamma - 1))))
