"""pwfs_bound/phase_prior.py (the maps' Gaussian prior on the pupil grid) on the reduced-grid
calibration: the operator and its adjoint, the exact piston-free variance, the split into KL
coefficients and the rest, agreement with the simulator's own maps, and the field estimator
through the CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, make_dataset

from pwfs_bound.estimate import DetectorModel, Estimator
from pwfs_bound.optics import params_of
from pwfs_bound.phase_prior import MapPrior, piston_free_variance


@pytest.fixture(scope="module")
def prior(calib):
    p = calib.params
    return MapPrior(calib.path, calib.kl_modes.shape[0], 2.0, int(p["screen_oversize"]))


def test_adjoint_and_unit_variance(prior):
    g = torch.Generator().manual_seed(3)
    w = torch.randn(4, 2, prior.M, prior.M, dtype=torch.float64, generator=g)
    y = torch.randn(4, prior.n_pup, dtype=torch.float64, generator=g)
    lhs, rhs = float((prior.G(w) * y).sum()), float((w * prior.Gt(y)).sum())
    assert abs(lhs - rhs) <= 1e-10 * abs(lhs)
    maps = prior.draw(2000, g)
    assert abs(float(maps.mean(dim=1).abs().max())) < 1e-12       # piston-free
    ms = float((maps * maps).mean())
    print(f"E[RMS^2] = {ms:.4f} (2000 draws)")
    assert abs(ms - 1.0) < 0.05    # sigma_eff normalises the maps to unit mean-square RMS


def test_piston_free_variance_formula_against_brute_force():
    """C(0) - 1^T C 1 / n^2 from the autocorrelation against the explicit covariance matrix."""
    P, M, fv = 9, 18, 2.0
    yy, xx = np.mgrid[:P, :P]
    pupil = (xx - 4) ** 2 + (yy - 4) ** 2 <= 16
    f = np.where(np.arange(M) < M // 2, np.arange(M), np.arange(M) - M).astype(float)
    f2 = f[None, :] ** 2 + f[:, None] ** 2
    a2 = np.where(f2 > 0, f2, np.inf) ** (-0.5 * fv)
    pts = np.argwhere(pupil)
    d = pts[:, None, :] - pts[None, :, :]
    ky, kx = np.meshgrid(np.arange(M), np.arange(M), indexing="ij")
    C = np.zeros((len(pts), len(pts)))
    for i in range(M):
        for j in range(M):
            if a2[i, j] > 0:
                C += a2[i, j] * np.cos(2 * np.pi * (ky[i, j] * d[..., 0] + kx[i, j] * d[..., 1]) / M)
    n = len(pts)
    Pi = np.eye(n) - 1.0 / n
    want = np.trace(Pi @ C @ Pi) / n
    assert abs(piston_free_variance(pupil, M, fv) / want - 1) < 1e-12


def test_split_is_exact(prior):
    """w = K^T Sigma^-1 c + P_perp v with c = K w, v = w gives back G w and 1/2 |w|^2, and the
    part v carries has no KL coefficients."""
    g = torch.Generator().manual_seed(4)
    w = torch.randn(3, 2, prior.M, prior.M, dtype=torch.float64, generator=g)
    gw = prior.G(w)
    c = gw @ prior.Q.T / prior.n_pup
    opd, neglog = prior.opd_and_prior(c, w, torch.ones(3, dtype=torch.float64))
    assert float((opd - gw).abs().max()) < 1e-10 * float(gw.abs().max())
    half_w2 = 0.5 * (w * w).flatten(1).sum(dim=1)
    assert torch.allclose(neglog, half_w2, rtol=1e-10)
    perp, _ = prior.opd_and_prior(torch.zeros_like(c), w, torch.ones(3, dtype=torch.float64))
    assert float((perp @ prior.Q.T).abs().max()) / prior.n_pup < 1e-12
    # r scales the map and the coefficient prior like a map of RMS r
    opd2, neglog2 = prior.opd_and_prior(2 * c, w, 2 * torch.ones(3, dtype=torch.float64))
    assert torch.allclose(opd2, 2 * gw, rtol=1e-10, atol=1e-12)
    assert torch.allclose(neglog2, half_w2, rtol=1e-10)


def test_prior_matches_the_simulators_maps(calib, prior, dataset_noiseless):
    """pwfs-sim's p = 2.0 maps (their RMS divided out) against the prior: the coefficient
    variances per mode group and the share of the variance outside the KL space."""
    c = dataset_noiseless.coeffs.astype(np.float64)
    r = dataset_noiseless.rms_nm.astype(np.float64)
    cn = c / r[:, None]
    emp = (cn * cn).mean(axis=0)
    th = np.diag(prior.Sigma.numpy())
    n = len(th)
    for a, b in [(0, 5), (5, 20), (20, 50), (50, n)]:
        ratio = emp[a:b].sum() / th[a:b].sum()
        print(f"modes {a}-{b}: simulator / prior variance {ratio:.3f}")
        assert abs(ratio - 1) < (0.25 if b <= 5 else 0.12)
    out_sim = float(np.mean(1 - (cn * cn).sum(axis=1)))
    out_th = 1 - float(np.trace(prior.Sigma))
    print(f"variance outside the {n} modes: simulator {out_sim:.4f}, prior {out_th:.4f}")
    assert out_th > 0.05 and abs(out_sim - out_th) < 0.15 * out_th


@pytest.fixture(scope="module")
def noisy(sim, calib, tmp_path_factory):
    out = tmp_path_factory.mktemp("field") / "ds"
    return make_dataset(sim, calib, out, "--frames", 4, "--magnitude", 8, "--seed", 15,
                        "--rms-min-nm", 60, "--rms-max-nm", 120)


def test_field_estimate_converges_and_beats_the_kl_only_fit(calib, noisy, prior):
    """On maps with phase outside the KL space, the field MAP (true RMS scale) reaches its
    optimum and is closer to the true coefficients than the KL-only MAP with the same Gaussian
    prior on the coefficients (which puts the rest of the map into them) and than the linear start."""
    meta = noisy.meta
    det = DetectorModel.from_params(params_of(meta), meta["magnitude"])
    n = prior.n
    r = noisy.rms_nm.astype(np.float64)
    field = Estimator(calib.path, n, det, dtype=torch.float64, map_prior=prior, max_iter=500)
    cf, res = field.estimate(noisy.frames, noisy.linear_slopes, scale_nm=r)
    pv = np.diag(prior.Sigma.numpy()) * float(np.mean(r * r))
    kl = Estimator(calib.path, n, det, prior_var=pv, dtype=torch.float64, max_iter=200)
    ck, _ = kl.estimate(noisy.frames, noisy.linear_slopes)
    truth = noisy.coeffs[:, :n].astype(np.float64)
    e = {k: np.linalg.norm(v[:, :n] - truth, axis=1)
         for k, v in (("linear", noisy.linear_slopes), ("kl", ck), ("field", cf))}
    print({k: v.round(2) for k, v in e.items()}, [(x.iterations, x.reason) for x in res])
    for x in res:
        assert x.reason in ("gtol", "ftol") and x.loss_final < x.loss_start, x
    assert e["field"].mean() < e["kl"].mean() and e["field"].mean() < e["linear"].mean()


def test_cli_field_model(noisy, tmp_path):
    out = tmp_path / "f.npy"
    cmd = [sys.executable, "-m", "pwfs_bound", "--data", str(noisy.path), "--frames", "2",
           "--out", str(out), "--threads", "1", "--modes", str(noisy.coeffs.shape[1])]
    r = subprocess.run(cmd + ["--model", "field"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "add --map" in r.stderr and not out.exists()
    r = subprocess.run(cmd + ["--prior-rms", "truth", "--map"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 2 and "--model field" in r.stderr and not out.exists()
    r = subprocess.run(cmd + ["--model", "field", "--map", "--prior-rms", "truth", "--trace", "7"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "must divide" in r.stderr and not out.exists()
    r = subprocess.run(cmd + ["--model", "field", "--map", "--prior-rms", "truth", "--trace", "10"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    a = np.load(out)
    side = json.loads(out.with_suffix(".json").read_text())
    assert a.shape == (2, noisy.coeffs.shape[1]) and np.isfinite(a).all()
    assert side["config"]["model"] == "field" and side["config"]["prior_rms"] == "truth"
    tr = np.load(out.with_name("f.trace.npy"))     # iterates at 0, 10, ..., 50
    n = a.shape[1]
    assert tr.shape == (2, 6, min(n, 400))
    np.testing.assert_allclose(tr[:, 0], noisy.linear_slopes[:2, :tr.shape[2]], rtol=1e-6)
    np.testing.assert_allclose(tr[:, -1], a[:, :tr.shape[2]], rtol=1e-6, atol=1e-6)
    assert not np.allclose(tr[:, 1], tr[:, 0])
    rms = noisy.rms_nm
    assert [f["prior_rms_nm"] for f in side["frames"]] == pytest.approx(rms[:2].tolist(), rel=1e-6)
