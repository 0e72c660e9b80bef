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
variance depending on the model (not on the data). With likelihood="emccd" (the CLI's
`--likelihood emccd`) every pixel observed at <= 100 ADU takes the exact law of the chain instead,
-log sum_{n <= 40} Poisson(n; lam) P(y | n) (DetectorModel.emccd_table): the Gaussian charges a lone
photon in a dark pixel ~90 nats where its true surprise is ~9, and a model with freedom enough
(the field model) scatters light into the dark pixels to explain such photons. With `prior`,
1/2 sum_i c_i^2 / sigma_i^2 is added (MAP; sigma_i^2 = mean of c_i^2 over a dataset's coeffs.npy).
Optionally each frame's sigma_i^2 is scaled by a factor of its own (`prior_scale`, the CLI's
`--prior-rms start`): the training maps are one PSD shape times an RMS drawn uniformly in 0-200 nm,
so given the RMS the coefficients have variances sigma_i^2 RMS^2 / E[RMS^2]; a 10 nm frame under the
whole mixture's prior is nearly unregularised. The factor is an estimate from the frame itself
(empirical Bayes): RSS(start)^2 / sum_i sigma_i^2, floored.
With `map_prior` (pwfs_bound/phase_prior.py, the CLI's `--model field`) the prior is instead the
maps' own Gaussian on the pupil grid at a scale r per frame, and the unknowns are the coefficients
and a latent for the rest of the map (the DM fitting error included); its part of the gradient is
preconditioned by a diagonal in Fourier space (_latent_fisher).

Optimiser. A batched L-BFGS (memory 10) written here rather than torch.optim.LBFGS, so that every
frame has its own curvature history, line search, stopping test and iteration count while the
optics is evaluated for all unfinished frames at once. It runs in whitened coordinates
z = L^T (c - c0), L L^T = J^T W J (+ prior precision), J = N_ph g sum(I0) D the linear Jacobian
from the calibration's interaction_frame.npy and W = 1/var of the flat-wavefront frame: near the
linear regime the Hessian in z is ~ the identity, so the first step is a Gauss-Newton step and the
gradient norm in z is the distance to the optimum in units of the linear Cramer-Rao errors.
Line search: backtracking from t = 1 (at most 12 times, each to the minimum of the parabola through
f(z), its slope and the rejected f(z + t d), kept in [0.1 t, 0.5 t]) to the Armijo condition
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
LIKELIHOOD_EMCCD = ("pixels observed at <= 100 ADU: the exact distribution of detector.c's chain, "
                    "-log sum_n Poisson(n; lam) P(y | n), P(y | n) of Gamma(n, g) + Normal(0, "
                    "read_noise_e/e_per_adu) rounded and clipped at 0, n <= 40; brighter pixels: "
                    + LIKELIHOOD)


@dataclass
class DetectorModel:
    n_photons: float
    gain_adu: float     # ADU per input electron: em_gain / e_per_adu
    dark_e: float
    var0: float         # read-noise and rounding variance, ADU^2
    read_adu: float = 1.0   # read noise, ADU
    # "gaussian": every pixel by the Gaussian approximation; "emccd": pixels observed at or below
    # dim_adu by the exact distribution of the chain (emccd_table), the others by the Gaussian
    likelihood: str = "gaussian"
    dim_adu: int = 100
    n_max: int = 40
    _table: torch.Tensor | None = field(default=None, repr=False)

    @classmethod
    def from_params(cls, p: dict, magnitude: float) -> "DetectorModel":
        return cls(photons(p, magnitude), p["em_gain"] / p["e_per_adu"], p["dark_e"],
                   (p["read_noise_e"] / p["e_per_adu"]) ** 2 + 1.0 / 12.0,
                   p["read_noise_e"] / p["e_per_adu"])

    def emccd_table(self) -> torch.Tensor:
        """log P(y | n) [n_max + 1, dim_adu + 1] float64: the probability that n input electrons
        give y ADU, y = max(floor(x + 1/2), 0), x = Gamma(n, gain_adu) + Normal(0, read_adu)
        (sim_ref/src/detector.c; Gamma(0) = 0). n = 0 in closed form; n >= 1 exact up to the
        read-noise integral, a trapezoid rule over +-8 sigma (4001 points) of the Gamma CDF
        differences over each ADU bin (a continuous integrand)."""
        if self._table is None:
            z = torch.linspace(-8.0, 8.0, 4001, dtype=torch.float64)
            wz = torch.exp(-0.5 * z * z)
            wz[0] *= 0.5
            wz[-1] *= 0.5
            wz = wz / wz.sum()
            y = torch.arange(self.dim_adu + 1, dtype=torch.float64)
            hi = (y + 0.5)[:, None] - self.read_adu * z[None, :]          # [Y, Z] bin edges in x
            lo = (y - 0.5)[:, None] - self.read_adu * z[None, :]
            # n = 0: the read noise alone, Phi((y + 1/2) / s) - Phi((y - 1/2) / s), in closed form
            Phi = lambda x: 0.5 * torch.erfc(-x / (self.read_adu * math.sqrt(2.0)))
            p0 = Phi(y + 0.5) - Phi(y - 0.5)
            p0[0] = Phi(torch.tensor(0.5, dtype=torch.float64))    # y = 0 takes everything below
            rows = [p0]
            for n in range(1, self.n_max + 1):
                F = lambda x, n=n: torch.special.gammainc(
                    torch.tensor(float(n), dtype=torch.float64),
                    torch.clamp(x, min=0.0) / self.gain_adu)
                cdf_hi, cdf_lo = F(hi), F(lo)
                cdf_lo[0] = 0.0                                    # y = 0 takes everything below
                rows.append(((cdf_hi - cdf_lo) * wz[None, :]).sum(dim=1))
            self._table = torch.log(torch.clamp(torch.stack(rows), min=1e-300))
        return self._table

    def mean_var(self, frame: torch.Tensor):
        lam = self.n_photons * frame + self.dark_e
        return lam * self.gain_adu, 2.0 * lam * self.gain_adu ** 2 + self.var0

    def nll(self, frame: torch.Tensor, y: torch.Tensor, mask=None) -> torch.Tensor:
        """[B] negative log-likelihood (constants dropped) of observed ADU y [B, H, W], over the
        pixels of mask [H * W] (bool) when given, else over all."""
        mu, var = self.mean_var(frame.double())
        t = 0.5 * (((y - mu) ** 2) / var + torch.log(var)).flatten(1)
        if self.likelihood == "emccd":
            # -log sum_n Poisson(n; lam) P(y | n) where y <= dim_adu (a pixel's form is fixed by
            # its observation, so the objective stays one likelihood per frame)
            tab = self.emccd_table().to(y.device)
            yf = y.flatten(1)
            dim = yf <= self.dim_adu
            lam = (self.n_photons * frame.double() + self.dark_e).flatten(1)
            n = torch.arange(self.n_max + 1, dtype=torch.float64, device=y.device)
            yi = torch.clamp(yf, max=self.dim_adu).long()
            logp = tab.T[yi]                                            # [B, pixels, n]
            lp = (n * torch.log(lam)[..., None] - lam[..., None] - torch.lgamma(n + 1) + logp)
            exact = -torch.logsumexp(lp, dim=-1)
            t = torch.where(dim, exact, t)
        elif self.likelihood != "gaussian":
            raise ValueError(f"likelihood {self.likelihood!r}: gaussian or emccd")
        if mask is not None:
            t = t[:, mask]
        return t.sum(dim=1)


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
                 pixels: str = "all", map_prior=None, keep_trace: bool = False):
        self.optics = PyramidOptics(calib_dir, n_modes=n_modes, dtype=dtype, device=device)
        self.det = detector
        self.n = n_modes
        self.device = device
        self.max_iter, self.gtol, self.ftol, self.memory = max_iter, gtol, ftol, memory
        self.prior_prec = None
        # map_prior (phase_prior.MapPrior): the maps' Gaussian on the pupil grid; the unknowns are
        # the n coefficients and the latent v of the rest, x = [z (n), v (2 M^2)] per frame.
        self.map_prior = map_prior
        # keep_trace: after estimate(), self.trace[b] lists (iteration, loss, c) of frame b's
        # accepted iterates (the convergence study)
        self.keep_trace, self.trace = keep_trace, None
        if map_prior is not None and (prior_var is not None or map_prior.n != n_modes):
            raise ValueError("map_prior replaces prior_var and must have n_modes modes")
        self.dim = n_modes + (map_prior.dim if map_prior is not None else 0)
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
        self.H_data = H0  # J^T W J: the map prior's whitening adds Sigma^-1 / r^2 per frame
        if self.prior_prec is not None:
            H0 = H0 + torch.diag(self.prior_prec)
        H0 = H0 + 1e-9 * torch.trace(H0) / n_modes * torch.eye(n_modes, dtype=H0.dtype,
                                                               device=device)
        self.L = torch.linalg.cholesky(H0)  # H0 = L L^T
        if map_prior is not None:
            self.latent_fisher = self._latent_fisher(var0, I0, detector)

    def _latent_fisher(self, var0, I0, detector, n_freq: int = 24, eps_nm: float = 2.0):
        """[M, M]: the data term's curvature along each latent component of the map prior at a
        1 nm map scale, at the flat wavefront, in the diagonal Fourier approximation:
        A_k^2 / sigma_eff^2 * s(|k|), s the Fisher information of a unit-amplitude cosine of
        frequency k on the pupil, (N_ph g)^2 sum_pixels (d frame / d amplitude)^2 / var,
        measured by central differences on cosines at n_freq radial frequencies (two orientations
        and random phases each) and interpolated in log-log. It preconditions the latent part:
        with v = u / sqrt(1 + r^2 F) the Hessian in u is ~ the identity."""
        mp = self.map_prior
        P, M = mp.P, mp.M
        gen = np.random.default_rng(0)
        k_max = M / math.sqrt(2.0)
        ks = np.geomspace(1.0, k_max, n_freq)
        yy, xx = np.divmod(np.asarray(mp.pupil_idx.cpu()), P)
        probes, kk = [], []
        for k in ks:
            for _ in range(2):
                th, ph = gen.uniform(0, 2 * np.pi, 2)
                cos = np.cos(2 * np.pi * k * (np.cos(th) * xx + np.sin(th) * yy) / M + ph)
                probes.append(cos - cos.mean())
                kk.append(k)
        pr = torch.as_tensor(np.array(probes), dtype=self.optics.dtype, device=self.device)
        w = (1.0 / var0).to(self.device)
        if self.mask is not None:
            w = w * self.mask
        scale = detector.n_photons * detector.gain_adu
        s = []
        with torch.no_grad():
            for b in range(0, len(pr), 8):
                x = pr[b:b + 8] * eps_nm
                d = (self.optics.frame_from_pupil_opd(x) - self.optics.frame_from_pupil_opd(-x))
                d = d.double().flatten(1) * (scale / (2 * eps_nm))
                # per unit amplitude: the probe's own mean square over the pupil is ~1/2
                amp2 = (pr[b:b + 8].double() ** 2).mean(dim=1) * 2.0
                s.append((d * d * w).sum(dim=1) / amp2)
        s = torch.cat(s).cpu().numpy()
        ls = np.log(np.maximum(s.reshape(n_freq, 2).mean(axis=1), 1e-300))
        f = np.where(np.arange(M) < M // 2, np.arange(M), np.arange(M) - M).astype(np.float64)
        kabs = np.sqrt(f[None, :] ** 2 + f[:, None] ** 2)
        s_k = np.exp(np.interp(np.log(np.maximum(kabs, 1.0)), np.log(ks), ls))
        A2 = (mp.A.cpu().numpy() / mp.sigma_eff) ** 2
        self.latent_sensitivity = (ks, np.exp(ls))  # kept for inspection
        return torch.as_tensor(A2 * s_k, dtype=torch.float64, device=self.device)

    # Per-frame quantities of a batch: y (frames), c0 (start), prec (prior precisions or None),
    # L (per-frame whitening factor or None: self.L), r (map RMS scale, map prior only).
    @staticmethod
    def _take(ctx: dict, idx) -> dict:
        return {k: (None if v is None else v[idx]) for k, v in ctx.items()}

    def _c_of_z(self, z, ctx):
        """c = c0 + L^{-T} z over the first n entries of z."""
        zc = z[:, :self.n]
        if ctx.get("L") is None:
            return ctx["c0"] + torch.linalg.solve_triangular(self.L.T, zc.T, upper=True).T
        Lt = ctx["L"].transpose(1, 2)
        return ctx["c0"] + torch.linalg.solve_triangular(Lt, zc[:, :, None], upper=True)[:, :, 0]

    def _objective(self, z, ctx):
        c = self._c_of_z(z, ctx)
        if self.map_prior is not None:
            mp = self.map_prior
            v = z[:, self.n:].reshape(-1, 2, mp.M, mp.M) * ctx["pv"][:, None]
            opd, prior = mp.opd_and_prior(c, v, ctx["r"])
            return self.det.nll(self.optics.frame_from_pupil_opd(opd.to(self.optics.dtype)),
                                ctx["y"], self.mask) + prior
        f = self.det.nll(self.optics.frame_from_coeffs(c), ctx["y"], self.mask)
        if ctx.get("prec") is not None:
            f = f + 0.5 * (c * c * ctx["prec"]).sum(dim=1)
        elif self.prior_prec is not None:
            f = f + 0.5 * (c * c * self.prior_prec).sum(dim=1)
        return f

    def _loss_grad(self, z, ctx):
        """[B] loss and [B, dim] gradient in z at z [B, dim] for the frames of ctx."""
        z = z.detach().requires_grad_()
        f = self._objective(z, ctx)
        g, = torch.autograd.grad(f.sum(), z)
        return f.detach(), g.detach()

    def loss(self, c: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """KL model: the objective at coefficients c [B, n] for frames y (no map prior)."""
        with torch.no_grad():
            c = c.to(self.device, torch.float64)
            f = self.det.nll(self.optics.frame_from_coeffs(c), y.to(self.device, torch.float64),
                              self.mask)
            if self.prior_prec is not None:
                f = f + 0.5 * (c * c * self.prior_prec).sum(dim=1)
        return f

    def estimate(self, frames_adu: np.ndarray, c_start: np.ndarray, prior_scale=None,
                 scale_nm=None):
        """frames_adu [B, H, W] uint16, c_start [B, >= n] nm -> (c [B, n] float64 nm, [FrameResult]).
        prior_scale [B]: each frame's factor on the prior variances (MAP only; None: 1). The
        whitening keeps the common prior: it only preconditions, the objective is each frame's.
        scale_nm [B]: with the map prior, each frame's map RMS scale r (required there); the
        whitening is then each frame's, J^T W J + Sigma^-1 / r^2."""
        t_start = time.perf_counter()
        y = torch.as_tensor(np.asarray(frames_adu, np.float64), device=self.device)
        c0 = torch.as_tensor(np.asarray(c_start, np.float64)[:, :self.n], device=self.device)
        B, n = c0.shape
        ctx = {"y": y, "c0": c0, "prec": None, "L": None, "r": None, "pv": None}
        if prior_scale is not None:
            if self.prior_prec is None:
                raise ValueError("prior_scale needs a prior")
            sc = torch.as_tensor(np.asarray(prior_scale, np.float64), device=self.device)
            ctx["prec"] = self.prior_prec[None, :] / sc[:, None]
        if self.map_prior is not None:
            if scale_nm is None:
                raise ValueError("the map prior needs each frame's scale_nm")
            r = torch.as_tensor(np.asarray(scale_nm, np.float64), device=self.device)
            if not bool(torch.all(r > 0)):
                raise ValueError("scale_nm must be positive")
            ctx["r"] = r
            ctx["pv"] = 1.0 / torch.sqrt(1.0 + (r * r)[:, None, None] * self.latent_fisher[None])
            H = self.H_data[None] + self.map_prior.Sigma_inv[None] / (r * r)[:, None, None]
            ctx["L"] = torch.linalg.cholesky(H)
        n = self.dim
        res = [FrameResult() for _ in range(B)]
        z = torch.zeros(B, n, dtype=torch.float64, device=self.device)
        if self.keep_trace:
            self.trace = [[(0, float("nan"), c0[b].cpu().numpy())] for b in range(B)]
        f, g = self._loss_grad(z, ctx)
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
                if float(r @ g[b]) > 0:  # -r is a descent direction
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
                ft, gt = self._loss_grad(zt, self._take(ctx, idx))
                still = []
                for j, k in enumerate(pending):
                    b = active[k]
                    res[b].evaluations += 1
                    if torch.isfinite(ft[j]) and ft[j] <= f[b] + 1e-4 * t[k] * slope[k]:
                        accepted[k] = (zt[j], ft[j], gt[j])
                    else:
                        still.append(k)
                        # safeguarded quadratic backtracking: the minimum of the parabola through
                        # f(0), f'(0) and f(t), kept in [0.1 t, 0.5 t]
                        tk, fk = float(t[k]), float(ft[j])
                        curv = fk - float(f[b]) - float(slope[k]) * tk
                        t_q = -float(slope[k]) * tk * tk / (2 * curv) if (
                            math.isfinite(fk) and curv > 0) else 0.5 * tk
                        t[k] = min(max(t_q, 0.1 * tk), 0.5 * tk)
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
                if self.keep_trace:
                    cb = self._c_of_z(zn[None], self._take(ctx, [b]))[0]
                    self.trace[b].append((res[b].iterations, float(fn), cb.cpu().numpy()))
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
        c = self._c_of_z(z, ctx).detach()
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


def mixture_rms_nm(rms_min_nm: float, rms_max_nm: float) -> float:
    """sqrt(E[RMS^2]) of an RMS drawn uniformly in [rms_min_nm, rms_max_nm] (pwfs-sim dataset)."""
    a, b = rms_min_nm, rms_max_nm
    return math.sqrt((a * a + a * b + b * b) / 3.0)


def prior_variances(coeffs_path) -> np.ndarray:
    """Per-mode prior variance: mean of c_i^2 over a dataset's coeffs.npy (nm^2)."""
    c = np.load(coeffs_path, mmap_mode="r")
    return np.mean(np.asarray(c, np.float64) ** 2, axis=0)
