"""The estimator's exact EMCCD likelihood (pwfs_bound/estimate.py, DetectorModel.emccd_table)
against `pwfs-sim noise` itself: ADU histograms of pixels at known mean photon counts from the dark
floor to ~10 photons, and the Gaussian approximation's failure there (the clipped read noise)."""
import json
import math

import numpy as np
import pytest
import torch

from test_trainer_noise import fake_source

from pwfs_bound.estimate import DetectorModel
from pwfs_bound.optics import params_of, photons

LAMBDAS = (0.02, 0.3, 2.0, 8.0)   # mean electrons per pixel
N_FRAMES = 1000


@pytest.fixture(scope="module")
def sim_levels(sim, calib, tmp_path_factory):
    root = tmp_path_factory.mktemp("bound_emccd")
    sim.run("dataset", "--calib", calib.path, "--out", root / "src", "--frames", 2, "--magnitude", 8,
            "--seed", 11, "--save-noiseless", "--threads", 2)
    meta = json.loads((root / "src" / "metadata.json").read_text())
    p = params_of(meta)
    nph = photons(p, 8.0)
    shape = np.load(root / "src" / "frames_noiseless.npy").shape[1:]
    level = np.arange(shape[0] * shape[1]) % len(LAMBDAS)
    frac = np.array([(lam - p["dark_e"]) / nph for lam in LAMBDAS])[level].reshape(shape)
    src = fake_source(root / "src", root / "levels_src", np.repeat(frac[None], N_FRAMES, 0))
    sim.run("noise", "--from", src, "--out", root / "levels", "--magnitude", 8, "--seed", 5,
            "--threads", 2)
    y = np.load(root / "levels" / "frames.npy").reshape(N_FRAMES, -1)
    return DetectorModel.from_params(p, 8.0), level, y


def predicted(det, lam):
    n = np.arange(det.n_max + 1)
    w = np.exp(n * math.log(lam) - lam - np.array([math.lgamma(k + 1) for k in n]))
    return w @ det.emccd_table().exp().numpy()


def test_histograms_match_the_simulator(sim_levels):
    det, level, y = sim_levels
    for k, lam in enumerate(LAMBDAS):
        obs = y[:, level == k].ravel()
        h = np.bincount(obs.astype(int), minlength=det.dim_adu + 1)[:det.dim_adu + 1]
        p = predicted(det, lam) * obs.size
        sel = p > 400                      # bins with >= 400 expected counts (5 % Poisson error)
        z = (h[sel] - p[sel]) / np.sqrt(p[sel])
        print(f"lambda {lam}: {sel.sum()} bins, P(0) sim {h[0] / obs.size:.4f} model "
              f"{p[0] / obs.size:.4f}, max |z| {np.abs(z).max():.2f}, chi2/bin {np.mean(z * z):.2f}")
        assert sel.sum() >= 2
        assert np.mean(z * z) < 1 + 4 * np.sqrt(2 / sel.sum()) and np.abs(z).max() < 4.5


def test_exact_likelihood_fits_the_simulator_better_than_the_gaussian(sim_levels):
    """The simulator's own draws are more probable under the exact distribution than under the
    Gaussian approximation (Gibbs: the true law maximises the expected log-likelihood), by a wide
    margin on the dim pixels; a single photon in a dark pixel costs the Gaussian many times its
    true surprise."""
    det, level, y = sim_levels
    ex = DetectorModel(det.n_photons, det.gain_adu, det.dark_e, det.var0, det.read_adu,
                       likelihood="emccd")
    for k, lam in enumerate(LAMBDAS[:3]):
        obs = torch.as_tensor(y[:, level == k].astype(np.float64))
        frame = torch.full_like(obs, (lam - det.dark_e) / det.n_photons)
        n_ex = float(ex.nll(frame, obs).sum()) / obs.numel()
        n_ga = float(det.nll(frame, obs).sum()) / obs.numel() + 0.5 * math.log(2 * math.pi)
        print(f"lambda {lam}: mean NLL per pixel exact {n_ex:.4f}, Gaussian {n_ga:.4f} nats")
        assert n_ex < n_ga - 0.05
    one = torch.tensor([[det.gain_adu * 3.0]])                  # ~one photon's worth of ADU
    frame = torch.tensor([[(0.02 - det.dark_e) / det.n_photons]])
    s_ex, s_ga = float(ex.nll(frame, one)), float(det.nll(frame, one))
    print(f"one photon at 0.02 e-: exact {s_ex:.1f}, Gaussian {s_ga:.1f} nats")
    assert s_ga > 5 * s_ex
