"""Datasets written by `pwfs-sim dataset`, their calibration, and the network input.

Dataset directory (sim_ref/README.md): frames.npy uint16 [N,H,W] (ADU) and/or frames_noiseless.npy
float32 [N,H,W] (fractions of the entering photons), coeffs.npy float32 [N,n_modes] (true KL
coefficients, nm), rms_nm.npy float32 [N] (map RMS over the pupil), rss_nm.npy float32 [N] (RSS of the
coefficients), linear_slopes.npy float32 [N,n_modes], metadata.json.
Calibration directory: metadata.json, reference_frame.npy float32 [H,W] (I0), valid_pixels.npy int32
[4,n_valid] (flat detector indices, rows I1..I4), and more that the trainer does not read.

Everything is memory-mapped: the paper's training set (17,100 x 140 x 140 uint16) is 670 MB and is
read one batch at a time.
"""
import hashlib
import json
import math
import os
from dataclasses import dataclass

import numpy as np

# Parameters a dataset sets on its own without changing the calibration (sim_ref/src/params.h): the
# wavefront statistics of the maps and the photometry/detector (the calibration is noiseless, in
# fractions of the entering photons). Every other shared parameter must match.
DATASET_ONLY_PARAMS = frozenset({
    "fvalue", "rms_min_nm", "rms_max_nm", "screen_oversize",
    "zero_point_ph_s_m2_nm", "throughput", "frame_time_s",
    "em_gain", "read_noise_e", "e_per_adu", "dark_e",
})


class CalibrationMismatch(ValueError):
    """The dataset was simulated with another calibration than the one given (one-line message)."""


def sha256_file(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def _params(meta):
    """The simulator parameters recorded in a metadata.json: its "params" object, else its top-level
    scalars (the exact layout is the simulator's; both are accepted)."""
    if isinstance(meta.get("params"), dict):
        return meta["params"]
    return {k: v for k, v in meta.items() if isinstance(v, (int, float, str, bool))}


# ---------------------------------------------------------------------------------------------------
# Calibration

@dataclass
class Calibration:
    dir: str
    metadata: dict
    id: str                      # the simulator's calibration_id (FNV-1a of params + code version)
    sha256: str                  # SHA-256 of metadata.json: the provenance hash of exported models
    reference_frame: np.ndarray  # (H, W) float32, noiseless flat-wavefront frame I0
    valid_pixels: np.ndarray     # (4, n_valid) int32, flat detector indices, rows I1..I4

    @property
    def frame_shape(self):
        return self.reference_frame.shape

    @property
    def identities(self):
        """Every name this calibration goes by: its calibration_id, a sha256 it declares, and the
        SHA-256 of its metadata.json."""
        m = self.metadata
        return {v for v in (self.id, m.get("sha256"), (m.get("calibration") or {}).get("sha256"),
                            self.sha256) if v}


def open_calibration(path):
    path = os.fspath(path)
    meta_path = os.path.join(path, "metadata.json")
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"{path}: not a calibration directory (no metadata.json)")
    meta = _read_json(meta_path)
    ref = np.load(os.path.join(path, "reference_frame.npy")).astype(np.float32)
    valid = np.load(os.path.join(path, "valid_pixels.npy"))
    if ref.ndim != 2:
        raise ValueError(f"{path}/reference_frame.npy: expected [H,W], got shape {ref.shape}")
    if valid.ndim != 2 or valid.shape[0] != 4:
        raise ValueError(f"{path}/valid_pixels.npy: expected [4,n_valid], got shape {valid.shape}")
    if valid.min() < 0 or valid.max() >= ref.size:
        raise ValueError(f"{path}/valid_pixels.npy: indices outside the {ref.shape} frame")
    return Calibration(path, meta, meta.get("calibration_id") or meta.get("sha256"),
                       sha256_file(meta_path), ref, valid.astype(np.int32))


def check_calibration(ds_meta, ds_dir, calib):
    """Refuses (CalibrationMismatch, one line) a dataset simulated with another calibration.
    The dataset's metadata["calibration"] names its calibration by "id" (what pwfs-sim writes: the
    calibration_id) or "sha256"; when it names one, that decides. Otherwise the parameters are
    compared: calibration["params"] when recorded, else the dataset's own "params" less
    DATASET_ONLY_PARAMS (the same list as pwfs-sim's dataset command)."""
    block = ds_meta.get("calibration") if isinstance(ds_meta.get("calibration"), dict) else {}
    named = [v for v in (block.get("id"), block.get("sha256")) if v]
    if named:
        if set(named) & calib.identities:
            return
        raise CalibrationMismatch(
            f"dataset {ds_dir} was simulated with calibration {named[0][:16]}, but {calib.dir} is "
            f"calibration {(calib.id or calib.sha256)[:16]}: use the matching --calib or re-simulate")
    if isinstance(block.get("params"), dict):
        ds_params, skip = block["params"], frozenset()
    else:
        ds_params, skip = _params(ds_meta), DATASET_ONLY_PARAMS
    cal_params = _params(calib.metadata)
    shared = sorted((set(ds_params) & set(cal_params)) - skip)
    if not shared:
        raise CalibrationMismatch(
            f"dataset {ds_dir}: metadata.json names no calibration and shares no parameters with "
            f"{calib.dir}/metadata.json, so the calibration cannot be checked")
    for k in shared:
        if ds_params[k] != cal_params[k]:
            raise CalibrationMismatch(
                f"dataset {ds_dir} was simulated with {k} = {ds_params[k]!r}, but calibration "
                f"{calib.dir} has {k} = {cal_params[k]!r}: use the matching --calib or re-simulate")


# ---------------------------------------------------------------------------------------------------
# Dataset

@dataclass
class Dataset:
    dir: str
    metadata: dict
    metadata_sha256: str
    frames: np.ndarray         # (N, H, W) uint16 ADU or float32 fractions, memory-mapped
    frames_kind: str           # "noisy" (frames.npy) or "noiseless" (frames_noiseless.npy)
    coeffs: np.ndarray         # (N, n_modes_all) float32 nm, memory-mapped
    rms_nm: np.ndarray         # (N,) float32, map RMS over the pupil (the sample weights use it)
    rss_nm: np.ndarray         # (N,) float32, RSS of the true coefficients (the paper's x axis)
    linear_slopes: np.ndarray  # (N, n_modes_all) float32 or None

    def __len__(self):
        return self.frames.shape[0]

    def describe(self):
        """What the run log records about this dataset."""
        return {"dir": os.path.abspath(self.dir), "metadata_sha256": self.metadata_sha256,
                "frames": self.frames_kind, "n_frames": len(self),
                "n_modes": int(self.coeffs.shape[1])}

    def rows(self, name, idx):
        """A copy of rows idx (increasing) of one array: frames, coeffs, rms_nm, rss_nm, linear_slopes."""
        return np.array(getattr(self, name)[np.asarray(idx)])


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


def open_dataset(path, calib, frames="auto"):
    """frames: "noisy" (frames.npy), "noiseless" (frames_noiseless.npy) or "auto" (noisy when present)."""
    path = os.fspath(path)
    meta_path = os.path.join(path, "metadata.json")
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"{path}: not a dataset directory (no metadata.json)")
    meta = _read_json(meta_path)
    check_calibration(meta, path, calib)

    def load(name, required=True):
        p = os.path.join(path, name)
        if not os.path.isfile(p):
            if required:
                raise FileNotFoundError(f"{path}: missing {name}")
            return None
        return np.load(p, mmap_mode="r")

    noisy = os.path.isfile(os.path.join(path, "frames.npy"))
    kind = {"auto": "noisy" if noisy else "noiseless"}.get(frames, frames)
    if kind not in ("noisy", "noiseless"):
        raise ValueError(f"frames must be auto, noisy or noiseless, not {frames!r}")
    fr = load("frames.npy" if kind == "noisy" else "frames_noiseless.npy")
    coeffs, rms, rss = load("coeffs.npy"), load("rms_nm.npy"), load("rss_nm.npy")
    lin = load("linear_slopes.npy", required=False)
    n = fr.shape[0]
    if fr.ndim != 3 or fr.shape[1:] != calib.frame_shape:
        raise ValueError(f"{path}: frames of shape {fr.shape[1:]}, calibration frames are "
                         f"{calib.frame_shape}")
    for name, a in (("coeffs", coeffs), ("rms_nm", rms), ("rss_nm", rss), ("linear_slopes", lin)):
        if a is not None and a.shape[0] != n:
            raise ValueError(f"{path}: {name}.npy has {a.shape[0]} rows, frames have {n}")
    return Dataset(path, meta, sha256_file(meta_path), fr, kind, coeffs, rms, rss, lin)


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
    fix = (e != 0) & ((bits & 1) == 0)                  # inexact with an even last bit: make it odd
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


def to_layout(x, layout):
    """(N, H, W) -> (N, C, h, w). "full": C = 1. "quadrants": C = 4, channel 2*qr + qc holds
    frame[qr*H/2:(qr+1)*H/2, qc*W/2:(qc+1)*W/2] (docs/model-format.md)."""
    n, h, w = x.shape
    if layout == "full":
        return x[:, None]
    if layout == "quadrants":
        if h % 2 or w % 2:
            raise ValueError(f"quadrants layout needs even frame sides, got {h}x{w}")
        q = x.reshape(n, 2, h // 2, 2, w // 2)                  # (N, qr, r, qc, c)
        return np.ascontiguousarray(q.transpose(0, 1, 3, 2, 4)).reshape(n, 4, h // 2, w // 2)
    raise ValueError(f"layout must be full or quadrants, not {layout!r}")


def layout_shape(frame_shape, layout, flux_channel=False):
    """(C, h, w) of the network input for frames of shape (H, W), with the flux plane or not."""
    h, w = frame_shape
    c, h, w = (1, h, w) if layout == "full" else (4, h // 2, w // 2)
    return (c + bool(flux_channel), h, w)


def mask_indices(valid_pixels, frame_shape, layout):
    """Flat indices into the 1 x h x w output of the last conv that the pupil-mask layer keeps,
    sorted (row-major, so the gather walks memory forward).
    "full": the union of the four pupils' valid detector pixels, used as they are.
    "quadrants": each pupil's pixels moved into its quadrant's local coordinates; the union over the
    four quadrants (equal sets when the pupil images are placed symmetrically)."""
    h, w = frame_shape
    flat = np.asarray(valid_pixels, dtype=np.int64).ravel()
    if layout == "full":
        return np.unique(flat)
    if layout == "quadrants":
        r, c = np.divmod(flat, w)
        return np.unique((r % (h // 2)) * (w // 2) + (c % (w // 2)))
    raise ValueError(f"layout must be full or quadrants, not {layout!r}")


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
