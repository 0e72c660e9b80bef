"""Reader and validator of the exported model format (docs/model-format.md) and of the calibration
directory (sim_ref/README.md). Every problem raises InputError with one line naming the file and the
field; nothing is half-read."""
import hashlib
import json
import math
import os

import numpy as np

SUPPORTED_LAYERS = ("conv2d", "relu", "pupil_gather", "linear")
CALIB_FILES = ("valid_pixels", "reference_frame", "reference_slopes", "reconstructor_slopes",
               "reconstructor_frame")


class InputError(ValueError):
    """A bad model or calibration directory; str() is the one-line message."""


def _npy_name(d, name, where):
    if not isinstance(name, str) or not name.endswith(".npy") or os.path.basename(name) != name:
        raise InputError(f"{where}: tensor file must be a plain '<name>.npy' inside the model directory, "
                         f"not {name!r}")
    path = os.path.join(d, name)
    if not os.path.isfile(path):
        raise InputError(f"{where}: {path} does not exist")
    return path


def _load(path, where, dtype, shape=None, ndim=None):
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:                                    # corrupt or not a .npy
        raise InputError(f"{where}: cannot read {path}: {e}") from None
    if a.dtype != np.dtype(dtype):
        raise InputError(f"{where}: {os.path.basename(path)} is {a.dtype}, expected {np.dtype(dtype)}")
    if ndim is not None and a.ndim != ndim:
        raise InputError(f"{where}: {os.path.basename(path)} has shape {a.shape}, expected {ndim} dimensions")
    if shape is not None and tuple(a.shape) != tuple(shape):
        raise InputError(f"{where}: {os.path.basename(path)} has shape {a.shape}, expected {tuple(shape)}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {os.path.basename(path)} holds NaN or Inf")
    return np.ascontiguousarray(a)


def _int(v, where, lo=1):
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise InputError(f"{where}: must be an integer >= {lo}, not {v!r}")
    return v


def referenced_npy(obj, out=None):
    """The .npy names of the manifest in document order, each once (the model-hash order)."""
    out = [] if out is None else out
    if isinstance(obj, dict):
        for v in obj.values():
            referenced_npy(v, out)
    elif isinstance(obj, list):
        for v in obj:
            referenced_npy(v, out)
    elif isinstance(obj, str) and obj.endswith(".npy") and obj not in out:
        out.append(obj)
    return out


def model_hash(d):
    """SHA-256 of manifest.json followed by every referenced .npy file's bytes, in manifest order."""
    h = hashlib.sha256()
    with open(os.path.join(d, "manifest.json"), "rb") as f:
        raw = f.read()
    h.update(raw)
    for name in referenced_npy(json.loads(raw)):
        path = os.path.join(d, name)
        if os.path.basename(name) != name or not os.path.isfile(path):      # a key load_model does not read
            raise InputError(f"{os.path.join(d, 'manifest.json')}: {name!r} is not a '<name>.npy' file in the "
                             f"model directory ({path} does not exist)")
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def load_model(d):
    """-> dict with name, layout, frame_h/w, input (c, h, w), frame_channels (1 or 4), flux_channel
    (None or its values and float32 constants), scale, reference_frame, layers, n_modes, sha256.
    Layers carry their arrays; shapes are checked against the running tensor shape."""
    mpath = os.path.join(d, "manifest.json")
    if not os.path.isfile(mpath):
        raise InputError(f"{mpath} does not exist (MODEL must be a model directory)")
    try:
        with open(mpath) as f:
            m = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{mpath}: not valid JSON: {e}") from None
    w = f"{mpath}"
    if not isinstance(m, dict) or m.get("format") != "pwfs-model":
        raise InputError(f"{w}: 'format' must be \"pwfs-model\"")
    if m.get("version") != 1:
        raise InputError(f"{w}: unsupported version {m.get('version')!r} (this generator reads version 1)")
    inp, pre = m.get("input"), m.get("preprocess")
    if not isinstance(inp, dict) or not isinstance(pre, dict):
        raise InputError(f"{w}: 'input' and 'preprocess' must be objects")
    layout = inp.get("layout")
    if layout not in ("full", "quadrants"):
        raise InputError(f"{w}: input.layout must be \"full\" or \"quadrants\", not {layout!r}")
    c, h, wd = (_int(inp.get(k), f"{w}: input.{k}") for k in ("channels", "height", "width"))
    scale = pre.get("scale")
    if not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise InputError(f"{w}: preprocess.scale must be a positive number, not {scale!r}")
    i0 = _load(_npy_name(d, pre.get("reference_frame"), f"{w}: preprocess.reference_frame"),
               f"{w}: preprocess.reference_frame", np.float32, ndim=2)
    fh, fw = i0.shape
    if not i0.sum(dtype=np.float64) > 0:
        raise InputError(f"{w}: preprocess.reference_frame must have a positive sum")
    flux = _flux_channel(inp.get("flux_channel", None), float(scale), f"{w}: input.flux_channel")
    frame_c = 1 if layout == "full" else 4          # the frame's planes; a flux plane comes after them
    want = (frame_c + (flux is not None),) + ((fh, fw) if layout == "full" else (fh // 2, fw // 2))
    if layout == "quadrants" and (fh % 2 or fw % 2):
        raise InputError(f"{w}: quadrant layout needs an even frame, reference frame is {fh}x{fw}")
    if (c, h, wd) != want:
        plus = " plus the flux_channel plane" if flux is not None else ""
        raise InputError(f"{w}: input is {c}x{h}x{wd} but a {layout} layout of the {fh}x{fw} reference "
                         f"frame{plus} is {want[0]}x{want[1]}x{want[2]}")
    n_modes = _int(m.get("n_modes"), f"{w}: n_modes")
    raw_layers = m.get("layers")
    if not isinstance(raw_layers, list) or not raw_layers:
        raise InputError(f"{w}: 'layers' must be a non-empty list")
    shape = ("tensor", c, h, wd)          # or ("vector", n)
    layers = []
    for i, L in enumerate(raw_layers):
        if not isinstance(L, dict):
            raise InputError(f"{w}: layers[{i}] must be an object")
        kind = L.get("type")
        lw = f"{w}: layers[{i}] {L.get('name', '?')!r}"
        if kind not in SUPPORTED_LAYERS:
            raise InputError(f"{lw}: unsupported layer type {kind!r} (supported: {', '.join(SUPPORTED_LAYERS)})")
        out = {"type": kind, "name": str(L.get("name", f"layer{i}")), "torch": L.get("torch")}
        if kind == "conv2d":
            if shape[0] != "tensor":
                raise InputError(f"{lw}: conv2d after a vector-valued layer")
            cin = _int(L.get("in_channels"), f"{lw}: in_channels")
            cout = _int(L.get("out_channels"), f"{lw}: out_channels")
            k = _int(L.get("kernel"), f"{lw}: kernel")
            pad = _int(L.get("padding"), f"{lw}: padding", lo=0)
            if cin != shape[1]:
                raise InputError(f"{lw}: in_channels {cin} but the incoming tensor has {shape[1]} channels")
            if k % 2 != 1 or pad != (k - 1) // 2:
                raise InputError(f"{lw}: only stride-1 'same' convolutions are supported "
                                 f"(odd kernel, padding (kernel-1)/2); got kernel {k}, padding {pad}")
            out["weight"] = _load(_npy_name(d, L.get("weight"), f"{lw}: weight"), f"{lw}: weight",
                                  np.float32, shape=(cout, cin, k, k))
            out["bias"] = None if L.get("bias") is None else _load(
                _npy_name(d, L["bias"], f"{lw}: bias"), f"{lw}: bias", np.float32, shape=(cout,))
            out.update(cin=cin, cout=cout, kernel=k, pad=pad)
            shape = ("tensor", cout, shape[2], shape[3])
        elif kind == "relu":
            pass
        elif kind == "pupil_gather":
            if shape[0] != "tensor":
                raise InputError(f"{lw}: pupil_gather needs a C x H x W tensor input")
            idx = _load(_npy_name(d, L.get("indices"), f"{lw}: indices"), f"{lw}: indices", np.int32, ndim=1)
            total = shape[1] * shape[2] * shape[3]
            if idx.size == 0 or idx.min() < 0 or idx.max() >= total:
                raise InputError(f"{lw}: indices must lie in [0, {total}) for the {shape[1]}x{shape[2]}x{shape[3]} "
                                 f"tensor (got [{idx.min() if idx.size else '-'}, {idx.max() if idx.size else '-'}])")
            out["indices"] = idx
            shape = ("vector", int(idx.size))
        elif kind == "linear":
            n_in = _int(L.get("in_features"), f"{lw}: in_features")
            n_out = _int(L.get("out_features"), f"{lw}: out_features")
            have = shape[1] if shape[0] == "vector" else shape[1] * shape[2] * shape[3]
            if n_in != have:
                raise InputError(f"{lw}: in_features {n_in} but the incoming value has {have} elements")
            out["weight"] = _load(_npy_name(d, L.get("weight"), f"{lw}: weight"), f"{lw}: weight",
                                  np.float32, shape=(n_out, n_in))
            out["bias"] = None if L.get("bias") is None else _load(
                _npy_name(d, L["bias"], f"{lw}: bias"), f"{lw}: bias", np.float32, shape=(n_out,))
            out.update(n_in=n_in, n_out=n_out, flatten=shape[0] == "tensor")
            shape = ("vector", n_out)
        layers.append(out)
    if shape != ("vector", n_modes):
        raise InputError(f"{w}: the last layer gives {shape[1:]} but n_modes is {n_modes}")
    return {"name": str(m.get("name", "model")), "layout": layout, "frame_h": fh, "frame_w": fw,
            "input": (c, h, wd), "scale": float(scale), "reference_frame": i0, "layers": layers,
            "n_modes": n_modes, "sha256": model_hash(d), "dir": d, "frame_channels": frame_c, "flux_channel": flux,
            "calibration_fingerprint": m.get("calibration_fingerprint")}


def _flux_channel(fc, scale, where):
    """input.flux_channel -> None, or dict with reference_total_adu F and max M (the JSON doubles) and
    their float32 constants k = RN32(F / scale) and max32 = RN32(M) (docs/arithmetic.md section 2),
    which must be finite and > 0 too: the runtime's plane value then is."""
    if fc is None:
        return None
    if not isinstance(fc, dict):
        raise InputError(f"{where} must be an object {{\"reference_total_adu\": F, \"max\": M}}, not {fc!r}")
    unknown = sorted(set(fc) - {"reference_total_adu", "max"})
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (keys: reference_total_adu, max)")
    vals = {}
    for key in ("reference_total_adu", "max"):
        v = fc.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
            raise InputError(f"{where}.{key} must be a finite number > 0, not {v!r}")
        vals[key] = float(v)
    with np.errstate(over="ignore", under="ignore"):
        k, max32 = np.float32(vals["reference_total_adu"] / scale), np.float32(vals["max"])
    for key, v32 in (("reference_total_adu", k), ("max", max32)):
        if not (np.isfinite(v32) and v32 > 0):
            what = "reference_total_adu / preprocess.scale" if key == "reference_total_adu" else "max"
            raise InputError(f"{where}.{key} is {vals[key]!r}: {what} in float32 ({float(v32)!r}) is not finite "
                             f"and > 0")
    return {"reference_total_adu": vals["reference_total_adu"], "max": vals["max"], "k": k, "max32": max32}


def load_calibration(d, frame_shape=None):
    """-> dict of the calibration arrays the linear paths need, checked for shape and consistency."""
    if not os.path.isdir(d):
        raise InputError(f"{d} is not a directory (CALIB must be a calibration directory)")
    w = d
    paths = {}
    for n in CALIB_FILES:
        p = os.path.join(d, n + ".npy")
        if not os.path.isfile(p):
            raise InputError(f"{w}: {n}.npy is missing")
        paths[n] = p
    i0 = _load(paths["reference_frame"], w, np.float32, ndim=2)
    if frame_shape is not None and tuple(i0.shape) != tuple(frame_shape):
        raise InputError(f"{w}: reference_frame is {i0.shape[0]}x{i0.shape[1]} but the model's frame is "
                         f"{frame_shape[0]}x{frame_shape[1]}")
    if not i0.sum(dtype=np.float64) > 0:
        raise InputError(f"{w}: reference_frame must have a positive sum")
    npx = i0.size
    valid = _load(paths["valid_pixels"], w, np.int32, ndim=2)
    if valid.shape[0] != 4 or valid.shape[1] == 0:
        raise InputError(f"{w}: valid_pixels has shape {valid.shape}, expected (4, n_valid)")
    if valid.min() < 0 or valid.max() >= npx:
        raise InputError(f"{w}: valid_pixels must lie in [0, {npx})")
    n_valid = valid.shape[1]
    rs = _load(paths["reference_slopes"], w, np.float32, shape=(2 * n_valid,))
    r_s = _load(paths["reconstructor_slopes"], w, np.float32, ndim=2)
    if r_s.shape[1] != 2 * n_valid:
        raise InputError(f"{w}: reconstructor_slopes has shape {r_s.shape}, expected (n_modes, {2 * n_valid})")
    r_f = _load(paths["reconstructor_frame"], w, np.float32, shape=(r_s.shape[0], npx))
    return {"reference_frame": i0, "valid_pixels": valid, "reference_slopes": rs,
            "reconstructor_slopes": r_s, "reconstructor_frame": r_f, "n_modes": r_s.shape[0],
            "n_valid": n_valid, "sha256": calib_hash(d), "dir": d}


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
