"""pwfs_bound/estimate.py and `python -m pwfs_bound` (the ML / MAP reference estimator) on the reduced-grid
calibration: recovery of known coefficients from an expected frame, improvement of the likelihood
over the linear start, the CLI's outputs and resumption, and its refusal of bad input."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, make_dataset

from pwfs_bound.estimate import DetectorModel, Estimator, prior_scale_from_start, prior_variances
from pwfs_bound.optics import params_of, read_metadata

N_FRAMES = 6


@pytest.fixture(scope="module")
def noisy(sim, calib, tmp_path_factory):
    out = tmp_path_factory.mktemp("bound") / "ds"
    return make_dataset(sim, calib, out, "--frames", N_FRAMES, "--magnitude", 8, "--seed", 5)


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "pwfs_bound", *map(str, args), "--threads", "1"],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def test_recovers_kl_coefficients_from_their_expected_frame(sim, calib, tmp_path):
    """A map made of the first 30 modes only (no fitting error) at ~80 nm RMS, its pwfs-sim frame
    turned into expected ADU: the ML estimate from a start 20 % off lands within 1 nm RSS."""
    n = 30
    rng = np.random.default_rng(0)
    c = rng.standard_normal(n) * 80.0 / np.sqrt(n)
    opd = np.tensordot(c, calib.kl_modes[:n].astype(np.float64), 1)
    frac = sim.frame(calib.path, opd, tmp_path, "--noiseless")
    det = DetectorModel.from_params(calib.params, 8.0)
    y = np.round(det.mean_var(torch.as_tensor(frac))[0].numpy())[None]
    est = Estimator(calib.path, n, det, dtype=torch.float64, max_iter=200, gtol=0.01)
    start = (0.8 * c + rng.standard_normal(n) * 2.0)[None]
    got, res = est.estimate(y, start)
    err = np.linalg.norm(got[0] - c)
    print(f"RSS error {err:.3f} nm from a start {np.linalg.norm(start[0] - c):.1f} nm off, "
          f"{res[0].iterations} iterations ({res[0].reason})")
    assert res[0].reason in ("gtol", "ftol")
    assert err < 1.0


@pytest.mark.parametrize("use_prior", [False, True])
def test_estimate_improves_on_the_linear_start(calib, noisy, use_prior):
    meta = noisy.meta
    det = DetectorModel.from_params(params_of(meta), meta["magnitude"])
    pv = prior_variances(noisy.path / "coeffs.npy") if use_prior else None
    n = calib.kl_modes.shape[0]
    est = Estimator(calib.path, n, det, prior_var=pv, dtype=torch.float64)
    c, res = est.estimate(noisy.frames[:4], noisy.linear_slopes[:4])
    truth = noisy.coeffs[:4, :n]
    l_truth = est.loss(torch.as_tensor(truth, dtype=torch.float64),
                       torch.as_tensor(noisy.frames[:4].astype(np.float64))).numpy()
    for b, r in enumerate(res):
        assert r.reason == "gtol" and 1 <= r.iterations <= 50, r
        assert r.loss_final < r.loss_start
        assert r.loss_final <= l_truth[b]  # the optimum of the objective, not merely a descent
    rss_lin = np.linalg.norm(noisy.linear_slopes[:4, :n] - truth, axis=1)
    rss_est = np.linalg.norm(c - truth, axis=1)
    print(f"prior={use_prior}: linear {rss_lin.round(1)}, estimate {rss_est.round(1)} nm")
    assert rss_est.mean() < rss_lin.mean()


def test_cli_writes_estimates_and_sidecar_and_resumes(calib, noisy, tmp_path):
    out = tmp_path / "est.npy"
    r = run_cli("--data", noisy.path, "--frames", 4, "--out", out, "--modes", 50, "--batch", 2)
    assert r.returncode == 0, r.stderr
    a = np.load(out)
    assert a.dtype == np.float32 and a.shape == (4, 50) and np.isfinite(a).all()
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["config"]["calibration_id"] == calib.meta["calibration_id"]
    assert [f["index"] for f in side["frames"]] == [0, 1, 2, 3]
    assert all(f["iterations"] >= 1 and f["seconds"] > 0 for f in side["frames"])
    assert not list(tmp_path.glob("*.partial.*"))
    assert "frames" in r.stderr  # progress on stderr
    # An interrupted run: frames 0-1 done (a sentinel in row 0), 2-3 not. The rerun keeps the
    # done rows and recomputes the others (deterministically: the same numbers as before).
    part = a.copy()
    part[0] = 12345.0
    part[2:] = np.nan
    np.save(tmp_path / "est.partial.npy", part)
    recs = side["frames"][:2] + [None, None]
    (tmp_path / "est.partial.json").write_text(json.dumps({"config": side["config"],
                                                           "frames": recs}))
    out.unlink()
    r = run_cli("--data", noisy.path, "--frames", 4, "--out", out, "--modes", 50, "--batch", 2)
    assert r.returncode == 0 and "resuming, 2/4" in r.stderr, r.stderr
    b = np.load(out)
    assert np.all(b[0] == 12345.0)
    assert np.allclose(b[1:], a[1:], atol=1e-4)
    assert not list(tmp_path.glob("*.partial.*"))


def test_cli_start_from_given_estimates(noisy, tmp_path):
    """--start: the estimator starts where it is told (from the truth it stays near the truth; the
    config records the start so a resume cannot mix starts)."""
    truth = np.load(noisy.path / "coeffs.npy")
    out = tmp_path / "t.npy"
    r = run_cli("--data", noisy.path, "--frames", 2, "--out", out, "--modes", 40, "--map",
                "--start", noisy.path / "coeffs.npy")
    assert r.returncode == 0, r.stderr
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["config"]["start"].endswith("coeffs.npy")
    lin = np.load(noisy.path / "linear_slopes.npy")[:2, :40]
    e_t = np.sqrt(((np.load(out) - truth[:2, :40]) ** 2).sum(1))
    e_l = np.sqrt(((lin - truth[:2, :40]) ** 2).sum(1))
    assert np.all(np.isfinite(e_t)) and e_t.mean() < e_l.mean() * 1.5


def test_prior_scaled_per_frame(calib, noisy):
    """--prior-rms start: the factor is RSS(start)^2 / sum sigma^2 (floored at 5 nm); a factor of 1
    is exactly the fixed prior, and a tighter prior pulls the estimate towards zero."""
    pv = prior_variances(noisy.path / "coeffs.npy")
    n = calib.kl_modes.shape[0]
    start = np.array([[3.0, 4.0] + [0.0] * (n - 2), [0.0] * n])
    assert np.allclose(prior_scale_from_start(start, pv[:n]), [25.0 / pv[:n].sum()] * 2)   # 5 nm floor
    start[0, :2] = [30.0, 40.0]
    assert np.isclose(prior_scale_from_start(start, pv[:n])[0], 2500.0 / pv[:n].sum())
    meta = noisy.meta
    det = DetectorModel.from_params(params_of(meta), meta["magnitude"])
    est = Estimator(calib.path, n, det, prior_var=pv, dtype=torch.float64)
    fr, lin = noisy.frames[:2], noisy.linear_slopes[:2]
    c_fixed, _ = est.estimate(fr, lin)
    c_one, _ = est.estimate(fr, lin, np.ones(2))
    assert np.array_equal(c_fixed, c_one)
    c_tight, _ = est.estimate(fr, lin, np.full(2, 1e-3))
    assert (np.linalg.norm(c_tight, axis=1) < np.linalg.norm(c_fixed, axis=1)).all()
    with pytest.raises(ValueError):
        Estimator(calib.path, n, det, dtype=torch.float64).estimate(fr, lin, np.ones(2))


def test_cli_map_uses_the_prior(noisy, tmp_path):
    out = tmp_path / "map.npy"
    r = run_cli("--data", noisy.path, "--frames", 2, "--out", out, "--modes", 40, "--map")
    assert r.returncode == 0, r.stderr
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["config"]["map"] and side["config"]["prior"].endswith("coeffs.npy")


def _bad(tmp_path, *args):
    before = sorted(os.listdir(tmp_path))
    r = run_cli(*args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("bound: error:"), r.stderr
    assert sorted(os.listdir(tmp_path)) == before  # nothing written
    return lines[0]


def test_bad_input(sim, calib, calib_frac, noisy, tmp_path):
    out = tmp_path / "o" / "x.npy"
    (tmp_path / "o").mkdir()
    o = tmp_path / "o"
    assert "not a dataset" in _bad(o, "--data", tmp_path / "missing", "--frames", 2, "--out", out)
    assert "has 6 frames" in _bad(o, "--data", noisy.path, "--frames", N_FRAMES + 1, "--out", out)
    assert "has 6 frames" in _bad(o, "--data", noisy.path, "--frames", 0, "--out", out)
    assert "is not the dataset's" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out,
                                          "--calib", calib_frac.path)
    assert "not a calibration" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out,
                                       "--calib", tmp_path)
    assert "calibration has 100 modes" in _bad(o, "--data", noisy.path, "--frames", 2, "--out",
                                               out, "--modes", 101)
    assert "does not exist" in _bad(o, "--data", noisy.path, "--frames", 2, "--out",
                                    tmp_path / "nodir" / "x.npy", "--modes", 50)
    assert "--indices" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out,
                               "--indices", "0,9", "--modes", 50)
    assert "--prior-rms needs --map" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out,
                                             "--modes", 50, "--prior-rms", "start")
    _bad(o, "--data", noisy.path, "--out", out)  # --frames missing: argparse's message, one line
    np.save(tmp_path / "short.npy", np.zeros((N_FRAMES - 1, 50), np.float32))
    assert "does not cover" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out, "--modes", 50,
                                    "--start", tmp_path / "short.npy")
    (tmp_path / "junk.npy").write_text("not npy")
    assert "not a readable .npy" in _bad(o, "--data", noisy.path, "--frames", 2, "--out", out, "--modes", 50,
                                         "--start", tmp_path / "junk.npy")
    nl = make_dataset(sim, calib, tmp_path / "nl", "--frames", 2, "--noiseless", "--seed", 1)
    assert "noiseless" in _bad(o, "--data", nl.path, "--frames", 1, "--out", out)
