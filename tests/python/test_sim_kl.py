"""KL modes of the small calibration: orthonormal over the pupil, piston-free, sorted by decreasing
variance, the first two spanning tip/tilt (docs/optics.md, "Modes and reconstructors")."""
import numpy as np

import pwfs_numpy_optics as npo


def modes_on_pupil(calib):
    pup = calib.pupil.astype(bool)
    return calib.kl_modes.astype(np.float64)[:, pup], pup


def test_kl_shapes_and_zero_outside_pupil(calib):
    p = calib.params
    km = calib.kl_modes
    assert km.dtype == np.float32 and km.shape == (p["n_modes"], p["pupil_px"], p["pupil_px"])
    assert np.all(km[:, ~calib.pupil.astype(bool)] == 0)
    assert calib.kl_variances.shape == (p["n_modes"],)


def test_kl_gram_is_identity(calib):
    """max |G - I| < 1e-6, G_ij = mean over pupil of m_i m_j, in float64 from the float32 file.

    (float32 storage alone contributes ~1e-8 here, well below the tolerance.)"""
    m, _ = modes_on_pupil(calib)
    g = m @ m.T / m.shape[1]
    err = np.abs(g - np.eye(len(g))).max()
    print(f"KL Gram max|G - I| = {err:.2e}")
    assert err < 1e-6


def test_kl_piston_free(calib):
    m, _ = modes_on_pupil(calib)
    assert np.abs(m.mean(axis=1)).max() < 1e-6


def test_kl_variances_non_increasing(calib):
    v = calib.kl_variances.astype(np.float64)
    assert np.all(v > 0)
    assert np.all(np.diff(v) <= 0)
    assert v[0] > 5 * v[-1]  # and actually spread (turbulence variance falls with order)


def test_first_two_modes_are_tip_tilt(calib):
    m, pup = modes_on_pupil(calib)
    x, y = npo.pupil_coords(calib.params)
    tt = np.stack([x[pup], y[pup]])
    tt /= np.sqrt(np.mean(tt ** 2, axis=1, keepdims=True))  # unit RMS tip and tilt (orthogonal)
    proj = m[:2] @ tt.T / m.shape[1]  # [mode, (tip, tilt)]
    in_plane = np.sum(proj ** 2, axis=1)  # fraction of each mode's variance in the tip/tilt plane
    print(f"tip/tilt fraction of modes 0, 1: {in_plane}")
    assert np.all(in_plane > 0.95)
    # together they span the plane: both singular values of the projection near 1
    assert np.linalg.svd(proj, compute_uv=False).min() > 0.95
    # and no later mode is mostly tip/tilt
    rest = np.sum((m[2:] @ tt.T / m.shape[1]) ** 2, axis=1)
    assert rest.max() < 0.1
