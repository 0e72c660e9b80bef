"""The fingerprint of a calibration: what a model was trained on, in a form that survives rounding.

A trained model reads KL coefficients of one basis and (for the paths built on the slopes
reconstructor) one reconstructor. A byte hash of the calibration would change from machine to
machine with the BLAS kernels' rounding; this records numbers that agree to rounding when the
calibration is the same and differ by orders of magnitude when it is not (a swapped or rotated
mode, another pupil, another detector geometry):

- the pupil mask and the valid-pixel table, exactly (SHA-256 of their little-endian bytes);
- for each predicted mode i, N_PROBES projections mean_pupil(m_i f_k) on fixed +-1 patterns f_k
  (a swapped degenerate partner moves them by ~1/sqrt(n_pupil), rounding by ~1e-7);
- the reference frame's sum and two patterned sums;
- for each predicted mode, the slopes reconstructor row's sum against a +-1 pattern and its L1 norm.

Written by pwfs_trainer/export.py into manifest.json ("calibration_fingerprint"), checked by the code
generator against the calibration it is given (docs/model-format.md).
"""
import hashlib

import numpy as np

from pwfs_formats import calibration_array

VERSION = 1
N_PROBES = 4
# |difference| tolerances. Modes are unit RMS, so |d proj| <= RMS(d mode) (Cauchy-Schwarz):
# MODE_TOL bounds the mode difference at 1e-5 of its RMS. The others are relative to what they
# are compared with (the frame's sum, the reconstructor row's L1 norm).
MODE_TOL = 1e-5
REL_TOL = 1e-5


def _patterns(shape, k):
    """k fixed +-1 patterns over an array of `shape`, from an integer hash of (flat index, probe):
    the same on every machine and NumPy version (no RNG)."""
    n = int(np.prod(shape))
    i = np.arange(n, dtype=np.uint64)
    out = np.empty((k, n), np.float64)
    for p in range(k):
        x = i * np.uint64(0x9E3779B97F4A7C15)
        x += np.full_like(i, p + 1) * np.uint64(0xD1B54A32D192ED03)
        x ^= x >> np.uint64(31)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(29)
        out[p] = np.where((x >> np.uint64(40)) & np.uint64(1), 1.0, -1.0)
    return out.reshape((k,) + tuple(shape))


def _sha(a, dtype):
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()).hexdigest()


def fingerprint(calib_dir, n_modes):
    """-> dict (JSON-ready) for the calibration directory's first n_modes modes."""
    load = lambda n: calibration_array(calib_dir, n)  # noqa: E731
    pupil = load("pupil").astype(bool)
    modes = load("kl_modes")
    if modes.shape[0] < n_modes:
        raise ValueError(f"{calib_dir}: {modes.shape[0]} KL modes, the model predicts {n_modes}")
    f = _patterns(pupil.shape, N_PROBES)[:, pupil]                     # [probe, n_pupil]
    m = modes[:n_modes][:, pupil].astype(np.float64)                   # [mode, n_pupil]
    proj = m @ f.T / pupil.sum()
    i0 = load("reference_frame").astype(np.float64)
    g = _patterns(i0.shape, 2)
    r = load("reconstructor_slopes")[:n_modes].astype(np.float64)
    h = _patterns(r.shape[1:], 1)[0]
    return {
        "version": VERSION,
        "n_modes": int(n_modes),
        "pupil_sha256": _sha(pupil, np.uint8),
        "valid_pixels_sha256": _sha(load("valid_pixels"), np.int32),
        "mode_projections": [[float(v) for v in row] for row in proj],
        "reference_frame": [float(i0.sum()), float((i0 * g[0]).sum()), float((i0 * g[1]).sum())],
        "reconstructor_slopes": [[float(a), float(b)] for a, b in zip(r @ h, np.abs(r).sum(axis=1))],
    }


def mismatch(recorded, calib_dir):
    """None when calib_dir matches the recorded fingerprint to rounding, else one line saying what
    differs (the first difference found)."""
    if recorded.get("version") != VERSION:
        return f"fingerprint version {recorded.get('version')!r} is not {VERSION}"
    n = int(recorded["n_modes"])
    try:
        now = fingerprint(calib_dir, n)
    except (OSError, ValueError) as e:
        return str(e)
    for key, what in (("pupil_sha256", "the pupil mask"), ("valid_pixels_sha256", "the valid-pixel table")):
        if recorded[key] != now[key]:
            return f"{what} differs"
    a, b = np.asarray(recorded["reference_frame"]), np.asarray(now["reference_frame"])
    if np.any(np.abs(a - b) > REL_TOL * abs(a[0])):
        return "the reference frame differs (another optical or detector setup)"
    d = np.abs(np.asarray(recorded["mode_projections"]) - np.asarray(now["mode_projections"])).max(axis=1)
    bad = np.flatnonzero(d > MODE_TOL)
    if bad.size:
        return (f"KL modes {', '.join(map(str, bad[:6]))}{' ...' if bad.size > 6 else ''} ({bad.size} of {n}) "
                f"differ (projections by up to {d.max():.2g}, tolerance {MODE_TOL:g} of the mode RMS)")
    a, b = np.asarray(recorded["reconstructor_slopes"]), np.asarray(now["reconstructor_slopes"])
    bad = np.flatnonzero(np.abs(a[:, 0] - b[:, 0]) > REL_TOL * a[:, 1])
    if bad.size:
        return f"slopes reconstructor rows {', '.join(map(str, bad[:6]))} ({bad.size} of {n}) differ"
    return None
