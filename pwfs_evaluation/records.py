"""The typed records the steps hand each other (a test set's results, one evaluation, its summary),
and the constants and names they share."""
import os
import sys
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np

from pwfs_formats import FormatError

from .metrics import rss_residual

PAPER = {"headline": {"magnitude": 8, "linear_nm": (71.0, 9.0), "cnn_nm": (44.0, 11.0)},
         "crossover_nm": {"8": 75.0, "9": 85.0, "10": 120.0}, "strehl": (0.722, 0.756),
         "efficiency_gain": 0.10}
WINDOW = 21
HEADLINE_WINDOW = (145.0, 150.0 + 5.0)
TOLERANCE_NM = 0.01           # C library vs PyTorch, every frame (nm RSS)
# ... plus this fraction of the frame's RSS for a reduced-precision build (bf16 convs or weights),
# checked against PyTorch with the same roundings: where the two float32 sums before a bf16 rounding
# differ in their last bit, the rounded value can differ by a bf16 unit (2^-8), and a few such
# values per frame move its modes by ~1e-4 of their size (measured: 0.05 nm on 227 nm synthetic
# frames; 0.003 nm on real m8 frames).
TOLERANCE_REDUCED_REL = 2.0 ** -11


def tolerance_text(rel):
    """The C-vs-PyTorch tolerance in words, for the report and the log."""
    return f"{TOLERANCE_NM} nm" + (f" + {rel:.3g} x the frame's RSS (reduced precision)" if rel else "")
FEW_FRAMES = 30               # fewer frames than this in the 150 nm window: said plainly

LABELS = {"cnn": "CNN", "cnn_torch": "CNN (PyTorch)", "cnn_c": "CNN (C library)",
          "linear": "linear, slopes (simulator)", "slopes_c": "linear, slopes (C library)",
          "frame": "linear, full frame", "ridge": "ridge, reduced intensities",
          "gain_mode": "linear + per-mode gains", "gain_sched": "linear + scheduled gains",
          "sched_c": "linear + scheduled gains (C library)"}


# Bad input to the evaluation: one line, exit status 2. The format readers' error itself, so a bad
# model, calibration or dataset directory is reported the same way as a bad option.
InputError = FormatError


def log(msg):
    print(f"evaluate: {msg}", file=sys.stderr, flush=True)


def num(v):
    """JSON-safe float (NaN/inf -> None)."""
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def mag_key(m):
    return None if m is None else (str(int(m)) if float(m).is_integer() else f"{m:g}")


@dataclass(eq=False)
class TestResult:
    """One test set: the frames used, their truth and x, and every estimator's output and residual."""
    __test__ = False              # a record, not a pytest class, wherever a test imports it

    name: str
    dir: str
    ds: object                    # pwfs_trainer.data dataset (memory-mapped)
    magnitude: Optional[float]
    fvalue: Optional[float]
    idx: np.ndarray               # frames used (indices into the dataset)
    x: np.ndarray                 # RSS of all true modes, nm
    truth: np.ndarray             # [n, n_modes] true coefficients, nm
    flux: Optional[np.ndarray]    # pupil_flux_fraction.npy of the frames used, when there is one
    photons_per_frame: Optional[float]
    est: dict = field(default_factory=dict)      # estimator key -> [n, n_modes]
    res: dict = field(default_factory=dict)      # estimator key -> [n] residual RSS
    notes: list = field(default_factory=list)
    checks: dict = field(default_factory=dict)

    @classmethod
    def load(cls, name, dirpath, ds, magnitude, fvalue, n_modes, idx):
        p = os.path.join(dirpath, "pupil_flux_fraction.npy")
        return cls(name, dirpath, ds, magnitude, fvalue, idx, np.asarray(ds.rss_nm[idx], np.float64),
                   np.asarray(ds.coeffs[idx, :n_modes], np.float64),
                   np.asarray(np.load(p, mmap_mode="r")[idx], np.float64) if os.path.isfile(p) else None,
                   ds.metadata.get("photons_per_frame"))

    def add(self, key, est):
        self.est[key] = est
        self.res[key] = rss_residual(est, self.truth, self.truth.shape[1])

    def keep(self, mask):
        """Keeps only the frames where mask is True (before any estimate is added)."""
        self.idx, self.x, self.truth = self.idx[mask], self.x[mask], self.truth[mask]
        if self.flux is not None:
            self.flux = self.flux[mask]

    @property
    def n(self):
        return len(self.x)

    def describe(self):
        return {"dir": os.path.abspath(self.dir), "metadata_sha256": self.ds.metadata_sha256,
                "magnitude": self.magnitude, "fvalue": self.fvalue, "n_frames": self.n,
                "frames": self.ds.frames_kind, "seed": self.ds.metadata.get("seed")}


@dataclass(eq=False)
class Evaluation:
    """Everything one evaluation computed: the test sets' results and what they were computed with."""
    tests: list                   # [TestResult]
    main: object                  # models.CNN: the evaluated model
    compares: list                # [models.CNN]: the --compare runs
    cinfo: Optional[dict]         # clib.c_build_info of the C library, None with --no-c
    ridge: object                 # pwfs_trainer.ridge.Ridge or None
    ridge_note: Optional[str]     # why there is no ridge baseline
    n_modes: int
    manifest: dict
    model_hash: str
    model_dir: str
    calib: object                 # pwfs_trainer.data calibration
    cnn_source: str               # "checkpoint" (--run) or "manifest"
    seconds: float
    gain_note: str
    residual: bool                # the network predicts the residual of its linear base
    device: str


@dataclass(eq=False)
class Summary:
    """The numbers of a report: metrics.json, key for key in this order."""
    headline: dict
    crossover_nm: dict
    crossover_vs_frame_nm: dict
    crossover_vs_ridge_nm: dict
    crossover_vs_gain_sched_nm: dict
    gain_baselines: Optional[str]
    c_vs_torch_max_nm: Optional[float]
    c_vs_torch_max_coeff_nm: Optional[float]
    c_vs_torch_max_curve_nm: Optional[float]
    c_vs_torch_ok: Optional[bool]
    c_vs_torch_tolerance_nm: float
    c_vs_torch_tolerance_rel: float
    slopes_c_vs_simulator: dict
    sched_c_vs_torch_max_rss_nm: Optional[float]
    frame_c_vs_numpy_max_coeff_nm: Optional[float]
    strehl_h_band: Optional[dict]
    model: dict
    cnn_output: str
    c_library: Optional[dict]
    calibration: dict
    datasets: dict
    ridge: Optional[dict]
    tests: dict
    fvalue_robustness: list
    weighting_ablation: list
    n_modes: int
    window: int
    paper: dict
    seconds: float
    device: str
    figures: list = field(default_factory=list)          # files drawn
    not_drawn: dict = field(default_factory=dict)        # title -> why not

    def as_dict(self):
        return {f.name: getattr(self, f.name) for f in fields(self)}
