"""Differentiable PyTorch model of the simulated PWFS optics (sim_ref/src/pyramid.c, docs/optics.md).

Everything is read from a calibration directory: the parameters of its metadata.json (the same
derivations as sim_ref/src/params.c: sub-band centres, modulation radius and point count per
sub-band, field-stop radius, pyramid shift, rebinning geometry), the pupil (pupil.npy) and the KL
modes (kl_modes.npy). No optical constant is restated here.

Per sub-band k (photon weight 1/n_lambda) the pupil field P exp(i 2 pi opd / lambda_k), centred on
the N x N grid with the half-pixel ramp, is Fourier transformed once; each modulation point j
multiplies it by the shifted pyramid mask M(u + m_j) and the field stop S(|u + m_j| <= r_k), is
transformed back, and adds (w_k / n_k) |G|^2 / (N^4 n_pup) to the output plane; the detector frame
is the flux-conserving rebinning R I R^T. The result is the noiseless frame as fractions of the
entering photons, as `pwfs-sim frame --noiseless` writes it.

`PyramidOptics(calib_dir, n_modes, dtype=torch.float64 | torch.float32, device=...)`:
`frame_from_opd(opd [B, P, P] nm)` and `frame_from_coeffs(c [B, n_modes] nm)` give [B, H, W]
frames, differentiable in their input.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

# Integer-valued parameters of sim_ref/src/params.c's table.
_INT_PARAMS = {"pupil_px", "screen_oversize", "n_modes", "dm_act_across", "kl_oversample",
               "n_lambda", "fft_px", "detector_px", "pupil_det_px", "pupil_offset_det_px"}


def read_metadata(path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "metadata.json"
    return json.loads(path.read_text())


def params_of(meta: dict) -> dict:
    """The parameter block of a calibration's or dataset's metadata.json, typed."""
    if "params" not in meta or not isinstance(meta["params"], dict):
        raise ValueError("metadata.json has no params block")
    return {k: (int(v) if k in _INT_PARAMS else float(v)) for k, v in meta["params"].items()}


# ---- what sim_ref/src/params.c derives --------------------------------------------------------
def sub_band_nm(p: dict, k: int) -> float:
    """Centre of sub-band k (pwfs_params_lambda_nm)."""
    if p["n_lambda"] <= 1:
        return p["lambda0_nm"]
    sub = p["bandwidth_nm"] / p["n_lambda"]
    return p["lambda0_nm"] - 0.5 * p["bandwidth_nm"] + (k + 0.5) * sub


def n_points(p: dict, lam_nm: float, mod_radius_ld: float | None = None) -> int:
    """Modulation points at lam_nm: a multiple of 4, >= one per lambda/D of circumference."""
    r_ld = (p["mod_radius_ld"] if mod_radius_ld is None else mod_radius_ld) * p["lambda0_nm"] / lam_nm
    if r_ld <= 0:
        return 1
    return max(4, 4 * int(math.ceil(2 * math.pi * r_ld / 4.0 - 1e-9)))


def collecting_area_m2(p: dict) -> float:
    return 0.25 * math.pi * (p["diameter_m"] ** 2 - p["obstruction_m"] ** 2)


def photons(p: dict, magnitude: float) -> float:
    """Photons entering the pupil per frame (pwfs_params_photons)."""
    return (p["zero_point_ph_s_m2_nm"] * 10.0 ** (-0.4 * magnitude) * p["bandwidth_nm"]
            * collecting_area_m2(p) * p["throughput"] * p["frame_time_s"])


def focal_u(N: int) -> np.ndarray:
    """Focal coordinate u = kappa + 1/2 (focal px) of each FFT bin."""
    k = np.arange(N)
    return np.where(k < N // 2, k, k - N) + 0.5


def rebin_matrix(p: dict) -> np.ndarray:
    """[detector_px, fft_px]: overlap of detector pixel c, [X0 + c q, X0 + (c+1) q), with output
    sample X, [X, X + 1)."""
    N, d = p["fft_px"], p["detector_px"]
    q = p["pupil_px"] / p["pupil_det_px"]
    x0 = 0.5 * N - 0.5 * d * q
    lo = x0 + np.arange(d)[:, None] * q
    xs = np.arange(N)[None, :]
    return np.clip(np.minimum(lo + q, xs + 1) - np.maximum(lo, xs), 0.0, None)


class PyramidOptics(torch.nn.Module):
    """The modulated polychromatic pyramid of one calibration, as a differentiable map."""

    def __init__(self, calib_dir, n_modes: int | None = None, dtype=torch.float64, device="cpu",
                 monochromatic: bool = False, mod_radius_ld: float | None = None):
        super().__init__()
        calib_dir = Path(calib_dir)
        self.meta = read_metadata(calib_dir)
        p = self.params = params_of(self.meta)
        self.dtype = dtype
        self.cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        N, P = p["fft_px"], p["pupil_px"]
        self.N, self.P, self.det = N, P, p["detector_px"]
        self.o = (N - P) // 2
        pupil = np.load(calib_dir / "pupil.npy").astype(bool)
        if pupil.shape != (P, P):
            raise ValueError(f"{calib_dir}/pupil.npy has shape {pupil.shape}, expected {(P, P)}")
        self.n_pup = int(pupil.sum())
        idx = np.flatnonzero(pupil.ravel())
        self.register_buffer("pupil_idx", torch.as_tensor(idx, device=device))
        # Flat indices of the pupil samples on the N x N grid and their centring ramp.
        X = idx % P + self.o
        Y = idx // P + self.o
        self.register_buffer("grid_idx", torch.as_tensor(Y * N + X, device=device))
        ramp = np.exp(-1j * math.pi * (X + Y) / N)
        self.register_buffer("ramp", torch.as_tensor(ramp, dtype=self.cdtype, device=device))

        # Sub-bands, modulation points, pyramid masks and field stops (pyramid.c's set-up).
        n_lam = 1 if monochromatic else p["n_lambda"]
        mod_r = p["mod_radius_ld"] if mod_radius_ld is None else mod_radius_ld
        px_per_ld = N / P
        s = p["pupil_offset_det_px"] * P / p["pupil_det_px"]
        u = focal_u(N)
        self.lambdas, self.n_pts, self.weights = [], [], []
        masks = []
        for k in range(n_lam):
            lam = p["lambda0_nm"] if monochromatic else sub_band_nm(p, k)
            n_k = n_points(p, lam, mod_r)
            rho = mod_r * p["lambda0_nm"] / lam * px_per_ld
            stop_r = 0.5 * p["field_stop_ld"] * p["lambda0_nm"] / lam * px_per_ld
            t = 2 * math.pi * np.arange(n_k) / n_k
            mx, my = rho * np.cos(t), rho * np.sin(t)
            if mod_r <= 0:
                mx, my = np.zeros(1), np.zeros(1)
            ux = u[None, None, :] + mx[:, None, None]
            uy = u[None, :, None] + my[:, None, None]
            m = np.exp(-2j * math.pi * s * (np.abs(ux) + np.abs(uy)) / N)
            if p["field_stop_ld"] > 0:
                m = m * (ux * ux + uy * uy <= stop_r * stop_r)
            masks.append(torch.as_tensor(m, dtype=self.cdtype, device=device))
            self.lambdas.append(lam)
            self.n_pts.append(n_k)
            self.weights.append(1.0 / n_lam / n_k / (float(N) ** 4 * self.n_pup))
        self.masks = masks  # per sub-band [n_k, N, N]
        R = rebin_matrix(p)
        self.register_buffer("R", torch.as_tensor(R, dtype=dtype, device=device))

        self.modes = None
        if n_modes:
            km = np.load(calib_dir / "kl_modes.npy", mmap_mode="r")
            if km.shape[0] < n_modes or km.shape[1:] != (P, P):
                raise ValueError(f"{calib_dir}/kl_modes.npy has shape {km.shape}: fewer than "
                                 f"{n_modes} modes or not {P} x {P}")
            mm = np.asarray(km[:n_modes]).reshape(n_modes, P * P)[:, idx]
            self.modes = torch.as_tensor(mm, dtype=dtype, device=device)  # [n_modes, n_pup]
        self.n_modes = n_modes or 0

    def to_device(self, device):
        self.to(device)
        self.masks = [m.to(device) for m in self.masks]
        if self.modes is not None:
            self.modes = self.modes.to(device)
        return self

    def pupil_field(self, opd: torch.Tensor, lam: float) -> torch.Tensor:
        """[B, N, N] complex: P exp(i 2 pi opd / lam) times the centring ramp, on the FFT grid."""
        B, N = opd.shape[0], self.N
        ph = opd * (2 * math.pi / lam)
        e_p = torch.polar(torch.ones_like(ph), ph) * self.ramp
        e = torch.zeros(B, N * N, dtype=self.cdtype, device=opd.device)
        return e.index_copy(1, self.grid_idx, e_p).reshape(B, N, N)

    def frame_from_pupil_opd(self, opd: torch.Tensor, autograd: bool = False) -> torch.Tensor:
        """opd [B, n_pup] nm on the pupil samples -> [B, H, W] noiseless frames.

        The gradient is the hand-written adjoint (_PyramidAdjoint: the same transforms in reverse,
        about 3x cheaper than autograd's); autograd=True differentiates the plain graph instead."""
        if autograd or not opd.requires_grad:
            return self._frame_graph(opd)
        return _PyramidAdjoint.apply(opd, self)

    def _frame_graph(self, opd: torch.Tensor) -> torch.Tensor:
        out = None
        for lam, w, masks in zip(self.lambdas, self.weights, self.masks):
            f = torch.fft.fft2(self.pupil_field(opd, lam))
            # all modulation points of the sub-band in one batched transform; unnormalised
            # backward DFT = N^2 ifft
            g = torch.fft.ifft2(f[:, None] * masks[None], norm="forward")
            inten = (g.real ** 2 + g.imag ** 2).sum(dim=1) * w
            out = inten if out is None else out + inten
        return self.R @ out @ self.R.T

    def frame_from_opd(self, opd: torch.Tensor) -> torch.Tensor:
        """opd [B, P, P] (or [P, P]) nm -> [B, H, W] (or [H, W])."""
        single = opd.ndim == 2
        o = opd.reshape(-1, self.P * self.P)[:, self.pupil_idx].to(self.dtype)
        f = self.frame_from_pupil_opd(o)
        return f[0] if single else f

    def opd_from_coeffs(self, c: torch.Tensor) -> torch.Tensor:
        return c.to(self.dtype) @ self.modes

    def frame_from_coeffs(self, c: torch.Tensor) -> torch.Tensor:
        """KL coefficients [B, n_modes] nm (mean_pupil(m_i opd)) -> [B, H, W]."""
        return self.frame_from_pupil_opd(self.opd_from_coeffs(c))


class _PyramidAdjoint(torch.autograd.Function):
    """Frame of a pupil OPD with its adjoint written out. With Gamma = R^T (dL/dframe) R on the
    output plane, G_j = IDFT(F A_j), A_j the masked stop of point j:
    Phi = sum_j w conj(A_j) DFT(Gamma G_j), Psi = IDFT(Phi) (unnormalised transforms),
    dL/dphase = 2 Re(i E conj(Psi)), dphase/dopd = 2 pi / lambda."""

    @staticmethod
    def forward(ctx, opd, model):
        out, saved = None, []
        with torch.no_grad():
            for lam, w, masks in zip(model.lambdas, model.weights, model.masks):
                e = model.pupil_field(opd, lam)
                g = torch.fft.ifft2(torch.fft.fft2(e)[:, None] * masks[None], norm="forward")
                inten = (g.real ** 2 + g.imag ** 2).sum(dim=1) * w
                out = inten if out is None else out + inten
                saved.append((e, g))
            frame = model.R @ out @ model.R.T
        ctx.model, ctx.saved = model, saved
        return frame

    @staticmethod
    def backward(ctx, grad_frame):
        model = ctx.model
        gam = model.R.T @ grad_frame.to(model.dtype) @ model.R  # [B, N, N]
        grad = None
        for (lam, w, masks), (e, g) in zip(zip(model.lambdas, model.weights, model.masks),
                                           ctx.saved):
            h = torch.fft.fft2(g * gam[:, None], norm="backward")
            phi = (masks.conj()[None] * h).sum(dim=1) * w
            psi = torch.fft.ifft2(phi, norm="forward")
            # dL/dphase = 2 Re(i E conj(Psi)) = -2 Im(E conj(Psi)), on the pupil samples
            B = e.shape[0]
            ep = e.reshape(B, -1)[:, model.grid_idx]
            pp = psi.reshape(B, -1)[:, model.grid_idx]
            dphi = -2.0 * (ep * pp.conj()).imag * (2 * math.pi / lam)
            grad = dphi if grad is None else grad + dphi
        ctx.saved = None
        return grad, None
