"""Photometry and EMCCD statistics of noisy datasets (docs/optics.md, "Photometry and detector").

With read noise and dark set to 0 the mean ADU of a pixel is N_ph I G / e_per_adu (I the noiseless
frame as fractions of the entering photons, N_ph = zero_point 10^(-0.4 M) bandwidth area throughput
frame_time) and its variance 2 N_ph I (G / e_per_adu)^2 (Poisson x Gamma: excess noise factor 2),
plus 1/12 for the rounding to integer ADU."""
import numpy as np
import pytest

import pwfs_numpy_optics as npo
from conftest import make_dataset

N = 40


@pytest.fixture(scope="module", params=[8.0, 10.0])
def noisy(request, sim, calib, tmp_path_factory):
    mag = request.param
    d = tmp_path_factory.mktemp(f"mag{mag}") / "ds"
    ds = make_dataset(sim, calib, d, "--frames", N, "--magnitude", mag, "--seed", 5,
                      "--save-noiseless", "--read-noise-e", 0, "--dark-e", 0)
    return mag, ds


def ds_params(ds):
    p = npo._find_params(ds.meta)
    assert p is not None, "dataset metadata.json has no parameter block"
    out = npo.default_params()
    out.update({k: (int(p[k]) if k in npo.INT_PARAMS else float(p[k])) for k in out if k in p})
    return out


def test_flags_recorded(noisy):
    _, ds = noisy
    p = ds_params(ds)
    assert p["read_noise_e"] == 0 and p["dark_e"] == 0


def test_photon_count_recorded_matches_formula(noisy):
    """If metadata.json records the photons per frame, it equals the documented formula."""
    mag, ds = noisy
    n_ph = npo.photons(ds_params(ds), mag)
    found = []

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if "photon" in k.lower() and isinstance(v, (int, float)) and "zero" not in k.lower():
                    found.append((k, float(v)))
                walk(v)

    walk(ds.meta)
    for k, v in found:
        assert abs(v / n_ph - 1) < 1e-6, (k, v, n_ph)
    if not found:
        pytest.skip("metadata.json does not record the photon count (checked by formula below)")


def test_mean_adu_matches_formula(noisy):
    mag, ds = noisy
    p = ds_params(ds)
    frames = ds.frames
    assert frames.dtype == np.uint16 and frames.shape[0] == N
    noiseless = ds.frames_noiseless.astype(np.float64)
    gain = p["em_gain"] / p["e_per_adu"]
    expect = npo.photons(p, mag) * noiseless.sum(axis=(1, 2)) * gain
    got = frames.astype(np.float64).sum(axis=(1, 2))
    ratio = got.mean() / expect.mean()
    print(f"magnitude {mag}: N_ph = {npo.photons(p, mag):.4g}, mean total ADU / formula = {ratio:.5f}")
    assert abs(ratio - 1) < 0.01


def test_noise_variance_has_excess_noise_factor_two(noisy):
    mag, ds = noisy
    p = ds_params(ds)
    mu = npo.expected_adu(p, mag, ds.frames_noiseless)
    var = npo.expected_adu_variance(p, mag, ds.frames_noiseless)
    resid2 = (ds.frames.astype(np.float64) - mu) ** 2
    lit = mu > 0
    ratio = resid2[lit].sum() / var[lit].sum()
    # the same ratio against pure Poisson (factor 1) would be ~2: the test tells them apart
    print(f"magnitude {mag}: observed variance / (2 mean G/e_per_adu) = {ratio:.4f}")
    assert abs(ratio - 1) < 0.1


def test_frames_match_their_noiseless_frames(noisy):
    """Pixels that receive no light stay at 0 ADU (no dark, no read noise)."""
    _, ds = noisy
    dark = ds.frames_noiseless.max(axis=0) == 0
    if dark.any():
        assert np.all(ds.frames[:, dark] == 0)


def test_clipping_at_65535(sim, calib, tmp_path):
    ds = make_dataset(sim, calib, tmp_path / "bright", "--frames", 2, "--magnitude", 0, "--seed", 1)
    f = ds.frames
    assert f.dtype == np.uint16
    assert f.max() == 65535  # clipped, not wrapped
    assert np.mean(f == 65535) > 0.1
