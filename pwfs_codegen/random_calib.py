"""python -m pwfs_codegen.random_calib --out DIR [--seed S] [--detector-px 140 --pupil-px 60 --offset-px 35
--n-modes 1603]: a seeded random calibration directory in sim_ref's layout (sim_ref/README.md), with
the files the code generator reads. Not physics: for tests and for building before sim_ref exists."""
import argparse
import json
import os
import sys

import numpy as np

from . import GENERATOR_VERSION
from .synthetic import random_calibration


def write_calibration(out, seed, det_px=140, pupil_px=60, offset_px=35, n_modes=1603):
    os.makedirs(out, exist_ok=True)
    arrays = random_calibration(seed, det_px, pupil_px, offset_px, n_modes)
    for name, arr in arrays.items():
        np.save(os.path.join(out, name + ".npy"), arr)
    meta = {"synthetic": True, "generator": "pwfs_codegen.random_calib " + GENERATOR_VERSION, "seed": seed,
            "params": {"detector_px": det_px, "pupil_det_px": pupil_px, "pupil_offset_det_px": offset_px,
                       "n_modes": n_modes},
            "n_valid": int(arrays["valid_pixels"].shape[1])}
    with open(os.path.join(out, "metadata.json"), "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write("\n")
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_codegen.random_calib", description=__doc__)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--detector-px", type=int, default=140)
    ap.add_argument("--pupil-px", type=int, default=60)
    ap.add_argument("--offset-px", type=int, default=35)
    ap.add_argument("--n-modes", type=int, default=1603)
    a = ap.parse_args(argv)
    try:
        meta = write_calibration(a.out, a.seed, a.detector_px, a.pupil_px, a.offset_px, a.n_modes)
    except (AssertionError, ValueError, OSError) as e:
        print(f"random_calib: {e or 'pupil images do not fit the detector'}", file=sys.stderr)
        return 2
    print(f"random_calib: {a.out}: {a.detector_px}x{a.detector_px}, {meta['n_valid']} valid px per pupil, "
          f"{a.n_modes} modes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
