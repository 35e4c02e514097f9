"""Configuration loading (``jaxsph.config.load``): the reference in docs/configuration.md matches the keys the
code accepts, defaults, presets and overrides, the error messages, and the params-used.toml round trip.
Host-only (no run is stepped): fast."""
import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest

from jaxsph import ConfigError, HydroConfig, Params, ViscosityConfig, load_config
from jaxsph import config as jconfig
from jaxsph.state import PARAMETERS

DOC = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
#: inline tables whose keys the reference documents in a table of their own
SUBTABLES = {"gravity.pm": jconfig.PM_KEYS, "gravity.external": jconfig.EXTERNAL_KEYS,
             "fit.target": jconfig.FIT_TARGET_KEYS, "feedback.bubbles": jconfig.BUBBLE_KEYS}


def documented() -> dict:
    """{section or subtable: {key: default cell}} from the tables under ``## `[section]` `` and
    ``### `a.b` `` headings of docs/configuration.md (first column a key in backticks)."""
    out, current = {}, None
    for line in DOC.read_text().splitlines():
        m = re.match(r"^#{2,3} `\[?([a-z_.]+)\]?`\s*$", line)
        if m:
            current = m.group(1)
            out[current] = {}
        elif line.startswith("#"):
            current = None
        elif current and (m := re.match(r"^\| `([A-Za-z_0-9]+)` \|[^|]*\| ([^|]*) \|", line)):
            out[current][m.group(1)] = m.group(2).strip()
    return out


def test_reference_documents_every_key_and_only_those():
    doc = documented()
    accepted = {s: tuple(keys) for s, keys in jconfig.SCHEMA.items()} | SUBTABLES
    assert set(doc) == set(accepted)
    for section, keys in accepted.items():
        assert set(doc[section]) == set(keys), section


def test_reference_defaults_are_the_codes():
    """Every default the reference writes as a TOML value (in backticks) is the default load fills in."""
    doc = documented()
    checked = 0
    for section, keys in jconfig.SCHEMA.items():
        for key, (_, default) in keys.items():
            cell = doc[section][key]
            if cell.startswith("`"):
                assert tomllib.loads(f"v = {cell.strip('`')}")["v"] == default, f"{section}.{key}"
                checked += 1
    assert checked > 40


def test_defaults_come_from_the_dataclasses():
    """One place for each default: the schema's are the fields' of HydroConfig, ViscosityConfig and Params."""
    schema = jconfig.SCHEMA
    for f in dataclasses.fields(HydroConfig):
        v = f.default.value if hasattr(f.default, "value") else f.default
        assert schema["hydro"][f.name][1] == v
    for name in ("model", "saturation", "timestep_alpha", "diffusion_courant"):
        d = getattr(ViscosityConfig, name)
        assert schema["viscosity"][name][1] == getattr(d, "value", d)
    for key, p in PARAMETERS.items():
        section, name = key.split(".")
        d = getattr(Params, p.field)
        assert schema[section][name][1] == (list(d) if isinstance(d, tuple) else d)
    spec = load_config({"run": {"t_end": 1.0}, "initial_conditions": {"problem": "lattice"}})
    assert spec.hydro == HydroConfig() and spec.params == Params()


def test_parameters_table():
    """One table for fit, sweep and Params: the sweep set, and the fittable subset of it."""
    assert set(PARAMETERS) == {"viscosity.eta", "viscosity.zeta", "viscosity.suppression",
                               "artificial_viscosity.alpha", "gravity.constant"}
    assert jconfig.FIT_PARAMETER_KEYS == ("viscosity.eta", "viscosity.zeta", "viscosity.suppression",
                                          "artificial_viscosity.alpha")
    fields = {f.name for f in dataclasses.fields(Params)}
    assert all(p.field in fields for p in PARAMETERS.values())


def minimal(**sections):
    raw = {"run": {"t_end": 1.0}, "initial_conditions": {"problem": "lattice"}}
    for k, v in sections.items():
        raw.setdefault(k, {}).update(v)
    return raw


@pytest.mark.parametrize("raw, overrides, message", [
    (minimal(hydr={"gamma": 1.4}), [], "unknown section [hydr] (did you mean 'hydro'?); allowed: run,"),
    (minimal(hydro={"gama": 1.4}), [], "unknown key hydro.gama (did you mean 'gamma'?); allowed: gamma, kernel"),
    (minimal(), ["run.chunk_steps=256"], "run.chunk_steps was removed: it never did anything; delete it"),
    (minimal(hydro={"gamma": "1.4"}), [], "hydro.gamma = '1.4': expected a number"),
    (minimal(hydro={"h_max_iterations": 4.5}), [], "hydro.h_max_iterations = 4.5: expected an integer"),
    (minimal(hydro={"courant": 1.5}), [], "hydro.courant = 1.5: must be <= 1"),
    (minimal(hydro={"gamma": 1.0}), [], "hydro.gamma = 1.0: must be > 1.0"),
    (minimal(hydro={"gamma": math.nan}), [], "hydro.gamma = nan: must be finite"),
    (minimal(), ["hydro.courant=nan"], "hydro.courant = nan: must be finite"),
    (minimal(run={"dimension": 4}), [], "run.dimension = 4: allowed values are 1, 2, 3"),
    (minimal(artificial_viscosity={"balsara": 1}), [], "artificial_viscosity.balsara = 1: expected true or false"),
    (minimal(hydro={"neighbour_backend": "cell"}), [], "allowed values are 'auto', 'jax_md', 'cells', 'levels'"),
    ({"initial_conditions": {"file": "ics.hdf5"}}, [], "run.t_end is required"),
    (minimal(viscosity={"eta": 0.1}), [], "viscosity.eta = 0.1 has no effect with viscosity.model = 'none'"),
    (minimal(viscosity={"model": "constant", "suppression": 0.5}), [], "is the Braginskii factor f"),
    (minimal(viscosity={"model": "braginskii", "eta": 0.5}), [], "the braginskii model computes eta"),
    (minimal(viscosity={"model": "braginskii"}), [], "needs a physical unit system"),
    (minimal(output={"times": [0.1, 0.2], "interval": 0.1}), [], "output: give 'times' or 'interval', not both"),
    (minimal(output={"times": [0.2, 0.1]}), [], "times must increase"),
    (minimal(output={"checkpoint_every": "5 parsecs"}), [], "output.checkpoint_every = '5 parsecs': expected"),
    (minimal(initial_conditions={"file": "ics.hdf5"}), [], "give exactly one of 'file' or 'problem'"),
    (minimal(initial_conditions={"problem": "sodd"}), [], "unknown problem (did you mean 'sod'?)"),
    (minimal(units={"length": "1 parsecs"}), [], "units.length = '1 parsecs': not a length"),
    (minimal(gravity={"pm": {"grid": 64, "sofening": 0.1}}), [], "unknown key gravity.pm.sofening (did you mean "
                                                                 "'softening'?)"),
    (minimal(gravity={"external": {"m200": "1e15 km"}}), [], "gravity.external.m200 = '1e15 km': not a mass"),
    (minimal(), ["hydro.gamma"], "--set 'hydro.gamma': expected section.key=value"),
    (minimal(), ["gamma=1.4"], "--set 'gamma=1.4': expected section.key=value"),
])
def test_errors_name_the_key_the_value_and_what_is_allowed(raw, overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(raw, overrides)
    assert message in str(err.value)


@pytest.mark.parametrize("fit, message", [
    ({"parameters": ["viscosity.eta"], "initial": [0.3]}, "[fit] needs parameters, initial and target"),
    ({"parameters": ["viscosity.etta"], "initial": [0.3], "target": {"analytic": "couette"}},
     "fit.parameters: 'viscosity.etta' cannot be fitted (did you mean 'viscosity.eta'?)"),
    ({"parameters": ["gravity.constant"], "initial": [0.3], "target": {"analytic": "couette"}},
     "'gravity.constant' cannot be fitted"),
    ({"parameters": ["viscosity.suppression"], "initial": [0.3], "target": {"analytic": "couette"}},
     "has no effect with viscosity.model = 'constant' (needs braginskii)"),
    ({"parameters": ["viscosity.eta"], "initial": [0.3, 1.0], "target": {"analytic": "couette"}},
     "one start value per parameter"),
    ({"parameters": ["viscosity.eta"], "initial": [0.3], "optimizer": "adamm", "target": {"analytic": "couette"}},
     "fit.optimizer = 'adamm': not an optax optimiser"),
    ({"parameters": ["viscosity.eta"], "initial": [0.3], "target": {"analytic": "couete"}},
     "fit.target.analytic = 'couete': allowed values are couette, poiseuille, shear_wave"),
    ({"parameters": ["viscosity.eta"], "initial": [0.3], "target": {"analytic": "couette", "field": ["x"]}},
     "unknown key fit.target.field (did you mean 'fields'?)"),
    ({"parameters": ["viscosity.eta"], "initial": [0.3], "target": {"snapshot": "nowhere.hdf5"}},
     "fit.target.snapshot: file 'nowhere.hdf5' not found"),
])
def test_fit_errors(fit, message):
    with pytest.raises(ConfigError) as err:
        load_config("couette", [f"fit.{k}={jconfig._fmt(v)}" for k, v in fit.items()])
    assert message in str(err.value)


def test_preset_with_overrides():
    spec = load_config("couette", ["viscosity.eta=0.25", "run.t_end=0.2", "initial_conditions.params.resolution=40"])
    assert spec.run.t_end == 0.2 and spec.run.precision == "float32"          # the preset's, then --set
    assert float(spec.params.eta) == 0.25 and spec.params.alpha == 0.0
    assert spec.ic_params["resolution"] == 40 and spec.ic_params["gap"] == 0.8   # merged into the preset's table
    assert spec.output_times == [0.1, 0.2]                                     # the preset's times below t_end
    spec = load_config("shear_wave", ["output.times=[0.1, 0.2]"])   # the user's times replace the preset's interval
    assert spec.output.interval is None and spec.output_times == [0.1, 0.2, 0.5]
    spec = load_config("couette", ["viscosity.model='none'"])       # a new model starts from its own defaults
    assert spec.values["viscosity"]["eta"] == 0.0


def test_set_values_are_toml():
    assert jconfig.parse_value("[0.1, 0.2]") == [0.1, 0.2]
    assert jconfig.parse_value("'constant'") == "constant" and jconfig.parse_value("constant") == "constant"
    assert jconfig.parse_value("true") is True and jconfig.parse_value("3") == 3
    raw = {}
    jconfig.apply_override(raw, "initial_conditions.params.n_side = 8")
    assert raw == {"initial_conditions": {"params": {"n_side": 8}}}


def test_typed_sections_and_units():
    spec = load_config(minimal(output={"interval": 0.25}, units={"length": "1 kpc", "mass": "1e10 solMass",
                                                                 "velocity": "1 km/s"}))
    assert spec.run == jconfig.RunSettings(t_end=1.0) and spec.fit is None
    assert spec.output == jconfig.OutputSettings(interval=0.25) and spec.output_times == [0.25, 0.5, 0.75, 1.0]
    assert spec.ic.problem == "lattice" and spec.ic.file is None
    assert spec.units["UnitLength_in_cm"] == pytest.approx(3.0856775814913673e21, rel=1e-12)
    assert spec.units["UnitVelocity_in_cm_per_s"] == 1e5
    assert load_config(minimal()).units == {"UnitLength_in_cm": 1.0, "UnitMass_in_g": 1.0,
                                            "UnitVelocity_in_cm_per_s": 1.0}


def test_run_seed_is_the_default_seed_of_random_generators():
    jittered = ["initial_conditions.params.jitter=0.3", "initial_conditions.params.n_side=4",
                "initial_conditions.params.arrangement='cubic'"]   # (no fcc or glass fits 4 spacings)
    a = load_config("lattice", jittered).make_initial_conditions()
    b = load_config("lattice", jittered + ["run.seed=0"]).make_initial_conditions()
    c = load_config("lattice", jittered + ["run.seed=7"]).make_initial_conditions()
    d = load_config("lattice", jittered + ["run.seed=0", "initial_conditions.params.seed=7"]).make_initial_conditions()
    assert (a.pos == b.pos).all() and not (a.pos == c.pos).all() and (c.pos == d.pos).all()


@pytest.mark.parametrize("source", ["sod", "couette", "hydrostatic_nfw", "evrard", "shear_wave"])
def test_params_used_round_trip(source, tmp_path):
    """load(to_toml()) gives the same values (what params-used.toml and --restart rely on)."""
    spec = load_config(source)
    path = tmp_path / "params-used.toml"
    path.write_text("# jaxsph x.y, git abc\n" + spec.to_toml())
    again = load_config(str(path))
    assert again.values == spec.values and again.params == spec.params and again.hydro == spec.hydro
    assert again.units == spec.units


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="configuration file 'nope.toml' not found"):
        load_config("nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(bad))
