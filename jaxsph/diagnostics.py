"""Conserved totals for logs, statistics.csv, ``info`` and tests (host-side numpy, float64 accumulation).

One implementation for a run's ``State`` (``totals``) and a snapshot's datasets (``info``): ``kind_totals`` of
each particle kind, summed by ``combine_totals``.  Imports no jax (``info`` uses it).
"""
from __future__ import annotations

import math

import numpy as np

STATISTICS_COLUMNS = ["step", "time", "dt", "E_kin", "E_therm", "E_pot", "E_total", "E_radiated", "E_injected",
                      "E_starformation", "M_stars", "px", "py", "pz", "Lx", "Ly", "Lz", "h_min", "h_max",
                      "neighbour_rebuilds"]


def _vec3(a):
    a = np.asarray(a, np.float64)
    out = np.zeros((a.shape[0], 3))
    out[:, : a.shape[1]] = a
    return out


def kind_totals(m, vel, pos, phi_self=None, phi_ext=None, u=None) -> dict:
    """Totals of one particle kind from its arrays (code units): mass M, E_kin, E_therm (sum m u; None without
    ``u``, the internal energy per unit mass), E_pot, momentum p and angular momentum L (3-vectors, about the
    origin).  ``phi_self``: the self-gravity potential, ``phi_ext``: an external field's (None: none)."""
    m = np.asarray(m, np.float64)
    v, x = _vec3(vel), _vec3(pos)
    e_kin = 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
    # PM potential energy 1/2 sum m phi (it includes each particle's constant mesh self-energy, which does not
    # change the energy's evolution); an external field's is sum m phi_ext (not halved)
    e_pot = 0.0 if phi_self is None else 0.5 * float(np.sum(m * np.asarray(phi_self, np.float64)))
    if phi_ext is not None:
        e_pot += float(np.sum(m * np.asarray(phi_ext, np.float64)))
    e_th = None if u is None else float(np.sum(m * np.asarray(u, np.float64)))
    return dict(M=float(m.sum()), E_kin=e_kin, E_therm=e_th, E_pot=e_pot, p=(m[:, None] * v).sum(axis=0),
                L=(m[:, None] * np.cross(x, v)).sum(axis=0))


def combine_totals(first: dict, *others: dict) -> dict:
    """The totals of several kinds (``kind_totals``), summed in the order given: M, E_kin, E_therm (of the
    kinds that have one), E_pot, E_total = E_kin + E_therm + E_pot, and the components px..Lz."""
    m, e_kin, e_th, e_pot, p, L = (first[k] for k in ("M", "E_kin", "E_therm", "E_pot", "p", "L"))
    e_th = 0.0 if e_th is None else e_th
    for k in others:
        m, e_kin, e_pot, p, L = m + k["M"], e_kin + k["E_kin"], e_pot + k["E_pot"], p + k["p"], L + k["L"]
        if k["E_therm"] is not None:
            e_th = e_th + k["E_therm"]
    return dict(M=m, E_kin=e_kin, E_therm=e_th, E_pot=e_pot, E_total=e_kin + e_th + e_pot, px=p[0], py=p[1],
                pz=p[2], Lx=L[0], Ly=L[1], Lz=L[2])


#: the totals of no particles: a start that makes ``combine_totals`` sum from 0 (``info`` does)
NO_PARTICLES = dict(M=0.0, E_kin=0.0, E_therm=0.0, E_pot=0.0, p=np.zeros(3), L=np.zeros(3))


def totals(state, gamma: float) -> dict:
    """Kinetic, thermal and potential energy, momentum and angular momentum (about the origin) of all
    particles: gas (fluid and boundary) and dark matter.  h_min, h_max of the gas (NaN without gas)."""
    from .eos import u_from_entropy  # plain arithmetic: numpy in, numpy out

    rho = np.asarray(state.rho, np.float64)
    ent = np.asarray(state.entropy, np.float64)
    gas = kind_totals(state.mass, state.vel, state.pos, state.potential, getattr(state, "potential_ext", None),
                      u=u_from_entropy(ent, rho, gamma))
    dm = []
    if getattr(state, "dm_pos", None) is not None:
        dm = [kind_totals(state.dm_mass, state.dm_vel, state.dm_pos, state.dm_potential, state.dm_potential_ext)]
    h = np.asarray(state.h, np.float64)
    out = combine_totals(gas, *dm)
    del out["M"]   # the columns of statistics.csv
    # the energy radiated since the start (cooling): E_total + E_radiated is what the dynamics conserves
    radiated = getattr(state, "radiated", None)
    out["E_radiated"] = 0.0 if radiated is None else float(radiated)
    # the energy AGN bubbles injected since the start: E_total + E_radiated - E_injected is conserved
    injected = getattr(state, "injected", None)
    out["E_injected"] = 0.0 if injected is None else float(injected)
    # star formation: the thermal energy its model took from the gas (E_total + E_radiated + E_starformation
    # - E_injected is conserved) and the mass in stars
    sf_energy = getattr(state, "sf_energy", None)
    out["E_starformation"] = 0.0 if sf_energy is None else float(sf_energy)
    dm_type = getattr(state, "dm_type", None)
    out["M_stars"] = 0.0 if dm_type is None else float(np.sum(np.where(np.asarray(dm_type) == 4,
                                                                         np.asarray(state.dm_mass, np.float64), 0.0)))
    return dict(out, h_min=float(h.min()) if h.size else float("nan"),
                h_max=float(h.max()) if h.size else float("nan"))


def momentum_scale(state) -> float:
    """sum m |v| over all particles: the scale against which a momentum change is judged."""
    out = float(np.sum(np.asarray(state.mass) * np.linalg.norm(np.asarray(state.vel), axis=1)))
    if getattr(state, "dm_pos", None) is not None:
        out += float(np.sum(np.asarray(state.dm_mass) * np.linalg.norm(np.asarray(state.dm_vel), axis=1)))
    return out


def statistics_row(state, gamma: float, rebuilds: int) -> dict:
    row = dict(step=int(state.step), time=float(state.time), dt=float(state.dt))
    row.update(totals(state, gamma))
    row["neighbour_rebuilds"] = int(rebuilds)
    return row


def wave_mode(pos, vel, mass, k: float, axis: int = 0) -> dict:
    """The plane-wave content of a velocity field along ``axis`` (numpy): ``amplitude`` the complex a of
    v_axis ~ Re(a exp(i k x)) (a = 2 sum m v_axis exp(-i k x) / sum m: |a| is a travelling or standing wave's
    velocity amplitude), ``noise`` the mass-weighted rms of what the wave does not explain (every component of
    v minus the wave): a lattice that melts shows as noise that grows far above the wave's amplitude."""
    pos, vel, mass = np.asarray(pos, np.float64), np.asarray(vel, np.float64), np.asarray(mass, np.float64)
    phase = np.exp(-1j * k * pos[:, axis])
    a = 2.0 * np.sum(mass * vel[:, axis] * phase) / np.sum(mass)
    rest = vel.copy()
    rest[:, axis] -= np.real(a * np.conj(phase))
    noise = math.sqrt(float(np.sum(mass[:, None] * rest**2) / np.sum(mass)))
    return {"amplitude": a, "noise": noise}


def travelling_waves(times, amplitudes, window: float) -> dict:
    """Split the complex mode amplitudes a(t) of ``wave_mode`` (sampled at ``times``, several per period) into
    a forward and a backward travelling wave, a(t) = a+ exp(-i w t) + a- exp(+i w t) (numpy).  ``omega``: the
    frequency w, from the slope of a's unwrapped phase over all samples (the forward wave dominating); then
    a+ and a- by least squares in consecutive windows of ``window`` time units (one period is natural).
    Returns omega, and per window ``t`` (its start), ``forward`` |a+|, ``backward`` |a-| and ``residual`` (the
    largest |a - fit|: small when the two waves explain a).  A wave that keeps its amplitude keeps |a+|; a
    medium that scatters it back grows |a-|; a sound speed off by d makes omega = (1 + d) c k."""
    t = np.asarray(times, np.float64)
    a = np.asarray(amplitudes, np.complex128)
    omega = -float(np.polyfit(t, np.unwrap(np.angle(a)), 1)[0])
    out = {"omega": omega, "t": [], "forward": [], "backward": [], "residual": []}
    start = t[0]
    while True:
        sel = (t >= start - 1e-12) & (t <= start + window + 1e-12)
        if start + window > t[-1] + 1e-12 or sel.sum() < 3:
            break
        m = np.stack([np.exp(-1j * omega * t[sel]), np.exp(1j * omega * t[sel])], axis=1)
        coef = np.linalg.lstsq(m, a[sel], rcond=None)[0]
        out["t"].append(float(start))
        out["forward"].append(float(abs(coef[0])))
        out["backward"].append(float(abs(coef[1])))
        out["residual"].append(float(np.abs(m @ coef - a[sel]).max()))
        start += window
    return {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in out.items()}
