"""Initial conditions from GADGET-layout HDF5 files (jaxsph.io.read_initial_conditions through the run
verb): anything missing, mis-shaped, non-finite or unphysical is an input error (exit 2) naming the dataset,
and nothing is written; an elongated 2-D box is read."""
import h5py
import numpy as np
import pytest

from jaxsph import cli


def write_ics(path, n=64, dim=3, box=1.0, **change):
    rng = np.random.default_rng(1)
    boxv = np.broadcast_to(np.asarray(box, float), (3,))
    pos = np.zeros((n, 3))
    pos[:, :dim] = rng.random((n, dim)) * boxv[:dim]
    data = {"Coordinates": pos, "Velocities": np.zeros((n, 3)), "Masses": np.full(n, 1.0 / n),
            "InternalEnergy": np.ones(n), "ParticleIDs": np.arange(1, n + 1, dtype=np.uint64)}
    header = {"BoxSize": box, "Dimension": dim}
    for k, v in change.items():
        if k in header:
            header[k] = v
        elif v is None:
            data.pop(k)
        else:
            data[k] = v
    with h5py.File(path, "w") as f:
        g = f.create_group("PartType0")
        for k, v in data.items():
            g[k] = v
        h = f.create_group("Header")
        for k, v in header.items():
            h.attrs[k] = v
    return path


def _bad(n=64):
    m = np.full(n, 1.0 / n)
    m[5] = 0.0
    u = np.ones(n)
    u[7] = -1.0
    x = np.random.default_rng(1).random((n, 3))
    x[9, 0] = 1.5
    vnan = np.zeros((n, 3))
    vnan[3, 1] = np.nan
    ids = np.arange(1, n + 1, dtype=np.uint64)
    ids[10] = ids[11]
    return [({"Masses": m}, "Masses <= 0 for particle IDs [6]"),
            ({"InternalEnergy": u}, "InternalEnergy < 0 for particle IDs [8]"),
            ({"Coordinates": x}, "outside the box"),
            ({"Velocities": vnan}, "Velocities is not finite for particle IDs [4]"),
            ({"ParticleIDs": ids}, "ParticleIDs are not unique"),
            ({"InternalEnergy": None}, "/PartType0/InternalEnergy is missing"),
            ({"Masses": np.ones(n - 1)}, "Masses has shape (63,), expected (64,)"),
            ({"Coordinates": np.zeros((n, 2))}, "Coordinates has shape (64, 2), expected (N, 3)"),
            ({"Dimension": 2}, "Header/Dimension = 2 but run.dimension = 3")]


@pytest.mark.parametrize("change, culprit", _bad())
def test_bad_initial_conditions_exit_2_naming_the_dataset(tmp_path, capsys, change, culprit):
    ics = write_ics(tmp_path / "ics.hdf5", **change)
    out = tmp_path / "never"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\nt_end = 0.1\n[initial_conditions]\nfile = "{ics}"\n')
    assert cli.main(["run", str(cfg), "--out", str(out)]) == 2
    assert culprit in capsys.readouterr().err
    assert not out.exists()
    assert cli.main(["run", str(tmp_path / "absent.toml")]) == 2


def test_elongated_2d_box_from_file_dry_run(tmp_path, capsys):
    """A 3-vector BoxSize and Dimension 2 are read; --dry-run validates them and writes nothing."""
    ics = write_ics(tmp_path / "ics.hdf5", n=400, dim=2, box=np.array([2.0, 1.0, 0.0]))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\ndimension = 2\nt_end = 0.1\n[initial_conditions]\nfile = "{ics}"\n')
    assert cli.main(["run", str(cfg), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    assert "400 particles, box (2.0, 1.0), dimension 2" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()
