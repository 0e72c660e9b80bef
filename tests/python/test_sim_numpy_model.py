"""Self-tests of the independent NumPy optics model (no C simulator needed).

They pin the model to docs/optics.md before it is used to judge the C frames: energy conservation,
the half-pixel centring, the flux-conserving rebinning, the facet geometry and sign convention, the
modulation point rule, photometry, and the power-law fit used on the simulator's maps."""
import math

import numpy as np
import pytest

import pwfs_numpy_optics as npo
from conftest import FRAC, SMALL

GEOMS = {"small": SMALL, "frac": FRAC}


def params(name):
    g = {k: v for k, v in GEOMS[name].items() if k not in ("n_modes", "dm_act_across")}
    return npo.default_params(**g)


def smooth_opd(p, seed, rms=100.0):
    return npo.phase_screen(p, np.random.default_rng(seed), rms, fvalue=3.0)


@pytest.mark.parametrize("geom", ["small", "frac"])
@pytest.mark.parametrize("mono", [True, False])
def test_output_plane_holds_all_light_without_field_stop(geom, mono):
    p = dict(params(geom), field_stop_ld=0.0)
    for opd in (np.zeros((p["pupil_px"],) * 2), smooth_opd(p, 1)):
        plane = npo.output_plane(p, opd, monochromatic=mono)
        assert abs(plane.sum() - 1) < 1e-12
        assert plane.min() >= 0


@pytest.mark.parametrize("geom", ["small", "frac"])
def test_field_stop_passes_the_light_inside_it(geom):
    """With the stop, the plane holds the PSF energy inside |u + m_j| <= r_k (Parseval), averaged
    over sub-bands and modulation points; the loss grows with the aberration."""
    p = params(geom)
    if not p["field_stop_ld"]:
        p["field_stop_ld"] = 26.0
    n = p["fft_px"]
    u = npo.focal_u(n)
    lost = []
    for rms in (0.0, 200.0):
        opd = npo.phase_screen(p, np.random.default_rng(7), rms, fvalue=2.0) if rms else \
            np.zeros((p["pupil_px"],) * 2)
        expect = 0.0
        for lam, w in npo.wavelengths(p):
            psf = np.abs(np.fft.fft2(npo.pupil_field(p, opd, lam))) ** 2
            psf /= psf.sum()
            r = p["field_stop_ld"] / 2 * (750.0 / lam) * n / p["pupil_px"]
            pts = npo.modulation_points(p, lam)
            for mx, my in pts:
                inside = (u[None, :] + mx) ** 2 + (u[:, None] + my) ** 2 <= r * r
                expect += w / len(pts) * psf[inside].sum()
        got = npo.output_plane(p, opd).sum()
        assert abs(got - expect) < 1e-12
        lost.append(1 - got)
    assert 0 < lost[0] < 0.02 and lost[1] > 2 * lost[0]


def test_field_stop_radius_scales_with_wavelength():
    """Stop diameter 28 lambda0/D at 2.5 focal px per lambda/D: radius 35 focal px at 750 nm,
    35 * 750/650 = 40.4 at 650 nm, 30.9 at 850 nm; the row u_y = 1/2 passes 70, 80, 62 bins."""
    p = params("small")
    assert p["field_stop_ld"] == 28.0
    for lam, n_bins in ((650.0, 80), (750.0, 70), (850.0, 62)):
        assert npo.field_stop(p, lam)[0, :].sum() == n_bins
    assert npo.field_stop(dict(p, field_stop_ld=0.0), 750.0) == 1.0


def test_no_pyramid_no_modulation_returns_the_pupil():
    """Forward then backward unnormalised DFT with the /N^4 n_pup scaling gives |P|^2 / n_pup."""
    p = params("small")
    plane = npo.output_plane(dict(p, field_stop_ld=0.0), smooth_opd(p, 2), monochromatic=True,
                             mod_radius_ld=0, pyramid=False)
    n, P = p["fft_px"], p["pupil_px"]
    o = (n - P) // 2
    expect = np.zeros((n, n))
    pup = npo.pupil_mask(p)
    expect[o:o + P, o:o + P] = pup / pup.sum()
    assert np.abs(plane - expect).max() < 1e-14


def test_flat_psf_centred_on_pixel_corner():
    """Bin k holds u = kappa + 1/2: the flat PSF is symmetric under u -> -u, i.e. bin k <-> N-1-k."""
    p = params("small")
    psf = np.abs(np.fft.fft2(npo.pupil_field(p, np.zeros((48, 48)), p["lambda0_nm"]))) ** 2
    assert np.allclose(psf, psf[::-1, ::-1], rtol=0, atol=1e-9 * psf.max())
    assert np.allclose(psf, psf[::-1, :], rtol=0, atol=1e-9 * psf.max())
    u = npo.focal_u(p["fft_px"])
    assert abs(np.sum(psf.sum(0) * u)) < 1e-9 * psf.sum()
    # the four bins around u = 0 are the brightest
    k = np.argsort(psf.ravel())[-4:]
    assert sorted(set(np.unravel_index(k, psf.shape)[0])) == [0, p["fft_px"] - 1]


@pytest.mark.parametrize("geom", ["small", "frac"])
def test_rebinning_conserves_flux(geom):
    p = params(geom)
    r = npo.rebin_matrix(p)
    n, d = p["fft_px"], p["detector_px"]
    q = p["pupil_px"] / p["pupil_det_px"]
    assert np.allclose(r.sum(axis=1), q)  # each detector pixel covers q samples
    x0 = n / 2 - d * q / 2
    inside = (np.arange(n) >= math.ceil(x0)) & (np.arange(n) + 1 <= x0 + d * q)
    assert np.allclose(r.sum(axis=0)[inside], 1)  # each covered sample is shared out fully
    rng = np.random.default_rng(3)
    plane = rng.random((n, n)) * inside[:, None] * inside[None, :]
    assert abs(npo.rebin(p, plane).sum() - plane.sum()) < 1e-9 * plane.sum()


def test_fractional_rebin_is_overlap_weighted():
    p = params("frac")  # q = 2.75, X0 = 1
    r = npo.rebin_matrix(p)
    assert np.allclose(r[0, :5], [0, 1, 1, 0.75, 0])
    assert np.allclose(r[1, 3:7], [0.25, 1, 1, 0.5])


@pytest.mark.parametrize("geom", ["small", "frac"])
def test_flat_four_pupils_equal_and_mirror_symmetric(geom):
    p = params(geom)
    f = npo.frame(p)
    sq = npo.pupil_squares(p, f)
    flux = sq.sum(axis=(1, 2))
    assert np.ptp(flux) / flux.mean() < 1e-12
    # I2 = x-mirror of I1, I4 = y-mirror of I1, I3 = both
    assert np.allclose(sq[1], sq[0][:, ::-1], atol=1e-14)
    assert np.allclose(sq[3], sq[0][::-1, :], atol=1e-14)
    assert np.allclose(sq[2], sq[0][::-1, ::-1], atol=1e-14)
    # most light in the pupil images
    assert flux.sum() > 0.85


def test_pupil_images_centred_where_the_contract_says():
    """Image (sx, sy) is centred at (detector_px/2 + sx off, detector_px/2 + sy off) (pixel edges)."""
    p = params("small")
    f = npo.frame(p, mod_radius_ld=p["valid_mod_ld"])
    d, off = p["detector_px"], p["pupil_offset_det_px"]
    pd = p["pupil_det_px"]
    for (sx, sy), (r0, c0) in zip(npo.QUADRANTS, npo.pupil_square_origins(p)):
        # centroid of the image in its square (the halo between the images is not symmetric)
        w = f[r0:r0 + pd, c0:c0 + pd]
        cc = c0 + np.arange(pd) + 0.5
        rc = r0 + np.arange(pd) + 0.5
        cx = (w.sum(0) * cc).sum() / w.sum()
        cy = (w.sum(1) * rc).sum() / w.sum()
        assert abs(cx - (d / 2 + sx * off)) < 0.1  # a misplacement would be >= 0.5
        assert abs(cy - (d / 2 + sy * off)) < 0.1


def test_modulation_points_rule():
    p = params("small")
    lams = npo.wavelengths(p)
    assert [round(l, 9) for l, _ in lams] == [650.0, 750.0, 850.0]
    assert np.isclose(sum(w for _, w in lams), 1)
    counts = [len(npo.modulation_points(p, l)) for l, _ in lams]
    assert counts == [24, 20, 20]
    for l, _ in lams:
        m = npo.modulation_points(p, l)
        r_ld = 3 * 750 / l
        assert len(m) % 4 == 0 and len(m) >= 2 * math.pi * r_ld
        rho = np.hypot(m[:, 0], m[:, 1])
        assert np.allclose(rho, r_ld * p["fft_px"] / p["pupil_px"])
    assert len(npo.modulation_points(p, 750.0, radius_ld=0)) == 1
    assert npo.wavelengths(p, monochromatic=True) == [(750.0, 1.0)]


def test_positive_x_gradient_moves_psf_to_positive_u_and_brightens_i1_i4():
    p = params("small")
    opd = npo.tilt_opd(p, 0.5)
    f = np.fft.fft2(npo.pupil_field(p, opd, p["lambda0_nm"]))
    psf = np.abs(f) ** 2
    u = npo.focal_u(p["fft_px"])
    cx = (psf.sum(0) * u).sum() / psf.sum()
    cy = (psf.sum(1) * u).sum() / psf.sum()
    assert abs(cx - 0.5 * p["fft_px"] / p["pupil_px"]) < 0.05 and abs(cy) < 1e-9
    flux = npo.pupil_squares(p, npo.frame(p, opd, monochromatic=True)).sum(axis=(1, 2))
    assert flux[0] > flux[1] and flux[3] > flux[2]
    assert np.isclose(flux[0], flux[3]) and np.isclose(flux[1], flux[2])


def test_valid_pixels_and_slopes_of_the_flat_model():
    p = params("small")
    v = npo.valid_pixels(p)
    area = math.pi / 4 * (p["pupil_det_px"] ** 2 - (p["pupil_det_px"] / 8) ** 2)
    assert abs(v.shape[1] - area) < 0.15 * area
    # each row of v is the same square pattern, shifted
    d = p["detector_px"]
    org = npo.pupil_square_origins(p)
    for k in range(4):
        rr, cc = np.divmod(v[k], d)
        assert np.array_equal(rr - org[k][0], np.divmod(v[0], d)[0] - org[0][0])
        assert np.array_equal(cc - org[k][1], np.divmod(v[0], d)[1] - org[0][1])
    ref = npo.raw_slopes(npo.frame(p), v)
    n = v.shape[1]
    assert abs(ref[:n].mean()) < 1e-12 and abs(ref[n:].mean()) < 1e-12


def test_photons_formula_matches_docs():
    p = npo.default_params()
    assert abs(npo.collecting_area_m2(p) - 49.48) < 0.01
    assert abs(npo.photons(p, 8) / 1.37e5 - 1) < 0.005
    assert np.isclose(npo.photons(p, 10) / npo.photons(p, 8), 10 ** -0.8)


@pytest.mark.parametrize("fvalue", [1.8, 2.0, 2.2])
def test_power_law_fit_recovers_fvalue_on_model_maps(fvalue):
    """The fit used on the simulator's maps is unbiased on maps made by the documented recipe."""
    p = params("small")
    rng = np.random.default_rng(int(fvalue * 10))
    maps = [npo.phase_screen(p, rng, rng.uniform(0, 200), fvalue) for _ in range(200)]
    pup = npo.pupil_mask(p)
    for m in maps[:5]:
        assert abs(m[pup].mean()) < 1e-9 and np.all(m[~pup] == 0)
    f, psd = npo.radial_psd(maps, npo.pupil_window(p))
    P = p["pupil_px"]
    fit = npo.fit_power_law(f, psd, 5 / P, (P / 2 - 2) / P)
    assert abs(fit - fvalue) < 0.05
