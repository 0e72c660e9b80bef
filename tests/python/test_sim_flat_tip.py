"""Flat wavefront and tip/tilt response of the simulated PWFS (small calibration).

Slopes are computed here, in Python, from the frames with valid_pixels.npy and reference_slopes.npy
(docs/optics.md, "Signals"): Sx = (I1 - I2 + I4 - I3)/n, Sy = (I1 - I4 + I2 - I3)/n, n the mean
summed flux per valid pixel. A positive OPD gradient along x brightens I1 and I4, so Sx > 0."""
import math

import numpy as np
import pytest

import pwfs_numpy_optics as npo


def test_flat_four_pupil_images_have_equal_flux(calib):
    ref = calib.reference_frame.astype(np.float64).ravel()
    v = calib.valid_pixels
    flux_valid = np.array([ref[row].sum() for row in v])
    sq = npo.pupil_squares(calib.params, calib.reference_frame.astype(np.float64))
    flux_sq = sq.sum(axis=(1, 2))
    for flux in (flux_valid, flux_sq):
        assert np.ptp(flux) / flux.mean() < 1e-4, flux


def test_flat_slopes_vanish(sim, calib, tmp_path):
    """A flat wavefront through `frame` gives slopes = reference (|s| < 1e-4), and the reference
    slopes average to 0 over the valid pixels (the four images are mirror images)."""
    p = calib.params
    f = sim.frame(calib.path, np.zeros((p["pupil_px"],) * 2), tmp_path, "--noiseless")
    s = npo.slopes(f, calib.valid_pixels, calib.reference_slopes)
    assert np.abs(s).max() < 1e-4
    n = calib.valid_pixels.shape[1]
    rs = calib.reference_slopes.astype(np.float64)
    assert abs(rs[:n].mean()) < 1e-4 and abs(rs[n:].mean()) < 1e-4
    # reference Sx is odd under the x mirror of the pupil square, Sy under the y mirror
    d, pd = p["detector_px"], p["pupil_det_px"]
    r0, c0 = npo.pupil_square_origins(p)[0]
    rr, cc = np.divmod(calib.valid_pixels[0], d)
    sx = np.zeros((pd, pd))
    sy = np.zeros((pd, pd))
    sx[rr - r0, cc - c0] = rs[:n]
    sy[rr - r0, cc - c0] = rs[n:]
    assert np.abs(sx + sx[:, ::-1]).max() < 1e-4
    assert np.abs(sy + sy[::-1, :]).max() < 1e-4


def test_valid_pixel_count_near_geometric_annulus(calib):
    p = calib.params
    pd = p["pupil_det_px"]
    area = math.pi / 4 * pd ** 2 * (1 - (p["obstruction_m"] / p["diameter_m"]) ** 2)
    n = calib.valid_pixels.shape[1]
    print(f"valid pixels per pupil image: {n} (annulus area {area:.1f} px)")
    assert abs(n - area) / area < 0.15
    # each row is the same pattern in its own square, inside that square
    d = p["detector_px"]
    for k, (r0, c0) in enumerate(npo.pupil_square_origins(p)):
        rr, cc = np.divmod(calib.valid_pixels[k], d)
        assert rr.min() >= r0 and rr.max() < r0 + pd and cc.min() >= c0 and cc.max() < c0 + pd
        r_ref, c_ref = np.divmod(calib.valid_pixels[0], d)
        o0 = npo.pupil_square_origins(p)[0]
        assert np.array_equal(rr - r0, r_ref - o0[0]) and np.array_equal(cc - c0, c_ref - o0[1])
    assert len(np.unique(calib.valid_pixels)) == calib.valid_pixels.size


SMALL_LD = 0.05  # tilt amplitude, lambda0/D: well inside the linear range of a 3 lambda/D modulation
LARGE_LD = 9.0   # three times the modulation radius: saturated


@pytest.fixture(scope="module")
def tilt_slopes(sim, calib, tmp_path_factory):
    """Mean Sx, Sy of x and y tilts of several amplitudes (lambda0/D)."""
    d = tmp_path_factory.mktemp("tilt")
    out = {}
    for axis in ("x", "y"):
        for a in (SMALL_LD, 2 * SMALL_LD, -SMALL_LD, LARGE_LD):
            f = sim.frame(calib.path, npo.tilt_opd(calib.params, a, axis=axis), d, "--noiseless",
                          name=f"t{axis}{a}")
            s = npo.slopes(f, calib.valid_pixels, calib.reference_slopes)
            n = len(s) // 2
            out[axis, a] = (s[:n].mean(), s[n:].mean())
    return out


def test_tip_sign(tilt_slopes):
    sx, sy = tilt_slopes["x", SMALL_LD]
    assert sx > 0 and abs(sy) < 1e-3 * abs(sx)
    sx, sy = tilt_slopes["y", SMALL_LD]
    assert sy > 0 and abs(sx) < 1e-3 * abs(sy)
    assert tilt_slopes["x", -SMALL_LD][0] < 0


def test_tip_linear_when_small(tilt_slopes):
    for axis, i in (("x", 0), ("y", 1)):
        r = tilt_slopes[axis, 2 * SMALL_LD][i] / tilt_slopes[axis, SMALL_LD][i]
        print(f"{axis}: response(2a)/response(a) = {r:.5f}")
        assert abs(r - 2) < 0.04  # within 2 % of 2
        odd = tilt_slopes[axis, -SMALL_LD][i] / tilt_slopes[axis, SMALL_LD][i]
        assert abs(odd + 1) < 0.02


def test_tip_saturates_at_large_amplitude(tilt_slopes):
    for axis, i in (("x", 0), ("y", 1)):
        k = tilt_slopes[axis, SMALL_LD][i] / SMALL_LD
        gain = tilt_slopes[axis, LARGE_LD][i] / (LARGE_LD * k)
        print(f"{axis}: optical gain at {LARGE_LD} lambda/D = {gain:.3f}")
        assert 0 < gain < 0.8


@pytest.mark.parametrize("mode", [0, 1])
def test_reconstructor_sees_injected_tip_tilt(sim, calib, tmp_path, mode):
    """KL modes 0/1 (tip/tilt) at 5 nm RMS through the slopes reconstructor give 5 nm back (1 %)."""
    a = 5.0
    opd = a * calib.kl_modes[mode].astype(np.float64)
    f = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    s = npo.slopes(f, calib.valid_pixels, calib.reference_slopes)
    c = calib.reconstructor_slopes.astype(np.float64) @ s
    print(f"mode {mode}: reconstructed {c[mode]:.4f} nm of {a}, rest rss {np.linalg.norm(np.delete(c, mode)):.4f}")
    assert abs(c[mode] - a) / a < 0.01
    assert np.linalg.norm(np.delete(c, mode)) < 0.05 * a
