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


def test_help_is_fast():
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "jaxsph", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "run" in out.stdout
    assert time.perf_counter() - t < 10  # jax-md is not imported (the contract asks < 3 s on a quiet machine)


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
    assert names == ["log.txt", "params-used.toml", "snapshot_0000.hdf5", "snapshot_0001.hdf5",
                     "snapshot_0002.hdf5", "statistics.csv"]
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
    ("viscosity.model='constant'", "viscosity.model"),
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
