"""The paper's configuration at full size (176 px, 1603 KL modes, 140 x 140 frames): slow.

Skipped by `make test`; run with `pytest --run-slow tests/python/test_sim_paper_grid.py` (the full
calibration takes several minutes on 2 cores; point PWFS_PAPER_CALIB at an existing default
calibration directory to reuse it). These are the simulator's statements at the real grid where the
reduced-grid tests can only use proportional counts."""
import os
from pathlib import Path

import numpy as np
import pytest

import pwfs_numpy_optics as npo
from conftest import THREADS, Calib, make_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper_calib(sim, tmp_path_factory):
    given = os.environ.get("PWFS_PAPER_CALIB")
    d = Path(given) if given else tmp_path_factory.mktemp("paper") / "calib"
    sim.run("calibrate", "--out", d, "--threads", THREADS, timeout=3600)  # reused when unchanged
    c = Calib(d)
    for k, v in npo.DEFAULTS.items():
        assert c.params[k] == v, f"{d} is not a default calibration ({k} = {c.params[k]})"
    return c


@pytest.fixture(scope="module")
def paper_ds(sim, paper_calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("paper_ds") / "ds"
    return make_dataset(sim, paper_calib, d, "--frames", 100, "--noiseless", "--seed", 3,
                        "--rms-min-nm", 20, "--rms-max-nm", 200)


def test_paper_valid_pixels(paper_calib):
    n = paper_calib.valid_pixels.shape[1]
    print(f"paper grid: {n} valid pixels per pupil image ({2 * n} slopes; the paper had 2820)")
    assert abs(n - 2820) / 2820 < 0.05
    assert np.array_equal(paper_calib.valid_pixels, npo.valid_pixels(paper_calib.params))


def test_paper_kl(paper_calib):
    km = paper_calib.kl_modes
    assert km.shape == (1603, 176, 176)
    pup = paper_calib.pupil.astype(bool)
    m = km.astype(np.float64)[:, pup]
    g = m @ m.T / m.shape[1]
    err = np.abs(g - np.eye(len(g))).max()
    print(f"paper grid KL Gram max|G - I| = {err:.2e}")
    assert err < 1e-6
    assert np.all(np.diff(paper_calib.kl_variances) <= 0)
    x, y = npo.pupil_coords(paper_calib.params)
    tt = np.stack([x[pup], y[pup]])
    tt /= np.sqrt(np.mean(tt ** 2, axis=1, keepdims=True))
    assert np.all(np.sum((m[:2] @ tt.T / m.shape[1]) ** 2, axis=1) > 0.95)


def test_paper_first_400_modes_hold_75_percent(paper_ds):
    c = paper_ds.coeffs.astype(np.float64)
    frac = np.sqrt(np.sum(c[:, :400] ** 2, axis=1) / np.sum(c ** 2, axis=1))
    print(f"paper grid: first 400 of 1603 modes hold {frac.mean():.3f} of the modal RMS "
          f"(min {frac.min():.3f})")
    assert frac.mean() >= 0.75
    assert np.all(paper_ds.rss_nm <= paper_ds.rms_nm * (1 + 1e-6))


def test_paper_first_50_modes_come_back(sim, paper_calib, tmp_path):
    r = paper_calib.reconstructor_slopes.astype(np.float64)
    km = paper_calib.kl_modes
    worst = 0.0
    for i in range(50):
        f = sim.frame(paper_calib.path, 5.0 * km[i].astype(np.float64), tmp_path, "--noiseless",
                      name=f"m{i}")
        c = r @ npo.slopes(f, paper_calib.valid_pixels, paper_calib.reference_slopes)
        worst = max(worst, abs(c[i] - 5.0) / 5.0)
    print(f"paper grid: first 50 modes at 5 nm, max relative error {worst:.4f}")
    assert worst < 0.01


def test_paper_frame_matches_numpy(sim, paper_calib, tmp_path):
    p = paper_calib.params
    opd = npo.phase_screen(p, np.random.default_rng(4), 120.0)
    c = sim.frame(paper_calib.path, opd, tmp_path, "--noiseless")
    ref = npo.frame(p, opd)
    err = np.abs(c - ref).max() / ref.max()
    print(f"paper grid polychromatic frame: max rel error {err:.2e}")
    assert err < 1e-4
