"""Unit conversion at the edges: the run's ``[units]`` (astropy-parsable strings) to the cgs factors that
snapshots record, and physical quantities to code units.  Host-side only (astropy is imported inside the
functions); inside jit everything is a float in code units.

``units_cgs`` gives the three factors UnitLength_in_cm, UnitMass_in_g, UnitVelocity_in_cm_per_s (GADGET's
names); the other helpers take that dict.
"""
from __future__ import annotations

#: [units] key -> (snapshot header attribute, cgs unit, default)
UNIT_KEYS = {"length": ("UnitLength_in_cm", "cm", "1 cm"), "mass": ("UnitMass_in_g", "g", "1 g"),
             "velocity": ("UnitVelocity_in_cm_per_s", "cm / s", "1 cm/s")}
#: code units = cgs (what a configuration without [units] uses)
CGS = {attr: 1.0 for attr, _, _ in UNIT_KEYS.values()}


class UnitsError(ValueError):
    """A unit string that astropy cannot parse or that has the wrong dimension; the message names the key."""


def units_cgs(units: dict) -> dict:
    """UnitLength_in_cm, UnitMass_in_g, UnitVelocity_in_cm_per_s from astropy-parsable strings (``[units]``
    length, mass, velocity; missing ones default to 1 cm, 1 g, 1 cm/s)."""
    from astropy import units as u

    out = {}
    for key, (attr, target, default) in UNIT_KEYS.items():
        target = u.Unit(target)
        text = units.get(key, default)
        try:
            q = u.Quantity(text)
            out[attr] = float(q.to_value(target))
        except Exception as e:  # astropy raises several kinds
            raise UnitsError(f"units.{key} = {text!r}: not a {target.physical_type} ({e})") from None
    return out


def mass_in_code_units(mass: str, units: dict) -> float:
    """An astropy mass string (e.g. "1e15 solMass") in code units of ``units`` (a ``units_cgs`` dict)."""
    from astropy import units as u

    try:
        grams = float(u.Quantity(mass).to_value(u.g))
    except Exception:
        raise UnitsError(f"{mass!r}: not a mass (e.g. \"1e15 solMass\")") from None
    return grams / units["UnitMass_in_g"]


def gravitational_constant(units: dict) -> float:
    """Newton's G in code units (astropy's CODATA value)."""
    from astropy import constants

    t = units["UnitLength_in_cm"] / units["UnitVelocity_in_cm_per_s"]
    return float(constants.G.cgs.value) * units["UnitMass_in_g"] * t**2 / units["UnitLength_in_cm"] ** 3


def critical_density(units: dict, redshift: float = 0.0, cosmology: str = "Planck18") -> float:
    """rho_crit(z) = 3 H(z)^2 / (8 pi G) of an astropy cosmology, in code units."""
    from astropy import cosmology as cosmo

    try:
        model = getattr(cosmo, cosmology)
    except AttributeError:
        raise ValueError(f"unknown astropy cosmology {cosmology!r} (e.g. 'Planck18', 'WMAP9')") from None
    rho = float(model.critical_density(redshift).to_value("g / cm3"))
    return rho * units["UnitLength_in_cm"] ** 3 / units["UnitMass_in_g"]
