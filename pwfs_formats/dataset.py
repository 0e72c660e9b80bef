"""The dataset directory (docs/dataset-format.md), and its check against a calibration."""
import os
from dataclasses import dataclass

import numpy as np

from .errors import FormatError, MissingFile
from .hashes import sha256_file
from .metadata import params, read_metadata

# Parameters a dataset sets on its own without changing the calibration (sim_ref/src/params.h): the
# wavefront statistics of the maps and the photometry/detector (the calibration is noiseless, in
# fractions of the entering photons). Every other shared parameter must match.
DATASET_ONLY_PARAMS = frozenset({
    "fvalue", "rms_min_nm", "rms_max_nm", "screen_oversize",
    "zero_point_ph_s_m2_nm", "throughput", "frame_time_s",
    "em_gain", "read_noise_e", "e_per_adu", "dark_e",
})


class CalibrationMismatch(FormatError):
    """The dataset was simulated with another calibration than the one given (one-line message)."""


def check_calibration(ds_meta, ds_dir, calib):
    """Refuses (CalibrationMismatch, one line) a dataset simulated with another calibration (a
    calibration.Calibration). The dataset's metadata["calibration"] names its calibration by "id"
    (what pwfs-sim writes: the calibration_id) or "sha256"; when it names one, that decides.
    Otherwise the parameters are compared: calibration["params"] when recorded, else the dataset's
    own "params" less DATASET_ONLY_PARAMS (the same list as pwfs-sim's dataset command)."""
    block = ds_meta.get("calibration") if isinstance(ds_meta.get("calibration"), dict) else {}
    named = [v for v in (block.get("id"), block.get("sha256")) if v]
    if named:
        if set(named) & calib.identities:
            return
        raise CalibrationMismatch(
            f"dataset {ds_dir} was simulated with calibration {named[0][:16]}, but {calib.dir} is "
            f"calibration {(calib.id or calib.metadata_sha256)[:16]}: use the matching --calib or re-simulate")
    if isinstance(block.get("params"), dict):
        ds_params, skip = block["params"], frozenset()
    else:
        ds_params, skip = params(ds_meta), DATASET_ONLY_PARAMS
    cal_params = calib.params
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
    pupil_flux_fraction: np.ndarray = None   # (N,) float32 or None

    def __len__(self):
        return self.frames.shape[0]

    @property
    def params(self):
        return params(self.metadata)

    def describe(self):
        """What the run log records about this dataset."""
        return {"dir": os.path.abspath(self.dir), "metadata_sha256": self.metadata_sha256,
                "frames": self.frames_kind, "n_frames": len(self),
                "n_modes": int(self.coeffs.shape[1])}

    def rows(self, name, idx):
        """A copy of rows idx (increasing) of one array: frames, coeffs, rms_nm, rss_nm, linear_slopes."""
        return np.array(getattr(self, name)[np.asarray(idx)])


def open_dataset(path, calib=None, frames="auto"):
    """Every array memory-mapped. frames: "noisy" (frames.npy), "noiseless" (frames_noiseless.npy)
    or "auto" (noisy when present). With calib (a calibration.Calibration) the dataset must be
    of that calibration and its frames of its shape."""
    path = os.fspath(path)
    meta = read_metadata(path, "dataset")
    if calib is not None:
        check_calibration(meta, path, calib)

    def load(name, required=True):
        p = os.path.join(path, name)
        if not os.path.isfile(p):
            if required:
                raise MissingFile(f"{path}: missing {name}")
            return None
        return np.load(p, mmap_mode="r")

    noisy = os.path.isfile(os.path.join(path, "frames.npy"))
    kind = {"auto": "noisy" if noisy else "noiseless"}.get(frames, frames)
    if kind not in ("noisy", "noiseless"):
        raise ValueError(f"frames must be auto, noisy or noiseless, not {frames!r}")
    fr = load("frames.npy" if kind == "noisy" else "frames_noiseless.npy")
    coeffs, rms, rss = load("coeffs.npy"), load("rms_nm.npy"), load("rss_nm.npy")
    lin = load("linear_slopes.npy", required=False)
    flux = load("pupil_flux_fraction.npy", required=False)
    n = fr.shape[0]
    if calib is not None and (fr.ndim != 3 or fr.shape[1:] != calib.frame_shape):
        raise FormatError(f"{path}: frames of shape {fr.shape[1:]}, calibration frames are "
                          f"{calib.frame_shape}")
    for name, a in (("coeffs", coeffs), ("rms_nm", rms), ("rss_nm", rss), ("linear_slopes", lin),
                    ("pupil_flux_fraction", flux)):
        if a is not None and a.shape[0] != n:
            raise FormatError(f"{path}: {name}.npy has {a.shape[0]} rows, frames have {n}")
    return Dataset(path, meta, sha256_file(os.path.join(path, "metadata.json")), fr, kind, coeffs, rms, rss,
                   lin, flux)
