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
"""
import os
from dataclasses import dataclass

import numpy as np
import torch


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

    def slopes(self, frames):
        f = frames.reshape(frames.shape[0], -1).double()
        i1, i2, i3, i4 = (f[:, self.valid[k]] for k in range(4))                  # (B, n_valid)
        total = (i1 + i2 + i3 + i4).sum(1, keepdim=True)
        inv_n = torch.where(total > 0, self.n_valid / total, torch.zeros_like(total))
        sx = ((i1 - i2 + i4 - i3) * inv_n).float()
        sy = ((i1 - i4 + i2 - i3) * inv_n).float()
        return torch.cat([sx, sy], 1) - self.ref                                  # (B, 2 n_valid) float32

    def __call__(self, frames):
        """(B, n_modes) float32 nm."""
        return (self.slopes(frames).double() @ self.R.T).float()


def bin_index(rss, edges):
    """b = number of k with rss >= e_k (torch or NumPy)."""
    if isinstance(rss, torch.Tensor):
        e = torch.as_tensor(edges, dtype=rss.dtype, device=rss.device)
        return (rss[:, None] >= e[None, :]).sum(1)
    return (np.asarray(rss)[:, None] >= np.asarray(edges)[None, :]).sum(1)


@dataclass
class GainTable:
    edges: np.ndarray      # (B-1,) float64 nm, increasing
    gains: np.ndarray      # (B, n_modes) float32

    def apply(self, chat):
        """g[b(rss(chat))] * chat for a (N, n) torch tensor or NumPy array."""
        if isinstance(chat, torch.Tensor):
            rss = chat.double().pow(2).sum(1).sqrt()
            g = torch.as_tensor(self.gains, device=chat.device)[bin_index(rss, self.edges)]
            return chat * g
        chat = np.asarray(chat)
        rss = np.sqrt((chat.astype(np.float64) ** 2).sum(1))
        return (chat * self.gains[bin_index(rss, self.edges)]).astype(np.float32)

    def state_dict(self):
        return {"edges": [float(e) for e in self.edges], "gains": self.gains.tolist()}

    @classmethod
    def from_state(cls, s):
        return cls(np.asarray(s["edges"], np.float64), np.asarray(s["gains"], np.float32))


def fit_gains(chat, truth, n_bins):
    """GainTable of n_bins RSS bins (edges at the quantiles of rss(chat)) from estimates chat and
    true coefficients truth, both (N, n)."""
    if n_bins < 1:
        raise ValueError(f"gain bins must be >= 1, not {n_bins}")
    chat, truth = np.asarray(chat, np.float64), np.asarray(truth, np.float64)
    if chat.shape != truth.shape or len(chat) < 2 * n_bins:
        raise ValueError(f"fitting {n_bins} gain bins needs at least {2 * n_bins} frames of matching "
                         f"shape, got {chat.shape} and {truth.shape}")
    rss = np.sqrt((chat ** 2).sum(1))
    edges = np.quantile(rss, np.arange(1, n_bins) / n_bins) if n_bins > 1 else np.zeros(0)
    b = bin_index(rss, edges)
    gains = np.ones((n_bins, chat.shape[1]))
    for k in range(n_bins):
        sel = b == k
        den = (chat[sel] ** 2).sum(0)
        gains[k] = np.where(den > 0, (truth[sel] * chat[sel]).sum(0) / np.where(den > 0, den, 1), 1.0)
    return GainTable(edges, gains.astype(np.float32))
