#!/usr/bin/env bash
# A reduced-grid run of every pwfs-sim command, for the sanitizer and valgrind tiers: the point is
# that each command runs clean (no memory error, no leak, no undefined behaviour), not the numbers.
set -euo pipefail
sim=$1  # may carry a wrapper, e.g. "valgrind -q ... pwfs-sim"
dir=$2
rm -rf "$dir" && mkdir -p "$dir"
# Progress and any sanitizer/valgrind report go to a log, shown when a command fails.
exec 3>&2 2>"$dir/stderr.log"
trap 'status=$?; if [ $status -ne 0 ]; then cat "$dir/stderr.log" >&3; fi' EXIT
small=(--pupil-px 48 --fft-px 120 --detector-px 40 --pupil-det-px 16 --pupil-offset-det-px 10
       --n-modes 30 --dm-act-across 10 --field-stop-ld 30)
# CALIB_THREADS=1 keeps OpenBLAS single-threaded (its own pool is invisible to TSan).
$sim calibrate --out "$dir/calib" "${small[@]}" --threads "${CALIB_THREADS:-2}"
$sim dataset --calib "$dir/calib" --out "$dir/ds0" --frames 6 --magnitude 9 --seed 4 --shard 0/2 \
  --save-noiseless --threads 2
$sim dataset --calib "$dir/calib" --out "$dir/ds1" --frames 6 --magnitude 9 --seed 4 --shard 1/2 \
  --save-noiseless --threads 2
$sim merge --out "$dir/ds" "$dir/ds0" "$dir/ds1"
$sim noise --from "$dir/ds" --out "$dir/dsn" --magnitude 10 --seed 5 --threads 1
python3 - "$dir" <<'PY'
import struct, sys
# a 48 x 48 float64 .npy of a small ramp, written without NumPy (the system python may lack it)
n = 48
hdr = "{'descr': '<f8', 'fortran_order': False, 'shape': (48, 48), }"
hdr += " " * (118 - len(hdr)) + "\n"
with open(sys.argv[1] + "/opd.npy", "wb") as f:
    f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr.encode())
    f.write(struct.pack("<%dd" % (n * n), *[0.5 * (i % n) for i in range(n * n)]))
# two such maps, float32, for `dataset --maps`
hdr = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 48, 48), }"
hdr += " " * (118 - len(hdr)) + "\n"
with open(sys.argv[1] + "/maps.npy", "wb") as f:
    f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr.encode())
    f.write(struct.pack("<%df" % (2 * n * n), *[0.25 * (i % (n + 1)) for i in range(2 * n * n)]))
PY
$sim frame --calib "$dir/calib" --phase "$dir/opd.npy" --out "$dir/frame.npy" --magnitude 8
$sim dataset --calib "$dir/calib" --out "$dir/dsmaps" --maps "$dir/maps.npy" --magnitude 9 --seed 2 \
  --save-noiseless --threads 2
# Bad input must fail cleanly (exit 2) under the sanitizers too.
if $sim dataset --calib "$dir/nope" --out "$dir/bad" --frames 2 --magnitude 8 --seed 1; then
  echo "sim_smoke: a missing calibration was accepted" >&3; exit 1
fi
echo "sim_smoke: all commands ran clean ($sim)" >&3
