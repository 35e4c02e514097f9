"""The four AGN-cluster presets of SS06 sec. 5 (issue 24 item 1): their configurations as the paper states
them, and a small run of the most complete one (cooling, star formation, bubbles, Braginskii viscosity,
hierarchical steps, isolated PM) through one bubble event.  float32, as the presets."""
from __future__ import annotations

import numpy as np
import pytest

from jaxsph import cli, problems
from jaxsph import config as jconfig

PRESETS = ("agn_cluster_cooling", "agn_cluster_bubbles", "agn_cluster_f03", "agn_cluster_f1")
GYR = 1 / 0.97779   # 1 Gyr in the kpc, km/s time unit
ERG = 1 / 1.98841e53   # 1 erg in 1e10 solMass (km/s)^2


def test_the_presets_are_the_papers_runs():
    """All four: cooling, star formation, the SS06 cluster to 0.15 t_H (2.095 Gyr), hierarchical steps.  (1) no
    bubbles, AV; (2) bubbles, AV; (3), (4) bubbles, Braginskii f = 0.3 and 1 with AV off (SS06 footnote 4).
    The bubbles: 2.5e60 erg, 30 kpc/h, every 1e8 yr, on the z axis through the halo's centre."""
    got = {}
    for name in PRESETS:
        spec = jconfig.load(name, [])
        config = spec.make_config((10000.0,) * 3, False)
        got[name] = config, spec.params
        assert config.cooling.on and config.star_formation.on
        assert config.hydro.time_stepping.value == "hierarchical"
        assert spec.values["run"]["t_end"] * 0.97779 == pytest.approx(0.15 * 13.968, rel=1e-3)
        assert spec.values["initial_conditions"]["params"]["core"] == 0.1   # (a cooling flow within 0.15 t_H)
    assert got["agn_cluster_cooling"][0].feedback is None
    for name in PRESETS[1:]:
        fb = got[name][0].feedback
        assert fb.energy == pytest.approx(2.5e60 * ERG, rel=1e-6)
        assert fb.radius == pytest.approx(30 / 0.7, rel=1e-6)
        assert fb.interval == pytest.approx(0.1 * GYR, rel=1e-4)
        assert fb.axis == (0.0, 0.0, 1.0)
    for name, alpha, f in (("agn_cluster_bubbles", 0.8, None), ("agn_cluster_f03", 0.0, 0.3),
                           ("agn_cluster_f1", 0.0, 1.0)):
        config, params = got[name]
        assert float(params.alpha) == alpha
        if f is None:
            assert not config.viscosity.on
        else:
            assert config.viscosity.model.value == "braginskii" and float(params.suppression) == f
    assert all(n in problems.PROBLEMS for n in PRESETS)


@pytest.mark.slow
def test_a_small_braginskii_bubble_cluster_runs_through_an_event(tmp_path):
    """agn_cluster_f03 at 2000 gas particles on a 32^3 mesh to t = 0.11 (the first bubble at 1e8 yr): the
    event is logged, E_injected is the bubble's energy, and E_total + E_radiated + E_starformation - E_injected
    changes by less than 1e-2 (its time integration at this resolution; measured 1.7e-4).  (At 1000 particles,
    1.4e11 solar masses each, no particle lies within 30 kpc/h of the bubble's centre and the event injects
    nothing, as its log says; at 2000 one does.)"""
    out = tmp_path / "agn"
    code = cli.main(["run", "agn_cluster_f03", "--out", str(out), "--quiet",
                     "--set", "initial_conditions.params.n_gas=2000", "--set", "gravity.pm.grid=32",
                     "--set", "run.t_end=0.11", "--set", "output.times=[0.11]"])
    assert code == 0
    assert "bubble 1 at t = 0.10227" in (out / "log.txt").read_text()
    rows = np.genfromtxt(out / "statistics.csv", delimiter=",", names=True)
    assert rows["E_injected"][-1] == pytest.approx(2.5e60 * ERG, rel=1e-5)
    budget = rows["E_total"] + rows["E_radiated"] + rows["E_starformation"] - rows["E_injected"]
    assert np.max(np.abs(budget / budget[0] - 1)) < 1e-2
