"""Snapshots (jaxsph.io.write_snapshot) read by yt's Gadget front end."""
import numpy as np
import pytest


def _write_state(path, box, n=512):
    """A snapshot of a random 3-D particle set straight from numpy (no run needed)."""
    from jaxsph import io
    from jaxsph.state import Config, State

    rng = np.random.default_rng(2)
    pos = rng.random((n, 3)) * np.asarray(box)
    z = np.zeros(n)
    st = State(pos=pos, vel=rng.normal(size=(n, 3)), mass=np.full(n, 1.0 / n), entropy=np.ones(n),
               h=np.full(n, 0.2), rho=1.0 + rng.random(n), omega=np.ones(n), divv=z, curl=z, accel=np.zeros((n, 3)),
               entropy_rate=z, vsig=z, boundary=np.zeros(n, bool), ids=np.arange(n), time=np.float64(0.25),
               dt=np.float64(0.01), step=np.int64(3))
    io.write_snapshot(path, st, Config(dimension=3, box=tuple(box)), "[hydro]\ngamma = 1.6666666666666667\n",
                      {"UnitLength_in_cm": 3.0857e21, "UnitMass_in_g": 1.989e43, "UnitVelocity_in_cm_per_s": 1e5})
    return st


def test_snapshots_load_in_yt(tmp_path):
    """yt's Gadget front end reads a cubic-box snapshot with no extra arguments (positions, densities, time
    and units); an elongated box (3-vector BoxSize, which yt's header parser does not take) needs yt's
    ``bounding_box`` argument, as the README says."""
    yt = pytest.importorskip("yt", reason="yt is in the test extra; without it this check cannot run")
    st = _write_state(tmp_path / "cube.hdf5", (1.0, 1.0, 1.0))
    ds = yt.load(str(tmp_path / "cube.hdf5"))
    ad = ds.all_data()
    assert ad["PartType0", "Masses"].size == st.pos.shape[0]
    np.testing.assert_allclose(np.sort(ad["PartType0", "Density"].d), np.sort(st.rho), rtol=1e-12)
    np.testing.assert_allclose(np.sort(ad["PartType0", "particle_position_x"].d), np.sort(st.pos[:, 0]),
                               rtol=1e-12)
    assert float(ds.current_time.in_units("code_time")) == pytest.approx(0.25)
    assert float(ds.length_unit.in_units("kpc")) == pytest.approx(1.0, rel=1e-3)
    st = _write_state(tmp_path / "long.hdf5", (2.0, 1.0, 1.0))
    ds = yt.load(str(tmp_path / "long.hdf5"), bounding_box=[[0, 2.0], [0, 1.0], [0, 1.0]])
    assert ds.all_data()["PartType0", "Masses"].size == st.pos.shape[0]
