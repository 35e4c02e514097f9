#!/usr/bin/env bash
# Run GADGET-2.0.7 (one MPI rank) on the jaxsph-format Sod-tube ICs in the current directory, to t = 0.2.
# Usage: bash benchmarks/peers/run_gadget.sh ICS.hdf5 [RANKS]   (default 1 rank)
# Writes ics_gadget.hdf5, sod3d_gadget.param, gadget.log and gadget_out/snapshot_000.hdf5 (t = 0.2) here.
# SOFTENING (env, default 0.1): SofteningGas, which with NOGRAVITY only sets the acceleration time-step
# criterion sqrt(2 * 0.025 * SOFTENING / |a|).
set -euo pipefail
PEERS=${PEERS:-/work/peers}   # the scratch folder the codes are built in (outside the repository)
HERE=$(cd "$(dirname "$0")" && pwd)
ICS=$1; RANKS=${2:-1}
PY=$PEERS/venv/bin/python; [ -x "$PY" ] || PY=python3
"$PY" "$HERE/convert_ics.py" "$ICS" --gadget ics_gadget.hdf5 >/dev/null
sed "s/SOFTENING/${SOFTENING:-0.1}/" "$HERE/sod3d_gadget.param" > sod3d_gadget.param
rm -rf gadget_out && mkdir gadget_out
# PERIODIC makes GADGET-2 set up its Ewald correction table at start-up even with NOGRAVITY (where it is
# never used): ~16 s on this machine, or a read of ewald_spc_table_64.dat from the current directory.
# By default a cached table is copied in (GADGET_EWALD_CACHE=0: compute it, as a bare first run would).
EWALD=$PEERS/gadget2/ewald_spc_table_64.dat
if [ "${GADGET_EWALD_CACHE:-1}" != 0 ] && [ -f "$EWALD" ]; then cp "$EWALD" .; fi
if [ "${GADGET_EWALD_CACHE:-1}" = 0 ]; then rm -f ewald_spc_table_64.dat; fi
mpirun --allow-run-as-root --oversubscribe -np "$RANKS" "$PEERS/gadget2/Gadget2" sod3d_gadget.param \
  > gadget.log 2>&1 || { tail -30 gadget.log >&2; exit 1; }
[ -f "$EWALD" ] || cp ewald_spc_table_64.dat "$EWALD" 2>/dev/null || true
[ -f gadget_out/snapshot_000.hdf5 ] || { echo "GADGET-2 wrote no snapshot" >&2; tail -30 gadget.log >&2; exit 1; }
