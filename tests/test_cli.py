"""The minimal command line of the core issue: ``run`` (built-in problem or TOML), ``problems``, exit codes
for bad configuration, and the contract's output files and snapshot layout."""
import csv
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from jaxsph import cli, config
from jaxsph.diagnostics import STATISTICS_COLUMNS

SMALL = ["--set", "run.dimension=1", "--set", "initial_conditions.params.resolution=100",
         "--set", "initial_conditions.params.half_length=1.0", "--set", "initial_conditions.params.right_length=1.0",
         "--set", "run.t_end=0.04", "--set", "output.times=[0.02, 0.04]"]


HELP = """
import runpy, sys
sys.argv = ["jaxsph", "--help"]
try:
    runpy.run_module("jaxsph", run_name="__main__")
except SystemExit as e:
    assert e.code == 0, e.code
print("IMPORTED", "jax" in sys.modules, "jax_md" in sys.modules, "jaxsph.cli" in sys.modules)
"""


def test_help_is_fast():
    """`python -m jaxsph --help` imports neither jax nor jax-md and answers within 3 s (0.3-0.7 s on this
    machine; importing jax alone takes longer than that bound allows on a loaded machine: ~1.5-3 s, jax-md
    ~15 s), also for every verb's --help."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "jaxsph", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "run" in out.stdout
    assert time.perf_counter() - t < 3
    out = subprocess.run([sys.executable, "-c", HELP], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "IMPORTED False False True" in out.stdout   # the command line was loaded, jax and jax-md were not
    for verb in ("run", "fit", "sweep", "info", "problems"):
        out = subprocess.run([sys.executable, "-c", HELP.replace('"--help"', f'"{verb}", "--help"')],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "IMPORTED False False True" in out.stdout, (verb, out.stderr)


def test_problems_lists_sod(capsys):
    assert cli.main(["problems"]) == 0
    assert "sod" in capsys.readouterr().out


@pytest.fixture(scope="module")
def sod_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert cli.main(["run", "sod", "--out", str(out)] + SMALL) == 0
    return out


def test_run_writes_contract_files(sod_run):
    names = sorted(p.name for p in sod_run.iterdir())
    assert names == ["log.txt", "params-used.toml", "restart", "snapshot_0000.hdf5", "snapshot_0001.hdf5",
                     "snapshot_0002.hdf5", "statistics.csv"]
    assert (sod_run / "restart" / "checkpoint.hdf5").is_file()   # the final state, to extend the run
    used = config.load(str(sod_run / "params-used.toml"))  # the written config reloads, defaults filled in
    assert used.values["run"]["dimension"] == 1 and used.values["hydro"]["gamma"] == 1.4
    assert "git" in (sod_run / "params-used.toml").read_text().splitlines()[0]
    rows = list(csv.DictReader(open(sod_run / "statistics.csv")))
    assert list(rows[0].keys()) == STATISTICS_COLUMNS and len(rows) >= 2


def test_snapshot_layout(sod_run):
    with h5py.File(sod_run / "snapshot_0002.hdf5") as f:
        hdr = f["Header"].attrs
        n = int(hdr["NumPart_ThisFile"][0])
        assert float(hdr["Time"]) == pytest.approx(0.04)
        assert int(hdr["Dimension"]) == 1 and len(hdr["NumPart_Total"]) == 6
        g = f["PartType0"]
        for name, shape in (("Coordinates", (n, 3)), ("Velocities", (n, 3)), ("ParticleIDs", (n,)),
                            ("Masses", (n,)), ("InternalEnergy", (n,)), ("Entropy", (n,)), ("Density", (n,)),
                            ("SmoothingLength", (n,)), ("Pressure", (n,)), ("BoundaryFlag", (n,)),
                            ("Acceleration", (n, 3)), ("EntropyRateArtificial", (n,))):
            assert g[name].shape == shape, name
        assert g["ParticleIDs"].dtype == np.uint64 and g["BoundaryFlag"].dtype == np.uint8
        assert np.all(g["Coordinates"][:, 1:] == 0)
        gamma = 1.4
        np.testing.assert_allclose(g["Pressure"][:], g["Entropy"][:] * g["Density"][:] ** gamma, rtol=1e-12)
        assert "[hydro]" in f["Parameters"].attrs["toml"]


@pytest.mark.parametrize("override, culprit", [
    ("hydro.gama=1.4", "did you mean 'gamma'"),
    ("hydro.gamma=1.0", "hydro.gamma"),
    ("run.dimension=4", "run.dimension"),
    ("run.t_end=-1", "run.t_end"),
    ("hydro.neighbours=1", "hydro.neighbours"),
    ("artificial_viscosity.alpha=nan", "artificial_viscosity.alpha"),
    ("initial_conditions.params.resolutoin=10", "resolutoin"),
    ("viscosity.model='braginski'", "viscosity.model"),
    ("viscosity.eta=-0.1", "viscosity.eta"),
    ("viscosity.eta=0.1", "viscosity.eta = 0.1 has no effect with viscosity.model = 'none'"),
    ("viscosity.model='braginskii'", "needs a physical unit system"),
    ("gravity.constant=[1,'x']", "gravity.constant"),
])
def test_bad_configuration_exits_2_and_writes_nothing(tmp_path, capsys, override, culprit):
    out = tmp_path / "never"
    assert cli.main(["run", "sod", "--out", str(out), "--set", override]) == 2
    assert culprit in capsys.readouterr().err
    assert not out.exists()


def test_toml_file_and_dry_run(tmp_path, capsys):
    cfg = tmp_path / "tube.toml"
    cfg.write_text("""
[run]
dimension = 1
t_end = 0.1
[initial_conditions]
problem = "sod"
params = { resolution = 50, mach = 3.0 }
[hydro]
gamma = 1.4
""")
    assert cli.main(["run", str(cfg), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    assert "t_end = 0.1" in text and "mach = 3.0" in text
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_viscous_couette_run_writes_viscosity_fields(tmp_path):
    """A tiny 2-D Couette run from the command line (float64): the contract's viscosity datasets, walls with
    their prescribed velocity and BoundaryFlag, a traceless shear stress, non-negative viscous heating."""
    out = tmp_path / "couette"
    args = ["run", "couette", "--out", str(out), "--set", "run.dimension=2", "--set", "run.precision='float64'",
            "--set", "run.t_end=0.01", "--set", "output.times=[0.01]",
            "--set", "initial_conditions.params={resolution = 25, length = 0.32, gap = 0.6, wall = 0.2}"]
    assert cli.main(args) == 0
    with h5py.File(out / "snapshot_0001.hdf5") as f:
        g = f["PartType0"]
        n = g["Coordinates"].shape[0]
        for name, shape in (("VelocityGradient", (n, 3, 3)), ("ViscousStress", (n, 3, 3)),
                            ("ShearViscosity", (n,)), ("BulkViscosity", (n,)), ("EntropyRateViscous", (n,)),
                            ("EntropyRateArtificial", (n,))):
            assert g[name].shape == shape, name
        wall = g["BoundaryFlag"][:] == 1
        assert 0 < wall.sum() < n
        vx = g["Velocities"][:, 0]
        assert set(np.unique(vx[wall])) == {-1.0, 1.0}
        np.testing.assert_allclose(g["ShearViscosity"][:], 0.5)
        s = g["ViscousStress"][:]
        assert np.abs(np.trace(s, axis1=1, axis2=2)).max() <= 1e-12 * np.abs(s).max()
        assert np.all(g["EntropyRateViscous"][:] >= 0) and g["EntropyRateViscous"][:].max() > 0
        assert np.all(g["EntropyRateViscous"][:][wall] == 0)
        np.testing.assert_allclose(g["EntropyRateArtificial"][:], 0.0, atol=0)  # alpha = 0 in the preset


@pytest.mark.slow
def test_braginskii_run_in_astrophysical_units(tmp_path):
    """Braginskii viscosity from the command line in kpc / 1e10 M_sun / km/s: ShearViscosity in the snapshot
    equals f 0.406 m_p^1/2 (k_B T)^5/2 / (e^4 ln Lambda) at each particle's temperature, by hand in cgs."""
    out = tmp_path / "brag"
    args = ["run", "shear_wave", "--out", str(out), "--set", "run.dimension=2", "--set", "run.t_end=1e-4",
            "--set", "run.precision='float64'", "--set", "output.times=[1e-4]",
            "--set", "initial_conditions.params={resolution = 16, amplitude = 10.0, sound_speed = 480.0}",
            "--set", "viscosity.model='braginskii'", "--set", "viscosity.eta=0.0",
            "--set", "viscosity.suppression=0.3", "--set", "viscosity.saturation=false",
            "--set", "units.length='1 kpc'", "--set", "units.mass='1e10 solMass'",
            "--set", "units.velocity='1 km/s'"]
    assert cli.main(args) == 0
    k_b, m_p, e_esu = 1.380649e-16, 1.67262192e-24, 4.80320471e-10
    with h5py.File(out / "snapshot_0000.hdf5") as f:
        hdr, g = f["Header"].attrs, f["PartType0"]
        uv, um, ul = (float(hdr[k]) for k in ("UnitVelocity_in_cm_per_s", "UnitMass_in_g", "UnitLength_in_cm"))
        assert ul == pytest.approx(3.0857e21, rel=1e-4) and uv == 1e5
        u = g["InternalEnergy"][:] * uv**2                          # erg / g
        temperature = (5 / 3 - 1) * u * 0.59 * m_p / k_b
        assert 0.5e7 < temperature.mean() < 2e7
        eta_cgs = 0.3 * 0.406 * np.sqrt(m_p) * (k_b * temperature) ** 2.5 / (e_esu**4 * 37.8)
        np.testing.assert_allclose(g["ShearViscosity"][:] * um * uv / ul**2, eta_cgs, rtol=1e-5)


def test_overriding_a_presets_viscosity_model_drops_its_coefficients():
    """`run couette --set viscosity.model='none'` switches viscosity off (the preset's eta does not linger and
    trip the eta-without-model check); a user's `output.times` replaces a preset's `interval`."""
    spec = config.load("couette", ["viscosity.model='none'"])
    assert spec.values["viscosity"]["eta"] == 0.0 and float(spec.params.eta) == 0.0
    spec = config.load("shear_wave", ["output.times=[0.1, 0.2]"])
    assert spec.values["output"]["interval"] is None and spec.output_times == [0.1, 0.2, 0.5]


@pytest.mark.parametrize("value", ["'10 kg'", "'0 steps'", "'-5 min'", "'often'"])
def test_bad_checkpoint_interval_is_an_input_error(tmp_path, capsys, value):
    assert cli.main(["run", "sod", "--out", str(tmp_path / "o"), "--set", f"output.checkpoint_every={value}"]) == 2
    assert "output.checkpoint_every" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
