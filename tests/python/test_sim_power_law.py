"""Power-law wavefront maps of `pwfs-sim dataset` (docs/optics.md, "Wavefront maps").

Needs `dataset --save-maps`, which writes maps_nm.npy (float32 [N, P, P], the OPD maps in nm, zero
outside the pupil). The radial PSD is fitted on maps tapered by a smooth annular window (sin^2 from
the obstruction to the rim) so the pupil edges do not leak; the fit range skips the lowest 5
frequency bins and the last 2 below Nyquist. test_sim_numpy_model checks this fit recovers p within
0.05 on maps drawn by the documented recipe at the same grid.

The "first 400 of 1603 modes hold >= 75 % of the modal RMS" statement is tested at the reduced grid
with the proportional count, round(400/1603 * n_modes) modes (25 of 100)."""
import numpy as np
import pytest

import pwfs_numpy_optics as npo
from conftest import make_dataset

N = 200
FVALUES = (1.8, 2.0, 2.2)


@pytest.fixture(scope="module")
def maps_ds(sim, calib, tmp_path_factory):
    out = {}
    for fv in FVALUES:
        d = tmp_path_factory.mktemp(f"maps{fv}") / "ds"
        out[fv] = make_dataset(sim, calib, d, "--frames", N, "--noiseless", "--save-maps",
                               "--fvalue", fv, "--seed", int(fv * 10))
    return out


@pytest.mark.parametrize("fvalue", FVALUES)
def test_radial_psd_slope(maps_ds, calib, fvalue):
    p = calib.params
    maps = maps_ds[fvalue].maps_nm
    assert maps.dtype == np.float32 and maps.shape == (N, p["pupil_px"], p["pupil_px"])
    f, psd = npo.radial_psd(maps.astype(np.float64), npo.pupil_window(p))
    P = p["pupil_px"]
    fit = npo.fit_power_law(f, psd, 5 / P, (P / 2 - 2) / P)
    print(f"fvalue {fvalue}: fitted p = {fit:.3f}")
    assert abs(fit - fvalue) < 0.1


def test_fvalue_recorded(maps_ds):
    for fv, ds in maps_ds.items():
        params = npo._find_params(ds.meta)
        assert params is not None and abs(float(params["fvalue"]) - fv) < 1e-12


@pytest.mark.parametrize("fvalue", [2.0])
def test_rms_scaling_exact(maps_ds, calib, fvalue):
    ds = maps_ds[fvalue]
    pup = calib.pupil.astype(bool)
    maps = ds.maps_nm.astype(np.float64)
    assert np.all(maps[:, ~pup] == 0)
    on = maps[:, pup]
    rms = ds.rms_nm.astype(np.float64)
    assert np.abs(on.mean(axis=1)).max() <= 1e-5 * rms.max()  # piston removed
    got = np.sqrt(np.mean(on ** 2, axis=1))
    big = rms > 1.0
    assert np.abs(got[big] / rms[big] - 1).max() < 1e-5
    assert np.abs(got - rms).max() < 1e-5 * max(rms.max(), 1.0)
    # drawn uniform in [rms_min_nm, rms_max_nm] = [0, 200]
    assert rms.min() >= 0 and rms.max() <= 200
    assert abs(rms.mean() - 100) < 4 * 200 / np.sqrt(12 * N)


@pytest.mark.parametrize("fvalue", [2.0])
def test_coeffs_are_projections_and_rss(maps_ds, calib, fvalue):
    ds = maps_ds[fvalue]
    pup = calib.pupil.astype(bool)
    m = calib.kl_modes.astype(np.float64)[:, pup]
    maps = ds.maps_nm.astype(np.float64)[:, pup]
    c = maps @ m.T / m.shape[1]
    assert ds.coeffs.shape == c.shape
    assert np.abs(ds.coeffs - c).max() < 1e-4 * ds.rms_nm.max()
    rss = np.sqrt(np.sum(ds.coeffs.astype(np.float64) ** 2, axis=1))
    assert np.abs(ds.rss_nm - rss).max() < 1e-5 * ds.rms_nm.max()
    assert np.all(ds.rss_nm <= ds.rms_nm * (1 + 1e-6))


@pytest.mark.parametrize("fvalue", FVALUES)
def test_leading_modes_hold_most_of_the_modal_rms(maps_ds, calib, fvalue):
    ds = maps_ds[fvalue]
    n_modes = calib.params["n_modes"]
    k = int(round(400 / 1603 * n_modes))
    c = ds.coeffs.astype(np.float64)
    keep = ds.rms_nm > 10
    frac = np.sqrt(np.sum(c[keep, :k] ** 2, axis=1) / np.sum(c[keep] ** 2, axis=1))
    print(f"fvalue {fvalue}: first {k} of {n_modes} modes hold {frac.mean():.3f} of the modal RMS"
          f" (min {frac.min():.3f})")
    assert frac.mean() >= 0.75
    assert np.all(ds.rss_nm <= ds.rms_nm * (1 + 1e-6))
