"""Multi-layer von Karman atmosphere in frozen flow, on the pupil grid, OPD in nm.

Each layer is one periodic phase screen of `screen_px` x `screen_px` samples (the pupil's sampling),
drawn by the power-spectrum method, plus Lane-style subharmonics (3 levels of 3 x 3 frequencies
below the grid's lowest) for the scales the periodic grid cannot hold. Every component is a plane
wave, so frozen flow translates the screen exactly by any sub-pixel distance: at time t the
Fourier coefficient at frequency f is multiplied by exp(-2 pi i f . v t) (a Fourier shift). All
layers share the grid, so their shifted spectra are summed and the pupil window of the sum is
obtained with one partial inverse FFT per step (the `pupil_px` rows and columns it needs).

Phase PSD at 500 nm (rad^2 m^2): 0.023 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6); layer l carries the fraction
w_l / sum(w) of it (its share of Cn^2). OPD = phase * 500 nm / (2 pi). Seeded: the same seed gives
the same screens on every machine (NumPy's PCG64, float64 draws).

The periodic part repeats after screen_px / px_per_m / |v| seconds (32 m at 20 m/s: 1.6 s).
"""
from __future__ import annotations

import math

import numpy as np

LAMBDA_REF_NM = 500.0
VK_COEF = 0.023  # 0.0229 = (24/5 Gamma(6/5))^(5/6) Gamma(11/6)^2 / (2 pi^(11/3)), commonly rounded


def seeing_to_r0(seeing_arcsec: float, wavelength_nm: float = LAMBDA_REF_NM) -> float:
    """Fried parameter (m) at wavelength_nm from the seeing FWHM 0.98 lambda / r0 (arcsec)."""
    return 0.98 * wavelength_nm * 1e-9 / (seeing_arcsec * math.pi / (180 * 3600))


def r0_to_seeing(r0_m: float, wavelength_nm: float = LAMBDA_REF_NM) -> float:
    return 0.98 * wavelength_nm * 1e-9 / r0_m * 180 * 3600 / math.pi


def von_karman_psd(f, r0: float, L0: float):
    """Phase PSD at 500 nm, rad^2 m^2, f in cycles/m."""
    return VK_COEF * r0 ** (-5.0 / 3.0) * (np.asarray(f, np.float64) ** 2 + 1.0 / L0 ** 2) ** (-11.0 / 6.0)


def bessel_k(nu: float, x):
    """Modified Bessel function K_nu(x) for x > 0: integral of exp(-x cosh t) cosh(nu t) dt, t >= 0."""
    x = np.atleast_1d(np.asarray(x, np.float64))
    out = np.empty_like(x)
    for i, xi in enumerate(x):
        t = np.linspace(0.0, math.acosh(60.0 / xi + 1.0), 20001)
        y = np.exp(-xi * np.cosh(t)) * np.cosh(nu * t)
        out[i] = np.sum((y[1:] + y[:-1]) * 0.5) * (t[1] - t[0])
    return out


def von_karman_structure_function(r, r0: float, L0: float):
    """D(r) in rad^2 at 500 nm: 0.17253 (L0/r0)^(5/3) [1 - 2 pi^(5/6)/Gamma(5/6) (r/L0)^(5/6) K_5/6(2 pi r/L0)]
    (-> 6.88 (r/r0)^(5/3) for r << L0). The 0.17253 goes with the 0.023 of the PSD."""
    r = np.atleast_1d(np.asarray(r, np.float64))
    c = (VK_COEF / 0.0228955) * 0.17253
    x = 2 * math.pi * r / L0
    return c * (L0 / r0) ** (5.0 / 3.0) * (1 - 2 * math.pi ** (5.0 / 6.0) / math.gamma(5.0 / 6.0)
                                          * (r / L0) ** (5.0 / 6.0) * bessel_k(5.0 / 6.0, x))


class Atmosphere:
    """layers: list of dicts {"weight", "speed_m_s", "direction_deg"}; direction 0 = +x (columns),
    90 = +y (rows). opd(t) -> [pupil_px, pupil_px] float64 nm (not piston-removed)."""

    N_SUB_LEVELS = 3

    def __init__(self, r0_m: float, L0_m: float, layers, pupil_px: int, px_per_m: float, seed: int,
                 screen_px: int = 704):
        if screen_px < pupil_px:
            raise ValueError(f"screen_px ({screen_px}) must be at least pupil_px ({pupil_px})")
        self.r0, self.L0, self.P, self.M = float(r0_m), float(L0_m), int(pupil_px), int(screen_px)
        self.dx = 1.0 / float(px_per_m)
        w = np.array([float(l["weight"]) for l in layers])
        self.weights = w / w.sum()
        th = np.deg2rad([float(l["direction_deg"]) for l in layers])
        sp = np.array([float(l["speed_m_s"]) for l in layers])
        self.velocity = np.stack([sp * np.cos(th), sp * np.sin(th)], axis=1)   # (vx, vy) m/s
        rng = np.random.Generator(np.random.PCG64(int(seed)))
        M, dx = self.M, self.dx
        self.f = np.fft.fftfreq(M, dx)                        # cycles/m on both axes
        df = 1.0 / (M * dx)
        fy, fx = np.meshgrid(self.f, self.f, indexing="ij")
        amp = np.sqrt(von_karman_psd(np.hypot(fx, fy), self.r0, self.L0)) * df
        amp[0, 0] = 0.0
        to_nm = LAMBDA_REF_NM / (2 * math.pi)
        self.spectra, self.sub = [], []
        for wl in self.weights:
            c = rng.standard_normal((M, M)) + 1j * rng.standard_normal((M, M))
            # numpy's ifft divides by M^2: the coefficient of exp(2 pi i f.x) is spectrum / M^2
            self.spectra.append((c * amp * (math.sqrt(wl) * to_nm * M * M)).astype(np.complex64))
            subs = []
            for p in range(1, self.N_SUB_LEVELS + 1):
                dfp = df / 3 ** p
                for iy in (-1, 0, 1):
                    for ix in (-1, 0, 1):
                        if ix == 0 and iy == 0:
                            continue
                        fxp, fyp = ix * dfp, iy * dfp
                        a = math.sqrt(von_karman_psd(math.hypot(fxp, fyp), self.r0, self.L0)) * dfp
                        cc = rng.standard_normal() + 1j * rng.standard_normal()
                        subs.append((fxp, fyp, cc * a * math.sqrt(wl) * to_nm))
            self.sub.append(subs)
        # the pupil window: the top-left P x P samples of the screen; sample centres at (i + 0.5) dx
        self.xw = (np.arange(self.P) + 0.5) * dx

    @staticmethod
    def _ramp(f, s):
        """exp(-2 pi i f s) with the phase reduced mod 1 in float64 first."""
        ph = np.mod(f * s, 1.0)
        return np.exp(-2j * math.pi * ph)

    def opd(self, t: float) -> np.ndarray:
        M, P = self.M, self.P
        total = np.zeros((M, M), np.complex64)
        win = np.zeros((P, P), np.float64)
        for l, spec in enumerate(self.spectra):
            sx, sy = self.velocity[l] * t
            ex = self._ramp(self.f, sx).astype(np.complex64)
            ey = self._ramp(self.f, sy).astype(np.complex64)
            total += spec * ey[:, None] * ex[None, :]
            for fxp, fyp, cc in self.sub[l]:
                # Re(c exp(2 pi i f.(x - v t))) on the window, separable
                px = np.exp(2j * math.pi * np.mod(fxp * (self.xw - sx), 1.0))
                py = np.exp(2j * math.pi * np.mod(fyp * (self.xw - sy), 1.0))
                win += np.real(cc * py[:, None] * px[None, :])
        part = np.fft.ifft(total, axis=1)[:, :P]
        part = np.fft.ifft(part, axis=0)[:P]
        return win + np.real(part).astype(np.float64)
