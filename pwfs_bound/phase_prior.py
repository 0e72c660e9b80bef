"""The training maps' own distribution as a Gaussian prior on the pupil grid, for the estimator.

sim_ref/src/phase_screen.c draws a map as the real part of the unnormalised backward DFT of
A_k (a_k + i b_k) on an M x M grid (M = screen_oversize * pupil_px, a_k, b_k ~ N(0, 1),
A_k = |f_k|^(-fvalue/2), A_0 = 0), keeps the top-left P x P corner, removes the pupil mean and
rescales to the drawn RMS r. Here that is a linear map of the latent w = (a, b) in R^(2 M^2):

    opd = r G w,   G w = Pi crop Re(DFT^-1(A (a + i b))) / sigma_eff

with Pi the pupil's piston removal and sigma_eff^2 = E[mean_pupil((Pi f)^2)] computed exactly from
the PSD and the pupil's autocorrelation, so that E[RMS^2] = r^2 for w ~ N(0, I). The Gaussian given
r stands in for "normalised to exactly r" (a frame's RMS is not a Gaussian's, but the maps' shape
statistics are).

The KL coefficients of a map (sim_ref's convention, c = Q^T opd / n_pup, Q the orthonormal modes on
the pupil samples) are c = r K w, K = Q^T G / n_pup, with covariance r^2 Sigma, Sigma = K K^T. The
estimator splits w into the part the first n coefficients fix and the rest:

    w = K^T Sigma^-1 c / r + P_perp v,   P_perp = I - K^T Sigma^-1 K
    opd = B c + r (G v - B Q^T G v / n_pup),   B = G K^T Sigma^-1   [n_pup x n]
    -log prior = 1/2 c^T Sigma^-1 c / r^2 + 1/2 (|v|^2 - c_v^T Sigma^-1 c_v),  c_v = Q^T G v / n_pup

exactly (no independence assumed between the coefficients and the rest): B c is the map's
conditional mean given its coefficients, including the phase outside the KL space that comes with
them; v carries what the coefficients do not determine (the DM fitting error and, with n < 1603,
the higher KL modes). Its coefficients are zero by construction, so c are the estimate's KL
coefficients.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch


def _freq_amplitude(M: int, fvalue: float) -> np.ndarray:
    """sqrt(PSD) on the M x M FFT grid, as phase_screen.c: |f|^(-fvalue/2) in cycles per screen."""
    f = np.where(np.arange(M) < M // 2, np.arange(M), np.arange(M) - M).astype(np.float64)
    f2 = f[None, :] ** 2 + f[:, None] ** 2
    with np.errstate(divide="ignore"):
        a = np.where(f2 > 0, f2 ** (-0.25 * fvalue), 0.0)
    return a


def piston_free_variance(pupil: np.ndarray, M: int, fvalue: float) -> float:
    """E[mean_pupil((Pi f)^2)] of the unscaled field f = crop Re(DFT^-1(A (a + i b))):
    C(0) - 1^T C 1 / n^2, with C(d) = sum_k A_k^2 cos(2 pi k.d / M) the field's covariance and
    1^T C 1 = sum_d C(d) R(d), R the pupil's periodic autocorrelation (no wrap: M >= 2 P - 1)."""
    P = pupil.shape[0]
    if M < 2 * P - 1:
        raise ValueError(f"screen grid {M} < 2 x pupil {P} - 1: covariance would wrap")
    a2 = _freq_amplitude(M, fvalue) ** 2
    C = np.real(np.fft.ifft2(a2)) * M * M  # sum_k A_k^2 e^{+i 2 pi k.d / M}
    m = np.zeros((M, M))
    m[:P, :P] = pupil
    R = np.real(np.fft.ifft2(np.abs(np.fft.fft2(m)) ** 2))
    n = float(pupil.sum())
    return float(C[0, 0] - np.sum(C * R) / n ** 2)


class MapPrior(torch.nn.Module):
    """The Gaussian map prior of one calibration's pupil and KL modes and one dataset's fvalue and
    screen size, split on the first n_modes KL coefficients (module docstring)."""

    def __init__(self, calib_dir, n_modes: int, fvalue: float, screen_oversize: int,
                 device="cpu", batch: int = 64):
        super().__init__()
        calib_dir = Path(calib_dir)
        pupil = np.load(calib_dir / "pupil.npy").astype(bool)
        P = pupil.shape[0]
        M = screen_oversize * P
        self.P, self.M, self.n = P, M, n_modes
        idx = np.flatnonzero(pupil.ravel())
        self.n_pup = len(idx)
        self.dim = 2 * M * M
        self.register_buffer("pupil_idx", torch.as_tensor(idx, device=device))
        self.sigma_eff = math.sqrt(piston_free_variance(pupil, M, fvalue))
        self.register_buffer("A", torch.as_tensor(_freq_amplitude(M, fvalue), device=device))
        km = np.load(calib_dir / "kl_modes.npy", mmap_mode="r")
        Q = np.asarray(km[:n_modes], np.float64).reshape(n_modes, P * P)[:, idx]
        self.register_buffer("Q", torch.as_tensor(Q, device=device))  # [n, n_pup]
        # Y = G G^T Q^T / n_pup (columns: the maps' covariance applied to each mode), batched.
        Y = torch.empty(n_modes, self.n_pup, dtype=torch.float64, device=device)
        for s in range(0, n_modes, batch):
            q = self.Q[s:s + batch] / self.n_pup
            Y[s:s + len(q)] = self.G(self.Gt(q))
        sigma = self.Q @ Y.T / self.n_pup
        sigma = 0.5 * (sigma + sigma.T)
        self.register_buffer("Sigma", sigma)                                   # [n, n]
        Ls = torch.linalg.cholesky(sigma)
        self.register_buffer("Sigma_inv", torch.cholesky_inverse(Ls))
        self.register_buffer("Bt", torch.cholesky_solve(Y, Ls))                # B^T [n, n_pup]

    # ---- the linear map G and its adjoint ------------------------------------------------------
    def G(self, w: torch.Tensor) -> torch.Tensor:
        """w [B, 2, M, M] -> Pi crop Re(DFT^-1(A (a + i b))) / sigma_eff on the pupil samples [B, n_pup]."""
        z = torch.complex(w[:, 0], w[:, 1]) * self.A
        f = torch.fft.ifft2(z, norm="forward").real[:, :self.P, :self.P]
        f = f.reshape(w.shape[0], -1)[:, self.pupil_idx]
        return (f - f.mean(dim=1, keepdim=True)) / self.sigma_eff

    def Gt(self, y: torch.Tensor) -> torch.Tensor:
        """Adjoint of G: y [B, n_pup] -> [B, 2, M, M]."""
        B = y.shape[0]
        y = (y - y.mean(dim=1, keepdim=True)) / self.sigma_eff
        grid = torch.zeros(B, self.M * self.M, dtype=y.dtype, device=y.device)
        rows = self.pupil_idx // self.P * self.M + self.pupil_idx % self.P
        grid[:, rows] = y
        # d/da_k sum_x y_x Re(A_k (a_k + i b_k) e^{i theta}) = A_k Re(sum_x y_x e^{i theta}),
        # d/db_k = -A_k Im(...)
        u = torch.fft.ifft2(grid.reshape(B, self.M, self.M), norm="forward") * self.A
        return torch.stack([u.real, -u.imag], dim=1)

    # ---- the split parametrisation --------------------------------------------------------------
    def opd_and_prior(self, c: torch.Tensor, v: torch.Tensor, r: torch.Tensor):
        """c [B, n] nm, v [B, 2, M, M], r [B] nm -> (opd [B, n_pup] nm, -log prior [B])."""
        g = self.G(v)
        cv = g @ self.Q.T / self.n_pup
        opd = c @ self.Bt + r[:, None] * (g - cv @ self.Bt)
        quad_c = ((c @ self.Sigma_inv) * c).sum(dim=1) / (r * r)
        quad_v = (v * v).flatten(1).sum(dim=1) - ((cv @ self.Sigma_inv) * cv).sum(dim=1)
        return opd, 0.5 * (quad_c + quad_v)

    def scale_from_start(self, c_start: np.ndarray, k: int = 400, floor_nm: float = 5.0) -> np.ndarray:
        """Each frame's map RMS implied by a starting estimate (empirical Bayes): the RSS of its
        first k coefficients over their share of the map variance, sqrt(RSS_k^2 / tr Sigma_k),
        the RSS floored at floor_nm. The first k only: a linear estimate's high modes are mostly
        noise."""
        k = min(k, self.n)
        c = np.asarray(c_start, np.float64)[:, :k]
        rss2 = np.maximum((c * c).sum(axis=1), floor_nm ** 2)
        return np.sqrt(rss2 / float(torch.trace(self.Sigma[:k, :k])))

    def draw(self, n: int, generator=None) -> torch.Tensor:
        """n unit-RMS-on-average maps [n, n_pup] from the prior (for tests)."""
        w = torch.randn(n, 2, self.M, self.M, dtype=torch.float64, generator=generator,
                        device=self.A.device)
        return self.G(w)
