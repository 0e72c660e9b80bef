"""pwfs_trainer/noise.py against `pwfs-sim noise` on the same noiseless frames (the conftest's reduced-grid
calibration): per-pixel means and variances over thousands of draws of one frame, and the ADU
histograms of a bright and a dark pixel, agree within 1 %; the photon count per magnitude is the
simulator's; the bright pixel follows the EMCCD's mean and excess-noise variance."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import noise

N_REPEAT = 3000      # draws of one real frame (per-pixel moments)
N_POOL = 4000        # frames of alternating bright / dark pixels (histograms: 3.2 M draws each)


def fake_source(src: Path, out: Path, frames: np.ndarray) -> Path:
    """A dataset directory that `pwfs-sim noise` accepts, holding the given noiseless frames."""
    out.mkdir()
    n = len(frames)
    meta = json.loads((src / "metadata.json").read_text())
    meta.update(n_frames=n, n_frames_total=n, first_frame=0)
    (out / "metadata.json").write_text(json.dumps(meta))
    np.save(out / "frames_noiseless.npy", frames.astype(np.float32))
    nm = np.load(src / "coeffs.npy").shape[1]
    np.save(out / "coeffs.npy", np.zeros((n, nm), np.float32))
    for name in ("rms_nm", "rss_nm", "pupil_flux_fraction"):
        np.save(out / f"{name}.npy", np.zeros(n, np.float32))
    return out


@pytest.fixture(scope="module")
def noise_sets(sim, calib, tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_noise")
    sim.run("dataset", "--calib", calib.path, "--out", root / "src", "--frames", 2, "--magnitude", 8,
            "--seed", 11, "--save-noiseless", "--threads", 2)
    frac = np.load(root / "src" / "frames_noiseless.npy")[0]                      # (H, W)
    bright, dark = int(np.argmax(frac)), int(np.argmin(frac))
    pool = np.where(np.arange(frac.size) % 2 == 0, frac.flat[bright], frac.flat[dark])
    sets = {}
    for name, frames, mag, seed in (("repeat", np.repeat(frac[None], N_REPEAT, 0), 8.0, 21),
                                    ("pool", np.repeat(pool.reshape(frac.shape)[None], N_POOL, 0), 9.0, 22)):
        src = fake_source(root / "src", root / f"{name}_src", frames)
        sim.run("noise", "--from", src, "--out", root / name, "--magnitude", mag, "--seed", seed,
                "--threads", 2)
        meta = json.loads((root / name / "metadata.json").read_text())
        sets[name] = (frames, np.load(root / name / "frames.npy").astype(np.float64), mag, meta)
    return json.loads((root / "src" / "metadata.json").read_text()), sets


def torch_draw(det, frames, mag, seed):
    out = [noise.noisy_batch(torch.from_numpy(frames[i:i + 500]), det, (mag, mag), seed + i)[0]
           for i in range(0, len(frames), 500)]
    return torch.cat(out).double().numpy()


def test_photons_per_magnitude(noise_sets):
    src_meta, sets = noise_sets
    det = noise.Detector.from_metadata(src_meta)
    for frames, _, mag, meta in sets.values():
        assert det.photons(mag) == pytest.approx(meta["photons_per_frame"], rel=1e-8)
    assert det.photons(8.0) / det.photons(10.0) == pytest.approx(10 ** 0.8, rel=1e-12)
    bad = dict(src_meta, photons_per_frame=src_meta["photons_per_frame"] * 1.01)
    with pytest.raises(ValueError, match="photons_per_frame"):
        noise.Detector.from_metadata(bad)
    with pytest.raises(ValueError, match="em_gain"):
        noise.Detector.from_metadata({"params": {k: v for k, v in src_meta["params"].items() if k != "em_gain"}})


def test_per_pixel_moments_match_sim(noise_sets):
    torch.set_num_threads(2)
    src_meta, sets = noise_sets
    det = noise.Detector.from_metadata(src_meta)
    frames, adu_c, mag, _ = sets["repeat"]
    adu_t = torch_draw(det, frames, mag, 1000)
    assert adu_t.shape == adu_c.shape and (adu_t == np.round(adu_t)).all() and adu_t.min() >= 0
    n = len(adu_c)
    stats = []
    for a in (adu_c, adu_t):
        m = a.mean(0)
        d = a - m
        v = (d ** 2).mean(0)
        stats.append((m, v, (d ** 4).mean(0)))
    (mc, vc, kc), (mt, vt, kt) = stats
    # Whole-frame sums of the per-pixel mean and variance: within 1 %.
    assert mt.sum() == pytest.approx(mc.sum(), rel=0.01)
    assert vt.sum() == pytest.approx(vc.sum(), rel=0.01)
    # Every pixel: the differences are within 5.5 standard errors (1,600 pixels), and they scatter
    # like noise (z-scores of unit spread), so no pixel or group of pixels is biased.
    z_mean = (mt - mc) / np.sqrt((vc + vt) / n)
    z_var = (vt - vc) / np.sqrt(np.maximum((kc - vc ** 2) + (kt - vt ** 2), 1e-12) / n)
    lit = vc > 0.1
    for z in (z_mean[lit], z_var[lit]):
        assert np.abs(z).max() < 5.5 and 0.85 < z.std() < 1.15
    # Physics of the brightest pixel: mean 10 ADU per electron's worth of photons (gain 300 / 30
    # e-/ADU), variance of an EMCCD (excess noise factor 2) plus read noise and rounding.
    b = int(np.argmax(frames[0]))
    mean_e = det.photons(mag) * float(frames[0].flat[b]) + det.dark_e
    g = det.em_gain / det.e_per_adu
    assert mc.flat[b] == pytest.approx(g * mean_e, rel=0.01) and mt.flat[b] == pytest.approx(g * mean_e, rel=0.01)
    var = 2 * g * g * mean_e + (det.read_noise_e / det.e_per_adu) ** 2 + 1 / 12
    assert vt.flat[b] == pytest.approx(var, rel=0.06) and vc.flat[b] == pytest.approx(var, rel=0.06)


def test_bright_and_dark_histograms_match_sim(noise_sets):
    src_meta, sets = noise_sets
    det = noise.Detector.from_metadata(src_meta)
    frames, adu_c, mag, _ = sets["pool"]
    adu_t = torch_draw(det, frames, mag, 5000)
    even = (np.arange(frames[0].size) % 2 == 0).reshape(frames[0].shape)
    for name, sel in (("bright", even), ("dark", ~even)):
        c, t = adu_c[:, sel].ravel(), adu_t[:, sel].ravel()
        top = int(max(c.max(), t.max())) + 2
        hc = np.bincount(c.astype(np.int64), minlength=top)[:top] / c.size
        ht = np.bincount(t.astype(np.int64), minlength=top)[:top] / t.size
        ks = np.abs(np.cumsum(hc) - np.cumsum(ht)).max()
        assert ks < 0.01, f"{name}: CDFs differ by {ks:.4f}"
        assert t.mean() == pytest.approx(c.mean(), rel=0.01), name
        if name == "bright":
            assert t.var() == pytest.approx(c.var(), rel=0.01), name
        else:
            # Dark: read noise clipped at 0 and rounded, and the rare dark/CIC electron's EM tail.
            assert ht[0] == pytest.approx(hc[0], rel=0.01) and ht[1] == pytest.approx(hc[1], rel=0.01)
            assert (t > 5).mean() == pytest.approx((c > 5).mean(), rel=0.05)
            assert 0.5 < hc[0] < 0.8                # most of N(0, 1 ADU) rounds or clips to 0
