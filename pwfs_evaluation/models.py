"""The reconstructors evaluated beside the linear one: CNNs from a training run's checkpoint or from an
exported model alone, the slopes reconstructor with per-mode and scheduled gains, the full-frame
linear reconstructor in NumPy."""
import json
import os

import numpy as np

from pwfs_formats import calibration_array, load_exported, model_hash, read_metadata

from .records import InputError
from .testsets import condition_of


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
        self.precision = None     # (storage, conv_precision) of a C build it stands for (load_manifest_cnn)

    @property
    def sample_weights(self):
        return bool(self.config.get("sample_weights", True))

    def attach_base(self, calib_dir):
        if self.base is not None:
            from pwfs_trainer.gains import SlopesLinear
            self.lin = SlopesLinear(calib_dir, self.n_modes)
            if self.precision is not None:      # the slopes rows as the library stores them
                import torch
                from pwfs_codegen.golden import round_storage
                r = round_storage(self.lin.R.cpu().numpy().astype(np.float32), self.precision[0])
                self.lin.R = torch.from_numpy(r.astype(np.float64)).to(self.lin.R.device)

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
                    out[i:i + batch] += self.base.apply(*self.lin.with_scale(torch.from_numpy(f.astype(np.float32)))).double().numpy()
        return out


def run_train_condition(run_dir, log):
    """Training magnitude / f-value of a run: its training set's metadata, else the directory name."""
    tr = ((log or {}).get("provenance") or {}).get("train") or {}
    d = tr.get("dir")
    meta = read_metadata(d, "dataset") if d and os.path.isfile(os.path.join(d, "metadata.json")) else {}
    mag, fv = condition_of(meta, d or "")
    return {"magnitude": mag, "fvalue": fv, "dir": d,
            "metadata_sha256": tr.get("metadata_sha256"), "n_frames": tr.get("n_frames")}


def load_run(run_dir, label=None):
    """CNN from RUN/best.pt (weights, preprocessing state, config) and RUN/log.json."""
    from pwfs_trainer import data
    from pwfs_trainer.export import load_checkpoint
    from pwfs_trainer.model import count_parameters
    best = os.path.join(run_dir, "best.pt")
    if not os.path.isfile(best):
        raise InputError(f"{run_dir}: no best.pt (train the model first: make train-model)")
    log = {}
    if os.path.isfile(os.path.join(run_dir, "log.json")):
        with open(os.path.join(run_dir, "log.json")) as f:
            log = json.load(f)
    from pwfs_trainer.gains import GainTable
    ck, model = load_checkpoint(best)
    pre = data.Preprocess.from_state(ck["preprocess"])
    log.setdefault("provenance", ck.get("provenance", {}))
    lb = ck.get("linear_base")
    base = GainTable.from_state(lb["scheduled"]) if lb and ck["config"].get("target") == "residual" else None
    return CNN(label or os.path.basename(os.path.normpath(run_dir)), model, pre, model.cfg.n_modes,
               count_parameters(model), data.sha256_file(best), run_train_condition(run_dir, log),
               ck.get("config", {}), run_dir, log, base), ck


def manifest_table(manifest, arrays):
    """gains.GainTable of an exported model's linear_base, or None."""
    from pwfs_trainer.gains import GainTable
    lb = manifest.get("linear_base")
    if not lb:
        return None
    fe, se = lb.get("flux_scale_edges"), lb.get("shape_edges")
    return GainTable(np.asarray(lb["rss_edges_nm"], np.float64), np.asarray(arrays[lb["gains"]], np.float32),
                     None if fe is None else np.asarray(fe, np.float32),
                     None if se is None else int(lb["shape_from_mode"]),
                     None if se is None else np.asarray(se, np.float64))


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
    from pwfs_trainer import data, gains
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


def _bf16(x):
    """x rounded to bf16 (to nearest even), subnormal results to signed zero: a BF16X2 tensor's values
    (docs/arithmetic.md section 4b)."""
    import torch
    y = x.to(torch.bfloat16).to(x.dtype)
    return torch.where(y.abs() < 2.0 ** -126, y * 0.0, y)


def load_manifest_cnn(model_dir, label=None, precision=None):
    """A torch module built layer by layer from an exported model (BatchNorm already folded), for a
    model without its training run (e.g. codegen's random model). precision: None (float32, the
    weights as stored) or (storage, conv_precision) of a C library build, whose rounding the module then
    applies (docs/arithmetic.md sections 2 and 4b): linear weights and the base's slopes rows in
    `storage`, and with bf16 convs every conv after the first with bf16 weights on its input rounded to
    bf16. The C library is checked against that to float32 rounding, not to the precision's."""
    import torch
    from pwfs_trainer import data
    from pwfs_codegen.golden import round_storage
    manifest, arrays = load_exported(model_dir)
    inp = manifest["input"]
    storage, conv_precision = precision or ("fp32", "fp32")
    convs = [i for i, L in enumerate(manifest["layers"]) if L["type"] == "conv2d"]
    bf16_convs = set(convs[1:]) if conv_precision == "bf16" else set()      # the first conv stays fp32

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.steps = []
            for i, L in enumerate(manifest["layers"]):
                t = L["type"]
                if t in ("conv2d", "linear"):
                    wa = np.array(arrays[L["weight"]], np.float32)
                    bf16_in = i in bf16_convs
                    if t == "linear" or bf16_in:
                        wa = round_storage(wa, storage if t == "linear" else "bf16")
                    w = torch.nn.Parameter(torch.from_numpy(wa), requires_grad=False)
                    b = (torch.nn.Parameter(torch.from_numpy(arrays[L["bias"]].copy()), requires_grad=False)
                         if L.get("bias") else None)
                    self.register_parameter(f"w{i}", w)
                    if b is not None:
                        self.register_parameter(f"b{i}", b)
                    self.steps.append((t, w, b, (L.get("padding", 0), bf16_in)))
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
                    x = F.conv2d(_bf16(x) if p[1] else x, w, b, padding=p[0])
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
    cnn = CNN(label or manifest.get("name", os.path.basename(model_dir)), net, pre, manifest["n_modes"],
              n_params, model_hash(model_dir),
              {"magnitude": None, "fvalue": None, "dir": None, "metadata_sha256":
               (manifest.get("provenance") or {}).get("dataset_metadata_sha256")},
              (manifest.get("provenance") or {}).get("train_config") or {}, base=base)
    if precision is not None:
        cnn.precision = (storage, conv_precision)
        cnn.ident = f"{cnn.ident}:{storage}:{conv_precision}"
    return cnn


def frame_reconstructor_numpy(calib_dir, frames, n_modes, chunk=256):
    """The full-frame linear reconstructor, float64: R_frame (I/sum(I) - I0/sum(I0)) (docs/arithmetic.md
    section 5); None when the calibration has no reconstructor_frame.npy."""
    p = os.path.join(calib_dir, "reconstructor_frame.npy")
    if not os.path.isfile(p):
        return None
    r = calibration_array(calib_dir, "reconstructor_frame", mmap=True)[:n_modes].astype(np.float64)   # (n, H*W)
    i0 = calibration_array(calib_dir, "reference_frame").astype(np.float64).ravel()
    ref = i0 / i0.sum()
    out = np.empty((len(frames), n_modes))
    for i in range(0, len(frames), chunk):
        f = np.asarray(frames[i:i + chunk], np.float64).reshape(-1, i0.size)
        out[i:i + chunk] = (f / f.sum(1, keepdims=True) - ref) @ r.T
    return out
