"""The info verb (jaxsph.info): a snapshot's summary; its conserved totals are diagnostics' (one
implementation for a run's State and a snapshot's datasets)."""
import h5py
import numpy as np
import pytest
from runs import tube_run

from jaxsph import cli, diagnostics


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    return tube_run(tmp_path_factory)


def test_info_summarises_a_snapshot(tube, capsys):
    _, d = tube
    capsys.readouterr()
    assert cli.main(["info", str(d / "whole" / "snapshot_0002.hdf5")]) == 0
    text = capsys.readouterr().out
    with h5py.File(d / "whole" / "snapshot_0002.hdf5") as f:
        m = f["PartType0"]["Masses"][()]
        n = m.size
    assert "t = 0.1" in text and f"{n} gas, 0 dark matter" in text and "dimension 1" in text
    assert f"mass {m.sum():.8g}" in text and "jaxsph" in text and "[hydro] gamma = 1.4" in text
    assert cli.main(["info", str(d / "missing.hdf5")]) == 2
    (d / "junk.hdf5").write_text("not hdf5")
    assert cli.main(["info", str(d / "junk.hdf5")]) == 2


def test_info_totals_are_the_runs_statistics(tube, capsys):
    """The totals `info` prints from a snapshot are the last row of the run's statistics.csv (both from
    diagnostics.kind_totals; the snapshot's InternalEnergy is u of the state's entropy)."""
    _, d = tube
    capsys.readouterr()
    assert cli.main(["info", str(d / "whole" / "snapshot_0002.hdf5")]) == 0
    text = capsys.readouterr().out
    last = dict(zip(diagnostics.STATISTICS_COLUMNS,
                    (d / "whole" / "statistics.csv").read_text().splitlines()[-1].split(",")))
    for key in ("E_kin", "E_therm", "E_total"):
        assert f"{key} {float(last[key]):.8g}" in text, key


def test_kind_totals_on_plain_arrays():
    """diagnostics' totals on numpy arrays (what info passes): E_kin = 1/2 sum m v^2, p = sum m v,
    L = sum m x cross v, 1/2 for self-gravity but not for an external field, summed over kinds in order."""
    m = np.array([1.0, 2.0])
    v = np.array([[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    x = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    gas = diagnostics.kind_totals(m, v, x, phi_self=np.array([-2.0, -4.0]), phi_ext=np.array([1.0, 1.0]),
                                  u=np.array([0.5, 0.25]))
    assert gas["E_kin"] == 0.5 * (1.0 + 2.0 * 9.0) and gas["E_therm"] == 1.0 and gas["M"] == 3.0
    assert gas["E_pot"] == 0.5 * (-2.0 - 8.0) + 3.0
    np.testing.assert_array_equal(gas["p"], [1.0, 6.0, 0.0])
    np.testing.assert_array_equal(gas["L"], [0.0, 0.0, -1.0 + 6.0])
    dm = diagnostics.kind_totals(np.array([4.0]), np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    assert dm["E_therm"] is None and dm["E_pot"] == 0.0
    tot = diagnostics.combine_totals(gas, dm)
    assert tot["E_kin"] == gas["E_kin"] + 2.0 and tot["E_therm"] == 1.0 and tot["pz"] == 4.0
    assert tot["E_total"] == tot["E_kin"] + tot["E_therm"] + tot["E_pot"]
    assert diagnostics.combine_totals(diagnostics.NO_PARTICLES, gas, dm) == pytest.approx(tot)
