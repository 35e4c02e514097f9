#!/usr/bin/env bash
# Run SWIFT on the jaxsph-format Sod-tube ICs in the current directory, to t = 0.2.
# Usage: bash benchmarks/peers/run_swift.sh ICS.hdf5 [THREADS]   (default 2 threads)
# Writes ics_swift.hdf5, sod3d_swift.yml, swift.log and sod3d_0001.hdf5 (the t = 0.2 snapshot) here.
set -euo pipefail
PEERS=${PEERS:-/work/peers}   # the scratch folder the codes are built in (outside the repository)
HERE=$(cd "$(dirname "$0")" && pwd)
ICS=$1; THREADS=${2:-2}
PY=$PEERS/venv/bin/python; [ -x "$PY" ] || PY=python3
"$PY" "$HERE/convert_ics.py" "$ICS" --swift ics_swift.hdf5 >/dev/null
cp "$HERE/sod3d_swift.yml" sod3d_swift.yml
rm -f sod3d_0000.hdf5 sod3d_0001.hdf5
"$PEERS/swift/bin/swift" --hydro --threads="$THREADS" sod3d_swift.yml > swift.log 2>&1 || {
  tail -30 swift.log >&2; exit 1; }
[ -f sod3d_0001.hdf5 ] || { echo "SWIFT wrote no t = 0.2 snapshot" >&2; tail -30 swift.log >&2; exit 1; }
