"""pwfs_trainer/gains.py: the torch slopes reconstructor against pwfs-sim's linear_slopes.npy (float32
rounding), the bin rule, the least-squares gains, and the optical-gain loss the scheduled table
corrects on real frames (the conftest's reduced-grid calibration)."""
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import gains


@pytest.fixture(scope="module")
def noisy_set(sim, calib, tmp_path_factory):
    out = tmp_path_factory.mktemp("trainer_gains") / "ds"
    sim.run("dataset", "--calib", calib.path, "--out", out, "--frames", 600, "--magnitude", 8,
            "--seed", 31, "--save-noiseless", "--threads", 2)
    return out


def test_slopes_estimate_matches_sim(calib, noisy_set):
    frames = np.load(noisy_set / "frames.npy")
    ref = np.load(noisy_set / "linear_slopes.npy")                       # (N, 100) float32 sgemv
    lin = gains.SlopesLinear(calib.path, ref.shape[1])
    chat = lin(torch.from_numpy(frames.astype(np.float32))).numpy()
    # Scale of the float32 sums: |R| |s| per mode; sgemv's rounding is a few ulp of it.
    s = lin.slopes(torch.from_numpy(frames.astype(np.float32))).double()
    bound = (s.abs() @ lin.R.abs().T).numpy()
    err = np.abs(chat - ref)
    assert (err <= 4e-6 * bound + 1e-6).all(), float((err / (bound + 1e-30)).max())
    assert np.abs(ref).max() > 50          # real signals, not zeros
    # The slopes themselves: one frame by hand, with the docs/optics.md formula.
    f, v = frames[0].astype(np.float64).ravel(), calib.valid_pixels.astype(np.int64)
    i1, i2, i3, i4 = (f[v[k]] for k in range(4))
    n = (i1 + i2 + i3 + i4).mean()
    by_hand = np.concatenate([(i1 - i2 + i4 - i3) / n, (i1 - i4 + i2 - i3) / n]) - calib.reference_slopes
    assert np.abs(s[0].numpy() - by_hand).max() < 1e-6


def test_bin_rule_and_least_squares():
    edges = np.array([10.0, 20.0])
    rss = np.array([0.0, 9.999, 10.0, 19.0, 20.0, 1e3])
    assert gains.bin_index(rss, edges).tolist() == [0, 0, 1, 1, 2, 2]
    assert gains.bin_index(torch.tensor(rss), edges).tolist() == [0, 0, 1, 1, 2, 2]
    rng = np.random.default_rng(0)
    c = rng.normal(size=(3000, 4)) * rng.uniform(1, 100, size=(3000, 1))
    # Estimates shrink with amplitude (gain 1 / (1 + rss/200)): the per-bin gains must grow.
    chat = c / (1 + np.sqrt((c ** 2).sum(1, keepdims=True)) / 200) + rng.normal(size=c.shape) * 0.1
    t1 = gains.fit_gains(chat, c, 1)
    g = (c * chat).sum(0) / (chat ** 2).sum(0)
    assert t1.edges.size == 0 and np.allclose(t1.gains[0], g, rtol=1e-6)
    t5 = gains.fit_gains(chat, c, 5)
    r = np.sqrt((chat ** 2).sum(1))
    assert np.allclose(t5.edges, np.quantile(r, [0.2, 0.4, 0.6, 0.8]))
    assert (np.diff(t5.gains.mean(1)) > 0).all()
    for t in (t1, t5):
        back = gains.GainTable.from_state(t.state_dict())
        assert np.array_equal(back.apply(chat), t.apply(chat))
        assert np.allclose(t.apply(torch.from_numpy(chat)).numpy(), t.apply(chat), rtol=1e-6)
    res = lambda est: np.sqrt(((est - c) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t5.apply(chat)) < res(t1.apply(chat)) < res(chat)
    with pytest.raises(ValueError, match="gain bins"):
        gains.fit_gains(chat, c, 0)


def test_scheduled_gains_on_sim_frames(calib, noisy_set):
    """Real PWFS frames: the optical gain falls with the RMS, so the fitted gains rise from the first
    bin to the last, and each correction lowers the residual on frames it was not fitted on."""
    frames = np.load(noisy_set / "frames.npy").astype(np.float32)
    c = np.load(noisy_set / "coeffs.npy")
    chat = np.load(noisy_set / "linear_slopes.npy")
    fit, test = slice(0, 400), slice(400, None)
    t1, t5 = gains.fit_gains(chat[fit], c[fit], 1), gains.fit_gains(chat[fit], c[fit], 5)
    lowmodes = slice(0, 10)
    assert t5.gains[-1, lowmodes].mean() > t5.gains[0, lowmodes].mean() * 1.05
    res = lambda est: np.sqrt(((est - c[test]) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t5.apply(chat[test])) < res(t1.apply(chat[test])) < res(chat[test])
    # Torch estimate of the same frames gives the same bins and corrected modes to rounding.
    lin = gains.SlopesLinear(calib.path, c.shape[1])
    est = t5.apply(lin(torch.from_numpy(frames[test]))).numpy()
    assert np.abs(est - t5.apply(chat[test])).max() < 1e-3


def test_flux_axis_shrinks_noisy_gains():
    """Constructed: the same coefficients seen bright (little noise) and faint (much noise); the flux
    axis fits a gain per flux bin, and the faint bin's least-squares gain is the Wiener shrinkage
    var(c) / (var(c) + var(noise)), which one table for both cannot be. Edges are float32 quantiles
    of the slopes scale, bin 0 the brightest (smallest scale)."""
    rng = np.random.default_rng(1)
    n = 8000
    c = rng.normal(size=(n, 3)) * 10.0
    faint = np.arange(n) >= n // 2
    sigma = np.where(faint, 10.0, 1.0)[:, None]                    # noise RMS per mode, nm
    chat = c + rng.normal(size=c.shape) * sigma
    scale = np.where(faint, 4e-3, 1e-3).astype(np.float32) * rng.uniform(0.9, 1.1, n).astype(np.float32)
    t = gains.fit_gains(chat, c, 1, scale, 2)
    assert t.n_flux == 2 and t.flux_edges.dtype == np.float32 and 1e-3 * 1.1 < t.flux_edges[0] < 4e-3 * 0.9
    assert t.gains.shape == (2, 1, 3) and t.edges.shape == (2, 0)
    assert np.allclose(t.gains[0, 0], 100 / 101, atol=0.01) and np.allclose(t.gains[1, 0], 0.5, atol=0.03)
    one = gains.fit_gains(chat, c, 1)
    res = lambda est: np.sqrt(((est - c) ** 2).sum(1)).mean()  # noqa: E731
    assert res(t.apply(chat, scale)) < 0.97 * res(one.apply(chat))
    # Round trip, torch twin, and the scale it needs.
    back = gains.GainTable.from_state(t.state_dict())
    assert np.array_equal(back.apply(chat.astype(np.float32), scale), t.apply(chat.astype(np.float32), scale))
    tt = t.apply(torch.from_numpy(chat.astype(np.float32)), torch.from_numpy(scale)).numpy()
    assert np.allclose(tt, t.apply(chat.astype(np.float32), scale), rtol=1e-6)
    with pytest.raises(ValueError, match="slopes scale"):
        t.apply(chat)
    with pytest.raises(ValueError, match="slopes scale"):
        t.apply(chat, scale.astype(np.float64))
    with pytest.raises(ValueError, match="flux bins"):
        gains.fit_gains(chat, c, 1, np.full(n, 1e-3, np.float32), 2)


def test_weighted_fit_follows_the_weights():
    """Weights pick which frames the least squares serves: frames with weight 0 do not move the gain."""
    rng = np.random.default_rng(2)
    c = rng.normal(size=(4000, 2))
    chat = np.concatenate([c[:2000] * 0.5, c[2000:] * 2.0])      # true gain 2 for the first half, 0.5 after
    w = np.r_[np.ones(2000), np.zeros(2000)]
    assert np.allclose(gains.fit_gains(chat, c, 1, weights=w).gains, 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="weights"):
        gains.fit_gains(chat, c, 1, weights=-w)


def test_flux_scale_is_the_runtimes():
    """s = RN32(RN32(n_valid) / RN32(valid-pixel sum)): float32 division, as the C slopes path."""
    lin = gains.SlopesLinear.__new__(gains.SlopesLinear)
    lin.n_valid = 2808
    total = torch.tensor([1366004.0, 3.0, 16777217.0], dtype=torch.float64)
    want = np.float32(2808) / total.numpy().astype(np.float32)
    assert np.array_equal(lin.flux_scale(total).numpy(), want) and lin.flux_scale(total).dtype == torch.float32
