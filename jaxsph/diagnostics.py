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


def totals(state, gamma: float) -> dict:
    """Kinetic and thermal energy, momentum and angular momentum (about the origin) of the fluid and
    boundary particles together."""
    m = np.asarray(state.mass, np.float64)
    v = _vec3(state.vel)
    x = _vec3(state.pos)
    rho = np.asarray(state.rho, np.float64)
    ent = np.asarray(state.entropy, np.float64)
    e_kin = 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
    e_th = float(np.sum(m * u_from_entropy(ent, rho, gamma)))
    p = (m[:, None] * v).sum(axis=0)
    L = (m[:, None] * np.cross(x, v)).sum(axis=0)
    # PM potential energy 1/2 sum m phi (it includes each particle's constant mesh self-energy, which does not
    # change the energy's evolution)
    e_pot = 0.0 if state.potential is None else 0.5 * float(np.sum(m * np.asarray(state.potential, np.float64)))
    if getattr(state, "potential_ext", None) is not None:   # external field: sum m phi_ext (not halved)
        e_pot += float(np.sum(m * np.asarray(state.potential_ext, np.float64)))
    return dict(E_kin=e_kin, E_therm=e_th, E_pot=e_pot, E_total=e_kin + e_th + e_pot, px=p[0], py=p[1], pz=p[2],
                Lx=L[0], Ly=L[1], Lz=L[2], h_min=float(np.min(state.h)), h_max=float(np.max(state.h)))


def statistics_row(state, gamma: float, rebuilds: int) -> dict:
    row = dict(step=int(state.step), time=float(state.time), dt=float(state.dt))
    row.update(totals(state, gamma))
    row["neighbour_rebuilds"] = int(rebuilds)
    return row
