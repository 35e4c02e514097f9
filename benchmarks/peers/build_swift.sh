#!/usr/bin/env bash
# Rebuild SWIFT from scratch under /work/peers (source: the public SWIFTSIM/SWIFT repository).
# Usage: bash benchmarks/peers/build_swift.sh [SRC_DIR]
#   SRC_DIR: an unpacked SWIFT source tree (default /work/peers/src/swift; if it is missing and a bare git
#   mirror is at /work/.mirror/SWIFTSIM+SWIFT/repo, the tree is unpacked from its HEAD, blob by blob, since
#   some large blobs (papers' figures) are absent from the mirror and `git archive` then fails).
# Result: /work/peers/swift/bin/swift (installed with `make install` into /work/peers/swift).
set -euo pipefail
PEERS=${PEERS:-/work/peers}   # the scratch folder the codes are built in (outside the repository)
HERE=$(cd "$(dirname "$0")" && pwd)
SRC=${1:-$PEERS/src/swift}
MIRROR=/work/.mirror/SWIFTSIM+SWIFT/repo
JOBS=${JOBS:-2}

if ! dpkg -s libhdf5-dev libgsl-dev libfftw3-dev libnuma-dev autoconf automake libtool >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq build-essential autoconf automake libtool pkg-config \
    libhdf5-dev libgsl-dev libfftw3-dev libnuma-dev
fi

# python with h5py + numpy for convert_ics.py / plateau.py (used by the run scripts)
if ! "$PEERS/venv/bin/python" -c "import h5py, numpy" 2>/dev/null; then
  python3 -m venv "$PEERS/venv" && "$PEERS/venv/bin/pip" install -q h5py numpy
fi

if [ ! -f "$SRC/configure.ac" ]; then
  [ -d "$MIRROR" ] || { echo "no SWIFT source at $SRC and no mirror at $MIRROR" >&2; exit 1; }
  mkdir -p "$SRC"
  git --git-dir="$MIRROR" rev-parse HEAD > "$SRC/SWIFT_COMMIT"
  git --git-dir="$MIRROR" ls-tree -r HEAD | grep -v '^160000' | while read -r mode _ h p; do
    mkdir -p "$SRC/$(dirname "$p")"
    git --git-dir="$MIRROR" cat-file blob "$h" > "$SRC/$p" 2>/dev/null || rm -f "$SRC/$p"
    [ "$mode" = 100755 ] && chmod +x "$SRC/$p" || true
  done
fi

cd "$SRC"
# the csds submodule (particle logger, off by default) is not in the snapshot; automake only needs its folder
mkdir -p csds
[ -f configure ] && [ -f Makefile.in ] || ./autogen.sh
mkdir -p build && cd build
# gadget2 SPH (density-entropy, Monaghan AV with the Balsara switch), cubic spline, 3-D, gamma 5/3,
# no MPI; default optimisation (-O3 -flto -ffast-math ...) and vectorisation (hand-vectorised gadget2 loops).
# --with-gcc-arch=native: configure does not know this CPU (family 6 model 167) and falls back to
# -march=core2 (+ -mavx512vbmi from AX_EXT); native is what its guess is meant to give.
# --enable-compiler-warnings=yes: warnings, not -Werror (the default for a git snapshot), because the
# hand-vectorised gadget2 density loops pass const pointers to non-const parameters (discarded-qualifiers).
../configure --prefix="$PEERS/swift" \
  --with-hydro=gadget2 --with-kernel=cubic-spline --with-hydro-dimension=3 --with-adiabatic-index=5/3 \
  --disable-mpi --disable-doxygen-doc \
  --with-gcc-arch=native --enable-compiler-warnings=yes \
  > "$PEERS/swift_configure.log" 2>&1 || { tail -40 "$PEERS/swift_configure.log"; exit 1; }
make -j"$JOBS" > "$PEERS/swift_make.log" 2>&1 || { tail -40 "$PEERS/swift_make.log"; exit 1; }
make install > "$PEERS/swift_install.log" 2>&1
"$PEERS/swift/bin/swift" --help 2>&1 | head -3 || true
echo "built $PEERS/swift/bin/swift"
