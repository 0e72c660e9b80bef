"""The C simulator against the independent NumPy model (pwfs_numpy_optics.py, from docs/optics.md).

Frames are compared by max |C - NumPy| / max(NumPy) < 1e-4 on three geometries: the integer
reduced one of the shared calibration, a deliberately non-integer one (2.75 simulation px per
detector px, a 27.5 px pyramid shift, a detector window offset from the FFT grid), and the paper's
(176 px pupil, 432 px FFT, 140 x 140 detector)."""
import numpy as np
import pytest

import pwfs_numpy_optics as npo

TOL = 1e-4


def rel_err(c, ref):
    return float(np.abs(np.asarray(c, float) - ref).max() / np.abs(ref).max())


CALIBS = {"small": "calib", "frac": "calib_frac", "default": "calib_default"}


@pytest.fixture(params=list(CALIBS))
def cal(request):
    return request.getfixturevalue(CALIBS[request.param])


def smooth_opd(p, seed, rms):
    """A smooth random map (PSD f^-3) of the given RMS over the pupil, nm."""
    return npo.phase_screen(p, np.random.default_rng(seed), rms, fvalue=3.0)


def test_metadata_records_the_requested_geometry(calib, calib_frac, calib_default):
    from conftest import DEFAULT_OPTICS, FRAC, SMALL
    for c, g in ((calib, SMALL), (calib_frac, FRAC), (calib_default, DEFAULT_OPTICS)):
        for k, v in g.items():
            assert c.params[k] == v, k
        if "photons_per_frame_mag0" in c.meta:
            assert abs(c.meta["photons_per_frame_mag0"] / npo.photons(c.params, 0) - 1) < 1e-6
    for k in ("pupil_px", "fft_px", "detector_px", "pupil_det_px", "pupil_offset_det_px"):
        assert calib_default.params[k] == npo.DEFAULTS[k]


def test_default_geometry_valid_pixel_count(calib_default):
    """The paper had 2820 valid pixels per pupil image (5640 slopes); the annulus is 2783 px."""
    p = calib_default.params
    n = calib_default.valid_pixels.shape[1]
    area = np.pi / 4 * p["pupil_det_px"] ** 2 * (1 - (p["obstruction_m"] / p["diameter_m"]) ** 2)
    print(f"default geometry: {n} valid pixels per pupil image, {2 * n} slopes (annulus {area:.0f})")
    assert abs(n - area) / area < 0.05
    assert abs(n - 2820) / 2820 < 0.05


def test_pupil_and_footprint_match_the_contract(cal):
    p = cal.params
    assert cal.pupil.dtype == np.uint8 and cal.pupil.shape == (p["pupil_px"],) * 2
    assert np.array_equal(cal.pupil.astype(bool), npo.pupil_mask(p))
    assert cal.pupil_footprint.shape == (p["detector_px"],) * 2
    assert np.array_equal(cal.pupil_footprint.astype(bool), npo.pupil_footprint(p).astype(bool))


def test_reference_frame_matches_numpy(cal):
    ref = npo.frame(cal.params)
    assert cal.reference_frame.dtype == np.float32
    err = rel_err(cal.reference_frame, ref)
    print(f"reference_frame max rel error {err:.2e}")
    assert err < TOL


def test_valid_pixels_match_numpy(cal):
    """Threshold on the summed pupil squares of a flat frame modulated at valid_mod_ld.

    The contract does not say monochromatic or not; the C set must equal one of the two model sets,
    and we report which."""
    p = cal.params
    v = cal.valid_pixels
    assert v.dtype == np.int32 and v.ndim == 2 and v.shape[0] == 4
    poly = npo.valid_pixels(p)
    mono = npo.valid_pixels(p, monochromatic=True)
    match = [name for name, m in (("polychromatic", poly), ("monochromatic", mono))
             if m.shape == v.shape and np.array_equal(m, v)]
    print(f"valid pixels: C {v.shape[1]}, model poly {poly.shape[1]}, mono {mono.shape[1]}; "
          f"C equals {match}")
    assert match, "valid_pixels.npy matches neither the polychromatic nor the monochromatic model"


def test_reference_slopes_match_numpy(cal):
    ref = npo.raw_slopes(npo.frame(cal.params), cal.valid_pixels)
    rs = cal.reference_slopes
    assert rs.dtype == np.float32 and rs.shape == (2 * cal.valid_pixels.shape[1],)
    assert np.abs(rs - ref).max() < TOL
    # and they are the slopes of the stored reference frame
    assert np.abs(rs - npo.raw_slopes(cal.reference_frame, cal.valid_pixels)).max() < 1e-5


@pytest.mark.parametrize("rms", [50.0, 150.0])
def test_monochromatic_frame_matches_numpy(sim, cal, tmp_path, rms):
    p = cal.params
    opd = smooth_opd(p, int(rms), rms)
    c = sim.frame(cal.path, opd, tmp_path, "--noiseless", "--monochromatic")
    assert c.shape == (p["detector_px"],) * 2
    err = rel_err(c, npo.frame(p, opd, monochromatic=True))
    print(f"monochromatic {rms} nm: max rel error {err:.2e}")
    assert err < TOL


@pytest.mark.parametrize("rms", [50.0, 150.0])
def test_polychromatic_frame_matches_numpy(sim, cal, tmp_path, rms):
    p = cal.params
    opd = smooth_opd(p, 1000 + int(rms), rms)
    c = sim.frame(cal.path, opd, tmp_path, "--noiseless")
    err = rel_err(c, npo.frame(p, opd))
    print(f"polychromatic {rms} nm: max rel error {err:.2e}")
    assert err < TOL


def test_large_tilt_frame_matches_numpy(sim, calib, tmp_path):
    """A 2 lambda/D tilt along x plus 1 along y: the modulation circle crosses the facet edges off-centre."""
    p = calib.params
    opd = npo.tilt_opd(p, 2.0) + npo.tilt_opd(p, 1.0, axis="y")
    c = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    assert rel_err(c, npo.frame(p, opd)) < TOL


def test_float32_and_float64_phase_give_the_same_frame(sim, calib, tmp_path):
    p = calib.params
    opd = smooth_opd(p, 5, 100.0).astype(np.float32)
    np.save(tmp_path / "o32.npy", opd)
    sim.run("frame", "--calib", calib.path, "--phase", tmp_path / "o32.npy", "--out",
            tmp_path / "f32.npy", "--noiseless")
    f64 = sim.frame(calib.path, opd.astype(np.float64), tmp_path, "--noiseless")
    f32 = np.load(tmp_path / "f32.npy")
    assert f32.dtype == np.float32 and f32.shape == f64.shape
    assert rel_err(f32, f64) < 1e-6


def test_frame_is_fractions_of_entering_photons(sim, calib, tmp_path):
    """Noiseless frames sum to the fraction of the light that reaches the detector window (<= 1)."""
    p = calib.params
    opd = smooth_opd(p, 9, 120.0)
    c = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    ref = npo.frame(p, opd)
    assert abs(c.sum() - ref.sum()) < 1e-5
    assert 0.9 < c.sum() <= 1 + 1e-6


def test_dataset_frames_match_numpy(calib, dataset_noiseless):
    """The dataset path (maps drawn inside the simulator, threads) against the model, frame by frame,
    and the in-pupil flux fraction by the documented definition."""
    ds = dataset_noiseless
    p = calib.params
    order = np.argsort(ds.rms_nm)
    picks = order[np.linspace(0, len(order) - 1, 5).astype(int)]
    for i in picks:
        opd = ds.maps_nm[i].astype(np.float64)
        ref = npo.frame(p, opd)
        err = rel_err(ds.frames_noiseless[i], ref)
        assert err < TOL, (i, float(ds.rms_nm[i]), err)
        assert abs(float(ds.pupil_flux_fraction[i]) - npo.pupil_flux_fraction(p, ref)) < 1e-5
