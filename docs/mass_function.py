"""The friends-of-friends mass function of a cosmological run's last snapshot against colossus (issue 25's
acceptance item, at the size this machine allows): FoF groups (b = 0.2, at least ``--min-members``
particles) binned in mass, against Sheth & Tormen (1999, colossus ``sheth99``, FoF masses) with the run's
cosmology and its initial spectrum (EH98 without wiggles, ``eisenstein98_zb``), each bin's expected count
N = V dn/dlnM dlnM and its Poisson error sqrt(N).  Prints a markdown table.

    python -m jaxsph run cosmological_box --out /tmp/dm32 --set initial_conditions.params.n=32 \\
        --set initial_conditions.params.gas=false \\
        --set "gravity.pm={ grid = 64, short_range = true, softening = 148.8 }"
    python docs/mass_function.py /tmp/dm32

Masses of the run in 10^10 M_sun (the preset's units), printed in M_sun / h.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--min-members", type=int, default=32)
    ap.add_argument("--bins", type=int, default=5)
    args = ap.parse_args()
    from colossus.cosmology import cosmology as cc
    from colossus.lss import mass_function

    from jaxsph import halos, io

    snap = io.read_snapshot(sorted(args.run.glob("snapshot_*.hdf5"))[-1])
    hdr = snap["Header"]
    h = float(hdr["HubbleParam"])
    z = max(float(hdr["Redshift"]), 0.0)
    parts = [snap["PartType1"]] + ([{"Coordinates": snap["Coordinates"], "Masses": snap["Masses"]}]
                                   if "Coordinates" in snap else [])
    pos = np.concatenate([p["Coordinates"] for p in parts])
    mass = np.concatenate([p["Masses"] for p in parts])
    box = float(np.atleast_1d(hdr["BoxSize"])[0])           # comoving, code units (kpc; Header says kpc/h)
    labels = halos.friends_of_friends(pos, box, b=0.2, min_members=args.min_members)
    groups = np.bincount(labels[labels >= 0], weights=mass[labels >= 0])
    m_sun_h = groups * 1e10 * h                               # (1e10 M_sun per code unit, as the preset)
    cc.setCosmology("run", params=dict(flat=True, H0=100.0 * h, Om0=float(hdr["Omega0"]),
                                       Ob0=float(hdr["OmegaBaryon"]), sigma8=0.9, ns=1.0, relspecies=False,
                                       Tcmb0=2.7255))
    volume = (box * h / 1000.0) ** 3                          # (Mpc/h)^3
    m_min = args.min_members * mass.max() * 1e10 * h
    edges = np.geomspace(m_min, max(m_sun_h.max(), m_min) * 1.0001, args.bins + 1)
    counts = np.histogram(m_sun_h, edges)[0]
    print(f"{args.run}: z = {z:.3g}, {len(pos)} particles, box {box * h / 1000:.4g} Mpc/h, "
          f"{len(groups)} FoF groups of >= {args.min_members} members")
    print("| M range [M☉/h] | FoF groups | Sheth & Tormen (colossus) | (N - N_ST) / sqrt(N_ST) |")
    print("| --- | ---: | ---: | ---: |")
    chi2 = 0.0
    for lo, hi, n in zip(edges[:-1], edges[1:], counts):
        m = np.geomspace(lo, hi, 33)
        dndlnm = mass_function.massFunction(m, z, mdef="fof", model="sheth99", q_out="dndlnM",
                                            ps_args={"model": "eisenstein98_zb"})
        expected = volume * np.trapezoid(dndlnm, np.log(m))
        dev = (n - expected) / np.sqrt(max(expected, 1e-30))
        chi2 += dev**2
        print(f"| {lo:.3g}–{hi:.3g} | {n} | {expected:.1f} | {dev:+.2f} |")
    print(f"chi^2 = {chi2:.2f} for {len(counts)} bins")
    return 0


if __name__ == "__main__":
    sys.exit(main())
