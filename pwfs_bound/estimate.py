"""The reference accuracy bound: a non-linear maximum-likelihood (or MAP) estimate of the first n KL
coefficients from one observed uint16 frame, through the differentiable optics of pwfs_bound/optics.py.

Likelihood. The detector (sim_ref/src/detector.c) draws n ~ Poisson(lam), lam = N_ph I + dark_e,
multiplies by Gamma(n, em_gain), adds Normal(0, read_noise_e) and rounds to ADU. We use a Gaussian
approximation with the exact mean and variance of that chain per pixel (clipping at 0 and 65535
ignored):
    mu  = lam g,   var = 2 lam g^2 + (read_noise_e / e_per_adu)^2 + 1/12,   g = em_gain / e_per_adu
    NLL(c) = 1/2 sum_pixels [ (y - mu(c))^2 / var(c) + log var(c) ]
over every detector pixel (or, with pixels="valid", over the slopes' valid pixels of the four pupil
images only: the dim pixels between them hold < 1 e- where the Gaussian form is poor), the
variance depending on the model (not on the data). With `prior`,
1/2 sum_i c_i^2 / sigma_i^2 is added (MAP; sigma_i^2 = mean of c_i^2 over a dataset's coeffs.npy).
Optionally each frame's sigma_i^2 is scaled by a factor of its own (`prior_scale`, the CLI's
`--prior-rms start`): the training maps are one PSD shape times an RMS drawn uniformly in 0-200 nm,
so given the RMS the coefficients have variances sigma_i^2 RMS^2 / E[RMS^2]; a 10 nm frame under the
whole mixture's prior is nearly unregularised. The factor is an estimate from the frame itself
(empirical Bayes): RSS(start)^2 / sum_i sigma_i^2, floored.

Optimiser. A batched L-BFGS (memory 10) written here rather than torch.optim.LBFGS, so that every
frame has its own curvature history, line search, stopping test and iteration count while the
optics is evaluated for all unfinished frames at once. It runs in whitened coordinates
z = L^T (c - c0), L L^T = J^T W J (+ prior precision), J = N_ph g sum(I0) D the linear Jacobian
from the calibration's interaction_frame.npy and W = 1/var of the flat-wavefront frame: near the
linear regime the Hessian in z is ~ the identity, so the first step is a Gauss-Newton step and the
gradient norm in z is the distance to the optimum in units of the linear Cramer-Rao errors.
Line search: backtracking (halving from t = 1, at most 12 times) to the Armijo condition
f(z + t d) <= f(z) + 1e-4 t g.d. Start: c0 = the dataset's linear estimate (linear_slopes.npy).
Stopping, per frame, whichever first: ||grad_z||_2 < gtol (default 0.05: the predicted further
decrease 1/2 ||grad_z||^2 is ~1e-3 nats) -> "gtol"; a decrease of NLL below ftol (1e-6 nats) over
an iteration -> "ftol"; no acceptable step -> "linesearch"; max_iter iterations -> "max_iter".
The optics runs in float32 or float64; the likelihood is summed in float64.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .optics import PyramidOptics, photons

LIKELIHOOD = ("Gaussian approximation with the exact per-pixel mean and variance of the EMCCD chain: "
              "var = 2 lam g^2 + (read_noise_e/e_per_adu)^2 + 1/12, lam = N_ph I + dark_e, "
              "g = em_gain/e_per_adu; clipping ignored; log var term included")


@dataclass
class DetectorModel:
    n_photons: float
    gain_adu: float     # ADU per input electron: em_gain / e_per_adu
    dark_e: float
    var0: float         # read-noise and rounding variance, ADU^2

    @classmethod
    def from_params(cls, p: dict, magnitude: float) -> "DetectorModel":
        return cls(photons(p, magnitude), p["em_gain"] / p["e_per_adu"], p["dark_e"],
                   (p["read_noise_e"] / p["e_per_adu"]) ** 2 + 1.0 / 12.0)

    def mean_var(self, frame: torch.Tensor):
        lam = self.n_photons * frame + self.dark_e
        return lam * self.gain_adu, 2.0 * lam * self.gain_adu ** 2 + self.var0

    def nll(self, frame: torch.Tensor, y: torch.Tensor, mask=None) -> torch.Tensor:
        """[B] negative log-likelihood (constants dropped) of observed ADU y [B, H, W], over the
        pixels of mask [H * W] (bool) when given, else over all."""
        mu, var = self.mean_var(frame.double())
        t = (((y - mu) ** 2) / var + torch.log(var)).flatten(1)
        if mask is not None:
            t = t[:, mask]
        return 0.5 * t.sum(dim=1)


@dataclass
class FrameResult:
    iterations: int = 0
    evaluations: int = 0
    loss_start: float = float("nan")
    loss_final: float = float("nan")
    grad_norm: float = float("nan")
    reason: str = ""
    seconds: float = 0.0


class Estimator:
    """ML / MAP estimator of n_modes KL coefficients for frames of one dataset's conditions."""

    def __init__(self, calib_dir, n_modes: int, detector: DetectorModel,
                 prior_var: np.ndarray | None = None, dtype=torch.float32, device="cpu",
                 max_iter: int = 50, gtol: float = 0.05, ftol: float = 1e-6, memory: int = 10,
                 pixels: str = "all"):
        self.optics = PyramidOptics(calib_dir, n_modes=n_modes, dtype=dtype, device=device)
        self.det = detector
        self.n = n_modes
        self.device = device
        self.max_iter, self.gtol, self.ftol, self.memory = max_iter, gtol, ftol, memory
        self.prior_prec = None
        if prior_var is not None:
            self.prior_prec = torch.as_tensor(1.0 / np.asarray(prior_var[:n_modes], np.float64),
                                              device=device)
        calib_dir = Path(calib_dir)
        # pixels="valid": only the slopes' valid pixels of the four pupil images (valid_pixels.npy)
        self.mask = None
        if pixels == "valid":
            v = np.load(calib_dir / "valid_pixels.npy").ravel()
            m = np.zeros(self.optics.det ** 2, bool)
            m[v] = True
            self.mask = torch.as_tensor(m, device=device)
        elif pixels != "all":
            raise ValueError(f"pixels = {pixels!r}: 'all' or 'valid'")
        # Whitening from the linear model: H0 = J^T W J (+ prior precision).
        D = np.load(calib_dir / "interaction_frame.npy", mmap_mode="r")
        D = torch.as_tensor(np.asarray(D[:, :n_modes], np.float64), device=device)
        I0 = torch.as_tensor(np.load(calib_dir / "reference_frame.npy").astype(np.float64),
                             device=device)
        _, var0 = detector.mean_var(I0.ravel())
        J = D * (detector.n_photons * detector.gain_adu * float(I0.sum()))
        w = 1.0 / var0 if self.mask is None else self.mask / var0
        H0 = J.T @ (J * w[:, None])
        if self.prior_prec is not None:
            H0 = H0 + torch.diag(self.prior_prec)
        H0 = H0 + 1e-9 * torch.trace(H0) / n_modes * torch.eye(n_modes, dtype=H0.dtype,
                                                               device=device)
        self.L = torch.linalg.cholesky(H0)  # H0 = L L^T

    # c = c0 + L^{-T} z
    def _c_of_z(self, z, c0):
        return c0 + torch.linalg.solve_triangular(self.L.T, z.T, upper=True).T

    def _loss_grad(self, z, c0, y, prec=None):
        """[B] loss and [B, n] gradient in z at z [B, n] for frames y [B, H, W]; prec [B, n]: each
        frame's prior precisions (None: self.prior_prec for all)."""
        z = z.detach().requires_grad_()
        c = self._c_of_z(z, c0)
        f = self.det.nll(self.optics.frame_from_coeffs(c), y, self.mask)
        if prec is not None:
            f = f + 0.5 * (c * c * prec).sum(dim=1)
        elif self.prior_prec is not None:
            f = f + 0.5 * (c * c * self.prior_prec).sum(dim=1)
        g, = torch.autograd.grad(f.sum(), z)
        return f.detach(), g.detach()

    def loss(self, c: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            c = c.to(self.device, torch.float64)
            f = self.det.nll(self.optics.frame_from_coeffs(c), y.to(self.device, torch.float64),
                              self.mask)
            if self.prior_prec is not None:
                f = f + 0.5 * (c * c * self.prior_prec).sum(dim=1)
        return f

    def estimate(self, frames_adu: np.ndarray, c_start: np.ndarray, prior_scale=None):
        """frames_adu [B, H, W] uint16, c_start [B, >= n] nm -> (c [B, n] float64 nm, [FrameResult]).
        prior_scale [B]: each frame's factor on the prior variances (MAP only; None: 1). The
        whitening keeps the common prior: it only preconditions, the objective is each frame's."""
        t_start = time.perf_counter()
        y = torch.as_tensor(np.asarray(frames_adu, np.float64), device=self.device)
        c0 = torch.as_tensor(np.asarray(c_start, np.float64)[:, :self.n], device=self.device)
        B, n = c0.shape
        prec = None
        if prior_scale is not None:
            if self.prior_prec is None:
                raise ValueError("prior_scale needs a prior")
            sc = torch.as_tensor(np.asarray(prior_scale, np.float64), device=self.device)
            prec = self.prior_prec[None, :] / sc[:, None]
        res = [FrameResult() for _ in range(B)]
        z = torch.zeros(B, n, dtype=torch.float64, device=self.device)
        f, g = self._loss_grad(z, c0, y, prec)
        for b in range(B):
            res[b].loss_start = float(f[b])
            res[b].evaluations = 1
        hist = [([], []) for _ in range(B)]  # per frame (s list, y list)
        active = []
        for b in range(B):
            gn = float(g[b].norm())
            if gn < self.gtol:
                res[b].reason = "gtol"
            else:
                active.append(b)
        while active:
            # L-BFGS two-loop direction per frame.
            d = torch.empty(len(active), n, dtype=torch.float64, device=self.device)
            for k, b in enumerate(active):
                q = g[b].clone()
                S, Y = hist[b]
                alphas = []
                for s_, y_ in zip(reversed(S), reversed(Y)):
                    rho = 1.0 / float(y_ @ s_)
                    a = rho * float(s_ @ q)
                    q -= a * y_
                    alphas.append((rho, a))
                gamma = float(S[-1] @ Y[-1]) / float(Y[-1] @ Y[-1]) if S else 1.0
                r = gamma * q
                for (s_, y_), (rho, a) in zip(zip(S, Y), reversed(alphas)):
                    r += (a - rho * float(y_ @ r)) * s_
                if float(r @ g[b]) <= 0:
                    d[k] = -r
                else:  # not a descent direction: reset the memory
                    hist[b] = ([], [])
                    d[k] = -g[b]
            # Backtracking line search, batched over the frames still searching.
            t = torch.ones(len(active), dtype=torch.float64, device=self.device)
            slope = (d * g[active]).sum(dim=1)
            pending = list(range(len(active)))
            accepted = {}
            for _ in range(13):
                if not pending:
                    break
                idx = [active[k] for k in pending]
                zt = z[idx] + t[pending, None] * d[pending]
                ft, gt = self._loss_grad(zt, c0[idx], y[idx], None if prec is None else prec[idx])
                still = []
                for j, k in enumerate(pending):
                    b = active[k]
                    res[b].evaluations += 1
                    if torch.isfinite(ft[j]) and ft[j] <= f[b] + 1e-4 * t[k] * slope[k]:
                        accepted[k] = (zt[j], ft[j], gt[j])
                    else:
                        still.append(k)
                for k in still:
                    t[k] *= 0.5
                pending = still
            next_active = []
            for k, b in enumerate(active):
                res[b].iterations += 1
                if k not in accepted:
                    res[b].reason = "linesearch"
                    continue
                zn, fn, gn_ = accepted[k]
                s_, y_ = zn - z[b], gn_ - g[b]
                decrease = float(f[b] - fn)
                z[b], f[b], g[b] = zn, fn, gn_
                if float(s_ @ y_) > 1e-12 * float(y_ @ y_):
                    S, Y = hist[b]
                    S.append(s_)
                    Y.append(y_)
                    if len(S) > self.memory:
                        S.pop(0)
                        Y.pop(0)
                if float(g[b].norm()) < self.gtol:
                    res[b].reason = "gtol"
                elif decrease < self.ftol:
                    res[b].reason = "ftol"
                elif res[b].iterations >= self.max_iter:
                    res[b].reason = "max_iter"
                else:
                    next_active.append(b)
            active = next_active
        c = self._c_of_z(z, c0).detach()
        dt = (time.perf_counter() - t_start) / B
        for b in range(B):
            res[b].loss_final = float(f[b])
            res[b].grad_norm = float(g[b].norm())
            res[b].seconds = dt
        return c.cpu().numpy(), res


def prior_scale_from_start(c_start: np.ndarray, prior_var: np.ndarray, floor_nm: float = 5.0) -> np.ndarray:
    """Each frame's factor on the prior variances, RSS(c_start)^2 / sum_i sigma_i^2 over the
    estimated modes, the RSS floored at floor_nm (a noise-level start must not pin the prior at 0)."""
    c = np.asarray(c_start, np.float64)[:, :len(prior_var)]
    rss2 = np.maximum((c * c).sum(axis=1), floor_nm ** 2)
    return rss2 / float(np.sum(prior_var))


def prior_variances(coeffs_path) -> np.ndarray:
    """Per-mode prior variance: mean of c_i^2 over a dataset's coeffs.npy (nm^2)."""
    c = np.load(coeffs_path, mmap_mode="r")
    return np.mean(np.asarray(c, np.float64) ** 2, axis=0)
