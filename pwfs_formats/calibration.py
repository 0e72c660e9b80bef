"""The calibration directory (docs/calibration-format.md).

Two hashes name a calibration, for two jobs:
- `calib_hash`: SHA-256 of metadata.json (when present) then the arrays the code generator reads,
  in CALIB_FILES order. Generated C records it (calib_hash_hex); a build is tied to these bytes.
- `metadata_sha256`: SHA-256 of metadata.json alone. Training provenance records it (an exported
  model's provenance.calibration_sha256): the metadata names the parameters and calibration_id,
  which is what the trainer checks datasets against.
`calibration_id` (the simulator's own name, FNV-1a of the parameters and physics version) is read
from the metadata, never computed here."""
import hashlib
import os
from dataclasses import dataclass

import numpy as np

from .errors import FormatError, MissingFile
from .fields import load_npy
from .hashes import sha256_file
from .metadata import params, read_metadata

CALIB_FILES = ("valid_pixels", "reference_frame", "reference_slopes", "reconstructor_slopes",
               "reconstructor_frame")


def calib_hash(d):
    """SHA-256 of metadata.json (when present) then the files the generator reads, in CALIB_FILES order."""
    h = hashlib.sha256()
    meta = os.path.join(d, "metadata.json")
    if os.path.isfile(meta):
        with open(meta, "rb") as f:
            h.update(f.read())
    for n in CALIB_FILES:
        with open(os.path.join(d, n + ".npy"), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def calibration_array(d, name, mmap=False):
    """Array `name` (without .npy) of calibration directory d as stored; memory-mapped on request
    (the reconstructors are tens to hundreds of MB)."""
    p = os.path.join(os.fspath(d), name + ".npy")
    if not os.path.isfile(p):
        raise MissingFile(f"{os.fspath(d)}: {name}.npy is missing")
    return np.load(p, mmap_mode="r" if mmap else None)


@dataclass
class Calibration:
    """What the trainer and the evaluation need of a calibration: its metadata and names, and the
    two arrays of the network's input (the rest is read on demand with calibration_array)."""
    dir: str
    metadata: dict
    id: str                      # the simulator's calibration_id (or a sha256 the metadata declares)
    metadata_sha256: str         # SHA-256 of metadata.json: the provenance hash of exported models
    reference_frame: np.ndarray  # (H, W) float32, noiseless flat-wavefront frame I0
    valid_pixels: np.ndarray     # (4, n_valid) int32, flat detector indices, rows I1..I4

    @property
    def frame_shape(self):
        return self.reference_frame.shape

    @property
    def params(self):
        return params(self.metadata)

    @property
    def identities(self):
        """Every name this calibration goes by: its calibration_id, a sha256 it declares, and the
        SHA-256 of its metadata.json."""
        m = self.metadata
        return {v for v in (self.id, m.get("sha256"), (m.get("calibration") or {}).get("sha256"),
                            self.metadata_sha256) if v}


def open_calibration(path):
    """-> Calibration: metadata.json, reference_frame.npy [H, W] and valid_pixels.npy [4, n_valid]
    inside the frame."""
    path = os.fspath(path)
    meta = read_metadata(path, "calibration")
    ref = calibration_array(path, "reference_frame").astype(np.float32)
    valid = calibration_array(path, "valid_pixels")
    if ref.ndim != 2:
        raise FormatError(f"{path}/reference_frame.npy: expected [H,W], got shape {ref.shape}")
    if valid.ndim != 2 or valid.shape[0] != 4:
        raise FormatError(f"{path}/valid_pixels.npy: expected [4,n_valid], got shape {valid.shape}")
    if valid.min() < 0 or valid.max() >= ref.size:
        raise FormatError(f"{path}/valid_pixels.npy: indices outside the {ref.shape} frame")
    return Calibration(path, meta, meta.get("calibration_id") or meta.get("sha256"),
                       sha256_file(os.path.join(path, "metadata.json")), ref, valid.astype(np.int32))


@dataclass(frozen=True)
class LinearCalibration:
    """The arrays the linear paths (slopes, full frame, slopes_gc, hybrid) are generated from,
    checked for dtype, shape and consistency."""
    dir: str
    reference_frame: np.ndarray       # float32 [H, W]
    valid_pixels: np.ndarray          # int32 [4, n_valid]
    reference_slopes: np.ndarray      # float32 [2 n_valid]
    reconstructor_slopes: np.ndarray  # float32 [n_modes, 2 n_valid]
    reconstructor_frame: np.ndarray   # float32 [n_modes, H W]
    n_modes: int
    n_valid: int
    calib_hash: str


def load_calibration(d, frame_shape=None):
    """-> LinearCalibration of directory d; frame_shape (H, W), when given, must be its frame's."""
    if not os.path.isdir(d):
        raise FormatError(f"{d} is not a directory (CALIB must be a calibration directory)")
    w = d
    paths = {}
    for n in CALIB_FILES:
        p = os.path.join(d, n + ".npy")
        if not os.path.isfile(p):
            raise FormatError(f"{w}: {n}.npy is missing")
        paths[n] = p
    i0 = load_npy(paths["reference_frame"], w, np.float32, ndim=2)
    if frame_shape is not None and tuple(i0.shape) != tuple(frame_shape):
        raise FormatError(f"{w}: reference_frame is {i0.shape[0]}x{i0.shape[1]} but the model's frame is "
                          f"{frame_shape[0]}x{frame_shape[1]}")
    if not i0.sum(dtype=np.float64) > 0:
        raise FormatError(f"{w}: reference_frame must have a positive sum")
    npx = i0.size
    valid = load_npy(paths["valid_pixels"], w, np.int32, ndim=2)
    if valid.shape[0] != 4 or valid.shape[1] == 0:
        raise FormatError(f"{w}: valid_pixels has shape {valid.shape}, expected (4, n_valid)")
    if valid.min() < 0 or valid.max() >= npx:
        raise FormatError(f"{w}: valid_pixels must lie in [0, {npx})")
    n_valid = valid.shape[1]
    rs = load_npy(paths["reference_slopes"], w, np.float32, shape=(2 * n_valid,))
    r_s = load_npy(paths["reconstructor_slopes"], w, np.float32, ndim=2)
    if r_s.shape[1] != 2 * n_valid:
        raise FormatError(f"{w}: reconstructor_slopes has shape {r_s.shape}, expected (n_modes, {2 * n_valid})")
    r_f = load_npy(paths["reconstructor_frame"], w, np.float32, shape=(r_s.shape[0], npx))
    return LinearCalibration(d, i0, valid, rs, r_s, r_f, r_s.shape[0], n_valid, calib_hash(d))
