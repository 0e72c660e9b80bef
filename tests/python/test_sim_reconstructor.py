"""Linear slopes reconstructor of the small calibration, and the per-frame signals of datasets.

- each of the first min(50, n_modes/2) KL modes pushed at 5 nm RMS through `frame --noiseless`,
  slopes (computed here) and reconstructor_slopes.npy comes back within 1 %;
- the linear reconstruction error relative to the RMS grows with the RMS (150 vs 20 nm);
- the in-pupil flux fraction falls as the RMS grows."""
import numpy as np
import pytest

import pwfs_numpy_optics as npo

A = 5.0  # nm RMS per mode


@pytest.fixture(scope="module")
def pushes(sim, calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("push")
    n = min(50, calib.params["n_modes"] // 2)
    km = calib.kl_modes.astype(np.float64)
    out = []
    for i in range(n):
        f = sim.frame(calib.path, A * km[i], d, "--noiseless", name=f"m{i}")
        out.append(npo.slopes(f, calib.valid_pixels, calib.reference_slopes))
    return np.array(out)


def test_shapes(calib):
    p = calib.params
    ns = 2 * calib.valid_pixels.shape[1]
    assert calib.interaction_slopes.shape == (ns, p["n_modes"])
    assert calib.reconstructor_slopes.shape == (p["n_modes"], ns)
    hw = p["detector_px"] ** 2
    assert calib.interaction_frame.shape == (hw, p["n_modes"])
    assert calib.reconstructor_frame.shape == (p["n_modes"], hw)


def test_first_modes_come_back(calib, pushes):
    r = calib.reconstructor_slopes.astype(np.float64)
    c = pushes @ r.T  # [mode pushed, mode reconstructed]
    n = len(c)
    diag = np.diag(c[:, :n])
    rel = np.abs(diag - A) / A
    off = np.array([np.linalg.norm(np.delete(c[i], i)) for i in range(n)]) / A
    print(f"{n} modes at {A} nm: max relative error {rel.max():.4f} (mode {rel.argmax()}), "
          f"max cross-talk rss {off.max():.4f}")
    assert rel.max() < 0.01
    assert off.max() < 0.05


def test_interaction_matrix_is_the_push_pull_response(calib, pushes):
    """A single 5 nm push agrees with the calibration's push-pull column to first order."""
    p = calib.params
    d = calib.interaction_slopes.astype(np.float64)[:, :len(pushes)]
    resp = pushes.T / A
    err = np.linalg.norm(resp - d, axis=0) / np.linalg.norm(d, axis=0)
    print(f"push vs interaction matrix: max relative column difference {err.max():.4f}"
          f" (push_nm = {p['push_nm']})")
    assert err.max() < 0.02


def test_reconstructor_is_truncated_pseudo_inverse(calib):
    d = calib.interaction_slopes.astype(np.float64)
    r = calib.reconstructor_slopes.astype(np.float64)
    s = np.linalg.svd(d, compute_uv=False)
    assert np.allclose(np.sort(calib.svd_slopes)[::-1], s, rtol=1e-4, atol=1e-6 * s[0])
    kept = s >= calib.params["svd_rcond"] * s[0]
    rd = r @ d
    if kept.all():
        assert np.abs(rd - np.eye(len(rd))).max() < 1e-3
    else:  # a projector of rank kept.sum()
        assert abs(np.trace(rd) - kept.sum()) < 1e-2


def test_linear_slopes_are_the_reconstructor_output(calib, dataset_noiseless):
    ds = dataset_noiseless
    s = npo.slopes_batch(ds.frames_noiseless, calib.valid_pixels, calib.reference_slopes)
    lin = s @ calib.reconstructor_slopes.astype(np.float64).T
    assert np.abs(ds.linear_slopes - lin).max() < 1e-3 * max(1.0, float(ds.rms_nm.max()))


def test_linear_error_grows_with_rms(dataset_noiseless):
    ds = dataset_noiseless
    rms = ds.rms_nm.astype(np.float64)
    err = np.linalg.norm(ds.linear_slopes.astype(np.float64) - ds.coeffs, axis=1)
    lo = (rms > 10) & (rms < 30)
    hi = (rms > 130) & (rms < 170)
    assert lo.sum() >= 10 and hi.sum() >= 10
    rel_lo = np.mean(err[lo] / rms[lo])
    rel_hi = np.mean(err[hi] / rms[hi])
    print(f"linear error / RMS: {rel_lo:.3f} at ~20 nm, {rel_hi:.3f} at ~150 nm; "
          f"absolute {np.mean(err[lo]):.1f} nm vs {np.mean(err[hi]):.1f} nm")
    assert rel_hi > 1.5 * rel_lo


def test_pupil_flux_fraction_is_the_footprint_sum(calib, dataset_noiseless):
    ds = dataset_noiseless
    fp = calib.pupil_footprint.astype(np.float64)
    frac = np.sum(ds.frames_noiseless.astype(np.float64) * fp, axis=(1, 2))
    assert np.abs(ds.pupil_flux_fraction - frac).max() < 1e-5
    assert np.all((ds.pupil_flux_fraction > 0) & (ds.pupil_flux_fraction <= 1))


def test_pupil_flux_fraction_falls_with_rms(dataset_noiseless):
    """Light scattered beyond the field stop is lost (docs/optics.md, pyramid step 5). Without the
    stop the fraction RISES with RMS in this optical model (less light on the facet edges)."""
    ds = dataset_noiseless
    rms = ds.rms_nm.astype(np.float64)
    fr = ds.pupil_flux_fraction.astype(np.float64)
    q1, q3 = np.quantile(rms, [0.25, 0.75])
    lo, hi = fr[rms <= q1].mean(), fr[rms >= q3].mean()
    # rank correlation (Spearman) of fraction against RMS
    rank = lambda a: np.argsort(np.argsort(a))  # noqa: E731
    rho = np.corrcoef(rank(rms), rank(fr))[0, 1]
    print(f"in-pupil flux fraction: {lo:.4f} (bottom RMS quartile) vs {hi:.4f} (top); "
          f"Spearman {rho:.3f}")
    assert hi < lo
    assert rho < -0.5
