"""The slopes linear reconstructor in PyTorch and its modal optical-gain tables.

Slopes exactly as sim_ref/src/slopes.c computes them (docs/optics.md, "Signals"): the four pupil
images' valid pixels I1..I4, n = mean of I1+I2+I3+I4 over the valid pixels (float64),
Sx = (I1 - I2 + I4 - I3)/n, Sy = (I1 - I4 + I2 - I3)/n rounded to float32, minus the reference
slopes; then chat = R[:n_modes] s with the calibration's reconstructor_slopes.npy (here in float64,
rounded once: the simulator's sgemv agrees to float32 rounding).

A PWFS's optical gains fall as the wavefront error grows, so the linear estimate is too small at
high RMS. Two corrections, fitted by least squares of the true coefficients c on the estimates chat:
- per mode: g_i = sum(c_i chat_i) / sum(chat_i^2);
- scheduled: the same in B bins of the estimate's own RSS over the n modes (the only thing a
  controller knows), bin edges e_1..e_{B-1} nm at the quantiles k/B of that RSS on the fitting set;
  frame -> bin b = number of k with rss >= e_k; estimate g[b] * chat.
The scheduled table with B = 1 is the per-mode one.
- with a flux axis: F flux bins of the frame's slopes scale s = RN32(n_valid / sum of the valid
  pixels) = 1 / (mean valid-pixel ADU), the number the slopes preprocessing divides by (the runtime
  has it for free): flux bin f = number of k with s >= fe_k (bin 0 the brightest), edges at the
  quantiles of s on the fitting set; each flux bin then has its own B RSS bins and tables. Why: at a
  faint star the estimate carries photon noise, and the least-squares gain of a noisy mode is smaller
  (a Wiener shrinkage); one table for every magnitude is right at one flux only.
- with a shape axis: within each flux bin, S bins of the share of the estimate's RSS in its
  high-order modes, q = sqrt(hi2 / rss2), hi2 the sum of squares of modes K..n-1 (K = shape_from);
  shape bin j = number of edges q_j with hi2 >= q_j^2 rss2 (the product form the runtime computes,
  so rss2 = 0 falls in the last bin), edges at the quantiles k/S of q over that flux bin's frames;
  each (flux, shape) cell then has its own B RSS bins and tables. Why: two wavefronts of the same RSS
  but different spectra (more or less high-order power) see different pyramid optical gains, so one
  table per RSS is right for one spectrum only.
Optionally the least squares are weighted per frame (w = b^rms, the paper's sample weights' shape):
the RSS bins mix frames of different true RMS, and an unweighted fit in a bin is pulled by its large
aberrations towards gains that amplify the small ones (measured: it then loses to the plain
slopes reconstructor at 50-100 nm).
"""
import os
from dataclasses import dataclass

import numpy as np
import torch

from pwfs_formats.linear_base import edge2_f32


class SlopesLinear:
    """chat = R s(frame) for torch batches of frames (B, H, W) (ADU or any flux unit)."""

    def __init__(self, calib_dir, n_modes, device="cpu"):
        load = lambda name: np.load(os.path.join(os.fspath(calib_dir), name), mmap_mode="r")  # noqa: E731
        valid = np.asarray(load("valid_pixels.npy"), np.int64)                   # (4, n_valid)
        ref = np.asarray(load("reference_slopes.npy"), np.float32)               # (2 n_valid,)
        r = load("reconstructor_slopes.npy")                                     # (n_all, 2 n_valid)
        if r.shape[0] < n_modes or r.shape[1] != 2 * valid.shape[1] or ref.shape != (r.shape[1],):
            raise ValueError(f"{calib_dir}: reconstructor_slopes.npy {r.shape}, reference_slopes.npy "
                             f"{ref.shape} and {valid.shape[1]} valid pixels do not fit {n_modes} modes")
        self.n_valid, self.n_modes = valid.shape[1], n_modes
        self.valid = torch.from_numpy(valid).to(device)
        self.ref = torch.from_numpy(ref.copy()).to(device)
        self.R = torch.from_numpy(np.array(r[:n_modes], np.float64)).to(device)   # (n, 2 n_valid)

    def _slopes_total(self, frames):
        f = frames.reshape(frames.shape[0], -1).double()
        i1, i2, i3, i4 = (f[:, self.valid[k]] for k in range(4))                  # (B, n_valid)
        total = (i1 + i2 + i3 + i4).sum(1, keepdim=True)
        inv_n = torch.where(total > 0, self.n_valid / total, torch.zeros_like(total))
        sx = ((i1 - i2 + i4 - i3) * inv_n).float()
        sy = ((i1 - i4 + i2 - i3) * inv_n).float()
        return torch.cat([sx, sy], 1) - self.ref, total[:, 0]                     # (B, 2 n_valid) float32

    def slopes(self, frames):
        return self._slopes_total(frames)[0]

    def flux_scale(self, total):
        """s = RN32(RN32(n_valid) / RN32(total)) per frame (float32), as the runtime's slopes
        preprocessing computes it for a uint16 frame (docs/arithmetic.md section 5)."""
        return torch.tensor(float(self.n_valid), dtype=torch.float32, device=total.device) / total.float()

    def __call__(self, frames):
        """(B, n_modes) float32 nm."""
        return (self.slopes(frames).double() @ self.R.T).float()

    def with_scale(self, frames):
        """(chat (B, n_modes) float32 nm, s (B,) float32 flux scale): what a GainTable applies to."""
        sl, total = self._slopes_total(frames)
        return (sl.double() @ self.R.T).float(), self.flux_scale(total)


def bin_index(rss, edges):
    """b = number of k with rss >= e_k (torch or NumPy)."""
    if isinstance(rss, torch.Tensor):
        e = torch.as_tensor(edges, dtype=rss.dtype, device=rss.device)
        return (rss[:, None] >= e[None, :]).sum(1)
    return (np.asarray(rss)[:, None] >= np.asarray(edges)[None, :]).sum(1)


@dataclass
class GainTable:
    """Shapes, F flux bins, S shape bins, B RSS bins, n modes (an axis present only with its bins):
    edges [F][S][B-1] float64 nm, gains [F][S][B][n] float32, flux_edges (F-1,) float32, shape_edges
    [F][S-1] float64 (edges of q, in (0, 1))."""
    edges: np.ndarray      # (B-1,) float64 nm, increasing; with a flux axis (F, B-1), one row per flux bin;
                           # with a shape axis one more level, (F, S, B-1) or (S, B-1)
    gains: np.ndarray      # (B, n_modes) float32; with a flux axis (F, B, n_modes); with a shape axis
                           # (F, S, B, n_modes) or (S, B, n_modes)
    flux_edges: np.ndarray = None  # (F-1,) float32 slopes-scale edges, increasing; None: no flux axis
    shape_from: int = None         # K: the first high-order mode of the shape axis; None: no shape axis
    shape_edges: np.ndarray = None  # (S-1,) float64 edges of q, increasing; with a flux axis (F, S-1)

    @property
    def n_flux(self):
        return 1 if self.flux_edges is None else len(self.flux_edges) + 1

    @property
    def n_shape(self):
        return 1 if self.shape_edges is None else np.shape(self.shape_edges)[-1] + 1

    def _shape_bin(self, chat, fb):
        """sb per frame: the number of j with hi2 >= q_j^2 rss2 (float64), q_j the edges of flux bin fb."""
        if self.shape_from is None:
            raise ValueError("this gain table has shape edges but no shape_from")
        q2 = np.asarray(self.shape_edges, np.float64).reshape(self.n_flux, self.n_shape - 1) ** 2
        if isinstance(chat, torch.Tensor):
            c = chat.double()
            hi2, rss2 = c[:, self.shape_from:].pow(2).sum(1), c.pow(2).sum(1)
            e = torch.as_tensor(q2[fb], device=chat.device)
            return (hi2[:, None] >= e * rss2[:, None]).sum(1).cpu().numpy()
        c = np.asarray(chat, np.float64)
        hi2, rss2 = (c[:, self.shape_from:] ** 2).sum(1), (c ** 2).sum(1)
        return (hi2[:, None] >= q2[fb] * rss2[:, None]).sum(1)

    def _tables(self, chat, scale):
        """[(rows, edges, gains)] per (flux, shape) cell for the frames chat of slopes scale `scale`."""
        n, nf, ns = len(chat), self.n_flux, self.n_shape
        edges = np.asarray(self.edges, np.float64)
        edges = edges.reshape(nf * ns, edges.shape[-1])
        g = self.gains.reshape((nf * ns,) + self.gains.shape[-2:])
        if nf == 1 and ns == 1:
            return [(slice(None), edges[0], g[0])]
        fb = np.zeros(n, np.int64)
        if self.flux_edges is not None:
            if scale is None:
                raise ValueError("this gain table has a flux axis: apply it with the frames' slopes scale")
            s = scale.cpu().numpy() if isinstance(scale, torch.Tensor) else np.asarray(scale)
            if s.dtype != np.float32 or s.shape != (n,):
                raise ValueError(f"the slopes scale must be float32 of shape ({n},), not {s.dtype} {s.shape}")
            fb = bin_index(s, self.flux_edges)
        cell = fb * ns + (self._shape_bin(chat, fb) if ns > 1 else 0)
        return [(np.flatnonzero(cell == k), edges[k], g[k]) for k in range(nf * ns)]

    def apply(self, chat, scale=None):
        """g[f(scale)][s(chat)][b(rss(chat))] * chat for a (N, n) torch tensor or NumPy array; scale (N,)
        float32 (SlopesLinear.with_scale) is needed when the table has a flux axis."""
        torch_in = isinstance(chat, torch.Tensor)
        out = chat.clone() if torch_in else np.array(chat, np.float32)
        for rows, edges, g in self._tables(chat, scale):
            if torch_in:
                idx = rows if isinstance(rows, slice) else torch.as_tensor(rows, device=chat.device)
                c = chat[idx]
                rss = c.double().pow(2).sum(1).sqrt()
                out[idx] = c * torch.as_tensor(g, device=chat.device)[bin_index(rss, edges)]
            else:
                c = np.asarray(chat)[rows]
                rss = np.sqrt((c.astype(np.float64) ** 2).sum(1))
                out[rows] = (c * g[bin_index(rss, edges)]).astype(np.float32)
        return out

    def state_dict(self):
        d = {"edges": np.asarray(self.edges, np.float64).tolist(), "gains": self.gains.tolist()}
        if self.flux_edges is not None:
            d["flux_edges"] = [float(e) for e in self.flux_edges]
        if self.shape_edges is not None:
            d["shape_from"] = int(self.shape_from)
            d["shape_edges"] = np.asarray(self.shape_edges, np.float64).tolist()
        return d

    @classmethod
    def from_state(cls, s):
        """The inverse of state_dict; a state without the flux or shape keys (older checkpoints) has no
        such axis."""
        fe, se = s.get("flux_edges"), s.get("shape_edges")
        return cls(np.asarray(s["edges"], np.float64), np.asarray(s["gains"], np.float32),
                   None if fe is None else np.asarray(fe, np.float32),
                   None if se is None else int(s["shape_from"]),
                   None if se is None else np.asarray(se, np.float64))


def _fit_rss(chat, truth, w, n_bins):
    """(edges, gains) of n_bins RSS bins on float64 chat, truth (N, n) with frame weights w (N,)."""
    rss = np.sqrt((chat ** 2).sum(1))
    edges = np.quantile(rss, np.arange(1, n_bins) / n_bins) if n_bins > 1 else np.zeros(0)
    b = bin_index(rss, edges)
    gains = np.ones((n_bins, chat.shape[1]))
    for k in range(n_bins):
        sel = b == k
        ww = w[sel][:, None]
        den = (ww * chat[sel] ** 2).sum(0)
        gains[k] = np.where(den > 0, (ww * truth[sel] * chat[sel]).sum(0) / np.where(den > 0, den, 1), 1.0)
    return edges, gains.astype(np.float32)


def _fit_shape(chat, truth, w, n_bins, n_shape, shape_from):
    """(shape edges (S-1,), edges (S, B-1), gains (S, B, n)) of one flux bin: n_shape bins of q at its
    quantiles, then n_bins RSS bins in each."""
    hi2, rss2 = (chat[:, shape_from:] ** 2).sum(1), (chat ** 2).sum(1)
    # q of rss2 = 0 is 1: the product rule puts such a frame in the last bin
    q = np.sqrt(np.divide(hi2, rss2, out=np.ones_like(rss2), where=rss2 > 0))
    qe = np.quantile(q, np.arange(1, n_shape) / n_shape)
    # the runtime compares against RN32(q^2): those must be strictly ascending, and q in (0, 1)
    e2 = edge2_f32(qe)
    if not (np.all(qe > 0) and np.all(qe < 1) and np.all(np.diff(e2) > 0)):
        raise ValueError(f"the estimates' shapes do not spread over {n_shape} shape bins (edges {qe.tolist()})")
    sb = (hi2[:, None] >= qe[None, :] ** 2 * rss2[:, None]).sum(1)      # as GainTable.apply
    counts = np.bincount(sb, minlength=n_shape)
    if counts.min() < 2 * n_bins:
        raise ValueError(f"fitting {n_bins} RSS bins per shape bin needs {2 * n_bins} frames in each, got "
                         f"{counts.tolist()} (shape edges {qe.tolist()})")
    fits = [_fit_rss(chat[sb == k], truth[sb == k], w[sb == k], n_bins) for k in range(n_shape)]
    return qe, np.stack([f[0] for f in fits]), np.stack([f[1] for f in fits])


def fit_gains(chat, truth, n_bins, scale=None, n_flux=1, weights=None, n_shape=1, shape_from=None):
    """GainTable of n_bins RSS bins (edges at the quantiles of rss(chat)) from estimates chat and
    true coefficients truth, both (N, n); with n_flux > 1, first n_flux bins of the slopes scale
    `scale` ((N,) float32, edges at its quantiles), each with its own RSS bins; with n_shape > 1,
    within each flux bin n_shape bins of q (the share of the RSS in modes shape_from..n-1, edges at
    its quantiles over the flux bin's frames), each with its own RSS bins. weights (N,): per-frame
    weights of the least squares (None: equal)."""
    if n_bins < 1 or n_flux < 1 or n_shape < 1:
        raise ValueError(f"gain bins, flux bins and shape bins must be >= 1, not {n_bins}, {n_flux} and {n_shape}")
    chat, truth = np.asarray(chat, np.float64), np.asarray(truth, np.float64)
    cells = n_bins * n_flux * n_shape
    if chat.shape != truth.shape or chat.ndim != 2 or len(chat) < 2 * cells:
        raise ValueError(f"fitting {n_flux} x {n_shape} x {n_bins} gain bins needs at least {2 * cells} frames "
                         f"of matching shape, got {chat.shape} and {truth.shape}")
    if n_shape > 1 and not (isinstance(shape_from, (int, np.integer)) and 1 <= shape_from < chat.shape[1]):
        raise ValueError(f"a shape axis needs shape_from in [1, {chat.shape[1] - 1}], not {shape_from!r}")
    w = np.ones(len(chat)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(chat),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"gain fit weights must be finite, >= 0 and one per frame ({len(chat)}), not {w.shape}")

    def fit(rows):
        if n_shape == 1:
            return _fit_rss(chat[rows], truth[rows], w[rows], n_bins)
        return _fit_shape(chat[rows], truth[rows], w[rows], n_bins, n_shape, int(shape_from))

    def table(fits, fe):
        if n_shape == 1:
            return GainTable(fits[0], fits[1], fe)
        return GainTable(fits[1], fits[2], fe, int(shape_from), fits[0])

    if n_flux == 1:
        return table(fit(slice(None)), None)
    s = np.asarray(scale)
    if s.dtype != np.float32 or s.shape != (len(chat),):
        raise ValueError(f"a flux axis needs the frames' slopes scale, float32 ({len(chat)},)")
    # float32 edges (what the runtime compares), strictly ascending: else the bins cannot be told apart
    fe = np.quantile(s.astype(np.float64), np.arange(1, n_flux) / n_flux).astype(np.float32)
    if not np.all(np.diff(fe) > 0):
        raise ValueError(f"the frames' fluxes do not spread over {n_flux} flux bins (edges {fe.tolist()})")
    fb = bin_index(s, fe)
    counts = np.bincount(fb, minlength=n_flux)
    if counts.min() < 2 * n_bins * n_shape:
        raise ValueError(f"the frames' fluxes do not spread over {n_flux} flux bins (frames per bin "
                         f"{counts.tolist()}, edges {fe.tolist()})")
    fits = [fit(fb == k) for k in range(n_flux)]
    return table([np.stack([f[i] for f in fits]) for i in range(len(fits[0]))], fe)
