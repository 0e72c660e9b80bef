"""pwfs_trainer/data.py: datasets in the simulator's format, calibration checks, preprocessing, layouts, masks."""
import json
import math
import os

import numpy as np
import pytest

from pwfs_trainer import data, synth


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_data")
    calib = synth.write_calibration(str(root / "calib"), n_modes=6, seed=0)
    ds = synth.write_dataset(str(root / "ds"), calib, n_frames=40, seed=1)
    return root, calib, ds


def test_reduced_intensity_by_hand():
    frames = np.array([[[1, 3], [0, 4]]], dtype=np.uint16)      # sum 8: s = 1000/8 = 125
    i0 = np.full((2, 2), 0.25, np.float32)                      # ref = 1000 * 0.25 = 250
    ref = data.reference_term(i0, 1000.0)
    x = data.reduced_intensity(frames, ref, 1000.0)
    assert x.dtype == np.float32
    np.testing.assert_array_equal(x[0], [[-125, 125], [-250, 250]])


def test_reduced_intensity_float32_scale():
    # The scale is float32(1000) / float32(total), rounded in float32 as the C runtime does.
    frames = np.array([[[1, 2]]], dtype=np.uint16)               # total 3
    ref = np.zeros((1, 2), np.float32)
    x = data.reduced_intensity(frames, ref, 1000.0)
    s = np.float32(1000) / np.float32(3)
    np.testing.assert_array_equal(x[0, 0], [s, np.float32(2 * np.float64(s))])
    # Random frames: within one float32 rounding of the exact value.
    rng = np.random.default_rng(0)
    fr = rng.integers(0, 3000, (3, 8, 8)).astype(np.uint16)
    i0 = rng.uniform(0.1, 1, (8, 8)).astype(np.float32)
    ref = data.reference_term(i0, 1000.0)
    x = data.reduced_intensity(fr, ref, 1000.0)
    s = (np.float32(1000) / fr.sum((1, 2)).astype(np.float32)).astype(np.float64)
    exact = fr * s[:, None, None] - ref
    assert np.all(np.abs(x - exact) <= 0.5 * np.spacing(np.abs(exact).astype(np.float32)))
    with pytest.raises(ValueError, match="no flux"):
        data.reduced_intensity(np.zeros((1, 2, 2), np.uint16), ref[:2, :2], 1000.0)


def test_fmaf_single_rounding():
    # a*b = 1.5 + 2^-23 + 2^-24 exactly: the midpoint between L = 1.5 + 2^-23 (odd last bit) and
    # 1.5 + 2^-22. c = -2^-60 puts the exact sum just below it, so fmaf gives L. Through float64 the
    # sum rounds onto the midpoint first, then ties-to-even goes up: one ulp wrong.
    a, b, c = np.float32(1.5), np.float32(1 + 2.0 ** -23), np.float32(-(2.0 ** -60))
    assert data.fmaf(np.array([a]), np.array([b]), np.array([c]))[0] == np.float32(1.5 + 2.0 ** -23)
    assert np.float32(np.float64(a) * np.float64(b) + np.float64(c)) == np.float32(1.5 + 2.0 ** -22)


def test_fmaf_special_values_match_the_golden_model():
    # Two independent emulations of C's fmaf (this one and the golden model's, codegen/fma.py) must
    # agree bit for bit, non-finite inputs and overflow included: C gives fmaf(inf, 1, 0) = inf,
    # fmaf(inf, 0, 1) = NaN, fmaf(3e38, 10, 0) = inf, and exact zeros keep their sign rules.
    golden_fma = pytest.importorskip("pwfs_codegen.fma")
    inf, nan, big = np.float32(np.inf), np.float32(np.nan), np.float32(3e38)
    a = np.array([inf, inf, -inf, big, big, nan, 1.0, -0.0, 1e-45, 1.5], np.float32)
    b = np.array([1.0, 0.0, 2.0, 10.0, -10.0, 1.0, inf, 1.0, 0.5, 1 + 2.0 ** -23], np.float32)
    c = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0, -inf, 0.0, 0.0, -(2.0 ** -60)], np.float32)
    got, want = data.fmaf(a, b, c), golden_fma.fmaf(a, b, c)
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
    assert np.isposinf(got[0]) and np.isnan(got[1]) and np.isneginf(got[2]) and np.isposinf(got[3])
    assert np.isneginf(got[4]) and np.isnan(got[5]) and np.isnan(got[6])
    rng = np.random.default_rng(5)
    x = rng.standard_normal((3, 20000)).astype(np.float32) * np.float32(1e3)
    np.testing.assert_array_equal(data.fmaf(*x).view(np.uint32), golden_fma.fmaf(*x).view(np.uint32))


def test_preprocessing_matches_codegen_golden(dirs):
    # The trainer's input is the C runtime's input, bit for bit (codegen's golden model holds the contract).
    golden = pytest.importorskip("pwfs_codegen.golden")
    _, calib_dir, ds_dir = dirs
    calib = data.open_calibration(calib_dir)
    frames = np.asarray(data.open_dataset(ds_dir, calib).frames[:])
    g = golden.Golden.__new__(golden.Golden)
    g.saturation_adu = 65535
    ref = data.reference_term(calib.reference_frame, 1000.0)
    i0 = calib.reference_frame.astype(np.float64)
    np.testing.assert_array_equal(ref, ((1000.0 * i0) / math.fsum(i0.ravel())).astype(np.float32))
    want, status = g.preprocess(frames, 1000.0, ref)
    got = data.reduced_intensity(frames, ref, 1000.0).reshape(len(frames), -1)
    assert (status == golden.OK).all()
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_frame_and_pixel_scaling(dirs):
    _, calib_dir, ds_dir = dirs
    calib = data.open_calibration(calib_dir)
    ds = data.open_dataset(ds_dir, calib)
    fr = ds.frames[:]
    x = data.Preprocess(calib.reference_frame, "full", "frame")(fr)
    np.testing.assert_allclose(x.mean((1, 2, 3)), 0, atol=1e-6)
    np.testing.assert_allclose(x.std((1, 2, 3)), 1, rtol=1e-5)
    pre = data.Preprocess(calib.reference_frame, "full", "pixel").fit(ds.frames, chunk=7)
    x = pre(fr)[:, 0]
    lit = calib.valid_pixels.ravel()
    np.testing.assert_allclose(x.reshape(len(fr), -1)[:, lit].mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(x.reshape(len(fr), -1)[:, lit].std(0), 1, rtol=1e-3)
    # The state round-trips (it travels in checkpoints).
    np.testing.assert_array_equal(data.Preprocess.from_state(pre.state_dict())(fr)[:, 0], x)


def test_quadrant_layout_order():
    f = np.arange(16, dtype=np.float32).reshape(1, 4, 4)
    q = data.to_layout(f, "quadrants")
    assert q.shape == (1, 4, 2, 2)
    np.testing.assert_array_equal(q[0, 0], [[0, 1], [4, 5]])       # top-left
    np.testing.assert_array_equal(q[0, 1], [[2, 3], [6, 7]])       # top-right
    np.testing.assert_array_equal(q[0, 2], [[8, 9], [12, 13]])     # bottom-left
    np.testing.assert_array_equal(q[0, 3], [[10, 11], [14, 15]])   # bottom-right
    assert data.to_layout(f, "full").shape == (1, 1, 4, 4)


def test_mask_indices():
    valid = np.array([[15], [13], [0], [2]], np.int32)               # one pixel per pupil, 4x4 frame
    np.testing.assert_array_equal(data.mask_indices(valid, (4, 4), "full"), [0, 2, 13, 15])
    # Quadrant-local: 15 -> (1,1), 13 -> (1,1), 0 -> (0,0), 2 -> (0,0) in a 2x2 channel.
    np.testing.assert_array_equal(data.mask_indices(valid, (4, 4), "quadrants"), [0, 3])
    # The synthetic pupils are placed symmetrically: each quadrant holds the same local set.
    foot, valid = synth.pupil_images(36, 12, 9)
    assert len(data.mask_indices(valid, (36, 36), "full")) == valid.size == foot.sum()
    assert len(data.mask_indices(valid, (36, 36), "quadrants")) == valid.shape[1]


def test_open_dataset(dirs):
    _, calib_dir, ds_dir = dirs
    calib = data.open_calibration(calib_dir)
    ds = data.open_dataset(ds_dir, calib)
    assert ds.frames.dtype == np.uint16 and ds.frames.shape == (40, 36, 36)
    assert isinstance(ds.frames, np.memmap) and ds.frames_kind == "noisy"
    assert ds.coeffs.shape == (40, 6) and ds.rms_nm.shape == (40,)
    pre = data.Preprocess(calib.reference_frame, "quadrants")
    x, y, rms = data.load_batch(ds, [5, 2, 9], pre, 4)
    assert x.shape == (3, 4, 18, 18) and y.shape == (3, 4)
    np.testing.assert_array_equal(y, ds.coeffs[[2, 5, 9], :4])
    np.testing.assert_array_equal(rms, ds.rms_nm[[2, 5, 9]])


def test_calibration_mismatch_refused(dirs):
    root, calib_dir, ds_dir = dirs
    other = synth.write_calibration(str(root / "calib_other"), n_modes=6, seed=1)
    # pwfs-sim names the calibration in the dataset's metadata: {"calibration": {"id": ...}}.
    with pytest.raises(data.CalibrationMismatch, match="simulated with calibration") as e:
        data.open_dataset(ds_dir, data.open_calibration(other))
    assert "\n" not in str(e.value)
    meta = json.load(open(os.path.join(ds_dir, "metadata.json")))
    calib = data.open_calibration(calib_dir)
    assert meta["calibration"]["id"] == calib.id
    # A dataset that names it by the SHA-256 of the calibration's metadata.json is accepted too.
    data.check_calibration(dict(meta, calibration={"sha256": calib.metadata_sha256}), "ds", calib)
    with pytest.raises(data.CalibrationMismatch):
        data.check_calibration(dict(meta, calibration={"sha256": "0" * 64}), "ds", calib)


def test_calibration_params_fallback(dirs):
    root, calib_dir, ds_dir = dirs
    calib = data.open_calibration(calib_dir)
    meta = json.load(open(os.path.join(ds_dir, "metadata.json")))
    del meta["calibration"]                                        # only the params to go by
    meta["params"]["fvalue"] = 2.2                                 # a dataset-only parameter: fine
    data.check_calibration(meta, "ds", calib)
    with pytest.raises(data.CalibrationMismatch, match="synth_seed = 0"):
        data.check_calibration(meta, "ds", data.open_calibration(
            synth.write_calibration(str(root / "calib_seed2"), n_modes=6, seed=2)))
    meta["params"]["pupil_det_px"] = 14
    with pytest.raises(data.CalibrationMismatch, match="pupil_det_px = 14"):
        data.check_calibration(meta, "ds", calib)


def test_noiseless_dataset(dirs):
    root, calib_dir, _ = dirs
    calib = data.open_calibration(calib_dir)
    nl = synth.write_dataset(str(root / "nl"), calib_dir, n_frames=5, seed=4, noiseless=True)
    ds = data.open_dataset(nl, calib)                       # auto: no frames.npy, so the float frames
    assert ds.frames_kind == "noiseless" and ds.frames.dtype == np.float32
    with pytest.raises(FileNotFoundError, match="frames.npy"):
        data.open_dataset(nl, calib, frames="noisy")
    x = data.Preprocess(calib.reference_frame, "full")(ds.frames[:])
    # Float frames sum in float64; the result is still I*s - ref rounded once.
    s = (np.float32(1000) / ds.frames[:].sum((1, 2), dtype=np.float64).astype(np.float32)).astype(np.float64)
    exact = ds.frames[:].astype(np.float64) * s[:, None, None] - data.reference_term(calib.reference_frame, 1000.0)
    assert np.all(np.abs(x[:, 0] - exact) <= 0.5 * np.spacing(np.abs(exact).astype(np.float32)))
