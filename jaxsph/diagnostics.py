"""Conserved totals for logs and tests (host-side numpy, float64 accumulation)."""
from __future__ import annotations

import numpy as np

from .eos import u_from_entropy

STATISTICS_COLUMNS = ["step", "time", "dt", "E_kin", "E_therm", "E_pot", "E_total", "px", "py", "pz",
                      "Lx", "Ly", "Lz", "h_min", "h_max", "neighbour_rebuilds"]


def _vec3(a):
    a = np.asarray(a, np.float64)
    out = np.zeros((a.shape[0], 3))
    out[:, : a.shape[1]] = a
    return out


def _kind_totals(m, vel, pos, phi_self, phi_ext):
    m = np.asarray(m, np.float64)
    v, x = _vec3(vel), _vec3(pos)
    e_kin = 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
    # PM potential energy 1/2 sum m phi (it includes each particle's constant mesh self-energy, which does not
    # change the energy's evolution); an external field's is sum m phi_ext (not halved)
    e_pot = 0.0 if phi_self is None else 0.5 * float(np.sum(m * np.asarray(phi_self, np.float64)))
    if phi_ext is not None:
        e_pot += float(np.sum(m * np.asarray(phi_ext, np.float64)))
    return e_kin, e_pot, (m[:, None] * v).sum(axis=0), (m[:, None] * np.cross(x, v)).sum(axis=0)


def totals(state, gamma: float) -> dict:
    """Kinetic, thermal and potential energy, momentum and angular momentum (about the origin) of all
    particles: gas (fluid and boundary) and dark matter.  h_min, h_max of the gas (NaN without gas)."""
    e_kin, e_pot, p, L = _kind_totals(state.mass, state.vel, state.pos, state.potential,
                                      getattr(state, "potential_ext", None))
    rho = np.asarray(state.rho, np.float64)
    ent = np.asarray(state.entropy, np.float64)
    e_th = float(np.sum(np.asarray(state.mass, np.float64) * u_from_entropy(ent, rho, gamma)))
    if getattr(state, "dm_pos", None) is not None:
        k, w, p_dm, L_dm = _kind_totals(state.dm_mass, state.dm_vel, state.dm_pos, state.dm_potential,
                                        state.dm_potential_ext)
        e_kin, e_pot, p, L = e_kin + k, e_pot + w, p + p_dm, L + L_dm
    h = np.asarray(state.h, np.float64)
    return dict(E_kin=e_kin, E_therm=e_th, E_pot=e_pot, E_total=e_kin + e_th + e_pot, px=p[0], py=p[1], pz=p[2],
                Lx=L[0], Ly=L[1], Lz=L[2], h_min=float(h.min()) if h.size else float("nan"),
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
