#!/usr/bin/env bash
# Rebuild GADGET-2.0.7 (Springel 2005) from scratch under /work/peers, for the 3-D Sod tube: pure SPH,
# no gravity, periodic 2 x 0.5 x 0.5 box (BoxSize 0.5 with LONG_X=4), HDF5 input/output, one MPI rank.
# Usage: bash benchmarks/peers/build_gadget.sh [SRC_DIR]
#   SRC_DIR: the unpacked distribution (default /work/peers/src/gadget2, holding Gadget2/*.c); if missing it
#   is unpacked, blob by blob, from the bare mirror of the public repository sfebruary/Gadget-2.0.7
#   (/work/.mirror/sfebruary+Gadget-2.0.7/repo; two binary example ICs are absent from the mirror).
# Result: /work/peers/gadget2/Gadget2 (the executable).
set -euo pipefail
PEERS=${PEERS:-/work/peers}   # the scratch folder the codes are built in (outside the repository)
HERE=$(cd "$(dirname "$0")" && pwd)
SRC=${1:-$PEERS/src/gadget2}
MIRROR=/work/.mirror/sfebruary+Gadget-2.0.7/repo
OUT=$PEERS/gadget2

if ! dpkg -s libhdf5-dev libgsl-dev libopenmpi-dev openmpi-bin >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq build-essential libhdf5-dev libgsl-dev \
    libopenmpi-dev openmpi-bin
fi

# python with h5py + numpy for convert_ics.py / plateau.py (used by the run scripts)
if ! "$PEERS/venv/bin/python" -c "import h5py, numpy" 2>/dev/null; then
  python3 -m venv "$PEERS/venv" && "$PEERS/venv/bin/pip" install -q h5py numpy
fi

if [ ! -f "$SRC/Gadget2/main.c" ]; then
  [ -d "$MIRROR" ] || { echo "no GADGET-2 source at $SRC and no mirror at $MIRROR" >&2; exit 1; }
  mkdir -p "$SRC"
  git --git-dir="$MIRROR" rev-parse HEAD > "$SRC/GADGET2_COMMIT"
  git --git-dir="$MIRROR" ls-tree -r HEAD | grep -v '/html/' | while read -r _ _ h p; do
    mkdir -p "$SRC/$(dirname "$p")"
    git --git-dir="$MIRROR" cat-file blob "$h" > "$SRC/$p" 2>/dev/null || rm -f "$SRC/$p"
  done
fi

rm -rf "$OUT/build" && mkdir -p "$OUT/build"
cp "$SRC"/Gadget2/*.c "$SRC"/Gadget2/*.h "$OUT/build/"
cd "$OUT/build"

# Compile-time options (see the guide at the end of Gadget2/Makefile.original / main.c):
#   PERIODIC, LONG_X=4   periodic box of 4 BoxSize x BoxSize x BoxSize (BoxSize 0.5 in the parameter file);
#                        LONG_X/Y/Z need NOGRAVITY (begrun.c refuses otherwise)
#   NOGRAVITY            no self-gravity (pure SPH); no PMGRID, so no FFTW
#   PEANOHILBERT, WALLCLOCK, SYNCHRONIZATION   the Makefile's defaults ("always recommended")
#   HAVE_HDF5            ICFormat / SnapFormat 3
#   single precision (no DOUBLEPRECISION), 32-bit IDs: the distribution's defaults
# H5_USE_16_API: the code uses the HDF5 1.6 API (H5Gopen/H5Dopen with two arguments ...).
# -fcommon: GCC >= 10 defaults to -fno-common; harmless if not needed.
OPT="-DPERIODIC -DLONG_X=4 -DNOGRAVITY -DPEANOHILBERT -DWALLCLOCK -DSYNCHRONIZATION -DHAVE_HDF5"
HDF5_CFLAGS=$(pkg-config --cflags hdf5-serial 2>/dev/null || echo -I/usr/include/hdf5/serial)
HDF5_LIBS=$(pkg-config --libs hdf5-serial 2>/dev/null || echo "-L/usr/lib/x86_64-linux-gnu/hdf5/serial -lhdf5")
CFLAGS="-O3 -march=native -fcommon -w $OPT -DH5_USE_16_API $HDF5_CFLAGS"
echo "$OPT" > "$OUT/OPTIONS"
for f in *.c; do mpicc $CFLAGS -c "$f" -o "${f%.c}.o" & 
  while [ "$(jobs -rp | wc -l)" -ge 2 ]; do wait -n; done
done
wait
mpicc *.o $HDF5_LIBS -lz -lgsl -lgslcblas -lm -o "$OUT/Gadget2"
echo "built $OUT/Gadget2 with $OPT"
