"""Prints how the slopes linear reconstructor does on a dataset, binned by wavefront RMS.

Input: a `pwfs-sim dataset` directory. Output (stdout): a table of the residual RSS over the first
N modes (nm) and the in-pupil flux fraction per RMS bin. Used by `make demo` until the trainer's
evaluation replaces it; NumPy only.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from pwfs_formats import FormatError, open_dataset  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--modes", type=int, default=400)
    ap.add_argument("--bin-nm", type=float, default=25.0)
    a = ap.parse_args()
    try:
        ds = open_dataset(a.dataset)
        for name in ("linear_slopes", "pupil_flux_fraction"):
            if getattr(ds, name) is None:
                raise FormatError(f"{a.dataset}: missing {name}.npy")
    except (OSError, ValueError) as e:
        sys.exit(f"linear_summary: {e}")
    meta, coeffs, linear = ds.metadata, ds.coeffs, ds.linear_slopes
    rss, flux = np.asarray(ds.rss_nm), np.asarray(ds.pupil_flux_fraction)
    m = min(a.modes, coeffs.shape[1])
    resid = np.sqrt(((np.asarray(linear[:, :m]) - np.asarray(coeffs[:, :m])) ** 2).sum(axis=1))
    mag = meta.get("magnitude")
    print(f"{a.dataset}: {len(rss)} frames, magnitude {mag}, f-value {ds.params['fvalue']}")
    print(f"slopes linear reconstructor, residual RSS over the first {m} modes (nm)")
    print(f"{'RSS of 1603 modes (nm)':>24} {'n':>5} {'residual mean':>14} {'std':>7} {'in-pupil flux':>14}")
    edges = np.arange(0, rss.max() + a.bin_nm, a.bin_nm)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (rss >= lo) & (rss < hi)
        if sel.sum() == 0:
            continue
        print(f"{lo:>11.0f} - {hi:<10.0f} {sel.sum():>5d} {resid[sel].mean():>14.1f} "
              f"{resid[sel].std():>7.1f} {flux[sel].mean():>14.3f}")


if __name__ == "__main__":
    main()
