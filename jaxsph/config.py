"""TOML -> typed objects.  The only place strings become choices; every error names the key and the value.

``load(path_or_dict, overrides)`` returns a ``RunSpec``: the static ``Config`` pieces, ``Params``, one typed
object per remaining section (``RunSettings``, ``ICSettings``, ``OutputSettings``, ``FitSettings``), the unit
system and the initial-condition source.  The box comes from the initial conditions, so
``RunSpec.make_config(box, periodic)`` finishes the ``Config``.

Every default is defined once, on the dataclass field it fills (``HydroConfig``, ``ViscosityConfig``, ``Config``,
``Params``, ``PMConfig`` and the settings classes here); ``SCHEMA`` pairs each TOML key with its check and takes
the default from there.  The reference of every key is docs/configuration.md (a test keeps the two in step).
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import enum
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import units as _units
from .cosmology import CosmologyConfig
from .fit_options import LEARNING_RATE, PROFILES, optax_optimizer
from .gravity import Assignment, Differencing, NFWConfig, PMConfig
from .io import SNAPSHOT_FIELDS
from .kernels import Kernel
from .state import (
    PARAMETERS,
    BoundaryConfig,
    Config,
    CoolingConfig,
    CoolingModel,
    FeedbackConfig,
    HydroConfig,
    NeighbourBackend,
    Params,
    Precision,
    StarFormationConfig,
    StarFormationModel,
    TimeStepping,
    ViscosityConfig,
    ViscosityModel,
    WallTreatment,
)


class ConfigError(ValueError):
    """Invalid configuration; the message names the key, the bad value and what is allowed."""


def _num(kind=float, lo=None, hi=None, lo_open=False, hi_open=False):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not isinstance(v, int)):
            raise ConfigError(f"{key} = {v!r}: expected {'an integer' if kind is int else 'a number'}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key} = {v!r}: must be finite")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ConfigError(f"{key} = {v!r}: must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and (v >= hi if hi_open else v > hi):
            raise ConfigError(f"{key} = {v!r}: must be {'<' if hi_open else '<='} {hi}")
        return kind(v)
    return check


def _choice(*allowed):
    def check(key, v):
        if v not in allowed:
            raise ConfigError(f"{key} = {v!r}: allowed values are {', '.join(map(repr, allowed))}")
        return v
    return check


def _bool(key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{key} = {v!r}: expected true or false")
    return v


def _str(key, v):
    if not isinstance(v, str):
        raise ConfigError(f"{key} = {v!r}: expected a string")
    return v


def _times(key, v):
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} = {v!r}: expected a non-empty list of times")
    out = [_num(float, 0.0, lo_open=True)(key, x) for x in v]
    if any(b <= a for a, b in zip(out, out[1:])):
        raise ConfigError(f"{key} = {v!r}: times must increase")
    return out


def _redshifts(key, v):
    """output.redshifts: a non-empty list of distinct redshifts >= 0, in any order (the run takes them in
    time order, the highest first)."""
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} = {v!r}: expected a non-empty list of redshifts")
    out = [_num(float, 0.0)(key, x) for x in v]
    if len(set(out)) != len(out):
        raise ConfigError(f"{key} = {v!r}: each redshift once")
    return sorted(out, reverse=True)


def _vector3(key, v):
    if not isinstance(v, list) or not 1 <= len(v) <= 3:
        raise ConfigError(f"{key} = {v!r}: expected a list of up to 3 numbers (x, y, z)")
    out = [_num(float)(key, x) for x in v]
    return out + [0.0] * (3 - len(out))


def _names(key, v):
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise ConfigError(f"{key} = {v!r}: expected a non-empty list of strings")
    return v


def _positive_list(key, v):
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{key} = {v!r}: expected a non-empty list of numbers")
    return [_num(float, 0.0, lo_open=True)(key, x) for x in v]


def checkpoint_interval(text: str):
    """``output.checkpoint_every``: ("seconds", s) for a wall-clock interval ("10 min", "30 s", "2 h"; astropy
    units), ("steps", n) for "N steps", or None for "never"."""
    t = text.strip()
    if t.lower() in ("never", "off", "none"):
        return None
    parts = t.split()
    if len(parts) == 2 and parts[1] in ("step", "steps"):
        try:
            n = int(parts[0])
        except ValueError:
            n = 0
        if n >= 1:
            return ("steps", n)
        raise ConfigError(f"output.checkpoint_every = {text!r}: the step count must be an integer >= 1")
    from astropy import units as u

    try:
        q = u.Quantity(t)
        seconds = float(q.to_value(u.s))
    except Exception:
        raise ConfigError(f"output.checkpoint_every = {text!r}: expected a wall-clock interval such as \"10 min\" "
                          "or \"30 s\", a step count such as \"500 steps\", or \"never\"") from None
    if not seconds > 0 or not math.isfinite(seconds):
        raise ConfigError(f"output.checkpoint_every = {text!r}: must be > 0")
    return ("seconds", seconds)


def _checkpoint_every(key, v):
    checkpoint_interval(_str(key, v))
    return v


_MISSING = object()


def _default(cls, name):
    """The default of field ``name`` of dataclass ``cls`` as TOML spells it (enums by value, tuples as lists);
    ``_MISSING`` for a required field."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default is not dataclasses.MISSING:
        v = f.default
    elif f.default_factory is not dataclasses.MISSING:
        v = f.default_factory()
    else:
        return _MISSING
    return v.value if isinstance(v, enum.Enum) else list(v) if isinstance(v, tuple) else v


def _keys(cls, **checks) -> dict:
    """``key -> (check, default)`` for TOML keys that fill fields of ``cls`` (defaults from the fields)."""
    return {k: (check, _default(cls, k)) for k, check in checks.items()}


# -- the typed sections that have no Config / Params counterpart ----------------------------------------------
@dataclass(frozen=True)
class RunSettings:
    """``[run]``: t_end (required), the dimension and precision of the ``Config``, the step cap and the seed
    of random initial conditions (the default of a problem generator's ``seed``)."""

    t_end: float
    dimension: int = Config.dimension
    precision: str = Config.precision.value
    max_steps: int = 1_000_000
    seed: int = 0
    #: one run decomposed over this many local devices (``jaxsph.domains``, docs/devices.md)
    devices: int = 1


@dataclass(frozen=True)
class ICSettings:
    """``[initial_conditions]``: exactly one of a GADGET-layout ``file`` or a built-in ``problem`` (with
    keyword ``params`` for its generator)."""

    file: str | None = None
    problem: str | None = None
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class OutputSettings:
    """``[output]``: folder, snapshot times (a list, or every ``interval``; t_end always; a cosmological run:
    scale factors, or ``redshifts``), statistics rows every so many steps (also the steps between host
    checks), the checkpoint interval."""

    dir: str = "out"
    times: list | None = None
    redshifts: list | None = None
    interval: float | None = None
    statistics_every: int = 10
    checkpoint_every: str = "10 min"


@dataclass(frozen=True)
class FitSettings:
    """``[fit]`` (``python -m jaxsph fit``): parameters (keys of ``state.PARAMETERS``), their start values,
    the target, the optimiser and the adjoint of the differentiable run."""

    parameters: list | None = None
    initial: list | None = None
    target: dict | None = None
    optimizer: str = "lbfgs"
    learning_rate: float = LEARNING_RATE
    iterations: int = 50
    tolerance: float = 1e-6
    adjoint: str = "checkpoint"
    checkpoint_every: int = 0


PM_KEYS = ("grid", "periodic", "softening", "assignment", "differencing", "G", "short_range", "asmth", "rcut")


def _pm(key, v):
    """``gravity.pm = { grid, periodic, softening, assignment, differencing, G, short_range, asmth, rcut }``
    (jaxsph.gravity)."""
    if not isinstance(v, dict):
        raise ConfigError(f"{key} = {v!r}: expected an inline table such as {{ grid = 64, softening = 0.01 }}")
    for k in v:
        if k not in PM_KEYS:
            raise ConfigError(f"unknown key {key}.{k}{_suggest(k, PM_KEYS)}; allowed: {', '.join(PM_KEYS)}")
    d = {k: _default(PMConfig, k) for k in ("grid", "softening", "assignment", "differencing")}
    out = {"grid": _num(int, 4)(f"{key}.grid", v.get("grid", d["grid"]))}
    if "periodic" in v:   # default: the box's periodicity
        out["periodic"] = _bool(f"{key}.periodic", v["periodic"])
    out["softening"] = _num(float, 0.0)(f"{key}.softening", v.get("softening", d["softening"]))
    out["assignment"] = _choice(*(a.value for a in Assignment))(f"{key}.assignment",
                                                                v.get("assignment", d["assignment"]))
    out["differencing"] = _choice(*(a.value for a in Differencing))(f"{key}.differencing",
                                                                    v.get("differencing", d["differencing"]))
    if "G" in v:   # default: Newton's constant in the run's units
        out["G"] = _num(float, 0.0, lo_open=True)(f"{key}.G", v["G"])
    out["short_range"] = _bool(f"{key}.short_range", v.get("short_range", _default(PMConfig, "short_range")))
    for k in ("asmth", "rcut"):   # (written to params-used.toml only with short_range)
        if k in v and not out["short_range"]:
            raise ConfigError(f"{key}.{k} is a setting of the short-range (TreePM) force: set {key}.short_range = "
                              "true, or leave it out")
        if out["short_range"]:
            out[k] = _num(float, 0.0, lo_open=True)(f"{key}.{k}", v.get(k, _default(PMConfig, k)))
    if out["short_range"] and not out["softening"] > 0:
        raise ConfigError(f"{key}.short_range = true needs {key}.softening > 0 (GADGET-2's spline softening of "
                          "the close pairs, Plummer-equivalent; e.g. 1/30 of the mean particle spacing)")
    return out


def _timescale(key, v):
    """A time: an astropy string (\"2.1 Gyr\") or a positive number in code units."""
    if isinstance(v, str):
        try:
            _units.quantity_in_code_units(v, "time", _units.CGS)
        except _units.UnitsError as e:
            raise ConfigError(f"{key}: {e}") from None
        return v
    return _num(float, 0.0, lo_open=True)(key, v)


BUBBLE_KEYS = ("energy", "radius", "distance", "interval", "first", "axis", "centre", "edge", "h")
#: the physical type of each bubble quantity (an astropy string, or a number in code units)
_BUBBLE_KINDS = {"energy": "energy", "radius": "length", "distance": "length", "interval": "time",
                 "first": "time"}


def _bubbles(key, v):
    """``feedback.bubbles = { energy = "2.5e60 erg", radius = "30 kpc/h", distance = "50 kpc/h",
    interval = "1e8 yr", first = (default: interval), axis = [0, 0, 1], centre = (default: the NFW halo's, or
    the box centre), edge = 0 (the tapered fraction of the radius), h = 0.7 }`` (jaxsph.feedback): quantities
    as astropy strings (``/h``: divided by h) or numbers in code units."""
    if not isinstance(v, dict):
        raise ConfigError(f"{key} = {v!r}: expected an inline table such as {{ energy = \"2.5e60 erg\", "
                          "radius = \"30 kpc/h\", distance = \"50 kpc/h\", interval = \"1e8 yr\" }")
    for k in v:
        if k not in BUBBLE_KEYS:
            raise ConfigError(f"unknown key {key}.{k}{_suggest(k, BUBBLE_KEYS)}; allowed: {', '.join(BUBBLE_KEYS)}")
    out = {}
    for k in ("energy", "radius", "distance", "interval"):
        if k not in v:
            raise ConfigError(f"{key}.{k} is required (e.g. {_units._EXAMPLE[_BUBBLE_KINDS[k]]}, or a number in "
                              "code units)")
    h = _num(float, 0.0, lo_open=True)(f"{key}.h", v.get("h", 0.7))
    for k, kind in _BUBBLE_KINDS.items():
        if k not in v:
            continue
        q = v[k]
        if isinstance(q, str):
            try:
                _units.quantity_in_code_units(q, kind, _units.CGS, h)
            except _units.UnitsError as e:
                raise ConfigError(f"{key}.{k}: {e}") from None
        else:
            lo_open = k in ("energy", "radius", "interval")
            _num(float, 0.0, lo_open=lo_open)(f"{key}.{k}", q)
        out[k] = q
    out["axis"] = _vector3(f"{key}.axis", v.get("axis", [0.0, 0.0, 1.0]))
    if not any(out["axis"]):
        raise ConfigError(f"{key}.axis = {v.get('axis')!r}: must be a non-zero vector")
    if "centre" in v:
        out["centre"] = _vector3(f"{key}.centre", v["centre"])
    out["edge"] = _num(float, 0.0, 1.0)(f"{key}.edge", v.get("edge", 0.0))
    out["h"] = h
    return out


EXTERNAL_KEYS = ("kind", "m200", "concentration", "centre", "redshift", "cosmology")


def _external(key, v):
    """``gravity.external = { kind = "nfw", m200 = "1e15 solMass" (or a number in code units),
    concentration, centre = [x, y, z] (default: the box centre), redshift = 0, cosmology = "Planck18" }``."""
    if not isinstance(v, dict):
        raise ConfigError(f"{key} = {v!r}: expected an inline table such as {{ kind = \"nfw\", m200 = \"1e15 "
                          "solMass\", concentration = 5.0 }")
    for k in v:
        if k not in EXTERNAL_KEYS:
            raise ConfigError(f"unknown key {key}.{k}{_suggest(k, EXTERNAL_KEYS)}; allowed: {', '.join(EXTERNAL_KEYS)}")
    out = {"kind": _choice("nfw")(f"{key}.kind", v.get("kind", "nfw"))}
    if "m200" not in v:
        raise ConfigError(f"{key}.m200 is required (a mass such as \"1e15 solMass\", or a number in code units)")
    cos = v.get("cosmology", "Planck18")
    if isinstance(cos, dict):   # a flat Lambda-CDM { H0 = 70, Om0 = 0.3 }
        extra = [k for k in cos if k not in ("H0", "Om0")]
        if extra or "H0" not in cos or "Om0" not in cos:
            raise ConfigError(f"{key}.cosmology = {cos!r}: a name such as 'Planck18' or a table {{ H0 = 70.0, "
                              "Om0 = 0.3 }} (a flat Lambda-CDM)")
        cos = {"H0": _num(float, 0.0, lo_open=True)(f"{key}.cosmology.H0", cos["H0"]),
               "Om0": _num(float, 0.0, 1.0, lo_open=True)(f"{key}.cosmology.Om0", cos["Om0"])}
    else:
        cos = _str(f"{key}.cosmology", cos)
        from astropy import cosmology

        if not hasattr(cosmology, cos) or cos.startswith("_"):
            raise ConfigError(f"{key}.cosmology = {cos!r}: not an astropy cosmology (e.g. 'Planck18', 'WMAP9'), "
                              "nor a table {{ H0 = 70.0, Om0 = 0.3 }}")
    m = v["m200"]
    if isinstance(m, str):   # (a trailing /h: divided by the cosmology's h)
        try:
            _units.quantity_in_code_units(m, "mass", _units.CGS, _units.little_h(cos))
        except _units.UnitsError:
            raise ConfigError(f"{key}.m200 = {m!r}: not a mass (e.g. \"1e15 solMass\" or \"1e15 solMass/h\")") from None
    else:
        _num(float, 0.0, lo_open=True)(f"{key}.m200", m)
    out["m200"] = m
    c = v.get("concentration", _default(Params, "nfw_concentration"))
    out["concentration"] = _num(float, 0.0, lo_open=True)(f"{key}.concentration", c)
    if "centre" in v:
        out["centre"] = _vector3(f"{key}.centre", v["centre"])
    out["redshift"] = _num(float, 0.0)(f"{key}.redshift", v.get("redshift", 0.0))
    out["cosmology"] = cos
    return out


def _limiter(key, v):
    """hydro.timestep_limiter: 0 (off) or a factor >= 2."""
    v = _num(float, 0.0)(key, v)
    if 0 < v < 2:
        raise ConfigError(f"{key} = {v:g}: must be 0 (off) or >= 2 (a step at most this factor times a neighbour's)")
    return v


_AXES = {"x": 0, "y": 1, "z": 2}


def _faces(key, v):
    """boundaries.faces: "auto" or [[axis, position, side], ...] (axis 0-2 or "x"/"y"/"z", side +1 / -1: the
    fluid on the + / - side of the plane x[axis] = position)."""
    if v == "auto":
        return v
    if not isinstance(v, list) or not v:
        raise ConfigError(f'{key}: expected "auto" or a non-empty list of [axis, position, side], got {v!r}')
    out = []
    for f in v:
        if not (isinstance(f, list) and len(f) == 3):
            raise ConfigError(f"{key}: each face is [axis, position, side], got {f!r}")
        axis, position, side = f
        axis = _AXES.get(axis, axis)
        if isinstance(axis, bool) or axis not in (0, 1, 2):
            raise ConfigError(f'{key}: a face\'s axis is 0, 1, 2 or "x", "y", "z", got {f[0]!r}')
        if isinstance(position, bool) or not isinstance(position, (int, float)) or not math.isfinite(position):
            raise ConfigError(f"{key}: a face's position is a finite number, got {position!r}")
        if side not in (1, -1) or isinstance(side, bool):
            raise ConfigError(f"{key}: a face's side is +1 (fluid above the plane) or -1 (below), got {side!r}")
        out.append([axis, float(position), side])
    return out


def _table(key, v):
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table")
    return v


_VISCOSITY_MODELS = tuple(m.value for m in ViscosityModel)
#: section -> key -> (check, default), in the order params-used.toml writes them.  The defaults come from the
#: dataclass fields the keys fill; the Braginskii plasma constants (SS06 eqs. 10-12) have none, so theirs
#: are here.
SCHEMA: dict[str, dict[str, tuple]] = {
    "run": _keys(RunSettings, dimension=_choice(1, 2, 3), precision=_choice(*(p.value for p in Precision)),
                 t_end=_num(float, 0.0, lo_open=True), max_steps=_num(int, 1), seed=_num(int, 0),
                 devices=_num(int, 1)),
    "initial_conditions": _keys(ICSettings, file=_str, problem=_str, params=_table),
    "units": {k: (_str, default) for k, (_, _, default) in _units.UNIT_KEYS.items()},
    "hydro": _keys(HydroConfig, gamma=_num(float, 1.0, lo_open=True), kernel=_choice(*(k.value for k in Kernel)),
                   neighbours=_num(float, 2.0), courant=_num(float, 0.0, 1.0, lo_open=True),
                   acceleration_accuracy=_num(float, 0.0, lo_open=True),
                   h_tolerance=_num(float, 0.0, 0.1, lo_open=True), h_max_iterations=_num(int, 1),
                   neighbour_skin=_num(float, 0.05, 1.0), capacity_factor=_num(float, 1.0),
                   neighbour_backend=_choice(*(b.value for b in NeighbourBackend)),
                   time_stepping=_choice(*(t.value for t in TimeStepping)), timestep_limiter=_limiter),
    "artificial_viscosity": {**_keys(Params, alpha=_num(float, 0.0)), **_keys(Config, balsara=_bool)},
    "viscosity": {**_keys(ViscosityConfig, model=_choice(*_VISCOSITY_MODELS)),
                  **_keys(Params, eta=_num(float, 0.0), zeta=_num(float, 0.0), suppression=_num(float, 0.0)),
                  "coulomb_log": (_num(float, 0.0, lo_open=True), 37.8),
                  "mean_molecular_weight": (_num(float, 0.0, lo_open=True), 0.59),
                  "ion_charge": (_num(float, 0.0, lo_open=True), 1.0),
                  "ion_mass": (_num(float, 0.0, lo_open=True), 1.0),
                  **_keys(ViscosityConfig, saturation=_bool, timestep_alpha=_num(float, 0.0, lo_open=True),
                          diffusion_courant=_num(float, 0.0, 1.0, lo_open=True), gradient_correction=_bool)},
    "cooling": {**_keys(CoolingConfig, model=_choice(*(m.value for m in CoolingModel)),
                        hydrogen_fraction=_num(float, 0.0, 1.0, lo_open=True),
                        temperature_floor=_num(float, 1.0, 1e9), timestep_factor=_num(float, 0.0)),
                "redshift": (_num(float, 0.0), None)},
    "feedback": {"bubbles": (_bubbles, None)},
    "star_formation": {**_keys(StarFormationConfig, model=_choice(*(m.value for m in StarFormationModel)),
                               beta=_num(float, 0.0, 1.0, lo_open=True, hi_open=True),
                               evaporation=_num(float, 0.0, lo_open=True),
                               supernova_temperature=_num(float, 0.0, lo_open=True),
                               cloud_temperature=_num(float, 0.0, lo_open=True), generations=_num(int, 1),
                               capacity=_num(int, 0), seed=_num(int, 0)),
                       "timescale": (_timescale, "2.1 Gyr")},
    "gravity": {"constant": (_vector3, _default(Params, "gravity")), "pm": (_pm, None),
                "external": (_external, None)},
    # comoving integration (jaxsph.cosmology): present when it names a cosmology or gives H0
    "cosmology": {"name": (_str, None), "H0": (_num(float, 0.0, lo_open=True), None),
                  "omega_matter": (_num(float, 0.0, 1.0, lo_open=True), None),
                  "omega_lambda": (_num(float, 0.0, 1.0, hi_open=True), None),
                  "omega_baryon": (_num(float, 0.0, 1.0), None),
                  "max_dlna": (_num(float, 0.0, 0.5, lo_open=True), _default(CosmologyConfig, "max_dlna"))},
    "boundaries": {"treatment": (_choice(*(t.value for t in WallTreatment)), WallTreatment.PRESCRIBED.value),
                   "faces": (_faces, "auto")},
    "output": _keys(OutputSettings, dir=_str, times=_times, redshifts=_redshifts,
                    interval=_num(float, 0.0, lo_open=True), statistics_every=_num(int, 1),
                    checkpoint_every=_checkpoint_every),
    # calibration (python -m jaxsph fit): see _check_fit and docs/configuration.md
    "fit": _keys(FitSettings, parameters=_names, initial=_positive_list, target=_table, optimizer=_str,
                 learning_rate=_num(float, 0.0, lo_open=True), iterations=_num(int, 1),
                 tolerance=_num(float, 0.0, lo_open=True), adjoint=_choice("checkpoint", "recursive", "none"),
                 checkpoint_every=_num(int, 0)),
}
#: the keys fit.parameters accepts (``state.PARAMETERS`` that are fittable)
FIT_PARAMETER_KEYS = tuple(k for k, p in PARAMETERS.items() if p.fittable)
FIT_TARGET_KEYS = ("snapshot", "fields", "analytic", "eta", "wall_offset")
#: keys that older versions accepted -> what to do instead (an error, so that no setting is silently dropped)
REMOVED_KEYS = {"run.chunk_steps": "it never did anything; delete it (output.statistics_every is the number of "
                                   "steps per chunk of the run loop)"}


def _suggest(word, options):
    close = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def parse_value(text: str):
    """A ``--set`` value: TOML syntax (numbers, booleans, quoted strings, lists), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(raw: dict, assignment: str) -> None:
    """Apply ``section.key=value`` (value in TOML syntax) to a raw TOML dict in place."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value")
    path, text = assignment.split("=", 1)
    parts = path.strip().split(".")
    if len(parts) < 2:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value")
    node = raw
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = parse_value(text.strip())


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class RunSpec:
    """A validated configuration.  ``values`` holds every key with defaults filled in (what params-used.toml
    writes; the typed views ``run``, ``ic``, ``output``, ``fit`` are read from it); ``units`` is the unit
    system as ``units.units_cgs`` gives it."""

    values: dict
    params: Params
    hydro: HydroConfig
    precision: Precision
    dimension: int
    balsara: bool
    problem: str | None
    ic_file: str | None
    ic_params: dict = field(default_factory=dict)
    units: dict = field(default_factory=lambda: dict(_units.CGS))

    @property
    def run(self) -> RunSettings:
        return RunSettings(**self.values["run"])

    @property
    def ic(self) -> ICSettings:
        return ICSettings(**self.values["initial_conditions"])

    @property
    def output(self) -> OutputSettings:
        return OutputSettings(**self.values["output"])

    @property
    def fit(self) -> FitSettings | None:
        """The [fit] table, or None when it names no fit (no parameters)."""
        f = self.values["fit"]
        return FitSettings(**f) if f["parameters"] is not None else None

    @property
    def t_end(self) -> float:
        """The run's end on its clock: run.t_end, or in a cosmological run the cosmic time of the scale factor
        run.t_end (``cosmology.cosmic_time``)."""
        return self._clock(self.values["run"]["t_end"])

    @property
    def output_times(self) -> list[float]:
        """The snapshot times on the run's clock, t_end last (a cosmological run: output.times are scale
        factors, output.redshifts redshifts)."""
        out = self.values["output"]
        end = self.values["run"]["t_end"]
        if out.get("redshifts"):
            times = sorted(1.0 / (1.0 + z) for z in out["redshifts"])
        elif out.get("times"):
            times = list(out["times"])
        elif out.get("interval"):
            k = int(math.floor(end / out["interval"] + 1e-9))
            times = [out["interval"] * (i + 1) for i in range(k)]
        else:
            times = []
        times = [t for t in times if t < end and abs(t - end) > 1e-12 * end] + [end]
        return [self._clock(t) for t in times]

    def _clock(self, t: float) -> float:
        cos = self.cosmology_config()
        if cos is None:
            return t
        import numpy as np

        from .cosmology import cosmic_time

        return float(cosmic_time(cos, t, np))

    def cosmology_config(self) -> CosmologyConfig | None:
        """The CosmologyConfig of [cosmology] in code units (H0 from km/s/Mpc), or None without one.  An
        astropy name takes its H0, Om0 and Ob0 and Omega_Lambda = 1 - Om0 (radiation and curvature
        neglected, as GADGET-2 does)."""
        c = self.values["cosmology"]
        if c["name"] is None and c["H0"] is None:
            return None
        if c["name"] is not None:
            ref = _units.astropy_cosmology(c["name"])
            h0, om = float(ref.H0.to_value("km / (s Mpc)")), float(ref.Om0)
            ol, ob = 1.0 - om, float(ref.Ob0 or 0.0)
        else:
            h0, om = c["H0"], c["omega_matter"]
            ol = 1.0 - om if c["omega_lambda"] is None else c["omega_lambda"]
            ob = c["omega_baryon"] or 0.0
        # H0 [km/s/Mpc] -> code units: 1 / (Mpc / km/s) ... times the code's time unit
        mpc_in_km = 3.0856775814913673e19
        t_unit = self.units["UnitLength_in_cm"] / self.units["UnitVelocity_in_cm_per_s"]
        try:
            return CosmologyConfig(hubble0=h0 / mpc_in_km * t_unit, omega_matter=om, omega_lambda=ol,
                                   omega_baryon=ob, little_h=h0 / 100.0, max_dlna=c["max_dlna"])
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def viscosity_config(self) -> ViscosityConfig:
        """The static viscosity choices; for Braginskii the eq. 10/12 constants in this run's units."""
        v = self.values["viscosity"]
        model = ViscosityModel(v["model"])
        extra = {}
        if model is ViscosityModel.BRAGINSKII:
            from .viscosity import braginskii_constants

            c = braginskii_constants(self.units, v["mean_molecular_weight"], v["coulomb_log"], v["ion_charge"],
                                     v["ion_mass"])
            extra = dict(braginskii_eta=c["eta_per_w52"], mfp_coefficient=c["mfp_per_w2"])
        return ViscosityConfig(model=model, saturation=v["saturation"], timestep_alpha=v["timestep_alpha"],
                               diffusion_courant=v["diffusion_courant"],
                               gradient_correction=v["gradient_correction"], **extra)

    def pm_config(self, periodic: bool) -> PMConfig | None:
        """The PMConfig of ``gravity.pm`` (None without it); G defaults to Newton's constant in the run's units
        (astropy), periodic to the box's periodicity."""
        pm = self.values["gravity"]["pm"]
        if pm is None:
            return None
        G = pm.get("G")
        if G is None:
            G = _units.gravitational_constant(self.units)
        pm_periodic = pm.get("periodic", periodic)
        if pm_periodic and not periodic:
            raise ConfigError("gravity.pm.periodic = true in a non-periodic box: periodic gravity needs a periodic "
                              "box (set gravity.pm.periodic = false for isolated gravity)")
        # (an explicit periodic = false in 2-D is refused when the keys are loaded; here the default, from an
        # open box)
        if not pm_periodic and self.dimension != 3:
            raise ConfigError(f"gravity.pm.periodic = false needs run.dimension = 3 (isolated PM uses the 3-D 1/r "
                              f"kernel; got {self.dimension})")
        return PMConfig(grid=pm["grid"], periodic=pm_periodic, softening=pm["softening"],
                        assignment=Assignment(pm["assignment"]), differencing=Differencing(pm["differencing"]),
                        G=G, short_range=pm["short_range"], asmth=pm.get("asmth", _default(PMConfig, "asmth")),
                        rcut=pm.get("rcut", _default(PMConfig, "rcut")))

    def nfw_halo(self) -> dict | None:
        """The ``gravity.external`` halo in code units, dict(m200, concentration, rho_crit, G), or None (what
        halo-dependent problem generators such as ``hydrostatic_nfw`` are given)."""
        cfg = self.nfw_config((0.0, 0.0, 0.0)) if self.values["gravity"]["external"] is not None else None
        if cfg is None:
            return None
        return dict(m200=float(self.params.nfw_m200), concentration=float(self.params.nfw_concentration),
                    rho_crit=cfg.rho_crit, G=cfg.G)

    def nfw_config(self, box) -> NFWConfig | None:
        """The NFWConfig of ``gravity.external`` (None without it): centre (default the box centre), the
        critical density at its redshift in its astropy cosmology and G, in the run's units."""
        ext = self.values["gravity"]["external"]
        if ext is None:
            return None
        centre = ext.get("centre") or [0.5 * b for b in box]
        return NFWConfig(centre=tuple(float(x) for x in centre[:3]),
                         rho_crit=_units.critical_density(self.units, ext["redshift"], ext["cosmology"]),
                         G=_units.gravitational_constant(self.units))

    def boundary_config(self, box, periodic: bool, particles=None) -> BoundaryConfig:
        """The wall treatment; ``boundaries.faces = "auto"`` finds the faces from ``particles`` = (pos,
        boundary) of the initial conditions or checkpoint (``walls.infer_faces``)."""
        from . import walls

        b = self.values["boundaries"]
        treatment = WallTreatment(b["treatment"])
        if treatment is WallTreatment.PRESCRIBED:
            return BoundaryConfig()
        if b["faces"] != "auto":
            faces = tuple((int(a), float(p), int(sd)) for a, p, sd in b["faces"])
            bad = [f for f in faces if f[0] >= self.dimension]
            if bad:
                raise ConfigError(f"boundaries.faces: axis {bad[0][0]} in {self.dimension} dimensions")
            return BoundaryConfig(treatment=treatment, faces=faces)
        if particles is None:
            raise ConfigError('boundaries.faces = "auto" needs the particles to find the faces in')
        pos, boundary = particles
        if not _any(boundary):
            raise ConfigError("boundaries.treatment = 'extrapolated': the initial conditions hold no boundary "
                              "particles (BoundaryFlag = 1); use 'prescribed' or add walls")
        try:
            faces = walls.infer_faces(pos, boundary, box, periodic, self.dimension)
        except ValueError as e:
            raise ConfigError(f"boundaries.faces = \"auto\": {e}") from None
        return BoundaryConfig(treatment=treatment, faces=faces)

    def make_config(self, box, periodic: bool, dark_matter: bool = False, particles=None) -> Config:
        """The static Config for initial conditions in ``box`` (``dark_matter``: they hold PartType1;
        ``particles``: their (pos, boundary), from which ``boundaries.faces = "auto"`` finds the wall faces)."""
        gravity = self.values["gravity"]["constant"]
        if dark_matter and self.values["gravity"]["pm"] is None:
            raise ConfigError("the initial conditions hold dark matter (PartType1), which needs gravity.pm: "
                              "self-gravity is its only force and the PM softening sets its time step")
        try:
            return Config(dimension=self.dimension, box=tuple(box), periodic=periodic, precision=self.precision,
                          hydro=self.hydro, balsara=self.balsara, viscosity=self.viscosity_config(),
                          constant_gravity=any(g != 0.0 for g in gravity), pm=self.pm_config(periodic),
                          nfw=self.nfw_config(box), cooling=self.cooling_config(),
                          feedback=self.feedback_config(box), star_formation=self.star_formation_config(),
                          boundaries=self.boundary_config(box, periodic, particles),
                          cosmology=self.cosmology_config())
        except ValueError as e:   # (what the Config itself refuses, e.g. a cosmology with hierarchical steps)
            raise ConfigError(str(e)) from None

    def star_formation_config(self) -> StarFormationConfig:
        """The static star-formation choices in code units, with the threshold density derived from them and
        the cooling function (``star_formation.derived``)."""
        c = self.values["star_formation"]
        model = StarFormationModel(c["model"])
        if model is StarFormationModel.NONE:
            return StarFormationConfig()
        from .star_formation import derived

        t0 = c["timescale"]
        t0 = _units.quantity_in_code_units(t0, "time", self.units) if isinstance(t0, str) else float(t0)
        keys = ("beta", "evaporation", "supernova_temperature", "cloud_temperature")
        return StarFormationConfig(model=model, timescale=t0, generations=c["generations"],
                                   capacity=c["capacity"], seed=c["seed"], **{k: c[k] for k in keys},
                                   **derived(self.cooling_config(), t0, *(c[k] for k in keys)))

    def feedback_config(self, box) -> FeedbackConfig | None:
        """The FeedbackConfig of ``feedback.bubbles`` in code units (None without it): the centre defaults to
        the NFW halo's (``gravity.external.centre``), else the box centre; ``first`` to one interval."""
        b = self.values["feedback"]["bubbles"]
        if b is None:
            return None
        from .feedback import unit_axis

        def code(k):
            q = b[k]
            if isinstance(q, str):
                return _units.quantity_in_code_units(q, _BUBBLE_KINDS[k], self.units, b["h"])
            return float(q)

        ext = self.values["gravity"]["external"]
        centre = b.get("centre") or (ext or {}).get("centre") or [0.5 * x for x in box] + [0.0] * (3 - len(box))
        interval = code("interval")
        return FeedbackConfig(energy=code("energy"), radius=code("radius"), distance=code("distance"),
                              interval=interval, first=code("first") if "first" in b else interval,
                              axis=unit_axis(b["axis"]), centre=tuple(float(x) for x in centre[:3]),
                              edge=float(b.get("edge", 0.0)))

    def cooling_config(self) -> CoolingConfig:
        """The static cooling choices, with the rate constants in this run's units (``cooling.constants``)."""
        c = self.values["cooling"]
        model = CoolingModel(c["model"])
        if model is CoolingModel.NONE:
            return CoolingConfig()
        from .cooling import constants

        return CoolingConfig(model=model, hydrogen_fraction=c["hydrogen_fraction"],
                             temperature_floor=c["temperature_floor"], redshift=c["redshift"],
                             timestep_factor=c["timestep_factor"],
                             **constants(self.units, self.hydro.gamma, c["hydrogen_fraction"]))

    def make_initial_conditions(self):
        """The ``InitialConditions`` of this configuration: a built-in generator (given run.dimension,
        run.seed, hydro.gamma, hydro.neighbours and the gravity.external halo where it takes them; keys of
        initial_conditions.params win) or a GADGET-layout file (``io.read_initial_conditions``)."""
        import inspect

        from . import io, problems

        if self.problem is None:
            return io.read_initial_conditions(self.ic_file, self.dimension)
        prob = problems.PROBLEMS[self.problem]
        sig = inspect.signature(prob.generator).parameters
        kw = dict(self.ic_params)
        for k in kw:
            if k not in sig or k in ("halo", "pm"):
                raise ConfigError(f"unknown key initial_conditions.params.{k} for problem {self.problem!r}; "
                                  f"allowed: {', '.join(p for p in sig if p not in ('dimension', 'halo', 'pm'))}")
        kw.setdefault("dimension", self.dimension)
        for name, value in (("seed", self.values["run"]["seed"]), ("gamma", self.hydro.gamma),
                            ("neighbours", self.hydro.neighbours),
                            ("wall_treatment", self.values["boundaries"]["treatment"])):
            if name in sig:
                kw.setdefault(name, value)
        if "halo" in sig:   # the equilibrium is built in the configured halo (gravity.external)
            kw.setdefault("halo", self.nfw_halo())
        if "pm" in sig and self.values["gravity"]["pm"] is not None:   # ... and the run's own PM field
            kw.setdefault("pm", self.pm_config(False))
        if "cosmology" in sig:   # (cosmological problems: the background, G and the units they are made in)
            kw.setdefault("cosmology", self.cosmology_config())
            kw.setdefault("units", self.units)
            pm = self.values["gravity"]["pm"]
            kw.setdefault("G", (pm or {}).get("G") or _units.gravitational_constant(self.units))
        try:
            return prob.generator(**kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"initial_conditions.params for {self.problem!r}: {e}") from None

    def to_toml(self) -> str:
        return dumps_toml(self.values)


def load(source: str | Path | dict, overrides: list[str] = ()) -> RunSpec:
    """Read and validate a configuration: a TOML file, a built-in problem name, or a dict; ``overrides`` are
    ``section.key=value`` assignments (``--set``) applied first.  Raises ``ConfigError``."""
    raw = _read(source)
    for ov in overrides:
        apply_override(raw, ov)
    raw = _with_preset(raw)
    _check_names(raw)
    values = {section: _fill(section, raw.get(section, {})) for section in SCHEMA}
    _check_consistency(values, raw)
    return _build(values)


def _read(source) -> dict:
    """The raw TOML dict of a file, a built-in problem's name or a dict (copied)."""
    from .problems import PROBLEMS

    if isinstance(source, dict):
        return copy.deepcopy(source)
    text = str(source)
    if text in PROBLEMS and not Path(text).is_file():
        return {"initial_conditions": {"problem": text}}
    path = Path(text)
    if not path.is_file():
        raise ConfigError(f"configuration file {text!r} not found (built-in problems: {', '.join(PROBLEMS)})")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{text}: not valid TOML: {e}") from None


def _with_preset(raw: dict) -> dict:
    """``raw`` over the defaults of its built-in problem, if it names one.  The user's output.times or
    interval replaces the preset's other one; a user's viscosity.model starts from that model's defaults."""
    from .problems import PROBLEMS

    problem = raw.get("initial_conditions", {}).get("problem")
    if problem is None:
        return raw
    if problem not in PROBLEMS:
        raise ConfigError(f"initial_conditions.problem = {problem!r}: unknown problem"
                          f"{_suggest(problem, PROBLEMS)}; built-in: {', '.join(PROBLEMS)}")
    defaults = copy.deepcopy(PROBLEMS[problem].defaults)
    user_out = raw.get("output", {})
    for a, b in (("times", "interval"), ("interval", "times")):
        if a in user_out and b not in user_out:
            defaults.get("output", {}).pop(b, None)
    if "model" in raw.get("viscosity", {}):
        defaults.pop("viscosity", None)
    return _merge(defaults, raw)


def _check_names(raw: dict) -> None:
    """Unknown sections and keys are errors, with a did-you-mean and the allowed names."""
    for section, table in raw.items():
        if section not in SCHEMA:
            raise ConfigError(f"unknown section [{section}]{_suggest(section, SCHEMA)}; "
                              f"allowed: {', '.join(SCHEMA)}")
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}] must be a table")
        for key in table:
            if f"{section}.{key}" in REMOVED_KEYS:
                raise ConfigError(f"{section}.{key} was removed: {REMOVED_KEYS[f'{section}.{key}']}")
            if key not in SCHEMA[section]:
                raise ConfigError(f"unknown key {section}.{key}{_suggest(key, SCHEMA[section])}; "
                                  f"allowed: {', '.join(SCHEMA[section])}")


def _fill(section: str, table: dict) -> dict:
    """One section's values: each key checked, or its default (an error if it has none)."""
    out = {}
    for key, (check, default) in SCHEMA[section].items():
        v = table.get(key, _MISSING)
        if v is _MISSING:
            if default is _MISSING:
                raise ConfigError(f"{section}.{key} is required")
            out[key] = copy.deepcopy(default)
        else:
            out[key] = None if v is None else check(f"{section}.{key}", v)
    return out


def _check_consistency(values: dict, raw: dict) -> None:
    """Rules across keys: one initial-condition source, times or interval, viscosity, the [fit] table."""
    ic = values["initial_conditions"]
    if (ic["file"] is None) == (ic["problem"] is None):
        raise ConfigError("initial_conditions: give exactly one of 'file' or 'problem'")
    if ic["file"] is not None and ic["params"]:
        raise ConfigError("initial_conditions.params is only for built-in problems")
    if values["output"]["times"] and values["output"]["interval"]:
        raise ConfigError("output: give 'times' or 'interval', not both")
    _check_cosmology(values, raw)
    _check_viscosity(values, raw)
    _check_cooling(values, raw)
    if values["boundaries"]["treatment"] != "prescribed" and values["hydro"]["time_stepping"] == "hierarchical":
        raise ConfigError("boundaries.treatment = 'extrapolated' needs hydro.time_stepping = 'global' (a "
                          "hierarchical sub-step's short pair list does not hold the wall particles' fluid "
                          "neighbours that the extrapolation needs)")
    if values["boundaries"]["treatment"] == "prescribed" and values["boundaries"]["faces"] != "auto":
        raise ConfigError("boundaries.faces has no effect with boundaries.treatment = 'prescribed'")
    _check_star_formation(values)
    # (the checks that need only the keys, here rather than where the Config is made: that follows the
    # initial conditions, and a problem's may take long to make -- a glass to relax)
    g, dim = values["gravity"], values["run"]["dimension"]
    if g["pm"] is not None and g["pm"].get("periodic") is False and dim != 3:
        raise ConfigError(f"gravity.pm.periodic = false needs run.dimension = 3 (isolated PM uses the 3-D 1/r "
                          f"kernel; got {dim})")
    if g["external"] is not None and dim != 3:
        raise ConfigError(f"gravity.external (an NFW halo) needs run.dimension = 3 (got {dim})")
    b = values["feedback"]["bubbles"]
    if b is not None and not raw.get("units") and any(isinstance(b[k], str) for k in _BUBBLE_KINDS if k in b):
        raise ConfigError("feedback.bubbles with physical quantities (e.g. \"2.5e60 erg\") needs a physical unit "
                          "system: give [units] length, mass and velocity")
    if any(k in raw.get("fit", {}) for k in ("parameters", "initial", "target")):
        _check_fit(values)   # a [fit] table of defaults only (as params-used.toml writes it) is no fit
        _check_fit_target(values)


def _build(values: dict) -> RunSpec:
    """The RunSpec of validated ``values``: HydroConfig, Params (in code units) and the unit system."""
    try:
        units = _units.units_cgs(values["units"]) if values["units"] != _UNIT_DEFAULTS else dict(_units.CGS)
    except _units.UnitsError as e:
        raise ConfigError(str(e)) from None
    h = values["hydro"]
    hydro = HydroConfig(**dict(h, kernel=Kernel(h["kernel"]),
                               neighbour_backend=NeighbourBackend(h["neighbour_backend"]),
                               time_stepping=TimeStepping(h["time_stepping"])))
    av, visc = values["artificial_viscosity"], values["viscosity"]
    ext = values["gravity"]["external"]
    nfw = {}
    if ext is not None:
        m200 = ext["m200"]
        if isinstance(m200, str):   # an astropy mass (/h: of the halo's cosmology) -> code units
            m200 = _units.quantity_in_code_units(m200, "mass", units, _units.little_h(ext["cosmology"]))
        nfw = dict(nfw_m200=float(m200), nfw_concentration=ext["concentration"])
    params = Params(alpha=av["alpha"], eta=visc["eta"], zeta=visc["zeta"], suppression=visc["suppression"],
                    gravity=tuple(values["gravity"]["constant"]), **nfw)
    ic = values["initial_conditions"]
    return RunSpec(values=values, params=params, hydro=hydro, precision=Precision(values["run"]["precision"]),
                   dimension=values["run"]["dimension"], balsara=av["balsara"], problem=ic["problem"],
                   ic_file=ic["file"], ic_params=dict(ic["params"]), units=units)


def _any(x) -> bool:
    import numpy as np

    return bool(np.any(np.asarray(x)))


_UNIT_DEFAULTS = {k: default for k, (_, default) in SCHEMA["units"].items()}


def _check_cosmology(values: dict, raw: dict) -> None:
    """[cosmology]: a name or the parameters; with it, run.t_end and output.times are scale factors."""
    c, out = values["cosmology"], values["output"]
    # (params-used.toml writes every key with its default: only a changed one says a cosmology was meant)
    given = [k for k, v in raw.get("cosmology", {}).items() if v != SCHEMA["cosmology"][k][1]]
    if c["name"] is None and c["H0"] is None:
        if given:
            raise ConfigError(f"[cosmology] gives {', '.join(given)} but neither 'name' (an astropy cosmology) nor "
                              "'H0': comoving integration needs one of them")
        if out["redshifts"]:
            raise ConfigError("output.redshifts needs a [cosmology] (comoving integration)")
        return
    params = [k for k in ("H0", "omega_matter", "omega_lambda", "omega_baryon") if c[k] is not None]
    if c["name"] is not None:
        if params:
            raise ConfigError(f"cosmology: give 'name' or the parameters ({', '.join(params)}), not both")
        try:
            _units.astropy_cosmology(c["name"])
        except ValueError as e:
            raise ConfigError(f"cosmology.name: {e}") from None
    elif c["omega_matter"] is None:
        raise ConfigError("cosmology.omega_matter is required with cosmology.H0")
    if out["interval"]:
        raise ConfigError("output.interval: in a cosmological run give output.times (scale factors) or "
                          "output.redshifts")
    if sum(bool(out[k]) for k in ("times", "redshifts")) > 1:
        raise ConfigError("output: give 'times' (scale factors) or 'redshifts', not both")
    if not values["run"]["t_end"] <= 100.0:
        raise ConfigError(f"run.t_end = {values['run']['t_end']}: in a cosmological run it is the final scale "
                          "factor (1 today)")
    if values["cooling"]["redshift"] is not None:
        raise ConfigError("cooling.redshift with a [cosmology]: the inverse Compton term takes the run's own "
                          "redshift at each step; leave it out")
    if values["units"] == _UNIT_DEFAULTS:
        raise ConfigError("[cosmology] needs a physical unit system ([units] length, mass, velocity; e.g. "
                          "\"1 kpc\", \"1e10 solMass\", \"1 km/s\"): H0 and G are converted into it")


def _check_viscosity(values: dict, raw: dict) -> None:
    """Inconsistent viscosity settings are errors, not silently ignored keys."""
    v = values["viscosity"]
    model = v["model"]
    if model == "none":
        for key, neutral in (("eta", 0.0), ("zeta", 0.0), ("suppression", 1.0)):
            if v[key] != neutral:
                raise ConfigError(f"viscosity.{key} = {v[key]!r} has no effect with viscosity.model = 'none'; "
                                  f"set model = 'constant' (eta, zeta) or 'braginskii' (suppression, zeta)")
    elif model == "constant":
        if v["suppression"] != 1.0:
            raise ConfigError(f"viscosity.suppression = {v['suppression']!r} is the Braginskii factor f; "
                              "with model = 'constant' set eta directly")
    elif model == "braginskii":
        if v["eta"] != 0.0:
            raise ConfigError(f"viscosity.eta = {v['eta']!r}: the braginskii model computes eta from SS06 eq. 12; "
                              "scale it with viscosity.suppression, or use model = 'constant'")
        if not raw.get("units"):
            raise ConfigError("viscosity.model = 'braginskii' needs a physical unit system: give [units] "
                              "length, mass and velocity (e.g. \"1 kpc\", \"1e10 solMass\", \"1 km/s\")")


def _check_cooling(values: dict, raw: dict) -> None:
    """Cooling needs physical units; its other keys act only with a model."""
    c = values["cooling"]
    if c["model"] == "none":
        # (params-used.toml writes every key with its default: only a changed one is a mistake)
        given = [k for k, (_, default) in SCHEMA["cooling"].items() if k != "model" and c[k] != default]
        if given:
            raise ConfigError(f"cooling.{given[0]} has no effect with cooling.model = 'none'; set model = 'kwh96'")
        return
    if not raw.get("units"):
        raise ConfigError(f"cooling.model = {c['model']!r} needs a physical unit system: give [units] length, "
                          "mass and velocity (e.g. \"1 kpc\", \"1e10 solMass\", \"1 km/s\")")


def _check_star_formation(values: dict) -> None:
    """Star formation needs cooling (its threshold and effective EOS are made of the cooling function) and, for
    its stars, gravity from the mesh where the gas feels any; its other keys act only with a model."""
    c = values["star_formation"]
    if c["model"] == "none":
        given = [k for k, (_, default) in SCHEMA["star_formation"].items() if k != "model" and c[k] != default]
        if given:
            raise ConfigError(f"star_formation.{given[0]} has no effect with star_formation.model = 'none'; set "
                              "model = 'sh03'")
        return
    if values["cooling"]["model"] == "none":
        raise ConfigError("star_formation.model = 'sh03' needs radiative cooling: set cooling.model = 'kwh96'")
    g = values["gravity"]
    if g["pm"] is None and (g["external"] is not None or any(x != 0.0 for x in g["constant"])):
        raise ConfigError("star_formation with gravity.external or gravity.constant needs gravity.pm: the stars "
                          "are collisionless particles, which are kicked with the mesh's forces (without any "
                          "gravity they move ballistically)")
    if values["run"]["dimension"] != 3:
        raise ConfigError(f"star_formation needs run.dimension = 3 (got {values['run']['dimension']})")


def _check_fit(values: dict) -> None:
    """The [fit] table: known parameters consistent with the viscosity model, one positive start value each,
    an optax optimiser."""
    f = values["fit"]
    model = ViscosityModel(values["viscosity"]["model"])
    if f["parameters"] is None or f["initial"] is None or f["target"] is None:
        raise ConfigError("[fit] needs parameters, initial and target")
    for name in f["parameters"]:
        if name not in FIT_PARAMETER_KEYS:
            raise ConfigError(f"fit.parameters: {name!r} cannot be fitted{_suggest(name, FIT_PARAMETER_KEYS)}; "
                              f"allowed: {', '.join(FIT_PARAMETER_KEYS)}")
        if model not in PARAMETERS[name].models:
            raise ConfigError(f"fit.parameters: {name!r} has no effect with viscosity.model = {model.value!r} "
                              f"(needs {' or '.join(m.value for m in PARAMETERS[name].models)})")
    try:
        optax_optimizer(f["optimizer"])
    except ValueError as e:
        raise ConfigError(f"fit.optimizer = {f['optimizer']!r}: {e}") from None
    if len(set(f["parameters"])) != len(f["parameters"]):
        raise ConfigError(f"fit.parameters = {f['parameters']!r}: each parameter once")
    if len(f["initial"]) != len(f["parameters"]):
        raise ConfigError(f"fit.initial = {f['initial']!r}: one start value per parameter "
                          f"({len(f['parameters'])}), all > 0 (fitted in log space)")


def _check_fit_target(values: dict) -> None:
    """fit.target: either snapshot file(s) with fittable fields or an analytic flow with its viscosity."""
    t = values["fit"]["target"]
    for key in t:
        if key not in FIT_TARGET_KEYS:
            raise ConfigError(f"unknown key fit.target.{key}{_suggest(key, FIT_TARGET_KEYS)}; "
                              f"allowed: {', '.join(FIT_TARGET_KEYS)}")
    if ("snapshot" in t) == ("analytic" in t):
        raise ConfigError("fit.target: give exactly one of snapshot = \"FILE\" (or a list) or analytic = "
                          f"one of {', '.join(PROFILES)}")
    if "snapshot" in t:
        files = t["snapshot"] if isinstance(t["snapshot"], list) else [t["snapshot"]]
        if not files or not all(isinstance(x, str) for x in files):
            raise ConfigError(f"fit.target.snapshot = {t['snapshot']!r}: expected a file name or a list of them")
        for name in files:
            if not Path(name).is_file():
                raise ConfigError(f"fit.target.snapshot: file {name!r} not found")
        for name in _names("fit.target.fields", t.get("fields", ["Velocities"])):
            if name not in SNAPSHOT_FIELDS:
                raise ConfigError(f"fit.target.fields: {name!r} is not a fittable snapshot field"
                                  f"{_suggest(name, SNAPSHOT_FIELDS)}; allowed: {', '.join(SNAPSHOT_FIELDS)}")
        for key in ("analytic", "eta", "wall_offset"):
            if key in t:
                raise ConfigError(f"fit.target.{key} belongs to an analytic target, not a snapshot one")
        return
    if t["analytic"] not in PROFILES:
        raise ConfigError(f"fit.target.analytic = {t['analytic']!r}: allowed values are {', '.join(PROFILES)}")
    if "fields" in t:
        raise ConfigError("fit.target.fields belongs to a snapshot target (an analytic one fits v_x)")
    if "eta" in t:
        _num(float, 0.0, lo_open=True)("fit.target.eta", t["eta"])
    elif not values["viscosity"]["eta"] > 0:
        raise ConfigError("fit.target: an analytic target needs the observed viscosity: give "
                          "fit.target.eta (or viscosity.eta)")
    if "wall_offset" in t:
        _num(float, 0.0)("fit.target.wall_offset", t["wall_offset"])


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + " }"
    return str(v)


def dumps_toml(values: dict, header: str = "") -> str:
    """Serialise a two-level dict (sections of scalars, lists and inline tables); None values are omitted."""
    lines = [header] if header else []
    for section, table in values.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            if v is not None:
                lines.append(f"{k} = {_fmt(v)}")
        lines.append("")
    return "\n".join(lines)
