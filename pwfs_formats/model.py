"""The exported model directory (docs/model-format.md, version 1): manifest.json and the .npy
tensors it names. Three ways in: `read_manifest` (the JSON, format and version checked),
`load_exported` (the JSON and its arrays as stored, for code that walks the layers itself) and
`load_model` (everything checked: layer types, shapes chained through the layers, dtypes, finite
values, index ranges, the flux channel, the linear base). One way out: `write_model`. Every
problem is one FormatError line naming the file and the field; nothing is half-read."""
import filecmp
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field

import numpy as np

from .errors import FormatError
from .fields import int_at_least, load_npy, npy_path
from .linear_base import LinearBase, read_linear_base
from .quadrant import LAYOUTS

FORMAT, VERSION = "pwfs-model", 1
SUPPORTED_LAYERS = ("conv2d", "relu", "pupil_gather", "linear")
MANIFEST = "manifest.json"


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
    """SHA-256 of manifest.json's bytes followed by every referenced .npy file's bytes, in manifest
    document order: the model's identity in generated C, ONNX and evaluation records."""
    d = os.fspath(d)
    h = hashlib.sha256()
    with open(os.path.join(d, MANIFEST), "rb") as f:
        raw = f.read()
    h.update(raw)
    for name in referenced_npy(json.loads(raw)):
        path = os.path.join(d, name)
        if os.path.basename(name) != name or not os.path.isfile(path):      # a key load_model does not read
            raise FormatError(f"{os.path.join(d, MANIFEST)}: {name!r} is not a '<name>.npy' file in the "
                              f"model directory ({path} does not exist)")
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def read_manifest(d):
    """-> the manifest as a dict, refused unless it is a pwfs-model version 1 JSON object."""
    mpath = os.path.join(os.fspath(d), MANIFEST)
    if not os.path.isfile(mpath):
        raise FormatError(f"{mpath} does not exist (MODEL must be a model directory)")
    try:
        with open(mpath) as f:
            m = json.load(f)
    except json.JSONDecodeError as e:
        raise FormatError(f"{mpath}: not valid JSON: {e}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise FormatError(f"{mpath}: 'format' must be \"{FORMAT}\"")
    if m.get("version") != VERSION:
        raise FormatError(f"{mpath}: unsupported version {m.get('version')!r} (this generator reads version 1)")
    return m


def load_exported(d):
    """-> (manifest dict, {name: array} of every referenced .npy, as stored)."""
    d = os.fspath(d)
    manifest = read_manifest(d)
    where = os.path.join(d, MANIFEST)
    arrays = {fn: np.load(npy_path(d, fn, where)) for fn in referenced_npy(manifest)}
    return manifest, arrays


@dataclass(frozen=True)
class FluxChannel:
    """input.flux_channel: F and M as the JSON doubles, and their float32 constants
    k = RN32(F / scale) and max32 = RN32(M) (docs/arithmetic.md section 2)."""
    reference_total_adu: float
    max: float
    k: np.float32
    max32: np.float32


@dataclass(frozen=True)
class Layer:
    """One checked layer; the fields of its type are set, the others None. conv2d: weight
    (cout, cin, k, k), bias, cin, cout, kernel, pad. pupil_gather: indices int32. linear: weight
    (n_out, n_in), bias, n_in, n_out, flatten (it reads a C x H x W tensor flattened)."""
    type: str
    name: str
    torch: str = None
    weight: np.ndarray = None
    bias: np.ndarray = None
    indices: np.ndarray = None
    cin: int = None
    cout: int = None
    kernel: int = None
    pad: int = None
    n_in: int = None
    n_out: int = None
    flatten: bool = None


@dataclass(frozen=True)
class Model:
    """A checked model. input is (C, H, W) of the network; frame_channels the frame's planes (1 or
    4), the flux plane (when flux_channel) after them."""
    dir: str
    name: str
    layout: str
    frame_h: int
    frame_w: int
    input: tuple
    frame_channels: int
    flux_channel: FluxChannel
    scale: float
    reference_frame: np.ndarray
    layers: list
    n_modes: int
    linear_base: LinearBase
    calibration_fingerprint: dict
    provenance: dict
    model_hash: str
    manifest: dict = field(repr=False, default=None)


def load_model(d):
    """-> the checked Model of directory d (see the module's docstring)."""
    d = os.fspath(d)
    m = read_manifest(d)
    w = os.path.join(d, MANIFEST)
    inp, pre = m.get("input"), m.get("preprocess")
    if not isinstance(inp, dict) or not isinstance(pre, dict):
        raise FormatError(f"{w}: 'input' and 'preprocess' must be objects")
    layout = inp.get("layout")
    if layout not in LAYOUTS:
        raise FormatError(f"{w}: input.layout must be \"full\" or \"quadrants\", not {layout!r}")
    c, h, wd = (int_at_least(inp.get(k), f"{w}: input.{k}") for k in ("channels", "height", "width"))
    scale = pre.get("scale")
    if not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise FormatError(f"{w}: preprocess.scale must be a positive number, not {scale!r}")
    i0 = load_npy(npy_path(d, pre.get("reference_frame"), f"{w}: preprocess.reference_frame"),
                  f"{w}: preprocess.reference_frame", np.float32, ndim=2)
    fh, fw = i0.shape
    if not i0.sum(dtype=np.float64) > 0:
        raise FormatError(f"{w}: preprocess.reference_frame must have a positive sum")
    flux = read_flux_channel(inp.get("flux_channel", None), float(scale), f"{w}: input.flux_channel")
    frame_c = 1 if layout == "full" else 4          # the frame's planes; a flux plane comes after them
    want = (frame_c + (flux is not None),) + ((fh, fw) if layout == "full" else (fh // 2, fw // 2))
    if layout == "quadrants" and (fh % 2 or fw % 2):
        raise FormatError(f"{w}: quadrant layout needs an even frame, reference frame is {fh}x{fw}")
    if (c, h, wd) != want:
        plus = " plus the flux_channel plane" if flux is not None else ""
        raise FormatError(f"{w}: input is {c}x{h}x{wd} but a {layout} layout of the {fh}x{fw} reference "
                          f"frame{plus} is {want[0]}x{want[1]}x{want[2]}")
    n_modes = int_at_least(m.get("n_modes"), f"{w}: n_modes")
    layers = _read_layers(m.get("layers"), d, w, (c, h, wd), n_modes)
    base = read_linear_base(m, d, n_modes, w)
    return Model(d, str(m.get("name", "model")), layout, fh, fw, (c, h, wd), frame_c, flux, float(scale), i0,
                 layers, n_modes, base, m.get("calibration_fingerprint"), m.get("provenance"), model_hash(d), m)


def _read_layers(raw_layers, d, w, chw, n_modes):
    if not isinstance(raw_layers, list) or not raw_layers:
        raise FormatError(f"{w}: 'layers' must be a non-empty list")
    shape = ("tensor",) + tuple(chw)          # or ("vector", n)
    layers = []
    for i, L in enumerate(raw_layers):
        if not isinstance(L, dict):
            raise FormatError(f"{w}: layers[{i}] must be an object")
        kind = L.get("type")
        lw = f"{w}: layers[{i}] {L.get('name', '?')!r}"
        if kind not in SUPPORTED_LAYERS:
            raise FormatError(f"{lw}: unsupported layer type {kind!r} (supported: {', '.join(SUPPORTED_LAYERS)})")
        out = {"type": kind, "name": str(L.get("name", f"layer{i}")), "torch": L.get("torch")}
        if kind == "conv2d":
            if shape[0] != "tensor":
                raise FormatError(f"{lw}: conv2d after a vector-valued layer")
            cin = int_at_least(L.get("in_channels"), f"{lw}: in_channels")
            cout = int_at_least(L.get("out_channels"), f"{lw}: out_channels")
            k = int_at_least(L.get("kernel"), f"{lw}: kernel")
            pad = int_at_least(L.get("padding"), f"{lw}: padding", lo=0)
            if cin != shape[1]:
                raise FormatError(f"{lw}: in_channels {cin} but the incoming tensor has {shape[1]} channels")
            if k % 2 != 1 or pad != (k - 1) // 2:
                raise FormatError(f"{lw}: only stride-1 'same' convolutions are supported "
                                  f"(odd kernel, padding (kernel-1)/2); got kernel {k}, padding {pad}")
            out["weight"] = load_npy(npy_path(d, L.get("weight"), f"{lw}: weight"), f"{lw}: weight",
                                     np.float32, shape=(cout, cin, k, k))
            out["bias"] = None if L.get("bias") is None else load_npy(
                npy_path(d, L["bias"], f"{lw}: bias"), f"{lw}: bias", np.float32, shape=(cout,))
            out.update(cin=cin, cout=cout, kernel=k, pad=pad)
            shape = ("tensor", cout, shape[2], shape[3])
        elif kind == "pupil_gather":
            if shape[0] != "tensor":
                raise FormatError(f"{lw}: pupil_gather needs a C x H x W tensor input")
            idx = load_npy(npy_path(d, L.get("indices"), f"{lw}: indices"), f"{lw}: indices", np.int32, ndim=1)
            total = shape[1] * shape[2] * shape[3]
            if idx.size == 0 or idx.min() < 0 or idx.max() >= total:
                raise FormatError(f"{lw}: indices must lie in [0, {total}) for the {shape[1]}x{shape[2]}x{shape[3]} "
                                  f"tensor (got [{idx.min() if idx.size else '-'}, {idx.max() if idx.size else '-'}])")
            out["indices"] = idx
            shape = ("vector", int(idx.size))
        elif kind == "linear":
            n_in = int_at_least(L.get("in_features"), f"{lw}: in_features")
            n_out = int_at_least(L.get("out_features"), f"{lw}: out_features")
            have = shape[1] if shape[0] == "vector" else shape[1] * shape[2] * shape[3]
            if n_in != have:
                raise FormatError(f"{lw}: in_features {n_in} but the incoming value has {have} elements")
            out["weight"] = load_npy(npy_path(d, L.get("weight"), f"{lw}: weight"), f"{lw}: weight",
                                     np.float32, shape=(n_out, n_in))
            out["bias"] = None if L.get("bias") is None else load_npy(
                npy_path(d, L["bias"], f"{lw}: bias"), f"{lw}: bias", np.float32, shape=(n_out,))
            out.update(n_in=n_in, n_out=n_out, flatten=shape[0] == "tensor")
            shape = ("vector", n_out)
        layers.append(Layer(**out))
    if shape != ("vector", n_modes):
        raise FormatError(f"{w}: the last layer gives {shape[1:]} but n_modes is {n_modes}")
    return layers


def read_flux_channel(fc, scale, where):
    """input.flux_channel -> None or FluxChannel, whose float32 constants must be finite and > 0
    too: the runtime's plane value then is."""
    if fc is None:
        return None
    if not isinstance(fc, dict):
        raise FormatError(f"{where} must be an object {{\"reference_total_adu\": F, \"max\": M}}, not {fc!r}")
    unknown = sorted(set(fc) - {"reference_total_adu", "max"})
    if unknown:
        raise FormatError(f"{where}: unknown key {unknown[0]!r} (keys: reference_total_adu, max)")
    vals = {}
    for key in ("reference_total_adu", "max"):
        v = fc.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
            raise FormatError(f"{where}.{key} must be a finite number > 0, not {v!r}")
        vals[key] = float(v)
    with np.errstate(over="ignore", under="ignore"):
        k, max32 = np.float32(vals["reference_total_adu"] / scale), np.float32(vals["max"])
    for key, v32 in (("reference_total_adu", k), ("max", max32)):
        if not (np.isfinite(v32) and v32 > 0):
            what = "reference_total_adu / preprocess.scale" if key == "reference_total_adu" else "max"
            raise FormatError(f"{where}.{key} is {vals[key]!r}: {what} in float32 ({float(v32)!r}) is not finite "
                              f"and > 0")
    return FluxChannel(vals["reference_total_adu"], vals["max"], k, max32)


def write_model(out_dir, manifest, tensors, finish=None):
    """Writes manifest (a dict) and tensors ({file name: array}, stored little-endian) as a model
    directory: into out_dir + ".tmp", then `finish(tmp_dir)` (e.g. an ONNX file beside them), then
    swapped in, so a reader never sees a half-written model. When every file equals what out_dir
    holds, out_dir is left alone (its times too: make does not regenerate from it)."""
    out_dir = os.path.abspath(out_dir)
    tmp = out_dir + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for fname, a in tensors.items():
        np.save(os.path.join(tmp, fname), np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")))
    with open(os.path.join(tmp, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=2)
        f.write("\n")
    if finish is not None:
        finish(tmp)
    if _same_files(tmp, out_dir):
        shutil.rmtree(tmp)
    else:
        shutil.rmtree(out_dir, ignore_errors=True)
        os.replace(tmp, out_dir)
    return out_dir


def _same_files(a, b):
    if not os.path.isdir(b) or sorted(os.listdir(a)) != sorted(os.listdir(b)):
        return False
    names = os.listdir(a)
    return filecmp.cmpfiles(a, b, names, shallow=False)[0] == names
