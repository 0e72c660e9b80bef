"""Datasets written by `pwfs-sim dataset`, their calibration, and the network input.

The directories are read by pwfs_formats (docs/dataset-format.md, docs/calibration-format.md),
whose readers this module re-exports under the trainer's names; here: several datasets read as one
(Concat), the preprocessing and the batches.

Everything is memory-mapped: the paper's training set (17,100 x 140 x 140 uint16) is 670 MB and is
read one batch at a time.
"""
import hashlib
import math

import numpy as np

from pwfs_formats import (DATASET_ONLY_PARAMS, Calibration, CalibrationMismatch, Dataset,  # noqa: F401
                          check_calibration, open_calibration, open_dataset, sha256_file)
from pwfs_formats.quadrant import layout_shape, to_layout  # noqa: F401
from pwfs_formats.quadrant import pupil_indices as mask_indices  # noqa: F401


class Concat:
    """Several datasets of one calibration read as one, nothing copied: global row i is row
    i - offsets[k] of dataset k. `n` keeps only the first n rows of the whole."""

    def __init__(self, datasets, n=0):
        self.sets = list(datasets)
        kinds = {d.frames_kind for d in self.sets}
        if len(kinds) != 1:
            raise ValueError(f"datasets mix noisy and noiseless frames: {[d.dir for d in self.sets]}")
        self.frames_kind = kinds.pop()
        self.offsets = np.cumsum([0] + [len(d) for d in self.sets])
        self.n = int(self.offsets[-1]) if n <= 0 else min(int(n), int(self.offsets[-1]))

    def __len__(self):
        return self.n

    def rows(self, name, idx):
        idx = np.asarray(idx)
        k = np.searchsorted(self.offsets, idx, side="right") - 1
        parts = [self.sets[j].rows(name, idx[k == j] - self.offsets[j]) for j in np.unique(k)]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def chunks(self, name, size=512):
        """(start, rows) over the first n rows, in order, `size` at a time."""
        for i in range(0, self.n, size):
            yield i, self.rows(name, np.arange(i, min(i + size, self.n)))

    def describe(self):
        """One dataset: its own description (as before sets were mixed). Several: their list, and a
        metadata_sha256 over their metadata hashes in order (what an exported model records)."""
        if len(self.sets) == 1:
            return self.sets[0].describe()
        shas = [d.metadata_sha256 for d in self.sets]
        return {"sets": [d.describe() for d in self.sets], "frames": self.frames_kind,
                "n_frames": int(self.offsets[-1]),
                "metadata_sha256": hashlib.sha256("\n".join(shas).encode()).hexdigest()}


# ---------------------------------------------------------------------------------------------------
# Preprocessing: frame -> reduced intensity -> scaling -> layout

def reference_term(reference_frame, scale):
    """ref = float32((scale * I0) / fsum(I0)) in float64 (docs/arithmetic.md section 2)."""
    i0 = np.asarray(reference_frame, dtype=np.float32).astype(np.float64)
    return ((scale * i0) / math.fsum(i0.ravel())).astype(np.float32)


def fmaf(a, b, c):
    """C's fmaf for float32 arrays (broadcast): exact float64 product, TwoSum, round to odd, then
    one rounding to float32 (docs/arithmetic.md section 1); float32(a*b + c) in float64 would round
    twice and differ on near-midpoint cases."""
    p = np.asarray(a, np.float32).astype(np.float64) * np.asarray(b, np.float32).astype(np.float64)
    c = np.asarray(c, np.float32).astype(np.float64)
    s = p + c
    bb = s - p
    e = (p - (s - bb)) + (c - bb)                       # exact error of s
    bits = np.ascontiguousarray(s).view(np.int64)
    # inexact with an even last bit: make it odd; an infinite or NaN sum stays as it is (its e is
    # NaN, and a step would turn an infinity into a NaN: C's fmaf(inf, 1, 0) is inf)
    fix = (e != 0) & ((bits & 1) == 0) & np.isfinite(s)
    bits = np.where(fix, bits + np.where(np.signbit(e) == np.signbit(s), 1, -1), bits)
    return bits.view(np.float64).astype(np.float32)


def reduced_intensity(frames, ref, scale):
    """x = fmaf(I, s, -ref) with s = float32(scale) / float32(sum(I)), float32; frames (N, H, W)
    uint16 or float, ref (H, W). For uint16 frames this is the C runtime's preprocessing bit for bit
    (docs/arithmetic.md section 3): the integer sum is exact. Float frames are summed in float64."""
    frames = np.asarray(frames)
    if np.issubdtype(frames.dtype, np.integer):
        total = frames.sum(axis=(1, 2), dtype=np.int64)
    else:
        total = frames.sum(axis=(1, 2), dtype=np.float64)
    if np.any(total <= 0):
        raise ValueError(f"frame {int(np.argmax(total <= 0))} has no flux (sum <= 0)")
    s = np.float32(scale) / total.astype(np.float32)                         # (N,) float32
    return fmaf(frames.astype(np.float32), s[:, None, None], -ref)           # (N, H, W)


class Preprocess:
    """Frames -> network input (N, C, h, w) float32.
    scaling: "fixed" (x scale, the paper's choice and the only one the model format carries),
    "frame" (each frame to mean 0, std 1), "pixel" (each pixel to mean 0, std 1 over the training set;
    needs fit()). The state travels in checkpoints so evaluation sees the same input."""

    def __init__(self, reference_frame, layout, scaling="fixed", scale=1000.0,
                 pixel_mean=None, pixel_std=None, flux_channel=None):
        if scaling not in ("fixed", "frame", "pixel"):
            raise ValueError(f"scaling must be fixed, frame or pixel, not {scaling!r}")
        self.reference_frame = np.asarray(reference_frame, dtype=np.float32)   # (H, W) I0
        self.layout, self.scaling, self.scale = layout, scaling, float(scale)
        self.ref = reference_term(self.reference_frame, self.scale)           # (H, W)
        self.pixel_mean, self.pixel_std = pixel_mean, pixel_std
        # {"reference_total_adu": F, "max": M} or None: one more input plane, the frame's flux
        # (docs/model-format.md, input.flux_channel), so that a network sees how noisy a frame is.
        self.flux_channel = None if flux_channel is None else {
            "reference_total_adu": float(flux_channel["reference_total_adu"]), "max": float(flux_channel["max"])}
        if self.flux_channel and not all(math.isfinite(v) and v > 0 for v in self.flux_channel.values()):
            raise ValueError(f"flux_channel values must be finite and > 0, not {self.flux_channel}")

    def fit(self, frames, chunk=512):
        """Per-pixel mean and std of the scaled reduced intensity over the training frames."""
        if self.scaling != "pixel":
            return self
        s1 = np.zeros(self.ref.shape)
        s2 = np.zeros(self.ref.shape)
        for i in range(0, len(frames), chunk):
            x = reduced_intensity(frames[i:i + chunk], self.ref, self.scale).astype(np.float64)
            s1 += x.sum(0)
            s2 += (x * x).sum(0)
        mean = s1 / len(frames)
        std = np.sqrt(np.maximum(s2 / len(frames) - mean * mean, 0.0))
        # Pixels that never vary (outside any light) would divide by zero; leave them unscaled.
        std[std <= 1e-9 * max(std.max(), 1e-30)] = 1.0
        self.pixel_mean, self.pixel_std = mean.astype(np.float32), std.astype(np.float32)
        return self

    def __call__(self, frames):
        x = reduced_intensity(frames, self.ref, self.scale)                      # (N, H, W)
        if self.scaling == "frame":
            m = x.mean(axis=(1, 2), keepdims=True, dtype=np.float64)
            sd = x.std(axis=(1, 2), keepdims=True, dtype=np.float64)
            x = ((x - m) / np.maximum(sd, 1e-30)).astype(np.float32)
        elif self.scaling == "pixel":
            if self.pixel_mean is None:
                raise RuntimeError("pixel-wise scaling needs fit() on the training frames first")
            x = (x - self.pixel_mean) / self.pixel_std
        x = to_layout(x, self.layout)                                            # (N, C, h, w)
        if self.flux_channel is None:
            return x
        v = flux_value(frame_totals(frames), self.scale, self.flux_channel)      # (N,)
        plane = np.broadcast_to(v[:, None, None, None], (x.shape[0], 1) + x.shape[2:])
        return np.concatenate([x, plane], axis=1)                                # (N, C + 1, h, w)

    def state_dict(self):
        return {"reference_frame": self.reference_frame, "layout": self.layout,
                "scaling": self.scaling, "scale": self.scale,
                "pixel_mean": self.pixel_mean, "pixel_std": self.pixel_std,
                "flux_channel": self.flux_channel}

    @classmethod
    def from_state(cls, s):
        return cls(s["reference_frame"], s["layout"], s["scaling"], s["scale"],
                   s["pixel_mean"], s["pixel_std"], s.get("flux_channel"))


def frame_totals(frames):
    """Each frame's sum: exact int64 for integer frames, float64 otherwise (reduced_intensity's)."""
    frames = np.asarray(frames)
    dt = np.int64 if np.issubdtype(frames.dtype, np.integer) else np.float64
    return frames.sum(axis=(1, 2), dtype=dt)


def flux_value(total, scale, flux_channel):
    """The flux plane's value per frame, float32 (docs/arithmetic.md section 3 step 6):
    min(sqrtf(RN32(s * k)), RN32(M)) with s = float32(scale) / float32(total) the CNN scale and
    k = RN32(F / scale): ~sqrt(F / total), 1 at the reference flux."""
    s = np.float32(scale) / np.asarray(total).astype(np.float32)
    k = np.float32(flux_channel["reference_total_adu"] / float(scale))
    return np.minimum(np.sqrt(s * k), np.float32(flux_channel["max"])).astype(np.float32)


def load_batch(ds, idx, pre, n_modes, cache=None):
    """ds a Dataset or Concat. x (B, C, h, w) float32, y (B, n_modes) float32 nm, rms (B,) float32 nm for frame indices idx,
    x from cache (pre applied to every frame beforehand) when given. Indices are read in increasing
    order: memory-mapped reads then walk the file forward."""
    idx = np.sort(np.asarray(idx))
    x = cache[idx] if cache is not None else pre(ds.rows("frames", idx))
    y = np.array(ds.rows("coeffs", idx)[:, :n_modes], dtype=np.float32)    # a copy: torch wants writable
    rms = np.array(ds.rows("rms_nm", idx), dtype=np.float32)
    return x, y, rms
