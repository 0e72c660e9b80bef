"""Independent NumPy model of the simulated PWFS, written from docs/optics.md only.

It exists to hold the C simulator (sim_ref/, `pwfs-sim`) against a second implementation of the same
contract: pupil, half-pixel centred FFT, pyramid phase mask, circular modulation, sub-band weights,
flux-conserving detector rebinning, valid pixels, slopes, in-pupil flux fraction, photometry and the
power-spectrum wavefront maps. Everything is float64; nothing here reads or imitates the C code.

Parameters are plain dicts with the names of sim_ref/src/params.h; `default_params()` gives the paper's
configuration, `params_from_metadata()` reads them back from a calibration's metadata.json.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

# The paper's configuration (docs/optics.md, sim_ref/src/params.h).
DEFAULTS = {
    "diameter_m": 8.0,
    "obstruction_m": 1.0,
    "pupil_px": 176,
    "fvalue": 2.0,
    "rms_min_nm": 0.0,
    "rms_max_nm": 200.0,
    "screen_oversize": 2,
    "n_modes": 1603,
    "dm_act_across": 56,
    "dm_coupling": 0.2,
    "L0_m": 100.0,
    "kl_oversample": 4,
    "lambda0_nm": 750.0,
    "bandwidth_nm": 300.0,
    "n_lambda": 3,
    "mod_radius_ld": 3.0,
    "fft_px": 432,
    "detector_px": 140,
    "pupil_det_px": 60,
    "pupil_offset_det_px": 35,
    "field_stop_ld": 103.4,
    "valid_mod_ld": 10.0,
    "valid_threshold": 0.5,
    "zero_point_ph_s_m2_nm": 5.86e7,
    "throughput": 0.25,
    "frame_time_s": 1e-3,
    "em_gain": 300.0,
    "read_noise_e": 30.0,
    "e_per_adu": 30.0,
    "dark_e": 0.01,
    "push_nm": 10.0,
    "svd_rcond": 1e-3,
}
INT_PARAMS = {"pupil_px", "screen_oversize", "n_modes", "dm_act_across", "kl_oversample",
              "n_lambda", "fft_px", "detector_px", "pupil_det_px", "pupil_offset_det_px"}


def default_params(**overrides) -> dict:
    p = dict(DEFAULTS)
    for k, v in overrides.items():
        k = k.replace("-", "_")
        if k not in p:
            raise KeyError(f"unknown parameter {k}")
        p[k] = int(v) if k in INT_PARAMS else float(v)
    return p


def _find_params(obj):
    """The dict inside a metadata.json that holds the parameters (top level or nested)."""
    if isinstance(obj, dict):
        if "pupil_px" in obj and "fft_px" in obj:
            return obj
        for v in obj.values():
            r = _find_params(v)
            if r is not None:
                return r
    return None


def params_from_metadata(path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "metadata.json"
    meta = json.loads(path.read_text())
    found = _find_params(meta)
    if found is None:
        raise ValueError(f"{path}: no parameter block (pupil_px, fft_px, ...) found")
    p = dict(DEFAULTS)
    for k in DEFAULTS:
        if k in found:
            p[k] = int(found[k]) if k in INT_PARAMS else float(found[k])
    return p


# ---------------------------------------------------------------------------------------------
# Pupil
# ---------------------------------------------------------------------------------------------
def pupil_coords(p):
    """x (columns) and y (rows) of the wavefront samples' centres, metres."""
    n = p["pupil_px"]
    ppm = n / p["diameter_m"]
    c = (np.arange(n) + 0.5 - n / 2) / ppm
    x, y = np.meshgrid(c, c, indexing="xy")
    return x, y


def pupil_mask(p) -> np.ndarray:
    x, y = pupil_coords(p)
    r = np.sqrt(x * x + y * y)
    return (r <= p["diameter_m"] / 2) & (r >= p["obstruction_m"] / 2)


# ---------------------------------------------------------------------------------------------
# Spectral sampling and modulation
# ---------------------------------------------------------------------------------------------
def wavelengths(p, monochromatic=False):
    """[(lambda_nm, photon weight)] of the sub-bands."""
    n = 1 if monochromatic else p["n_lambda"]
    if n <= 1:
        return [(p["lambda0_nm"], 1.0)]
    sub = p["bandwidth_nm"] / n
    lam0 = p["lambda0_nm"]
    return [(lam0 - 0.5 * p["bandwidth_nm"] + (k + 0.5) * sub, 1.0 / n) for k in range(n)]


def n_mod_points(radius_ld_at_lambda: float) -> int:
    if radius_ld_at_lambda <= 0:
        return 1
    return 4 * int(math.ceil(2 * math.pi * radius_ld_at_lambda / 4))


def modulation_points(p, lam_nm, radius_ld=None) -> np.ndarray:
    """[n, 2] (m_x, m_y) modulation offsets in focal px at wavelength lam_nm."""
    r_ld = p["mod_radius_ld"] if radius_ld is None else radius_ld
    r_lam = r_ld * p["lambda0_nm"] / lam_nm  # radius in lambda/D at this wavelength
    n = n_mod_points(r_lam)
    if r_lam <= 0:
        return np.zeros((1, 2))
    rho = r_lam * p["fft_px"] / p["pupil_px"]
    t = 2 * np.pi * np.arange(n) / n
    return np.stack([rho * np.cos(t), rho * np.sin(t)], axis=1)


def focal_u(n_fft: int) -> np.ndarray:
    """Focal coordinate u = kappa + 1/2 (focal px) of each FFT bin."""
    k = np.arange(n_fft)
    kappa = np.where(k < n_fft // 2, k, k - n_fft)
    return kappa + 0.5


def mask_shift_px(p) -> float:
    return p["pupil_offset_det_px"] * p["pupil_px"] / p["pupil_det_px"]


def field_stop(p, lam_nm, mx=0.0, my=0.0):
    """S(u + m): the circular field stop (diameter field_stop_ld lambda0/D, a fixed sky angle)
    centred on the apex, seen from a PSF displaced by m; 1.0 when there is none."""
    d_ld = p.get("field_stop_ld", 0.0)
    if d_ld <= 0:
        return 1.0
    r = d_ld / 2 * (p["lambda0_nm"] / lam_nm) * (p["fft_px"] / p["pupil_px"])
    u = focal_u(p["fft_px"])
    ux = u[None, :] + mx
    uy = u[:, None] + my
    return (ux * ux + uy * uy <= r * r).astype(float)


def pyramid_mask(p, mx=0.0, my=0.0) -> np.ndarray:
    """M(u + m) on the FFT bins, [row = u_y][col = u_x]."""
    n = p["fft_px"]
    s = mask_shift_px(p)
    u = focal_u(n)
    ax = np.exp(-2j * np.pi * s * np.abs(u + mx) / n)
    ay = np.exp(-2j * np.pi * s * np.abs(u + my) / n)
    return ay[:, None] * ax[None, :]  # the sag |u_x| + |u_y| separates


# ---------------------------------------------------------------------------------------------
# Optics
# ---------------------------------------------------------------------------------------------
def pupil_field(p, opd_nm, lam_nm, pupil=None) -> np.ndarray:
    n, P = p["fft_px"], p["pupil_px"]
    o = (n - P) // 2
    pup = pupil_mask(p) if pupil is None else pupil
    e = np.zeros((n, n), complex)
    e[o:o + P, o:o + P] = pup * np.exp(2j * np.pi * np.asarray(opd_nm, float) / lam_nm)
    ramp = np.exp(-1j * np.pi * np.arange(n) / n)
    return e * ramp[:, None] * ramp[None, :]


def output_plane(p, opd_nm, monochromatic=False, mod_radius_ld=None, pyramid=True) -> np.ndarray:
    """The N x N pupil-image plane as fractions of the entering photons: it sums to 1 (all entering
    light) without a field stop, to the fraction the stop passes with one."""
    n = p["fft_px"]
    pup = pupil_mask(p)
    n_pup = int(pup.sum())
    out = np.zeros((n, n))
    for lam, w in wavelengths(p, monochromatic):
        f = np.fft.fft2(pupil_field(p, opd_nm, lam, pup))
        pts = modulation_points(p, lam, mod_radius_ld)
        for mx, my in pts:
            m = pyramid_mask(p, mx, my) if pyramid else 1.0
            g = np.fft.ifft2(f * m * field_stop(p, lam, mx, my)) * (n * n)  # unnormalised backward transform
            out += (w / len(pts)) * np.abs(g) ** 2 / (n ** 4 * n_pup)
    return out


def rebin_matrix(p) -> np.ndarray:
    """[detector_px, fft_px] overlap of detector pixel c with output sample X ([X, X+1))."""
    n, d = p["fft_px"], p["detector_px"]
    q = p["pupil_px"] / p["pupil_det_px"]
    x0 = n / 2 - d * q / 2
    lo = x0 + np.arange(d)[:, None] * q
    hi = lo + q
    xs = np.arange(n)[None, :]
    return np.clip(np.minimum(hi, xs + 1) - np.maximum(lo, xs), 0, None)


def rebin(p, plane) -> np.ndarray:
    r = rebin_matrix(p)
    return r @ plane @ r.T


def frame(p, opd_nm=None, monochromatic=False, mod_radius_ld=None) -> np.ndarray:
    """Noiseless detector frame as fractions of the entering photons."""
    if opd_nm is None:
        opd_nm = np.zeros((p["pupil_px"],) * 2)
    return rebin(p, output_plane(p, opd_nm, monochromatic, mod_radius_ld))


# ---------------------------------------------------------------------------------------------
# Pupil images, valid pixels, slopes, flux fraction
# ---------------------------------------------------------------------------------------------
# Facet signs (sx, sy) of I1..I4.
QUADRANTS = [(+1, +1), (-1, +1), (-1, -1), (+1, -1)]


def pupil_square_origins(p):
    """(row0, col0) of the pupil_det_px squares of I1..I4 on the detector."""
    d, pd, off = p["detector_px"], p["pupil_det_px"], p["pupil_offset_det_px"]
    return [(d // 2 + sy * off - pd // 2, d // 2 + sx * off - pd // 2) for sx, sy in QUADRANTS]


def pupil_squares(p, frame_) -> np.ndarray:
    """[4, pd, pd] the four pupil-image squares I1..I4."""
    pd = p["pupil_det_px"]
    return np.stack([frame_[r:r + pd, c:c + pd] for r, c in pupil_square_origins(p)])


def valid_pixels(p, flat_frame=None, monochromatic=False) -> np.ndarray:
    """int32 [4, n_valid] flat detector indices (rows I1..I4, row-major in each square)."""
    if flat_frame is None:
        flat_frame = frame(p, monochromatic=monochromatic, mod_radius_ld=p["valid_mod_ld"])
    sq = pupil_squares(p, flat_frame)
    s = sq.sum(axis=0)
    rr, cc = np.nonzero(s >= p["valid_threshold"] * s.max())  # row-major order
    d = p["detector_px"]
    return np.stack([(r0 + rr) * d + (c0 + cc) for r0, c0 in pupil_square_origins(p)]).astype(np.int32)


def raw_slopes(frame_, valid) -> np.ndarray:
    f = np.asarray(frame_, float).ravel()
    i1, i2, i3, i4 = (f[v] for v in valid)
    n = np.mean(i1 + i2 + i3 + i4)
    sx = (i1 - i2 + i4 - i3) / n
    sy = (i1 - i4 + i2 - i3) / n
    return np.concatenate([sx, sy])


def slopes(frame_, valid, ref_slopes) -> np.ndarray:
    return raw_slopes(frame_, valid) - np.asarray(ref_slopes, float)


def slopes_batch(frames, valid, ref_slopes) -> np.ndarray:
    """[N, 2 n_valid] slopes of a stack of frames [N, H, W]."""
    f = np.asarray(frames, float).reshape(len(frames), -1)
    i1, i2, i3, i4 = (f[:, v] for v in valid)
    n = np.mean(i1 + i2 + i3 + i4, axis=1, keepdims=True)
    s = np.concatenate([(i1 - i2 + i4 - i3) / n, (i1 - i4 + i2 - i3) / n], axis=1)
    return s - np.asarray(ref_slopes, float)[None, :]


def reduced_intensity(frame_, ref_frame) -> np.ndarray:
    f = np.asarray(frame_, float)
    r = np.asarray(ref_frame, float)
    return f / f.sum() - r / r.sum()


def pupil_footprint(p) -> np.ndarray:
    """uint8 [H, W]: detector pixels whose centres lie in the geometric annulus of a pupil image."""
    d, pd, off = p["detector_px"], p["pupil_det_px"], p["pupil_offset_det_px"]
    r_out = pd / 2
    r_in = pd / 2 * p["obstruction_m"] / p["diameter_m"]
    c = np.arange(d) + 0.5
    x, y = np.meshgrid(c, c, indexing="xy")
    fp = np.zeros((d, d), bool)
    for sx, sy in QUADRANTS:
        rad = np.hypot(x - (d / 2 + sx * off), y - (d / 2 + sy * off))
        fp |= (rad <= r_out) & (rad >= r_in)
    return fp.astype(np.uint8)


def pupil_flux_fraction(p, frame_) -> float:
    return float(np.sum(np.asarray(frame_, float) * pupil_footprint(p)))


# ---------------------------------------------------------------------------------------------
# Photometry and detector statistics
# ---------------------------------------------------------------------------------------------
def collecting_area_m2(p) -> float:
    return math.pi / 4 * (p["diameter_m"] ** 2 - p["obstruction_m"] ** 2)


def photons(p, magnitude) -> float:
    return (p["zero_point_ph_s_m2_nm"] * 10 ** (-0.4 * magnitude) * p["bandwidth_nm"]
            * collecting_area_m2(p) * p["throughput"] * p["frame_time_s"])


def expected_adu(p, magnitude, frame_noiseless):
    """Mean ADU per pixel (no read noise, no clipping, dark included)."""
    e = photons(p, magnitude) * np.asarray(frame_noiseless, float) + p["dark_e"]
    return e * p["em_gain"] / p["e_per_adu"]


def expected_adu_variance(p, magnitude, frame_noiseless):
    """Variance of ADU per pixel: EMCCD excess noise factor 2, read noise, rounding (1/12)."""
    lam = photons(p, magnitude) * np.asarray(frame_noiseless, float) + p["dark_e"]
    g = p["em_gain"] / p["e_per_adu"]
    return 2 * lam * g * g + (p["read_noise_e"] / p["e_per_adu"]) ** 2 + 1.0 / 12


# ---------------------------------------------------------------------------------------------
# Wavefront maps (power-spectrum method) and their analysis
# ---------------------------------------------------------------------------------------------
def phase_screen(p, rng, rms_nm, fvalue=None) -> np.ndarray:
    """A map following docs/optics.md (our own random numbers, not the C streams)."""
    P = p["pupil_px"]
    m = p["screen_oversize"] * P
    fv = p["fvalue"] if fvalue is None else fvalue
    f = np.fft.fftfreq(m)
    fr = np.hypot(f[None, :], f[:, None])
    psd = np.zeros_like(fr)
    psd[fr > 0] = fr[fr > 0] ** (-fv)
    w = rng.standard_normal((m, m)) + 1j * rng.standard_normal((m, m))
    scr = np.fft.ifft2(w * np.sqrt(psd)).real[:P, :P]
    pup = pupil_mask(p)
    scr = scr - scr[pup].mean()
    scr *= rms_nm / np.sqrt(np.mean(scr[pup] ** 2))
    return np.where(pup, scr, 0.0)


def radial_psd(maps, window) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthally averaged periodogram of windowed maps, averaged over the stack.

    Returns (f, psd) with f in cycles per sample for integer radial bins of the FFT grid."""
    maps = np.asarray(maps, float)
    n = maps.shape[-1]
    acc = np.zeros((n, n))
    for m in maps:
        w = m * window
        acc += np.abs(np.fft.fft2(w)) ** 2
    acc /= len(maps)
    f = np.fft.fftfreq(n)
    fr = np.hypot(f[None, :], f[:, None]) * n  # in bins
    ib = np.rint(fr).astype(int)
    nb = n // 2
    psd = np.array([acc[ib == b].mean() for b in range(nb)])
    return np.arange(nb) / n, psd


def pupil_window(p) -> np.ndarray:
    """A smooth window that vanishes at the outer edge and at the central obstruction.

    sin^2 taper over the radial range [r_in, r_out] of the pupil: removes the edge discontinuities
    (which would leak power ~ f^-3 and bias a power-law fit)."""
    x, y = pupil_coords(p)
    r = np.hypot(x, y)
    r_in, r_out = p["obstruction_m"] / 2, p["diameter_m"] / 2
    t = np.clip((r - r_in) / (r_out - r_in), 0, 1)
    return np.sin(np.pi * t) ** 2


def fit_power_law(f, psd, fmin, fmax) -> float:
    """Least-squares slope p of log psd = c - p log f over fmin <= f <= fmax."""
    sel = (f >= fmin) & (f <= fmax) & (psd > 0)
    a = np.polyfit(np.log(f[sel]), np.log(psd[sel]), 1)
    return float(-a[0])


def tilt_opd(p, amp_ld, lam_nm=None, axis="x") -> np.ndarray:
    """OPD (nm) of a tilt that moves the PSF by amp_ld lambda/D at lam_nm (default lambda0)."""
    lam = p["lambda0_nm"] if lam_nm is None else lam_nm
    x, y = pupil_coords(p)
    c = x if axis == "x" else y
    return amp_ld * lam / p["diameter_m"] * c * pupil_mask(p)
