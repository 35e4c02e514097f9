#!/usr/bin/env python3
"""Turn the jaxsph Sod-tube initial conditions (benchmarks/peers_sod3d.py's write_ics: GADGET layout,
/Header + /PartType0) into files that SWIFT and GADGET-2.0.7 read, with exactly the same particles.

    python convert_ics.py ICS.hdf5 [--swift ics_swift.hdf5] [--gadget ics_gadget.hdf5] [--gadget-long-x 4]

SWIFT  (ICs read by io_read_initial_conditions): the jaxsph file plus a /Units group (cgs = internal units,
       all 1) and Dimension 3; BoxSize stays the 3-vector (2, 0.5, 0.5); SmoothingLength is required
       rescaled to SWIFT's convention (see write_swift; SWIFT iterates h to the target neighbour number before
       the first step anyway).  Everything else (positions, velocities, masses, u, IDs) is copied as is.
GADGET-2 (read_ic.c, ICFormat 3): the header attributes it reads are NumPart_ThisFile, NumPart_Total,
       NumPart_Total_HighWord, MassTable, Time, NumFilesPerSnapshot, Flag_Entropy_ICs (BoxSize comes from the
       parameter file).  The box is 2 x 0.5 x 0.5 = LONG_X x BoxSize with LONG_X = 4, BoxSize = 0.5, so the
       coordinates stay as they are; BoxSize is written as the scalar 0.5 for consistency.  IDs are
       written as uint32 (GADGET-2 without LONGIDS), the blocks as float32 / float64 as given (HDF5
       converts on reading).  GADGET-2 reads 'InitCondFile' + '.hdf5', so name the output *.hdf5.
"""
import argparse

import h5py
import numpy as np

SWIFT_ETA = 1.2348               # resolution_eta in sod3d_swift.yml (48 neighbours, cubic spline)
JAXSPH_H_OVER_SPACING = 1.5      # peers_sod3d.write_ics: SmoothingLength = 1.5 / n
BLOCKS = ("Coordinates", "Velocities", "Masses", "InternalEnergy", "ParticleIDs", "SmoothingLength")


def read(path):
    with h5py.File(path, "r") as f:
        hdr = dict(f["Header"].attrs)
        parts = {k: f["PartType0"][k][()] for k in BLOCKS if k in f["PartType0"]}
    return hdr, parts


def header_common(g, hdr, n):
    g.attrs["NumPart_ThisFile"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
    g.attrs["NumPart_Total"] = np.array([n, 0, 0, 0, 0, 0], np.uint32)
    g.attrs["NumPart_Total_HighWord"] = np.zeros(6, np.uint32)
    g.attrs["MassTable"] = np.zeros(6)
    g.attrs["Time"] = float(hdr.get("Time", 0.0))
    g.attrs["Redshift"] = 0.0
    g.attrs["NumFilesPerSnapshot"] = np.int32(1)
    g.attrs["Flag_Entropy_ICs"] = np.int32(0)
    g.attrs["Flag_Sfr"] = np.int32(0)
    g.attrs["Flag_Cooling"] = np.int32(0)
    g.attrs["Flag_Feedback"] = np.int32(0)
    g.attrs["Flag_StellarAge"] = np.int32(0)
    g.attrs["Flag_Metals"] = np.int32(0)
    g.attrs["Omega0"] = 0.0
    g.attrs["OmegaLambda"] = 0.0
    g.attrs["HubbleParam"] = 1.0


def write_swift(path, hdr, parts):
    n = len(parts["Coordinates"])
    box = np.broadcast_to(np.asarray(hdr["BoxSize"], float), (3,)).copy()
    with h5py.File(path, "w") as f:
        g = f.create_group("Header")
        header_common(g, hdr, n)
        g.attrs["BoxSize"] = box
        g.attrs["Dimension"] = np.int32(3)
        u = f.create_group("Units")
        for k in ("Unit length in cgs (U_L)", "Unit mass in cgs (U_M)", "Unit time in cgs (U_t)",
                  "Unit current in cgs (U_I)", "Unit temperature in cgs (U_T)"):
            u.attrs[k] = 1.0
        p = f.create_group("PartType0")
        if "SmoothingLength" not in parts:
            raise SystemExit("SWIFT needs SmoothingLength in the ICs")
        for k, v in parts.items():
            if k == "ParticleIDs":
                v = v.astype(np.uint64)
            elif k == "SmoothingLength":
                # SWIFT's h is the kernel's 'h' (support H = kernel_gamma h = 1.8257 h for the cubic spline);
                # jaxsph writes 1.5 x the local lattice spacing, so this gives eta x spacing, the converged h
                # of a uniform lattice at 48 neighbours (SWIFT iterates h before the first step anyway).  With
                # 1.5 x spacing the periodic 0.5-wide sides would hold fewer than 3 top-level cells at N / 8.
                v = v * (SWIFT_ETA / JAXSPH_H_OVER_SPACING)
            p[k] = v
    return box


def write_gadget(path, hdr, parts, long_x):
    n = len(parts["Coordinates"])
    box = np.broadcast_to(np.asarray(hdr["BoxSize"], float), (3,))
    side = box[1]
    if not (abs(box[2] - side) < 1e-12 and abs(box[0] - long_x * side) < 1e-12):
        raise SystemExit(f"box {box} is not LONG_X={long_x} x BoxSize x BoxSize; rebuild GADGET-2 with another LONG_X")
    if parts["ParticleIDs"].max() >= 2**32:
        raise SystemExit("IDs do not fit 32 bits (GADGET-2 built without LONGIDS)")
    with h5py.File(path, "w") as f:
        g = f.create_group("Header")
        header_common(g, hdr, n)
        g.attrs["BoxSize"] = float(side)
        p = f.create_group("PartType0")
        for k, v in parts.items():
            p[k] = v.astype(np.uint32) if k == "ParticleIDs" else v
    return side


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ics")
    ap.add_argument("--swift")
    ap.add_argument("--gadget")
    ap.add_argument("--gadget-long-x", type=float, default=4.0)
    a = ap.parse_args(argv)
    hdr, parts = read(a.ics)
    n = len(parts["Coordinates"])
    if a.swift:
        box = write_swift(a.swift, hdr, parts)
        print(f"{a.swift}: N = {n}, BoxSize = {tuple(box)}")
    if a.gadget:
        side = write_gadget(a.gadget, hdr, parts, a.gadget_long_x)
        print(f"{a.gadget}: N = {n}, BoxSize = {side} (x LONG_X = {a.gadget_long_x:g})")


if __name__ == "__main__":
    main()
