"""Particle arrangements (``jaxsph.arrangements``, issue 27): the close-packed lattices' geometry, numpy only.

Each lattice is checked against its definition, independent of how it is built: the nearest-neighbour
distance (fcc and hcp: (sqrt(2) V)^(1/3) with 12 neighbours there; the triangular lattice: 6 neighbours at
sqrt(2 V / sqrt(3))), periodic wrap-around included, and the number density of the cubic lattice of the same
spacing to the box's whole-cell rounding.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from jaxsph import arrangements, diagnostics, problems


def _distances(pos, box):
    d = pos[:, None, :] - pos[None, :, :]
    d -= np.round(d / np.asarray(box)) * np.asarray(box)   # nearest image
    r = np.sqrt(np.sum(d * d, axis=-1))
    np.fill_diagonal(r, np.inf)
    return r


S = 1 / 8                                    # the spacing: volume S^D per particle
D_3 = 2.0 ** (1 / 6) * S                     # fcc/hcp nearest-neighbour distance: V = d^3 / sqrt(2)
D_2 = math.sqrt(2 / math.sqrt(3)) * S        # triangular lattice: V = sqrt(3) d^2 / 2


@pytest.mark.parametrize("kind, box, n_nearest, d", [
    # boxes of whole unstretched cells: fcc a = sqrt(2) d; hcp d x sqrt(3) d x sqrt(8/3) d; 2-D d x sqrt(3) d
    ("fcc", (4 * math.sqrt(2) * D_3, 3 * math.sqrt(2) * D_3, 5 * math.sqrt(2) * D_3), 12, D_3),
    ("hcp", (6 * D_3, 3 * math.sqrt(3) * D_3, 3 * math.sqrt(8 / 3) * D_3), 12, D_3),
    ("hexagonal", (7 * D_2, 4 * math.sqrt(3) * D_2), 6, D_2),
])
def test_close_packed_lattices_have_their_nearest_neighbours_at_the_close_packing_distance(kind, box,
                                                                                          n_nearest, d):
    pos = arrangements.positions(kind, box, S)
    dim = len(box)
    assert pos.shape[1] == dim and np.all(pos >= 0) and np.all(pos < np.asarray(box))
    assert math.isclose(np.prod(box) / len(pos), S**dim, rel_tol=1e-12)   # the cubic lattice's density
    r = _distances(pos, box)
    nearest = r.min(axis=1)
    assert np.allclose(nearest, d, rtol=1e-12)   # every site alike, also across the periodic seams
    counts = np.sum(r < d * 1.01, axis=1)
    assert np.all(counts == n_nearest)
    if kind == "hcp":   # ABAB stacking: each site has 3 + 3 neighbours in the layers above and below, not fcc's
        second = np.sort(r, axis=1)[:, n_nearest]
        assert np.allclose(second, math.sqrt(2) * d, rtol=1e-12)   # fcc's and hcp's second shell: sqrt(2) d


def test_a_lattice_that_does_not_fit_the_box_is_stretched_to_whole_cells():
    box = (1.0, 0.6, 0.8)   # 5.04, 3.02 and 4.03 cells of 0.198
    counts, sides = arrangements.lattice_cells("fcc", box, S)
    ideal = (4 * S**3) ** (1 / 3)
    assert np.allclose(np.asarray(counts) * sides, box)
    assert np.all(np.abs(sides / ideal - 1) <= arrangements.MAX_STRETCH)
    assert len(arrangements.positions("fcc", box, S)) == 4 * np.prod(counts)


def test_an_unstretched_fcc_lattice_is_exact():
    # 4 cells of side (4 V)^(1/3) = 4^(1/3) / 8 exactly fill a box of 4^(4/3) / 8: no stretch
    side = 4 * 4 ** (1 / 3) / 8
    pos = arrangements.positions("fcc", (side,) * 3, 1 / 8)
    assert len(pos) == 4 * 4**3
    r = _distances(pos, (side,) * 3).min(axis=1)
    assert np.allclose(r, 2 ** (1 / 6) / 8, rtol=1e-12)   # a / sqrt(2), a = 4^(1/3) / 8


def test_unknown_or_misfit_arrangements_are_refused_with_the_choices():
    with pytest.raises(ValueError, match="'hexagonal'"):
        arrangements.positions("fcc", (1.0, 1.0), 0.1)           # fcc is 3-D: the hint names the 2-D one
    with pytest.raises(ValueError, match="'cubic', 'fcc', 'hcp', 'glass'"):
        arrangements.positions("bcc", (1.0, 1.0, 1.0), 0.1)
    with pytest.raises(ValueError, match="stretch"):
        arrangements.positions("fcc", (1.0, 0.625, 1.0), 0.125)   # 3.15 cells across: 5 % stretch
    with pytest.raises(ValueError, match="multiple of the spacing"):
        arrangements.positions("cubic", (1.0, 0.33, 1.0), 0.1)


def test_problems_take_the_arrangement_and_keep_the_density():
    for kind in ("cubic", "fcc"):
        ic = problems.uniform_lattice(n_side=16, arrangement=kind, rho=2.0)   # (fcc: 10.08 cells a side)
        assert math.isclose(float(np.sum(ic.mass)), 2.0, rel_tol=1e-12)   # rho x box volume, whatever the count
        assert ic.meta["arrangement"] == kind
    ic = problems.sound_wave(resolution=32)
    assert ic.meta["arrangement"] == "fcc" and ic.box == (1.0, 0.25, 0.25)
    # the particles are moved by xi = -(A / k) sin k x: the lattice's x layers (equally many particles each)
    # are closer where the density is higher, spacing ~ 1 / (1 + A cos k x) (to O(A^2) and O((k dx)^2 A))
    amp = 0.01
    ic = problems.sound_wave(resolution=32, amplitude=amp)
    layers = np.unique(np.round(ic.pos[:, 0], 12))
    gaps = np.diff(layers)
    mid = 0.5 * (layers[1:] + layers[:-1])
    model = np.mean(gaps) / (1 + amp * np.cos(2 * np.pi * mid))
    assert np.max(np.abs(gaps / model - 1)) < 0.1 * amp
    assert np.max(np.abs(gaps / np.mean(gaps) - 1)) > 0.9 * amp   # (the wave is there)
    assert np.allclose(ic.vel[:, 0], amp * np.cos(2 * np.pi * ic.pos[:, 0]))
    with pytest.raises(ValueError, match="does not exist in 2-D"):
        problems.sound_wave(dimension=2, arrangement="fcc")


def test_the_problems_default_to_a_stable_arrangement():
    # fcc / the triangular lattice where they fit the box within 2 %, else a glass; 1-D: the cubic lattice
    assert arrangements.stable((1.0,) * 3, 1 / 16) == "fcc"            # 10.08 fcc cells a side: 0.8 % stretch
    assert arrangements.stable((1.0,) * 3, 1 / 10) == "glass"          # 6.3 cells: 5 %
    assert arrangements.stable((1.0, 1.0), 1 / 16) == "glass"          # 8.6 rows of sqrt(3) a: 4.5 %
    a = (2 / 3**0.5) ** 0.5 / 16                                       # the triangular lattice's side
    assert arrangements.stable((15 * a, 4 * 3**0.5 * a), 1 / 16) == "hexagonal"   # whole cells
    assert arrangements.stable((1.0,), 0.1) == "cubic"
    ic = problems.uniform_lattice(n_side=16)
    assert ic.meta["arrangement"] == "fcc" and len(ic.pos) == 4 * 10**3
    assert ic.entropy is None                                          # (a lattice's SPH density is uniform)


def test_travelling_waves_separates_a_forward_and_a_backward_wave():
    t = np.arange(0.0, 5.0 + 1e-9, 0.125)
    w = 2 * np.pi * 1.03
    fwd = 1e-3 * (1 - 0.01 * t) * np.exp(0.3j)            # a slowly decaying forward wave
    back = 1e-5 * t * np.exp(-1.1j)                        # a growing backward one
    a = fwd * np.exp(-1j * w * t) + back * np.exp(1j * w * t)
    out = diagnostics.travelling_waves(t, a, 1.0)
    assert out["omega"] == pytest.approx(w, rel=1e-3)
    assert np.allclose(out["t"], [0, 1, 2, 3, 4])
    mid = out["t"] + 0.5
    assert np.allclose(out["forward"], 1e-3 * (1 - 0.01 * mid), rtol=2e-3)
    # (to 1e-3 of the forward wave: what leaks between the two through omega, which the backward one perturbs)
    assert np.allclose(out["backward"], 1e-5 * mid, rtol=0.0, atol=1e-6)
    assert out["residual"].max() < 1e-5     # (the waves change by 1e-5 across a window)
