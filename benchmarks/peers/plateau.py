#!/usr/bin/env python3
"""Post-shock density plateau of the Sod tube: the median density of the particles with 1.22 < x < 1.32
in a snapshot (exact 0.2298), for SWIFT (PartType0/Densities), GADGET-2 (PartType0/Density) or jaxsph.
Also counts the steps from a run's log when one is given with --log (SWIFT's swift.log: the step lines
after the initial fake step 0; GADGET-2's gadget.log: 'Begin Step N' lines, step 0 included, so the last N).

    python plateau.py SNAPSHOT.hdf5 [--log swift.log|gadget.log]
"""
import argparse
import re

import h5py
import numpy as np

LO, HI, EXACT = 1.22, 1.32, 0.2298


def plateau(path):
    with h5py.File(path, "r") as f:
        g = f["PartType0"]
        x = g["Coordinates"][:, 0]
        rho = g["Densities" if "Densities" in g else "Density"][()]
        t = float(np.ravel(f["Header"].attrs["Time"])[0])
    sel = (x > LO) & (x < HI)
    return t, float(np.median(rho[sel])), int(sel.sum())


def steps(log):
    text = open(log, errors="replace").read()
    g = re.findall(r"^Begin Step (\d+), Time: ([\d.e+-]+)", text, re.M)
    if g:   # GADGET-2: Step 0 is the first kick from t = 0; the last 'Begin Step N' reaches TimeMax
        return int(g[-1][0]), float(g[-1][1])
    s = re.findall(r"^\s+(\d+)\s+([\d.e+-]+)\s+[\d.]+\s+[-\d.]+\s+[\d.e+-]+\s+\d+\s+\d+\s+\d+", text, re.M)
    if s:   # SWIFT: step 0 is the initial fake step; the last step number ends at time_end
        return int(s[-1][0]), float(s[-1][1])
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot")
    ap.add_argument("--log")
    a = ap.parse_args(argv)
    t, rho, n = plateau(a.snapshot)
    line = f"{a.snapshot}: t = {t:g}, plateau rho = {rho:.4f} (median of {n} particles, exact {EXACT})"
    if a.log:
        st = steps(a.log)
        line += f"; steps = {st[0]} (last at t = {st[1]:g})" if st else "; steps: not found in the log"
    print(line)


if __name__ == "__main__":
    main()
