"""Evaluation, the paper's way ("Results", "Model Robustness"): the metrics, and the report driver.

    python -m trainer.evaluate --model MODEL_DIR [--run RUN_DIR] --calib CALIB --test DIR [--test DIR ...]
        [--compare LABEL=RUN_DIR ...] [--train DIR --val DIR] [--out build/report] [--no-c] [--no-ridge]
    make evaluate                     # the demo's model, run and test sets -> build/report/

Metrics. x axis: RSS of the true coefficients (rss_nm.npy, all 1603 modes: the modal RMS without the
fitting error). Residual: RSS over the first n_modes (400; the model's) of (estimate - truth), nm.
Curves: moving averages over 21 consecutive frames in x, with +/- 1 standard deviation of the window.

Reconstructors, per test set (a `pwfs-sim dataset` directory; a directory of test_m{mag}_p{fvalue}
datasets is searched for them):
  cnn_torch   the run's best.pt in PyTorch, float32 (checked to export to MODEL_DIR byte for byte);
              without --run, a torch network built from MODEL_DIR's tensors;
  cnn_c       `pwfs-reconstruct --path cnn` (the C library users ship; checked to be built from
              MODEL_DIR and CALIB by its generated header and the build hash linked into it);
              `--path hybrid` (base + network) for a network trained on the residual of its base;
  linear      the simulator's slopes reconstructor (linear_slopes.npy): the paper's baseline;
  gain_mode   the slopes reconstructor (gains.py, torch, from the test frames) times per-mode gains;
  gain_sched  the same with gains scheduled in RSS bins of the estimate: the model's own linear_base
              when it has one (a residual network), else both tables fitted on the run's training
              sets' linear_slopes.npy (gains.py: least squares of the truth on the estimate);
  sched_c     `--path slopes_gc`: the scheduled base in the C library (models with a linear_base);
  slopes_c    `--path slopes`: the same reconstructor in the C library (a consistency number);
  frame       `--path frame`: the full-frame linear reconstructor (NumPy float64 without the C library);
  ridge       trainer/ridge.py, fitted on the run's training set (its validation set picks lambda);
  cnn:LABEL   each --compare run in PyTorch (other magnitudes, f-values, the sample-weight ablation).
"cnn" in the report is cnn_c when the C library ran, else cnn_torch. The two must agree to < 0.01 nm on
every frame; the report says loudly when they do not, and the exit status is then 1.
Output: OUT/report.md, OUT/metrics.json, OUT/*.png, written beside OUT and renamed into place.
Bad input (missing model, run or dataset; a dataset or C build of another calibration or model):
one line on stderr, exit status 2, OUT untouched.
"""
import argparse
import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from codegen.fingerprint import mismatch as fingerprint_mismatch

H_BAND_NM = 1650.0   # Marechal Strehl in H band, as the paper's Strehl figures


def rss_residual(estimate, truth, n_modes=400):
    """(N,) nm: sqrt(sum over the first n_modes of (estimate - truth)^2), in float64."""
    e = np.asarray(estimate, np.float64)[:, :n_modes] - np.asarray(truth, np.float64)[:, :n_modes]
    return np.sqrt((e * e).sum(1))


def error_by_mode(estimate, truth, n_modes=400):
    """(n_modes,) nm: RMS over frames of each mode's error."""
    e = np.asarray(estimate, np.float64)[:, :n_modes] - np.asarray(truth, np.float64)[:, :n_modes]
    return np.sqrt((e * e).mean(0))


def moving_average(x, y, window=21):
    """Frames sorted by x; every run of `window` consecutive frames gives one point:
    (mean x, mean y, std y). Returns three arrays of length N - window + 1."""
    order = np.argsort(x, kind="stable")
    xs, ys = np.asarray(x, np.float64)[order], np.asarray(y, np.float64)[order]
    if len(xs) < window:
        raise ValueError(f"{len(xs)} frames, fewer than the window of {window}")
    wx = np.lib.stride_tricks.sliding_window_view(xs, window)
    wy = np.lib.stride_tricks.sliding_window_view(ys, window)
    return wx.mean(1), wy.mean(1), wy.std(1)


def window_stats(x, y, lo=145.0, hi=155.0):
    """The headline number: residuals of the frames with lo <= x <= hi (paper: 150 nm RMS)."""
    sel = (np.asarray(x) >= lo) & (np.asarray(x) <= hi)
    v = np.asarray(y, np.float64)[sel]
    return {"n": int(sel.sum()), "mean": float(v.mean()) if len(v) else float("nan"),
            "std": float(v.std()) if len(v) else float("nan")}


def crossover(x, residual_linear, residual_cnn, window=21):
    """The RMS above which the CNN beats the linear reconstructor: the x of the last crossing of the
    two moving averages (linearly interpolated), after which the CNN stays better to the end of the
    data. x[0] of the curve when the CNN is better everywhere; None when it is not better at the top."""
    xm, lin, _ = moving_average(x, residual_linear, window)
    _, cnn, _ = moving_average(x, residual_cnn, window)
    d = lin - cnn                                     # > 0 where the CNN wins
    if d[-1] <= 0:
        return None
    worse = np.nonzero(d <= 0)[0]
    if len(worse) == 0:
        return float(xm[0])
    j = worse[-1]                                     # d[j] <= 0 < d[j+1]
    t = -d[j] / (d[j + 1] - d[j])
    return float(xm[j] + t * (xm[j + 1] - xm[j]))


def marechal_strehl(rms_nm, wavelength_nm=H_BAND_NM):
    return float(np.exp(-(2 * np.pi * rms_nm / wavelength_nm) ** 2))


def strehl_gain(total_nm, linear_nm, cnn_nm, wavelength_nm=H_BAND_NM):
    """The paper's argument: an AO residual of total_nm with the linear reconstructor becomes
    sqrt(total^2 - linear^2 + cnn^2) with the CNN; sensitivity ~ Strehl^2, so the efficiency gain is
    (S_cnn / S_lin)^2 - 1. Paper, 150 / 71 / 44 nm: 139 nm, 72.2 % -> 75.6 %, ~10 %."""
    new = float(np.sqrt(total_nm ** 2 - linear_nm ** 2 + cnn_nm ** 2))
    s0, s1 = marechal_strehl(total_nm, wavelength_nm), marechal_strehl(new, wavelength_nm)
    return {"residual_nm": new, "strehl_linear": s0, "strehl_cnn": s1,
            "efficiency_gain": (s1 / s0) ** 2 - 1}


# ===================================================================================================
# The report driver: `python -m trainer.evaluate` / `make evaluate` -> build/report/
# ===================================================================================================

PAPER = {"headline": {"magnitude": 8, "linear_nm": (71.0, 9.0), "cnn_nm": (44.0, 11.0)},
         "crossover_nm": {"8": 75.0, "9": 85.0, "10": 120.0}, "strehl": (0.722, 0.756),
         "efficiency_gain": 0.10}
WINDOW = 21
HEADLINE_WINDOW = (145.0, 150.0 + 5.0)
TOLERANCE_NM = 0.01           # C library vs PyTorch, every frame (issue 4)
FEW_FRAMES = 30               # fewer frames than this in the 150 nm window: said plainly
TEST_PATTERN = re.compile(r"test_m(?P<mag>[0-9.]+)_p(?P<fv>[0-9.]+)$")
COND_PATTERN = re.compile(r"_m(?P<mag>[0-9.]+)_p(?P<fv>[0-9.]+)$")


class InputError(ValueError):
    """Bad input to the report driver: one line, exit status 2."""


def _log(msg):
    print(f"evaluate: {msg}", file=sys.stderr, flush=True)


def _num(v):
    """JSON-safe float (NaN/inf -> None)."""
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def _mag_key(m):
    return None if m is None else (str(int(m)) if float(m).is_integer() else f"{m:g}")


def condition_of(meta, path):
    """(magnitude or None, fvalue or None) of a dataset: its metadata, else its directory name."""
    mag = meta.get("magnitude") if isinstance(meta, dict) else None
    fv = (meta.get("params") or {}).get("fvalue") if isinstance(meta, dict) else None
    m = COND_PATTERN.search(os.path.basename(os.path.normpath(path)))
    if m:
        mag = float(m["mag"]) if mag is None else mag
        fv = float(m["fv"]) if fv is None else fv
    return (None if mag is None else float(mag)), (None if fv is None else float(fv))


def find_test_dirs(paths):
    """Each path is a dataset directory, or a directory holding test_m{mag}_p{fvalue} datasets."""
    out = []
    for p in paths:
        if os.path.isfile(os.path.join(p, "metadata.json")):
            out.append(p)
        elif os.path.isdir(p):
            found = sorted(d for d in glob.glob(os.path.join(p, "test_m*_p*"))
                           if TEST_PATTERN.search(d) and os.path.isfile(os.path.join(d, "metadata.json")))
            if not found:
                raise InputError(f"{p}: no test_m{{mag}}_p{{fvalue}} dataset in it (run make demo-sim)")
            out.extend(found)
        else:
            raise InputError(f"{p}: no such test dataset (run make demo-sim)")
    seen, uniq = set(), []
    for d in out:
        k = os.path.realpath(d)
        if k not in seen:
            seen.add(k)
            uniq.append(d)
    return uniq


# ---------------------------------------------------------------------------------------------------
# CNNs: from a training run's checkpoint (best.pt), or straight from an exported model directory

class CNN:
    """A network evaluated in PyTorch, float32, eval mode (no autocast, whatever it was trained with)."""

    def __init__(self, label, module, pre, n_modes, params, ident, train_cond=None, config=None,
                 run_dir=None, log=None, base=None):
        self.label, self.module, self.pre, self.n_modes = label, module, pre, n_modes
        self.base = base          # gains.GainTable a residual network's output is added to, or None
        self.lin = None           # gains.SlopesLinear of the calibration (attach_base)
        self.params, self.ident = params, ident          # ident: sha256 of best.pt or the model hash
        self.train_cond = train_cond or {}               # magnitude, fvalue of its training set
        self.config = config or {}
        self.run_dir, self.log = run_dir, log or {}

    @property
    def sample_weights(self):
        return bool(self.config.get("sample_weights", True))

    def attach_base(self, calib_dir):
        if self.base is not None:
            from .gains import SlopesLinear
            self.lin = SlopesLinear(calib_dir, self.n_modes)

    def predict(self, frames, device, batch=64):
        import torch
        out = np.empty((len(frames), self.n_modes), np.float64)
        self.module.to(device).eval()
        with torch.no_grad():
            for i in range(0, len(frames), batch):
                f = np.asarray(frames[i:i + batch])
                x = torch.from_numpy(self.pre(f)).to(device)
                out[i:i + batch] = self.module(x).double().cpu().numpy()
                if self.base is not None:
                    out[i:i + batch] += self.base.apply(self.lin(torch.from_numpy(f.astype(np.float32)))).double().numpy()
        return out


def _run_train_condition(run_dir, log):
    """Training magnitude / f-value of a run: its training set's metadata, else the directory name."""
    tr = ((log or {}).get("provenance") or {}).get("train") or {}
    d = tr.get("dir")
    meta = {}
    if d and os.path.isfile(os.path.join(d, "metadata.json")):
        with open(os.path.join(d, "metadata.json")) as f:
            meta = json.load(f)
    mag, fv = condition_of(meta, d or "")
    return {"magnitude": mag, "fvalue": fv, "dir": d,
            "metadata_sha256": tr.get("metadata_sha256"), "n_frames": tr.get("n_frames")}


def load_run(run_dir, label=None):
    """CNN from RUN/best.pt (weights, preprocessing state, config) and RUN/log.json."""
    from . import data
    from .export import load_checkpoint
    from .model import count_parameters
    best = os.path.join(run_dir, "best.pt")
    if not os.path.isfile(best):
        raise InputError(f"{run_dir}: no best.pt (train the model first: make train-model)")
    log = {}
    if os.path.isfile(os.path.join(run_dir, "log.json")):
        with open(os.path.join(run_dir, "log.json")) as f:
            log = json.load(f)
    from .gains import GainTable
    ck, model = load_checkpoint(best)
    pre = data.Preprocess.from_state(ck["preprocess"])
    log.setdefault("provenance", ck.get("provenance", {}))
    lb = ck.get("linear_base")
    base = GainTable.from_state(lb["scheduled"]) if lb and ck["config"].get("target") == "residual" else None
    return CNN(label or os.path.basename(os.path.normpath(run_dir)), model, pre, model.cfg.n_modes,
               count_parameters(model), data.sha256_file(best), _run_train_condition(run_dir, log),
               ck.get("config", {}), run_dir, log, base), ck


def manifest_table(manifest, arrays):
    """gains.GainTable of an exported model's linear_base, or None."""
    from .gains import GainTable
    lb = manifest.get("linear_base")
    if not lb:
        return None
    return GainTable(np.asarray(lb["rss_edges_nm"], np.float64), np.asarray(arrays[lb["gains"]], np.float32))


def train_dirs(pv_train):
    """The training set directories a run's provenance names (one set, or the "sets" of several)."""
    pv_train = pv_train or {}
    if pv_train.get("sets"):
        return [s.get("dir") for s in pv_train["sets"]]
    return [pv_train["dir"]] if pv_train.get("dir") else []


def gain_baselines(main, ck, manifest, arrays, calib, n_modes, train_override=None):
    """(per-mode GainTable, scheduled GainTable, note): from the model's linear_base when it has one
    (the per-mode table from its checkpoint's, when the run is given), else fitted on the training
    sets' linear_slopes.npy (the simulator's estimates of their noisy frames) and coeffs.npy."""
    from . import data, gains
    sched = manifest_table(manifest, arrays)
    lb = (ck or {}).get("linear_base")
    if sched is not None and lb:
        return gains.GainTable.from_state(lb["per_mode"]), sched, "the model's linear_base (fitted before training)"
    dirs = [train_override] if train_override else train_dirs((main.log.get("provenance") or {}).get("train"))
    dirs = [d for d in dirs if d and os.path.isfile(os.path.join(d, "linear_slopes.npy"))]
    if not dirs:
        return None, sched, "no gain baselines: the training sets (with linear_slopes.npy) are not there (give --train)"
    try:
        sets = [data.open_dataset(d, calib) for d in dirs]
    except data.CalibrationMismatch as e:
        raise InputError(str(e)) from None
    chat = np.concatenate([np.asarray(d.linear_slopes[:, :n_modes], np.float32) for d in sets])
    truth = np.concatenate([np.asarray(d.coeffs[:, :n_modes], np.float32) for d in sets])
    bins = int((main.config or {}).get("gain_bins", 5))
    note = f"fitted on the {len(chat)} frames of the training set(s) {', '.join(dirs)}"
    return gains.fit_gains(chat, truth, 1), sched or gains.fit_gains(chat, truth, bins), note


def load_manifest_cnn(model_dir, label=None):
    """A torch module built layer by layer from an exported model (BatchNorm already folded), for a
    model without its training run (e.g. codegen's random model)."""
    import torch
    from . import data
    from .export import load_exported, model_hash
    manifest, arrays = load_exported(model_dir)
    inp = manifest["input"]

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.steps = []
            for i, L in enumerate(manifest["layers"]):
                t = L["type"]
                if t in ("conv2d", "linear"):
                    w = torch.nn.Parameter(torch.from_numpy(arrays[L["weight"]].copy()), requires_grad=False)
                    b = (torch.nn.Parameter(torch.from_numpy(arrays[L["bias"]].copy()), requires_grad=False)
                         if L.get("bias") else None)
                    self.register_parameter(f"w{i}", w)
                    if b is not None:
                        self.register_parameter(f"b{i}", b)
                    self.steps.append((t, w, b, L.get("padding", 0)))
                elif t == "relu":
                    self.steps.append((t, None, None, None))
                elif t == "pupil_gather":
                    idx = torch.from_numpy(arrays[L["indices"]].astype(np.int64))
                    self.register_buffer(f"i{i}", idx)
                    self.steps.append((t, idx, None, None))
                else:
                    raise InputError(f"{model_dir}: unknown layer type {t!r}")

        def forward(self, x):
            F = torch.nn.functional
            for t, w, b, p in self.steps:
                if t == "conv2d":
                    x = F.conv2d(x, w, b, padding=p)
                elif t == "relu":
                    x = torch.relu(x)
                elif t == "pupil_gather":
                    x = x.flatten(1).index_select(1, w)
                else:
                    x = F.linear(x.flatten(1), w, b)
            return x

    net = Net()
    base = manifest_table(manifest, arrays) if manifest.get("cnn_output") == "residual" else None
    ref = arrays[manifest["preprocess"]["reference_frame"]]
    pre = data.Preprocess(ref, inp["layout"], "fixed", manifest["preprocess"]["scale"],
                          flux_channel=inp.get("flux_channel"))
    n_params = int(sum(a.size for k, a in arrays.items() if k not in (manifest["preprocess"]["reference_frame"],)
                       and not any(L.get("indices") == k for L in manifest["layers"])))
    return CNN(label or manifest.get("name", os.path.basename(model_dir)), net, pre, manifest["n_modes"],
               n_params, model_hash(model_dir),
               {"magnitude": None, "fvalue": None, "dir": None, "metadata_sha256":
                (manifest.get("provenance") or {}).get("dataset_metadata_sha256")},
               (manifest.get("provenance") or {}).get("train_config") or {}, base=base)


# ---------------------------------------------------------------------------------------------------
# The C library (build/bin/pwfs-reconstruct)

def c_build_info(cli, header=None):
    """What the built CLI holds: model sha256, calibration hash, build hash, storage, read from the
    generated header and checked against the hash string linked into the binary."""
    if not os.path.isfile(cli):
        raise InputError(f"{cli}: not built (run make, or pass --no-c)")
    cands = [header] if header else [os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(cli))), d,
                                                  "pwfsnet.h") for d in ("include", "generated")]
    for h in cands:
        if h and os.path.isfile(h):
            with open(h) as f:
                head = f.read(4096)
            info = {"header": h}
            for key, pat in (("model_name", r"\* model: (.*), sha256"),
                             ("model_sha256", r"\* model: .*sha256 ([0-9a-f]{64})"),
                             ("calib_sha256", r"\* calibration: sha256 ([0-9a-f]{64})"),
                             ("build_hash", r"\* build hash: ([0-9a-f]{64})"), ("options", r"\* options: (.*)")):
                m = re.search(pat, head)
                info[key] = m.group(1).strip() if m else None
            if info["model_sha256"] and info["build_hash"]:
                with open(cli, "rb") as f:
                    blob = f.read()
                if info["build_hash"].encode() not in blob:
                    continue                      # a header of another build; try the next
                info["storage"] = (re.search(r"storage=(\S+)", info["options"] or "") or [None, None])[1]
                return info
    raise InputError(f"{cli}: cannot tell which model it was built from (no generated pwfsnet.h with its "
                     f"build hash); rebuild with make, or pass --no-c")


def run_c(cli, frames_path, path, threads, tmpdir):
    """(modes float64 [N, n], status int32 [N]) from `pwfs-reconstruct --path path`."""
    out = os.path.join(tmpdir, f"c_{path}.npy")
    st = os.path.join(tmpdir, f"c_{path}_status.npy")
    cmd = [cli, "--frames", frames_path, "--out", out, "--path", path, "--threads", str(threads),
           "--status-out", st]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
        raise InputError(f"{' '.join(cmd)}: exit {r.returncode}: {last}")
    modes, status = np.load(out).astype(np.float64), np.load(st)
    os.remove(out)
    os.remove(st)
    return modes, status


def frame_reconstructor_numpy(calib_dir, frames, n_modes, chunk=256):
    """The full-frame linear reconstructor, float64: R_frame (I/sum(I) - I0/sum(I0)) (docs/arithmetic.md
    section 5); None when the calibration has no reconstructor_frame.npy."""
    p = os.path.join(calib_dir, "reconstructor_frame.npy")
    if not os.path.isfile(p):
        return None
    r = np.load(p, mmap_mode="r")[:n_modes].astype(np.float64)             # (n, H*W)
    i0 = np.load(os.path.join(calib_dir, "reference_frame.npy")).astype(np.float64).ravel()
    ref = i0 / i0.sum()
    out = np.empty((len(frames), n_modes))
    for i in range(0, len(frames), chunk):
        f = np.asarray(frames[i:i + chunk], np.float64).reshape(-1, i0.size)
        out[i:i + chunk] = (f / f.sum(1, keepdims=True) - ref) @ r.T
    return out


# ---------------------------------------------------------------------------------------------------
# A cache of the slow outputs (torch and C over whole test sets), keyed by what they depend on

class Cache:
    def __init__(self, root):
        self.root = root

    def _path(self, key):
        h = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
        return os.path.join(self.root, h[:32] + ".npy")

    def get(self, key, make):
        if not self.root:
            return make()
        p = self._path(key)
        if os.path.isfile(p):
            try:
                return np.load(p)
            except (OSError, ValueError):
                pass
        v = make()
        if v is not None:
            os.makedirs(self.root, exist_ok=True)
            tmp = p + f".{os.getpid()}.tmp.npy"
            np.save(tmp, v)
            os.replace(tmp, p)
        return v


# ---------------------------------------------------------------------------------------------------
# Per test set: every estimator's output and residual

LABELS = {"cnn": "CNN", "cnn_torch": "CNN (PyTorch)", "cnn_c": "CNN (C library)",
          "linear": "linear, slopes (simulator)", "slopes_c": "linear, slopes (C library)",
          "frame": "linear, full frame", "ridge": "ridge, reduced intensities",
          "gain_mode": "linear + per-mode gains", "gain_sched": "linear + scheduled gains",
          "sched_c": "linear + scheduled gains (C library)"}


class TestResult:
    def __init__(self, name, dirpath, ds, magnitude, fvalue, n_modes, idx):
        self.name, self.dir, self.ds = name, dirpath, ds
        self.magnitude, self.fvalue = magnitude, fvalue
        self.idx = idx                                                   # frames used (indices)
        self.x = np.asarray(ds.rss_nm[idx], np.float64)                  # RSS of all true modes
        self.truth = np.asarray(ds.coeffs[idx, :n_modes], np.float64)
        self.est, self.res, self.notes, self.checks = {}, {}, [], {}
        p = os.path.join(dirpath, "pupil_flux_fraction.npy")
        self.flux = np.asarray(np.load(p, mmap_mode="r")[idx], np.float64) if os.path.isfile(p) else None
        self.photons_per_frame = ds.metadata.get("photons_per_frame")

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


def _curve_stats(x, y, window=WINDOW):
    if len(x) < window:
        return None
    return moving_average(x, y, window)


# ---------------------------------------------------------------------------------------------------

def evaluate_all(args):
    from . import data
    from . import ridge as ridge_mod
    from .export import export_model, model_hash
    t0 = time.time()
    if not os.path.isfile(os.path.join(args.model, "manifest.json")):
        raise InputError(f"{args.model}: no manifest.json (export the model first: make export-model)")
    try:
        calib = data.open_calibration(args.calib)
    except (FileNotFoundError, ValueError) as e:
        raise InputError(str(e)) from None
    with open(os.path.join(args.model, "manifest.json")) as f:
        manifest = json.load(f)
    mhash = model_hash(args.model)
    prov = manifest.get("provenance") or {}
    named = {v for v in (prov.get("calibration_sha256"), prov.get("calibration_id")) if v}
    fp = manifest.get("calibration_fingerprint")
    if fp is not None:
        # The fingerprint survives rounding and recomputation (another machine, a newer simulator
        # that gives the same numbers): it decides, not the ids.
        why = fingerprint_mismatch(fp, args.calib)
        if why:
            raise InputError(f"{args.calib} is not the calibration model {args.model} was trained on: {why}")
    elif named and not (named & calib.identities):
        raise InputError(f"model {args.model} was trained with calibration "
                         f"{(prov.get('calibration_id') or prov.get('calibration_sha256'))[:16]}, but "
                         f"{args.calib} is calibration {(calib.id or calib.sha256)[:16]}")
    n_modes = int(manifest["n_modes"])

    # The main CNN: the run's checkpoint, which must be the exported model.
    tmp_root = args.tmp_root
    work = tempfile.mkdtemp(prefix="work-", dir=tmp_root)
    ck = None
    if args.run:
        main_cnn, ck = load_run(args.run, "CNN")
        export_model(os.path.join(args.run, "best.pt"), os.path.join(work, "model"), name=manifest.get("name"),
                     onnx=False, calib_dir=args.calib)
        if model_hash(os.path.join(work, "model")) != mhash:
            raise InputError(f"{args.run}/best.pt does not export to {args.model} (another run, or "
                             f"re-trained since the export: make export-model)")
        shutil.rmtree(os.path.join(work, "model"))
        cnn_source = "checkpoint"
    else:
        main_cnn = load_manifest_cnn(args.model, "CNN")
        cnn_source = "manifest"
    main_cnn.ident_model = mhash
    compares = []
    for spec in args.compare or []:
        label, _, rd = spec.partition("=")
        if not rd:
            raise InputError(f"--compare {spec}: expected LABEL=RUN_DIR")
        c, _ = load_run(rd, label)
        compares.append(c)
    from .export import load_exported
    residual = manifest.get("cnn_output") == "residual"
    for c in [main_cnn] + compares:
        c.attach_base(args.calib)
    g_mode, g_sched, gain_note = gain_baselines(main_cnn, ck, manifest, load_exported(args.model)[1], calib,
                                                n_modes, args.train)
    lin = None
    if g_sched is not None:
        from .gains import SlopesLinear
        lin = SlopesLinear(args.calib, n_modes)

    # The C library.
    cinfo = None
    if not args.no_c:
        cinfo = c_build_info(args.cli, args.c_header)
        if cinfo["model_sha256"] != mhash:
            raise InputError(f"{args.cli} is built from model {cinfo['model_name']} "
                             f"({cinfo['model_sha256'][:16]}), not {args.model} ({mhash[:16]}): run "
                             f"`make generate all MODEL={args.model}`, or pass --no-c")
        from codegen.manifest import calib_hash
        ch = calib_hash(args.calib)
        if cinfo["calib_sha256"] != ch:
            raise InputError(f"{args.cli} is built with calibration {str(cinfo['calib_sha256'])[:16]}, not "
                             f"{args.calib} ({ch[:16]}): rebuild with CALIB={args.calib}, or pass --no-c")

    # Test sets.
    tests = []
    for d in find_test_dirs(args.test):
        try:
            ds = data.open_dataset(d, calib)
        except data.CalibrationMismatch as e:
            raise InputError(str(e)) from None
        except (FileNotFoundError, ValueError) as e:
            raise InputError(str(e)) from None
        if ds.coeffs.shape[1] < n_modes:
            raise InputError(f"{d}: {ds.coeffs.shape[1]} modes, the model has {n_modes}")
        mag, fv = condition_of(ds.metadata, d)
        n = len(ds) if args.max_frames <= 0 else min(args.max_frames, len(ds))
        tests.append(TestResult(os.path.basename(os.path.normpath(d)), d, ds, mag, fv, n_modes, np.arange(n)))
    if not tests:
        raise InputError("no test dataset given (--test DIR)")

    # Ridge on the main run's training set.
    rg, ridge_note = None, None
    if not args.no_ridge:
        tr_dir = args.train or main_cnn.train_cond.get("dir")
        va_dir = args.val or ((main_cnn.log.get("provenance") or {}).get("val") or {}).get("dir")
        if tr_dir and os.path.isfile(os.path.join(tr_dir, "metadata.json")):
            try:
                tr = data.open_dataset(tr_dir, calib)
                have_val = va_dir and os.path.isfile(os.path.join(va_dir, "metadata.json"))
                va = data.open_dataset(va_dir, calib) if have_val else None
            except data.CalibrationMismatch as e:
                raise InputError(str(e)) from None
            cache = args.ridge_cache or (os.path.join(args.run, f"ridge_n{n_modes}.npz") if args.run else None)
            rg = ridge_mod.fit_cached(cache, tr, calib, n_modes, va, log=_log)
            rg.info["train_dir"] = os.path.abspath(tr_dir)
        else:
            ridge_note = (f"no ridge baseline: the training set {tr_dir or '(unknown: give --train)'} "
                          f"is not there")

    import torch
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if (args.device == "auto" and torch.cuda.is_available()) else
                          ("cpu" if args.device == "auto" else args.device))
    cache = Cache(None if args.no_cache else args.cache)
    for t in tests:
        _log(f"{t.name}: {t.n} frames (magnitude {t.magnitude}, f-value {t.fvalue})")
        frames = t.ds.frames[:t.n]
        lit = np.asarray(frames).reshape(t.n, -1).sum(1, dtype=np.float64) > 0     # no flux: no input

        def masked(fn, frames=frames, lit=lit):
            """fn on the frames with flux; NaN rows (left out below) for the others."""
            if lit.all():
                return fn(frames)
            out = np.full((len(lit), n_modes), np.nan)
            if lit.any():
                out[lit] = fn(np.asarray(frames)[lit])
            return out

        key = {"ds": t.ds.metadata_sha256, "n": t.n, "frames": t.ds.frames_kind, "n_modes": n_modes}
        est = {}
        if t.ds.linear_slopes is not None:
            est["linear"] = np.asarray(t.ds.linear_slopes[:t.n, :n_modes], np.float64)
        else:
            t.notes.append("no linear_slopes.npy: no simulator slopes baseline")
        est["cnn_torch"] = cache.get({**key, "cnn": main_cnn.ident, "v": 1},
                                     lambda: masked(lambda f: main_cnn.predict(f, device)))
        for c in compares:
            est["cnn:" + c.label] = cache.get({**key, "cnn": c.ident, "v": 1},
                                              lambda c=c: masked(lambda f: c.predict(f, device)))
        if lin is not None:
            def lin_est(f):
                return np.concatenate([lin(torch.from_numpy(np.asarray(f[i:i + 256], np.float32))).numpy()
                                       for i in range(0, len(f), 256)])
            chat = masked(lin_est)
            est["gain_sched"] = g_sched.apply(chat.astype(np.float32)).astype(np.float64)
            if g_mode is not None:
                est["gain_mode"] = g_mode.apply(chat.astype(np.float32)).astype(np.float64)
        if cinfo is not None:
            fpath = os.path.join(t.dir, "frames.npy" if t.ds.frames_kind == "noisy" else "frames_noiseless.npy")
            if t.n < len(t.ds):
                fpath = os.path.join(work, "frames.npy")
                np.save(fpath, np.ascontiguousarray(frames))
            paths = [("hybrid" if residual else "cnn", "cnn_c"), ("slopes", "slopes_c"), ("frame", "frame")]
            if manifest.get("linear_base"):
                paths.append(("slopes_gc", "sched_c"))
            for path, k in paths:
                def make(path=path):
                    m, st = run_c(args.cli, fpath, path, args.c_threads, work)
                    m[st != 0] = np.nan                 # refused frames (saturated, no flux)
                    return m
                est[k] = cache.get({**key, "c": cinfo["build_hash"], "path": path, "v": 1}, make)[:, :n_modes]
            if os.path.isfile(os.path.join(args.calib, "reconstructor_frame.npy")):
                fr = masked(lambda f: frame_reconstructor_numpy(args.calib, f, n_modes))
                both = np.isfinite(fr).all(1) & np.isfinite(est["frame"]).all(1)
                t.checks["frame_c_vs_numpy_max_coeff_nm"] = float(
                    np.max(np.abs(fr[both] - est["frame"][both]), initial=0))
        else:
            fr = masked(lambda f: frame_reconstructor_numpy(args.calib, f, n_modes)) \
                if os.path.isfile(os.path.join(args.calib, "reconstructor_frame.npy")) else None
            if fr is not None:
                est["frame"] = fr
            else:
                t.notes.append("no reconstructor_frame.npy in the calibration: no full-frame baseline")
        if rg is not None:
            est["ridge"] = masked(lambda f: rg.predict(f, calib))
        keep = np.ones(t.n, bool)
        for v in est.values():
            keep &= np.isfinite(v).all(1)
        if not keep.all():
            t.notes.append(f"{int((~keep).sum())} of {t.n} frames without a valid output (no flux, or "
                           f"refused by the C library: saturated, no flux in the pupils): left out of "
                           f"every number and curve")
            t.keep(keep)
        for k, v in est.items():
            t.add(k, v[keep])
        t.add("cnn", t.est["cnn_c"] if "cnn_c" in t.est else t.est["cnn_torch"])
    shutil.rmtree(work, ignore_errors=True)
    return {"tests": tests, "main": main_cnn, "compares": compares, "cinfo": cinfo, "ridge": rg,
            "ridge_note": ridge_note, "n_modes": n_modes, "manifest": manifest, "model_hash": mhash,
            "calib": calib, "cnn_source": cnn_source, "tmp_root": tmp_root, "seconds": time.time() - t0,
            "gain_note": gain_note, "residual": residual,
            "device": str(device)}


# ---------------------------------------------------------------------------------------------------
# Groupings: which models and test sets each figure and table compares

def _same(a, b):
    return a is not None and b is not None and abs(float(a) - float(b)) < 1e-9


def model_list(R):
    """[(estimator key, CNN)], the main model first."""
    return [("cnn", R["main"])] + [("cnn:" + c.label, c) for c in R["compares"]]


def main_fvalue(R):
    fv = R["main"].train_cond.get("fvalue")
    if fv is not None:
        return fv
    fvs = [t.fvalue for t in R["tests"] if t.fvalue is not None]
    return max(set(fvs), key=fvs.count) if fvs else None


def tests_by_magnitude(R, fvalue=None):
    """{magnitude: TestResult} at the main f-value (the first such test set per magnitude)."""
    fv = main_fvalue(R) if fvalue is None else fvalue
    out = {}
    for t in R["tests"]:
        if (fv is None or t.fvalue is None or _same(t.fvalue, fv)) and t.magnitude not in out:
            out[t.magnitude] = t
    return dict(sorted(out.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))


def headline_test(R):
    """The magnitude-8 test set at the main f-value; else the training magnitude's; else the first."""
    by = tests_by_magnitude(R)
    for m in (8.0, R["main"].train_cond.get("magnitude")):
        for k, t in by.items():
            if _same(k, m):
                return t
    return next(iter(by.values()), R["tests"][0])


def find_test(R, magnitude, fvalue):
    for t in R["tests"]:
        if _same(t.magnitude, magnitude) and _same(t.fvalue, fvalue):
            return t
    return None


def magnitude_models(R):
    """Models for the residual-vs-RMS figure: the main one and those trained like it but for the
    magnitude (the paper's models trained on magnitude 8 and 9)."""
    m = R["main"]
    out = []
    for k, c in model_list(R):
        fv_ok = c is m or c.train_cond.get("fvalue") is None or _same(c.train_cond.get("fvalue"), main_fvalue(R))
        if c is m or (fv_ok and c.sample_weights == m.sample_weights
                      and not _same(c.train_cond.get("magnitude"), m.train_cond.get("magnitude"))):
            out.append((k, c))
    return out


def fvalue_groups(R):
    """f-value robustness: models trained at the same magnitude with the same sample weighting (on
    one or several f-values), and the test sets at that magnitude for every f-value there is. []
    when there are not two such test sets."""
    groups = {}
    for k, c in model_list(R):
        mag, fv = c.train_cond.get("magnitude"), c.train_cond.get("fvalue")
        if mag is None or fv is None:
            continue
        groups.setdefault((mag, c.sample_weights), {}).setdefault(fv, (k, c))
    out = []
    for (mag, sw), by_fv in groups.items():
        # Every f-value tested at this magnitude: with models trained on one f-value only, this is
        # still how that model fares on turbulence of other spectral slopes.
        tests = {}
        for t in R["tests"]:
            if _same(t.magnitude, mag) and t.fvalue is not None:
                tests.setdefault(float(t.fvalue), t)
        if len(tests) >= 2:
            out.append({"magnitude": mag, "sample_weights": sw, "models": by_fv, "tests": tests})
    return out


def ablation_groups(R):
    """Sample-weighting ablation: models trained on the same set (magnitude, f-value, layout) with and
    without sample weights, and the test set of that condition."""
    groups = {}
    for k, c in model_list(R):
        mag, fv = c.train_cond.get("magnitude"), c.train_cond.get("fvalue")
        if mag is None or fv is None:
            continue
        g = groups.setdefault((mag, fv, c.config.get("layout")), {})
        g.setdefault(c.sample_weights, (k, c))
    out = []
    for (mag, fv, layout), g in groups.items():
        t = find_test(R, mag, fv)
        if len(g) == 2 and t is not None:
            out.append({"magnitude": mag, "fvalue": fv, "layout": layout, "on": g[True], "off": g[False], "test": t})
    return out


def model_label(c):
    tc = c.train_cond
    bits = []
    if tc.get("magnitude") is not None:
        bits.append(f"m{_mag_key(tc['magnitude'])}")
    if tc.get("fvalue") is not None:
        bits.append(f"p{tc['fvalue']:.1f}")
    if not c.sample_weights:
        bits.append("unweighted")
    return f"{c.label} (trained {' '.join(bits)})" if bits else c.label


# ---------------------------------------------------------------------------------------------------
# Numbers: metrics.json

def _stats(x, y, lo, hi):
    s = window_stats(x, y, lo, hi)
    return {"mean": _num(s["mean"]), "std": _num(s["std"])}, s["n"]


def summarize(R):
    tests, n_modes, main = R["tests"], R["n_modes"], R["main"]
    lo, hi = HEADLINE_WINDOW
    ht = headline_test(R)
    head = {"magnitude": ht.magnitude if ht.magnitude is None or not float(ht.magnitude).is_integer()
            else int(ht.magnitude), "fvalue": ht.fvalue, "test": ht.name, "window_nm": [lo, hi]}
    n = window_stats(ht.x, ht.x, lo, hi)["n"]
    head["n"] = n
    for key, name in (("linear", "linear_nm"), ("cnn", "cnn_nm"), ("ridge", "ridge_nm"), ("frame", "frame_nm"),
                      ("cnn_torch", "cnn_torch_nm"), ("cnn_c", "cnn_c_nm"), ("slopes_c", "slopes_c_nm"),
                      ("gain_mode", "gain_mode_nm"), ("gain_sched", "gain_sched_nm"), ("sched_c", "sched_c_nm")):
        head[name] = _stats(ht.x, ht.res[key], lo, hi)[0] if key in ht.res else {"mean": None, "std": None}
    head["few_frames"] = n < FEW_FRAMES
    if head["linear_nm"]["mean"] and head["cnn_nm"]["mean"] is not None:
        head["reduction"] = 1 - head["cnn_nm"]["mean"] / head["linear_nm"]["mean"]
    for k in ("gain_mode", "gain_sched"):
        if head[k + "_nm"]["mean"] and head["cnn_nm"]["mean"] is not None:
            head[f"ratio_cnn_over_{k}"] = head["cnn_nm"]["mean"] / head[k + "_nm"]["mean"]

    cross = {"8": None, "9": None, "10": None}
    cross_frame, cross_ridge, cross_gain = {}, {}, {}
    for mag, t in tests_by_magnitude(R).items():
        k = _mag_key(mag) or t.name
        if t.n < WINDOW or "linear" not in t.res:
            cross[k] = None
            continue
        cross[k] = crossover(t.x, t.res["linear"], t.res["cnn"], WINDOW)
        if "frame" in t.res:
            cross_frame[k] = crossover(t.x, t.res["frame"], t.res["cnn"], WINDOW)
        if "ridge" in t.res:
            cross_ridge[k] = crossover(t.x, t.res["ridge"], t.res["cnn"], WINDOW)
        if "gain_sched" in t.res:
            cross_gain[k] = crossover(t.x, t.res["gain_sched"], t.res["cnn"], WINDOW)

    c_rss = c_coef = c_curve = None
    s_coef = s_rss = None
    g_rss = None
    if R["cinfo"] is not None:
        c_rss = c_coef = c_curve = 0.0
        s_coef = s_rss = 0.0
        for t in tests:
            c_rss = max(c_rss, float(np.max(np.abs(t.res["cnn_c"] - t.res["cnn_torch"]), initial=0)))
            c_coef = max(c_coef, float(np.max(np.abs(t.est["cnn_c"] - t.est["cnn_torch"]), initial=0)))
            if t.n >= WINDOW:
                a, b = _curve_stats(t.x, t.res["cnn_c"]), _curve_stats(t.x, t.res["cnn_torch"])
                c_curve = max(c_curve, float(np.max(np.abs(a[1] - b[1]))), float(np.max(np.abs(a[2] - b[2]))))
            if "sched_c" in t.res and "gain_sched" in t.res:
                g_rss = max(g_rss or 0.0, float(np.max(np.abs(t.res["sched_c"] - t.res["gain_sched"]), initial=0)))
            if "linear" in t.est:
                s_coef = max(s_coef, float(np.max(np.abs(t.est["slopes_c"] - t.est["linear"]), initial=0)))
                s_rss = max(s_rss, float(np.max(np.abs(t.res["slopes_c"] - t.res["linear"]), initial=0)))

    strehl = None
    if head["linear_nm"]["mean"] is not None and head["cnn_nm"]["mean"] is not None:
        try:
            strehl = strehl_gain(150.0, head["linear_nm"]["mean"], head["cnn_nm"]["mean"])
        except (ValueError, FloatingPointError):
            strehl = None
        if strehl is not None and not np.isfinite(strehl["residual_nm"]):
            strehl = None
    if strehl is not None and head.get("ridge_nm", {}).get("mean") is not None:
        strehl["ridge"] = strehl_gain(150.0, head["linear_nm"]["mean"], head["ridge_nm"]["mean"])

    per_test = {}
    for t in tests:
        d = {"n": t.n, "magnitude": t.magnitude, "fvalue": t.fvalue, "notes": t.notes,
             "mean_residual_nm": {k: _num(v.mean()) for k, v in t.res.items()},
             "window_150_nm": {k: _stats(t.x, v, lo, hi)[0] for k, v in t.res.items()},
             "window_150_n": window_stats(t.x, t.x, lo, hi)["n"]}
        # Ratios of mean residuals, CNN over each gain baseline: over all frames and per 25 nm bin of x.
        for k in ("gain_mode", "gain_sched"):
            if k in t.res:
                bins = {}
                for b0 in np.arange(0, float(np.ceil(max(t.x.max(), 1) / 25) * 25), 25.0):
                    sel = (t.x >= b0) & (t.x < b0 + 25)
                    if sel.sum():
                        bins[f"{b0:.0f}-{b0 + 25:.0f}"] = _num(t.res["cnn"][sel].mean() / t.res[k][sel].mean())
                d[f"ratio_cnn_over_{k}"] = {"all": _num(t.res["cnn"].mean() / t.res[k].mean()), "by_rms_bin": bins}
        if "linear" in t.est:
            eb_c, eb_l = error_by_mode(t.est["cnn"], t.truth, n_modes), error_by_mode(t.est["linear"], t.truth, n_modes)
            ratio = eb_c / np.maximum(eb_l, 1e-30)
            d["error_by_mode_ratio_cnn_over_linear"] = {"modes_0_9": _num(ratio[:10].mean()),
                                                        "all": _num(ratio.mean()), "min": _num(ratio.min())}
        per_test[t.name] = d

    rob = []
    for g in fvalue_groups(R):
        rows = {}
        for fv_test, t in g["tests"].items():
            for fv_model, (k, c) in g["models"].items():
                rows[f"model p{fv_model:.1f} on test p{fv_test:.1f}"] = _stats(t.x, t.res[k], lo, hi)[0]
            rows[f"linear on test p{fv_test:.1f}"] = (_stats(t.x, t.res["linear"], lo, hi)[0]
                                                      if "linear" in t.res else None)
        rob.append({"magnitude": g["magnitude"], "sample_weights": g["sample_weights"],
                    "trained_fvalues": sorted(float(f) for f in g["models"]),
                    "tested_fvalues": sorted(g["tests"]), "window_150_nm": rows})
    abl = []
    for g in ablation_groups(R):
        t = g["test"]
        abl.append({"magnitude": g["magnitude"], "fvalue": g["fvalue"], "test": t.name,
                    "weighted_nm": _stats(t.x, t.res[g["on"][0]], lo, hi)[0],
                    "unweighted_nm": _stats(t.x, t.res[g["off"][0]], lo, hi)[0],
                    "weighted_mean_all_nm": _num(t.res[g["on"][0]].mean()),
                    "unweighted_mean_all_nm": _num(t.res[g["off"][0]].mean())})

    datasets = {t.name: {**t.describe(), "role": "test"} for t in tests}
    pv = main.log.get("provenance") or {}
    for role in ("train", "val"):
        if pv.get(role):
            cond = _run_train_condition(None, {"provenance": {"train": pv[role]}})
            datasets[role] = {"dir": pv[role].get("dir"), "metadata_sha256": pv[role].get("metadata_sha256"),
                              "n_frames": pv[role].get("n_frames"), "role": role,
                              "magnitude": cond["magnitude"], "fvalue": cond["fvalue"]}
    for c in R["compares"]:
        tr = (c.log.get("provenance") or {}).get("train") or {}
        datasets[f"train:{c.label}"] = {"dir": tr.get("dir"), "metadata_sha256": tr.get("metadata_sha256"),
                                        "n_frames": tr.get("n_frames"), "role": f"train of {c.label}",
                                        "magnitude": c.train_cond.get("magnitude"),
                                        "fvalue": c.train_cond.get("fvalue")}
    mf = R["manifest"]
    ok = None if c_rss is None else bool(c_rss < TOLERANCE_NM and (c_curve or 0) < TOLERANCE_NM)
    return {
        "headline": head,
        "crossover_nm": {k: _num(v) for k, v in cross.items()},
        "crossover_vs_frame_nm": {k: _num(v) for k, v in cross_frame.items()},
        "crossover_vs_ridge_nm": {k: _num(v) for k, v in cross_ridge.items()},
        "crossover_vs_gain_sched_nm": {k: _num(v) for k, v in cross_gain.items()},
        "gain_baselines": R.get("gain_note"),
        "c_vs_torch_max_nm": _num(c_rss),
        "c_vs_torch_max_coeff_nm": _num(c_coef),
        "c_vs_torch_max_curve_nm": _num(c_curve),
        "c_vs_torch_ok": ok,
        "c_vs_torch_tolerance_nm": TOLERANCE_NM,
        "slopes_c_vs_simulator": {"max_coeff_nm": _num(s_coef), "max_rss_nm": _num(s_rss)},
        "sched_c_vs_torch_max_rss_nm": _num(g_rss),
        "frame_c_vs_numpy_max_coeff_nm": _num(max((t.checks["frame_c_vs_numpy_max_coeff_nm"] for t in tests
                                                    if "frame_c_vs_numpy_max_coeff_nm" in t.checks), default=None)),
        "strehl_h_band": strehl,
        "model": {"params": int(main.params), "hash": R["model_hash"], "dir": os.path.abspath(R["model_dir"]),
                  "name": mf.get("name"), "layout": (mf.get("input") or {}).get("layout"), "n_modes": n_modes,
                  "source": R["cnn_source"],
                  "checkpoint_sha256": main.ident if R["cnn_source"] == "checkpoint" else None,
                  "train_magnitude": main.train_cond.get("magnitude"), "train_fvalue": main.train_cond.get("fvalue"),
                  "sample_weights": main.sample_weights,
                  "compares": {c.label: {"params": int(c.params), "checkpoint_sha256": c.ident,
                                         "run": os.path.abspath(c.run_dir),
                                         "train_magnitude": c.train_cond.get("magnitude"),
                                         "train_fvalue": c.train_cond.get("fvalue"), "sample_weights": c.sample_weights}
                               for c in R["compares"]}},
        "cnn_output": "C library" if R["cinfo"] is not None else "PyTorch",
        "c_library": None if R["cinfo"] is None else {
            k: R["cinfo"].get(k) for k in ("model_name", "model_sha256", "calib_sha256", "build_hash", "storage")},
        "calibration": {"dir": os.path.abspath(R["calib"].dir), "id": R["calib"].id, "sha256": R["calib"].sha256},
        "datasets": datasets,
        "ridge": None if R["ridge"] is None else {**R["ridge"].info, "lambda": R["ridge"].lam},
        "tests": per_test,
        "fvalue_robustness": rob,
        "weighting_ablation": abl,
        "n_modes": n_modes, "window": WINDOW,
        "paper": {"headline": {"magnitude": 8, "linear_nm": {"mean": 71.0, "std": 9.0},
                               "cnn_nm": {"mean": 44.0, "std": 11.0}},
                  "crossover_nm": PAPER["crossover_nm"], "strehl_h_band": {"linear": 0.722, "cnn": 0.756},
                  "efficiency_gain": 0.10},
        "seconds": round(R["seconds"], 1), "device": R["device"],
    }


# ---------------------------------------------------------------------------------------------------
# report.md

def _f(v, nd=1):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def _ms(d, nd=1):
    if not d or d.get("mean") is None:
        return "n/a"
    return f"{d['mean']:.{nd}f} +/- {_f(d.get('std'), nd)}"


def _g(v):
    return "n/a" if v is None else f"{v:.2g}"


def write_report(path, R, M, figs):
    L = []
    w = L.append
    h, lo_hi = M["headline"], M["headline"]["window_nm"]
    n_modes = R["n_modes"]
    w("# PWFS CNN reconstructor: evaluation report\n")
    w(f"`python -m trainer.evaluate` ({M['seconds']:.0f} s, torch on {M['device']}). Definitions as the "
      f"paper's: x = RSS of the true coefficients (all modes of `rss_nm.npy`), residual = RSS of "
      f"(estimate - truth) over the first {n_modes} modes, curves = moving averages over {WINDOW} frames "
      f"sorted by x with +/- 1 sigma bands. \"CNN\" below is the **{M['cnn_output']}** output.\n")
    if M["c_vs_torch_ok"] is None:
        w("> **C library not evaluated** (`--no-c`): every CNN number is PyTorch's.\n")
    elif M["c_vs_torch_ok"]:
        w(f"> C library vs PyTorch: **agree**, max |RSS_C - RSS_torch| = {_g(M['c_vs_torch_max_nm'])} nm over "
          f"every frame (max |coefficient difference| {_g(M['c_vs_torch_max_coeff_nm'])} nm, max curve "
          f"difference {_g(M['c_vs_torch_max_curve_nm'])} nm) < {TOLERANCE_NM} nm.\n")
    else:
        w(f"> # !!! C LIBRARY AND PYTORCH DISAGREE !!!\n> max |RSS_C - RSS_torch| = "
          f"{_g(M['c_vs_torch_max_nm'])} nm, max curve difference {_g(M['c_vs_torch_max_curve_nm'])} nm, "
          f"max |coefficient difference| {_g(M['c_vs_torch_max_coeff_nm'])} nm: the tolerance is "
          f"{TOLERANCE_NM} nm. The C numbers below are not the model's.\n")

    w(f"## Headline: residual at 150 nm RMS, magnitude {h['magnitude']}\n")
    w(f"Test set `{h['test']}` (f-value {h['fvalue']}), frames with {lo_hi[0]:g} <= x <= {lo_hi[1]:g} nm: "
      f"**n = {h['n']}**." + (f" That is few frames (< {FEW_FRAMES}): the means below are rough, and "
                              f"the standard deviations rougher." if h["few_frames"] else "") + "\n")
    if h["magnitude"] != 8:
        w(f"There is no magnitude-8 test set at f-value {h['fvalue']}; the paper's numbers are for "
          f"magnitude 8.\n")
    w("| reconstructor | ours (nm, mean +/- std) | paper (nm) |\n| --- | --- | --- |")
    w(f"| linear, slopes (simulator) | {_ms(h['linear_nm'])} | 71 +/- 9 |")
    w(f"| CNN ({M['cnn_output']}) | {_ms(h['cnn_nm'])} | 44 +/- 11 |")
    if h["cnn_c_nm"]["mean"] is not None:
        w(f"| CNN (PyTorch) | {_ms(h['cnn_torch_nm'])} | |")
    w(f"| ridge on reduced intensities | {_ms(h['ridge_nm'])} | (not in the paper) |")
    w(f"| linear, full frame | {_ms(h['frame_nm'])} | (not in the paper) |")
    if h["slopes_c_nm"]["mean"] is not None:
        w(f"| linear, slopes (C library) | {_ms(h['slopes_c_nm'])} | |")
    w(f"| linear + per-mode gains | {_ms(h['gain_mode_nm'])} | (not in the paper) |")
    w(f"| linear + scheduled gains | {_ms(h['gain_sched_nm'])} | (not in the paper) |")
    if h["sched_c_nm"]["mean"] is not None:
        w(f"| linear + scheduled gains (C library) | {_ms(h['sched_c_nm'])} | |")
    red = h.get("reduction")
    if red is None:
        w("\nCNN vs linear: n/a (paper: 38 % less residual, \"about 40 %\").\n")
    else:
        w(f"\nCNN vs linear: the CNN's residual is {100 * abs(red):.0f} % {'below' if red >= 0 else 'ABOVE'} "
          f"the linear one's (paper: 38 % below, \"about 40 %\").\n")
    rg = [(k, h.get(f"ratio_cnn_over_{k}")) for k in ("gain_mode", "gain_sched")]
    if any(v is not None for _, v in rg):
        w("CNN over the gain baselines at 150 nm: " + ", ".join(
            f"{LABELS[k]} {_f(v, 3)}" for k, v in rg) + f" (below 1: the CNN is better). Gains: {M['gain_baselines']}.\n")
        for t in R["tests"]:
            r = M["tests"][t.name].get("ratio_cnn_over_gain_sched")
            if r:
                w(f"- `{t.name}`, CNN / scheduled gains, mean residual ratio: all frames {_f(r['all'], 3)}; by RMS "
                  f"bin " + ", ".join(f"{b} {_f(v, 2)}" for b, v in r["by_rms_bin"].items()))
        w("")
    elif M.get("gain_baselines"):
        w(f"- {M['gain_baselines']}.\n")
    s = M["strehl_h_band"]
    w("### H-band Marechal Strehl\n")
    if s:
        w(f"An AO system at 150 nm RMS with the linear reconstructor goes to sqrt(150^2 - "
          f"{h['linear_nm']['mean']:.1f}^2 + {h['cnn_nm']['mean']:.1f}^2) = **{s['residual_nm']:.1f} nm** with "
          f"the CNN: Strehl (1.65 um) **{100 * s['strehl_linear']:.1f} % -> {100 * s['strehl_cnn']:.1f} %** "
          f"({100 * (s['strehl_cnn'] - s['strehl_linear']):+.1f} points), efficiency (~Strehl^2) "
          f"**{100 * s['efficiency_gain']:+.1f} %**. Paper: 139 nm, 72.2 % -> 75.6 %, ~+10 %.")
        if s.get("ridge") and np.isfinite(s["ridge"]["residual_nm"]):
            L[-1] += (f" The ridge baseline in the CNN's place: {s['ridge']['residual_nm']:.1f} nm, "
                      f"{100 * s['ridge']['efficiency_gain']:+.1f} %.")
        w("")
    else:
        w("Not computable (no frames in the window, or a residual above 150 nm).\n")

    w("## Crossover: the RMS above which the CNN beats the linear reconstructor\n")
    w("The last crossing of the two moving averages, after which the CNN stays better (n/a: the CNN is "
      "not better at the top of the data).\n")
    w("| magnitude | vs slopes (ours) | paper | vs full frame | vs ridge | vs scheduled gains |\n"
      "| --- | --- | --- | --- | --- | --- |")
    for k, v in M["crossover_nm"].items():
        have = any(_mag_key(t.magnitude) == k for t in R["tests"])
        if not have and v is None:
            w(f"| {k} | (no test set) | {PAPER['crossover_nm'].get(k, '')} | | | |")
            continue
        w(f"| {k} | {_f(v, 0) + ' nm' if v is not None else 'n/a'} | {PAPER['crossover_nm'].get(k, '')} nm | "
          f"{_f(M['crossover_vs_frame_nm'].get(k), 0)} | {_f(M['crossover_vs_ridge_nm'].get(k), 0)} | "
          f"{_f(M['crossover_vs_gain_sched_nm'].get(k), 0)} |")
    w("")

    w("## Residual by RMS bin\n")
    keys = [k for k in ("linear", "frame", "ridge", "gain_mode", "gain_sched", "cnn") if any(k in t.res for t in R["tests"])]
    cmp_keys = [k for k, _ in model_list(R)[1:]]
    for t in R["tests"]:
        ks = [k for k in keys + cmp_keys if k in t.res]
        w(f"`{t.name}` (magnitude {t.magnitude}, f-value {t.fvalue}, {t.n} frames), mean residual (nm):\n")
        w("| x (nm) | n | " + " | ".join(LABELS.get(k, k) for k in ks) + " |")
        w("| --- | --- | " + " | ".join("---" for _ in ks) + " |")
        top = float(np.ceil(max(t.x.max(), 1) / 25) * 25)
        for lo in np.arange(0, top, 25.0):
            sel = (t.x >= lo) & (t.x < lo + 25)
            if sel.sum() == 0:
                continue
            vals = [t.res[k][sel].mean() for k in ks]
            best = int(np.argmin(vals))
            w(f"| {lo:.0f}-{lo + 25:.0f} | {int(sel.sum())} | " +
              " | ".join((f"**{v:.1f}**" if i == best else f"{v:.1f}") for i, v in enumerate(vals)) + " |")
        for note in t.notes:
            w(f"\n- {note}")
        w("")

    w("## Checks\n")
    if M["c_vs_torch_ok"] is not None:
        src = "the checkpoint" if R["cnn_source"] == "checkpoint" else "a network built from the model's tensors"
        w(f"- CNN, C library vs PyTorch (float32, {src}): max over frames |RSS_C - RSS_torch| = "
          f"{_g(M['c_vs_torch_max_nm'])} nm, max |coefficient difference| = {_g(M['c_vs_torch_max_coeff_nm'])} nm, "
          f"max difference of the moving averages and sigmas = {_g(M['c_vs_torch_max_curve_nm'])} nm "
          f"(tolerance {TOLERANCE_NM} nm): **{'PASS' if M['c_vs_torch_ok'] else 'FAIL'}**.")
        sc = M["slopes_c_vs_simulator"]
        w(f"- Slopes reconstructor, C library vs the simulator's linear_slopes.npy: max |coefficient "
          f"difference| = {_g(sc['max_coeff_nm'])} nm, max |RSS difference| = {_g(sc['max_rss_nm'])} nm "
          f"(the runtime's float arithmetic differs from the simulator's in the last bits, docs/arithmetic.md).")
        if M["sched_c_vs_torch_max_rss_nm"] is not None:
            w(f"- Scheduled-gain base, C library (`--path slopes_gc`) vs torch: max |RSS difference| = "
              f"{_g(M['sched_c_vs_torch_max_rss_nm'])} nm" + (" (the CNN above is `--path hybrid`, base + network)."
                                                             if R.get("residual") else "."))
        if M["frame_c_vs_numpy_max_coeff_nm"] is not None:
            w(f"- Full-frame reconstructor, C library (float32) vs NumPy float64: max |coefficient difference| = "
              f"{_g(M['frame_c_vs_numpy_max_coeff_nm'])} nm.")
        ci = M["c_library"]
        w(f"- C library: model {ci['model_name']} ({ci['model_sha256'][:16]}), build {ci['build_hash'][:16]}, "
          f"storage {ci['storage']}; checked to be built from this model and calibration.")
    else:
        w("- C library not run (`--no-c`); the full-frame baseline is NumPy float64.")
    if R["cnn_source"] == "checkpoint":
        w(f"- The checkpoint `{R['main'].run_dir}/best.pt` exports to the evaluated model byte for byte.")
    w("")

    w("## Inputs\n")
    mm = M["model"]
    w(f"- Model `{mm['dir']}`: {mm['name']}, {mm['layout']} layout, {mm['n_modes']} modes, "
      f"{mm['params']:,} parameters, hash `{mm['hash'][:16]}`; "
      + (f"trained on magnitude {mm['train_magnitude']}, f-value {mm['train_fvalue']}, sample weights "
         f"{'on' if mm['sample_weights'] else 'off'}." if R["cnn_source"] == "checkpoint" else
         "no training run given (--run): its training conditions are unknown."))
    for lab, c in mm["compares"].items():
        w(f"- Compared run `{c['run']}` ({lab}): magnitude {c['train_magnitude']}, f-value {c['train_fvalue']}, "
          f"sample weights {'on' if c['sample_weights'] else 'off'}, {c['params']:,} parameters (PyTorch only).")
    w(f"- Calibration `{M['calibration']['dir']}` ({M['calibration']['id']}).")
    if M["ridge"]:
        rgi = M["ridge"]
        w(f"- Ridge: {rgi['n_train']} training frames of `{rgi.get('train_dir')}`, {rgi['n_pixels']} pixels "
          f"({rgi['pixels']}), reduced intensity x 1000 centred, closed form in float64 ({rgi['form']} normal "
          f"equations), alpha = {rgi['alpha']:g} (lambda = alpha x mean eigenvalue of the Gram matrix) "
          + ("chosen on the validation set." if rgi.get("val_metadata_sha256") else "(no validation set: fixed)."))
    elif R["ridge_note"]:
        w(f"- {R['ridge_note']}.")
    w("\n| dataset | role | magnitude | f-value | frames | metadata sha256 |\n| --- | --- | --- | --- | --- | --- |")
    for name, d in M["datasets"].items():
        w(f"| `{name}` | {d.get('role')} | {d.get('magnitude')} | {d.get('fvalue')} | {d.get('n_frames')} | "
          f"`{(d.get('metadata_sha256') or '')[:16]}` |")
    w("")

    w("## Figures\n")
    for f in figs:
        if f.get("file"):
            w(f"### {f['title']}\n\n![{f['title']}]({f['file']})\n\n{f.get('caption', '')}\n")
    skipped = [f for f in figs if not f.get("file")]
    if skipped:
        w("### Not drawn\n")
        for f in skipped:
            w(f"- {f['title']}: {f['note']}")
        w("")
    if M["fvalue_robustness"]:
        w("## f-value robustness (150 nm window)\n")
        for g in M["fvalue_robustness"]:
            for k, v in g["window_150_nm"].items():
                w(f"- magnitude {g['magnitude']}, {k}: {_ms(v)} nm")
        w("")
    if M["weighting_ablation"]:
        w("## Sample-weighting ablation\n")
        for g in M["weighting_ablation"]:
            w(f"- `{g['test']}`: at 150 nm weighted {_ms(g['weighted_nm'])} vs unweighted "
              f"{_ms(g['unweighted_nm'])} nm; "
              f"over all frames {_f(g['weighted_mean_all_nm'])} vs {_f(g['unweighted_mean_all_nm'])} nm.")
        w("")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


# ---------------------------------------------------------------------------------------------------

def _install(tmp, out):
    """tmp -> out atomically enough: out is either the old report or the new one, never half of one."""
    old = None
    if os.path.exists(out):
        old = out.rstrip("/") + f".old-{os.getpid()}"
        os.rename(out, old)
    os.rename(tmp, out)
    if old:
        shutil.rmtree(old, ignore_errors=True)


def run(args):
    tmp = args.tmp_root = os.path.abspath(args.out).rstrip("/") + f".tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        R = evaluate_all(args)
        R["model_dir"] = args.model
        M = summarize(R)
        from . import figures
        figs = figures.draw_all(R, M, tmp, calib_dir=args.calib)
        M["figures"] = [f["file"] for f in figs if f.get("file")]
        M["not_drawn"] = {f["title"]: f["note"] for f in figs if not f.get("file")}
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump(M, f, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
            f.write("\n")
        write_report(os.path.join(tmp, "report.md"), R, M, figs)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        _install(tmp, args.out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return M


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m trainer.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="exported model directory (manifest.json)")
    ap.add_argument("--run", default=None, help="its training run (best.pt, log.json); without it the CNN "
                                               "is built from the model's tensors")
    ap.add_argument("--calib", required=True)
    ap.add_argument("--test", action="append", required=True,
                    help="a test dataset, or a directory of test_m{mag}_p{fvalue} datasets (repeatable)")
    ap.add_argument("--compare", action="append", default=[], metavar="LABEL=RUN_DIR",
                    help="another training run, evaluated in PyTorch (repeatable): other magnitudes, "
                         "f-values (robustness figure), sample weights off (ablation figure)")
    ap.add_argument("--train", default=None, help="ridge training set (default: the run's)")
    ap.add_argument("--val", default=None, help="ridge validation set (default: the run's)")
    ap.add_argument("--out", default="build/report")
    ap.add_argument("--cli", default="build/bin/pwfs-reconstruct")
    ap.add_argument("--c-header", default=None, help="the generated pwfsnet.h of the CLI's build "
                                                     "(default: beside the CLI's bin/)")
    ap.add_argument("--no-c", action="store_true", help="skip the C library (PyTorch numbers only)")
    ap.add_argument("--c-threads", type=int, default=2)
    ap.add_argument("--no-ridge", action="store_true")
    ap.add_argument("--ridge-cache", default=None, help="default: RUN/ridge_n{n_modes}.npz")
    ap.add_argument("--cache", default="build/eval-cache", help="outputs of torch and C per (model, dataset)")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--max-frames", type=int, default=0, help="first N frames of each test set (0: all)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--device", default="auto")
    args = ap.parse_args(argv)
    try:
        M = run(args)
    except InputError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    h = M["headline"]
    _log(f"report -> {os.path.join(args.out, 'report.md')}")
    print(f"evaluate: magnitude {h['magnitude']}, x in [145, 155] nm (n = {h['n']}): linear "
          f"{_ms(h['linear_nm'])}, CNN {_ms(h['cnn_nm'])}, ridge {_ms(h['ridge_nm'])} nm "
          f"(paper 71 +/- 9 vs 44 +/- 11); crossover "
          f"{', '.join(f'm{k} {_f(v, 0)}' for k, v in M['crossover_nm'].items() if v is not None) or 'n/a'} nm "
          f"(paper 75/85/120); c_vs_torch {_g(M['c_vs_torch_max_nm'])} nm; CNN / scheduled gains at 150 nm "
          f"{_f(h.get('ratio_cnn_over_gain_sched'), 3)}, / per-mode gains {_f(h.get('ratio_cnn_over_gain_mode'), 3)}",
          file=sys.stderr)
    print(f"evaluate: report in {os.path.join(args.out, 'report.md')}")
    if M["c_vs_torch_ok"] is False:
        print(f"evaluate: C LIBRARY AND PYTORCH DISAGREE by {_g(M['c_vs_torch_max_nm'])} nm "
              f"(tolerance {TOLERANCE_NM} nm)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
