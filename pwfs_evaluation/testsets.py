"""Test sets: which dataset directories to evaluate on, their observing condition, and opening them."""
import glob
import os
import re

import numpy as np

from pwfs_formats import params

from .records import InputError, TestResult

TEST_PATTERN = re.compile(r"test_m(?P<mag>[0-9.]+)_p(?P<fv>[0-9.]+)$")
COND_PATTERN = re.compile(r"_m(?P<mag>[0-9.]+)_p(?P<fv>[0-9.]+)$")


def condition_of(meta, path):
    """(magnitude or None, fvalue or None) of a dataset: its metadata, else its directory name."""
    mag = meta.get("magnitude") if isinstance(meta, dict) else None
    fv = params(meta).get("fvalue")
    m = COND_PATTERN.search(os.path.basename(os.path.normpath(path)))
    if m:
        mag = float(m["mag"]) if mag is None else mag
        fv = float(m["fv"]) if fv is None else fv
    return (None if mag is None else float(mag)), (None if fv is None else float(fv))


def find_test_dirs(paths):
    """Each path is a dataset directory, or a directory holding test_m{mag}_p{fvalue} datasets."""
    out = []
    for p in paths:
        if os.path.isfile(os.path.join(p, "metadata.json")):
            out.append(p)
        elif os.path.isdir(p):
            found = sorted(d for d in glob.glob(os.path.join(p, "test_m*_p*"))
                           if TEST_PATTERN.search(d) and os.path.isfile(os.path.join(d, "metadata.json")))
            if not found:
                raise InputError(f"{p}: no test_m{{mag}}_p{{fvalue}} dataset in it (run make demo-sim)")
            out.extend(found)
        else:
            raise InputError(f"{p}: no such test dataset (run make demo-sim)")
    seen, uniq = set(), []
    for d in out:
        k = os.path.realpath(d)
        if k not in seen:
            seen.add(k)
            uniq.append(d)
    return uniq


def open_tests(paths, calib, n_modes, max_frames=0):
    """[TestResult] of every test set the paths name, checked against the calibration and the
    model's modes; the first max_frames frames of each (0: all)."""
    from pwfs_trainer import data
    tests = []
    for d in find_test_dirs(paths):
        try:
            ds = data.open_dataset(d, calib)
        except data.CalibrationMismatch as e:
            raise InputError(str(e)) from None
        except (FileNotFoundError, ValueError) as e:
            raise InputError(str(e)) from None
        if ds.coeffs.shape[1] < n_modes:
            raise InputError(f"{d}: {ds.coeffs.shape[1]} modes, the model has {n_modes}")
        mag, fv = condition_of(ds.metadata, d)
        n = len(ds) if max_frames <= 0 else min(max_frames, len(ds))
        tests.append(TestResult.load(os.path.basename(os.path.normpath(d)), d, ds, mag, fv, n_modes, np.arange(n)))
    if not tests:
        raise InputError("no test dataset given (--test DIR)")
    return tests
