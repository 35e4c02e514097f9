"""HDF5 snapshots and initial conditions in the GADGET format-3 layout of contracts.md (h5py).

Vectors always have 3 columns (unused ones 0 in 1 and 2 D).  Files are written to a temporary name and
renamed, so a crash never leaves a half-written snapshot under the final name.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .problems import InitialConditions


class InitialConditionsError(ValueError):
    """Unreadable or unphysical initial conditions; the message names the file and the dataset."""


def units_cgs(units: dict) -> dict:
    """UnitLength_in_cm, UnitMass_in_g, UnitVelocity_in_cm_per_s from astropy-parsable strings."""
    from astropy import units as u

    out = {}
    for key, attr, target in (("length", "UnitLength_in_cm", u.cm), ("mass", "UnitMass_in_g", u.g),
                              ("velocity", "UnitVelocity_in_cm_per_s", u.cm / u.s)):
        text = units.get(key, "1 " + target.to_string())
        try:
            q = u.Quantity(text)
            out[attr] = float(q.to_value(target))
        except Exception as e:  # astropy raises several kinds
            from .config import ConfigError

            raise ConfigError(f"units.{key} = {text!r}: not a {target.physical_type} ({e})") from None
    return out


def _pad3(a):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    out = np.zeros((a.shape[0], 3))
    out[:, : a.shape[1]] = a
    return out


def viscous_fields(state) -> dict:
    """The viscosity datasets of contracts.md as float64 numpy arrays.  With physical viscosity off the
    coefficients, stress and viscous entropy rate are zero and VelocityGradient (not computed then) is left out.

    ViscousStress = eta sigma + zeta delta div v with sigma the traceless 3 x 3 rate of strain (SS06 eq. 20,
    planar symmetry in 1/2 D: out-of-plane derivatives zero)."""
    n = state.pos.shape[0]
    rate = np.asarray(state.entropy_rate, np.float64)
    if state.grad_v is None:
        zero = np.zeros(n)
        return {"ViscousStress": np.zeros((n, 3, 3)), "ShearViscosity": zero, "BulkViscosity": zero,
                "EntropyRateViscous": zero, "EntropyRateArtificial": rate}
    gv = np.asarray(state.grad_v, np.float64)
    d = gv.shape[-1]
    g3 = np.zeros((n, 3, 3))
    g3[:, :d, :d] = gv
    div = np.trace(g3, axis1=1, axis2=2)
    eye = np.eye(3)
    sigma = g3 + g3.transpose(0, 2, 1) - (2.0 / 3.0) * div[:, None, None] * eye
    eta = np.asarray(state.eta, np.float64)
    zeta = np.asarray(state.zeta, np.float64)
    visc = np.asarray(state.entropy_rate_visc, np.float64)
    return {"VelocityGradient": g3, "ViscousStress": eta[:, None, None] * sigma + (zeta * div)[:, None, None] * eye,
            "ShearViscosity": eta, "BulkViscosity": zeta, "EntropyRateViscous": visc,
            "EntropyRateArtificial": rate - visc}


def write_snapshot(path, state, config, params_toml: str = "", units: dict | None = None,
                   nbrs=None) -> Path:
    """Write ``state`` (a ``State``) to ``path`` atomically.  Fields as in contracts.md."""
    import h5py

    from .eos import pressure, u_from_entropy

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    gamma = config.hydro.gamma
    n = state.n
    rho = np.asarray(state.rho, np.float64)
    ent = np.asarray(state.entropy, np.float64)
    units = units or {"UnitLength_in_cm": 1.0, "UnitMass_in_g": 1.0, "UnitVelocity_in_cm_per_s": 1.0}
    with h5py.File(tmp, "w") as f:
        hdr = f.create_group("Header")
        hdr.attrs["NumPart_ThisFile"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
        hdr.attrs["NumPart_Total"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
        hdr.attrs["NumPart_Total_HighWord"] = np.zeros(6, np.uint32)
        hdr.attrs["MassTable"] = np.zeros(6)
        hdr.attrs["Time"] = float(state.time)
        hdr.attrs["Redshift"] = 0.0
        box = np.asarray(config.box, np.float64)
        full = np.zeros(3)
        full[: box.size] = box
        hdr.attrs["BoxSize"] = float(box[0]) if np.all(box == box[0]) and box.size == 3 else full
        hdr.attrs["Dimension"] = config.dimension
        hdr.attrs["Periodic"] = int(config.periodic)
        hdr.attrs["NumFilesPerSnapshot"] = 1
        hdr.attrs["Omega0"] = 0.0
        hdr.attrs["OmegaLambda"] = 0.0
        hdr.attrs["HubbleParam"] = 1.0
        hdr.attrs["Flag_Entropy_ICs"] = 0
        for k, v in units.items():
            hdr.attrs[k] = v
        g = f.create_group("PartType0")
        g["Coordinates"] = _pad3(state.pos)
        g["Velocities"] = _pad3(state.vel)
        g["ParticleIDs"] = np.asarray(state.ids).astype(np.uint64)
        g["Masses"] = np.asarray(state.mass, np.float64)
        g["InternalEnergy"] = np.asarray(u_from_entropy(ent, rho, gamma))
        g["Entropy"] = ent
        g["Density"] = rho
        g["SmoothingLength"] = np.asarray(state.h, np.float64)
        g["Pressure"] = np.asarray(pressure(ent, rho, gamma))
        g["BoundaryFlag"] = np.asarray(state.boundary).astype(np.uint8)
        g["Acceleration"] = _pad3(state.accel)
        for name, arr in viscous_fields(state).items():
            g[name] = arr
        g["VelocityDivergence"] = np.asarray(state.divv, np.float64)
        parts = [np.asarray(p, np.float64) for p in (getattr(state, "potential", None),
                                                      getattr(state, "potential_ext", None)) if p is not None]
        if parts:   # self-gravity plus external potential
            g["Potential"] = sum(parts)
        if getattr(state, "potential_ext", None) is not None:
            g["PotentialExternal"] = np.asarray(state.potential_ext, np.float64)
        p = f.create_group("Parameters")
        p.attrs["toml"] = params_toml
    os.replace(tmp, path)
    return path


def read_snapshot(path) -> dict:
    """All datasets of /PartType0 and the header attributes, as numpy (for analysis and tests)."""
    import h5py

    with h5py.File(path, "r") as f:
        out = {k: np.asarray(v) for k, v in f["PartType0"].items()}
        out["Header"] = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in f["Header"].attrs.items()}
        if "Parameters" in f:
            out["Parameters"] = str(f["Parameters"].attrs.get("toml", ""))
    return out


def read_initial_conditions(path, dimension: int, periodic: bool = True) -> InitialConditions:
    """Read GADGET-layout initial conditions; every defect is an ``InitialConditionsError`` naming the
    file and dataset (missing, mis-shaped, non-finite, m <= 0, u < 0, outside the box, duplicate IDs)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise InitialConditionsError(f"initial conditions file {str(path)!r} not found")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InitialConditionsError(f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        def need(name):
            if "PartType0" not in f or name not in f["PartType0"]:
                raise InitialConditionsError(f"{path}: dataset /PartType0/{name} is missing")
            return np.asarray(f["PartType0"][name])

        hdr = dict(f["Header"].attrs) if "Header" in f else {}
        pos = need("Coordinates")
        n = pos.shape[0]
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise InitialConditionsError(f"{path}: /PartType0/Coordinates has shape {pos.shape}, expected (N, 3)")
        g = f["PartType0"]
        vel = np.asarray(g["Velocities"]) if "Velocities" in g else np.zeros_like(pos)
        if "Masses" in g:
            mass = np.asarray(g["Masses"], np.float64)
        elif "MassTable" in hdr and float(hdr["MassTable"][0]) > 0:
            mass = np.full(n, float(hdr["MassTable"][0]))
        else:
            raise InitialConditionsError(f"{path}: neither /PartType0/Masses nor Header/MassTable[0] > 0")
        u = need("InternalEnergy").astype(np.float64)
        ids = need("ParticleIDs")
        boundary = np.asarray(g["BoundaryFlag"]) if "BoundaryFlag" in g else np.zeros(n, np.uint8)
        h = np.asarray(g["SmoothingLength"], np.float64) if "SmoothingLength" in g else None
        for name, arr, shape in (("Velocities", vel, (n, 3)), ("Masses", mass, (n,)),
                                 ("InternalEnergy", u, (n,)), ("ParticleIDs", ids, (n,)),
                                 ("BoundaryFlag", boundary, (n,))):
            if arr.shape != shape:
                raise InitialConditionsError(f"{path}: /PartType0/{name} has shape {arr.shape}, expected {shape}")
        for name, arr in (("Coordinates", pos), ("Velocities", vel), ("Masses", mass), ("InternalEnergy", u)):
            bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
            if bad.any():
                raise InitialConditionsError(
                    f"{path}: /PartType0/{name} is not finite for particle IDs {ids[bad][:10].tolist()}")
        if (mass <= 0).any():
            raise InitialConditionsError(f"{path}: /PartType0/Masses <= 0 for particle IDs "
                                         f"{ids[mass <= 0][:10].tolist()}")
        if (u < 0).any():
            raise InitialConditionsError(f"{path}: /PartType0/InternalEnergy < 0 for particle IDs "
                                         f"{ids[u < 0][:10].tolist()}")
        if len(np.unique(ids)) != n:
            raise InitialConditionsError(f"{path}: /PartType0/ParticleIDs are not unique")
        dim = int(hdr.get("Dimension", dimension))
        if dim != dimension:
            raise InitialConditionsError(f"{path}: Header/Dimension = {dim} but run.dimension = {dimension}")
        if "BoxSize" not in hdr:
            raise InitialConditionsError(f"{path}: Header/BoxSize is missing")
        bs = np.atleast_1d(np.asarray(hdr["BoxSize"], np.float64))
        box = tuple(float(b) for b in (np.full(3, bs[0]) if bs.size == 1 else bs)[:dim])
        p = pos[:, :dim]
        outside = ((p < 0) | (p >= np.asarray(box))).any(axis=1)
        if outside.any():
            raise InitialConditionsError(f"{path}: particles outside the box {box}: IDs {ids[outside][:10].tolist()}")
    return InitialConditions(pos=p, vel=vel[:, :dim], mass=mass, u=u, h=h, box=box, periodic=periodic,
                             boundary=boundary.astype(bool), ids=ids.astype(np.int64), meta={"file": str(path)})
