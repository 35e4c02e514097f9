"""The ``info`` verb (``python -m jaxsph info SNAPSHOT``): a short summary of a snapshot -- time, counts, box,
units, conserved totals and the parameters it was made with.  Reads HDF5 only (no jax)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .diagnostics import NO_PARTICLES, combine_totals, kind_totals
from .output import EXIT_INPUT


def _physical(value: float, unit_cgs: float, cgs: str, show: str) -> str:
    """value (code units) in ``show`` units, or '' for dimensionless (1 cgs unit) runs."""
    if unit_cgs == 1.0:
        return ""
    from astropy import units as u

    return f" = {(value * unit_cgs * u.Unit(cgs)).to_value(u.Unit(show)):.6g} {show}"


def _kind(f, kind: str) -> dict:
    """``diagnostics.kind_totals`` of /PartType0, /PartType1 or /PartType4 (Potential is self-gravity plus
    PotentialExternal); prints the gas's density and smoothing-length ranges."""
    g = f[kind]
    data = {name: np.asarray(g[name], np.float64) for name in ("Masses", "Velocities", "Coordinates")}
    u = np.asarray(g["InternalEnergy"], np.float64) if kind == "PartType0" and "InternalEnergy" in g else None
    if u is not None and int(f["Header"].attrs.get("Flag_Entropy_ICs", 0)) == 1:
        u = None   # (initial conditions whose InternalEnergy is the entropy A: u needs the SPH density)
        print("  gas: InternalEnergy holds the entropy A (Flag_Entropy_ICs = 1); E_therm needs the SPH density "
              "and is not counted below")
    phi_self = phi_ext = None
    if "Potential" in g:
        phi_ext = np.asarray(g["PotentialExternal"], np.float64) if "PotentialExternal" in g else None
        phi_self = np.asarray(g["Potential"], np.float64) - (0.0 if phi_ext is None else phi_ext)
    keep = ~np.asarray(g["BoundaryFlag"], bool) if "BoundaryFlag" in g else np.ones(data["Masses"].size, bool)
    if kind == "PartType0" and "Density" in g and keep.any():
        rho = np.asarray(g["Density"], np.float64)[keep]
        h = np.asarray(g["SmoothingLength"], np.float64)[keep]
        print(f"  gas: density {rho.min():.4g} .. {rho.max():.4g}, smoothing length {h.min():.4g} .. "
              f"{h.max():.4g}" + (f", {int((~keep).sum())} boundary particles" if (~keep).any() else ""))
    return kind_totals(data["Masses"], data["Velocities"], data["Coordinates"], phi_self, phi_ext, u=u)


def cmd_info(args) -> int:
    """A short summary of a snapshot: time, counts, box, conserved totals, the parameters it was made with."""
    import tomllib

    import h5py

    path = Path(args.snapshot)
    if not path.is_file():
        print(f"error: snapshot {str(path)!r} not found", file=sys.stderr)
        return EXIT_INPUT
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        print(f"error: {path}: not a readable HDF5 file ({e})", file=sys.stderr)
        return EXIT_INPUT
    with f:
        if "Header" not in f:
            print(f"error: {path}: no /Header group (not a GADGET-layout snapshot)", file=sys.stderr)
            return EXIT_INPUT
        hdr = dict(f["Header"].attrs)
        ul = float(hdr.get("UnitLength_in_cm", 1.0))
        um = float(hdr.get("UnitMass_in_g", 1.0))
        uv = float(hdr.get("UnitVelocity_in_cm_per_s", 1.0))
        t = float(hdr.get("Time", 0.0))
        print(f"{path}: t = {t:.6g}{_physical(t, ul / uv, 's', 'Myr')}, redshift {float(hdr.get('Redshift', 0)):g}")
        counts = [int(x) for x in hdr.get("NumPart_Total", [0] * 6)]
        other = sum(counts[2:]) - counts[4]
        print(f"  particles: {counts[0]} gas, {counts[1]} dark matter" + (f", {counts[4]} stars" if counts[4] else "")
              + (f", {other} other" if other else ""))
        dim = int(hdr.get("Dimension", 3))
        box = np.atleast_1d(np.asarray(hdr.get("BoxSize", 0.0), np.float64))
        box = np.full(dim, box[0]) if box.size == 1 else box[:dim]
        print(f"  box {' x '.join(f'{b:g}' for b in box)}{_physical(float(box.max()), ul, 'cm', 'kpc')}, "
              f"dimension {dim}, periodic {bool(hdr.get('Periodic', 1))}")
        print(f"  units: length {ul:g} cm, mass {um:g} g, velocity {uv:g} cm/s")
        tot = combine_totals(NO_PARTICLES, *(_kind(f, kind) for kind in ("PartType0", "PartType1", "PartType4")
                                             if kind in f))
        e_unit = um * uv * uv
        print(f"  totals: mass {tot['M']:.8g}{_physical(tot['M'], um, 'g', 'solMass')}, E_kin {tot['E_kin']:.8g}, "
              f"E_therm {tot['E_therm']:.8g}, E_pot {tot['E_pot']:.8g}, E_total {tot['E_total']:.8g}"
              f"{_physical(tot['E_total'], e_unit, 'erg', 'erg')}, "
              f"momentum ({tot['px']:.6g}, {tot['py']:.6g}, {tot['pz']:.6g})")
        if "Parameters" in f:
            text = str(f["Parameters"].attrs.get("toml", ""))
            try:
                params = tomllib.loads(text)
            except tomllib.TOMLDecodeError:
                params = {}
            first = text.splitlines()[0] if text.startswith("#") else ""
            print("  made with" + (f" {first.lstrip('# ')}" if first else "") + ":")
            for section in ("run", "initial_conditions", "hydro", "artificial_viscosity", "viscosity", "cooling",
                            "star_formation", "feedback", "gravity"):
                if section in params:
                    items = ", ".join(f"{k} = {v}" for k, v in params[section].items())
                    print(f"    [{section}] {items}")
    return 0
