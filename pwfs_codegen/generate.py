"""Model + calibration -> build/generated/<prefix>.h, <prefix>.c, <prefix>_weights.S, <prefix>_weights.bin.

Prepare-time work happens here, once: validation, BatchNorm is already folded by the trainer, ReLU
is fused into the conv before it, weights are re-laid for the kernels, the workspace is planned.
The runtime then only computes. Output is deterministic: the same inputs and options give
byte-identical files (no timestamps, no absolute paths), and files whose content is unchanged are
not rewritten, so make does not rebuild them.
"""
import hashlib
import math
import os

import jinja2
import numpy as np

from . import GENERATOR_VERSION
from . import layout as L
from .emit import array_body, c_name, c_string, check_prefix, float_literal
from .fingerprint import mismatch as fingerprint_mismatch
from .linear_base import parse_gate, plan_gated, plan_hybrid, plan_slopes_gc
from .manifest import InputError, load_calibration, load_model

PATHS = ("cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated")    # pwfsrec_path order
BLOB_MIN_ELEMENTS = 65536      # larger arrays go into the binary blob instead of C source
TEMPLATES = os.path.join(os.path.dirname(__file__), "templates")


class Arrays:
    """Named constant arrays: small ones as C initialisers, large ones as slices of one blob."""

    def __init__(self, prefix):
        self.prefix, self.c, self.blob, self._blob_bytes = prefix, [], [], 0
        self.names = set()

    def add(self, name, arr, comment=""):
        name = f"{self.prefix}_{name}"
        assert name not in self.names, name
        self.names.add(name)
        arr = np.ascontiguousarray(arr)
        ctype = {np.dtype(np.float32): "float", np.dtype(np.int32): "int32_t",
                 np.dtype(np.uint16): "uint16_t", np.dtype(np.uint32): "uint32_t"}[arr.dtype]
        entry = {"name": name, "ctype": ctype, "n": int(arr.size), "comment": comment}
        if arr.size >= BLOB_MIN_ELEMENTS:
            raw = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
            entry.update(offset=self._blob_bytes, nbytes=len(raw), raw=raw)
            pad = (-len(raw)) % 64
            self._blob_bytes += len(raw) + pad
            entry["pad"] = pad
            self.blob.append(entry)
        else:
            entry["body"] = array_body(arr)
            self.c.append(entry)
        return name

    def blob_bytes(self):
        return b"".join(e["raw"] + b"\0" * e["pad"] for e in self.blob)


def _ref(i0, scale):
    s0 = math.fsum(i0.astype(np.float64).reshape(-1))
    return ((scale * i0.astype(np.float64)) / s0).astype(np.float32)


def _flux_plane(model, prefix):
    """The PRE_CNN op's flux plane (input.flux_channel), or None: its channel (the last input one,
    after the frame's) and the names and exact literals of its constants (docs/arithmetic.md
    section 2), which the header defines."""
    fc = model.flux_channel
    if fc is None:
        return None
    P = prefix.upper()
    return {"plane": model.frame_channels, "plane_name": f"{P}_FLUX_PLANE",
            "k": float_literal(fc.k), "k_name": f"{P}_FLUX_K", "max": float_literal(fc.max32),
            "max_name": f"{P}_FLUX_MAX", "reference_total_adu": repr(fc.reference_total_adu),
            "max_json": repr(fc.max), "scale": repr(model.scale)}


F32, BF16X2 = "PWFSREC_T_F32", "PWFSREC_T_BF16X2"     # pwfsrec_tensor_format


def _conv_formats(model, conv_precision):
    """{conv layer index: [in_format, out_format]} (docs/arithmetic.md section 4b). fp32: all F32.
    bf16: a conv reading the output of the conv before it (directly or through the ReLU fused into
    that one) reads BF16X2 channel pairs, which that conv stores; the first conv keeps the fp32
    chain on the fp32 preprocessed frame (measured on the shipped model at 150 nm: 0.048 nm RSS
    change of its modes against fp32, 0.145 nm with that conv in bf16 too), and the last conv,
    which feeds the gather or the linear, stores F32. A BF16X2 tensor may reach only a bf16 conv:
    a standalone ReLU between two convs (the kernels' ReLU works on floats) is refused."""
    layers = model.layers
    convs = [i for i, lay in enumerate(layers) if lay.type == "conv2d"]
    fmt = {i: [F32, F32] for i in convs}
    if conv_precision == "fp32":
        return fmt
    for a, b in zip(convs, convs[1:]):
        between = layers[a + 1:b]            # only relus: a conv never follows a vector (load_model)
        rest = between[1:] if between and between[0].type == "relu" else between
        if rest:
            raise InputError(f"{os.path.join(model.dir, 'manifest.json')}: layer {rest[0].name!r}: a standalone "
                             f"{rest[0].type} between convs {layers[a].name!r} and {layers[b].name!r}, whose "
                             f"tensor --conv-precision bf16 stores as bf16 channel pairs that only a bf16 conv "
                             f"reads; use --conv-precision fp32")
        fmt[a][1], fmt[b][0] = BF16X2, BF16X2
    return fmt


def _format_note(fmt, lay, consumer):
    """The generated op's comment on its tensor formats (bf16 generation only)."""
    fin = ("BF16X2 (bf16 channel pairs; the bf16 chain, odd channel first)" if fmt[0] == BF16X2
           else "F32 (the fp32 chain)")
    fout = (f"BF16X2 (rounded to bf16 at the store, {(lay.cout + 1) // 2} pair planes, for {consumer})"
            if fmt[1] == BF16X2 else f"F32 (for {consumer})")
    return f"--conv-precision bf16: in {fin}, out {fout}; docs/arithmetic.md section 4b"


def _plan_cnn(model, arr, storage, prefix, conv_precision="fp32"):
    c_in, h, w = model.input
    convs = [l for l in model.layers if l.type == "conv2d"]
    halo = max([l.pad for l in convs], default=0)
    c_max = max([c_in] + [l.cout for l in convs])
    g = L.geometry(c_in, h, w, halo)
    formats = _conv_formats(model, conv_precision)
    # Two ping-pong tensor buffers of c_max planes each. A BF16X2 tensor (--conv-precision bf16)
    # takes ceil(C / 2) planes of plane_stride 32-bit words, the same geometry and halos, so fewer
    # than an F32 tensor of C channels and within the same buffer: the plan does not change.
    tensor_floats = L.align(c_max * g["plane_stride"])
    bufs = [0, tensor_floats]
    vec_base = 2 * tensor_floats
    vec_cap = max([(l.n_in or 0) for l in model.layers] + [(l.n_out or 0) + 16 for l in model.layers]
                  + [int(l.indices.size) for l in model.layers if l.type == "pupil_gather"])
    vec_cap = L.align(vec_cap + 16)
    vecs = [vec_base, vec_base + vec_cap]
    end = vec_base + 2 * vec_cap

    supports = L.conv_supports(model.layers, (h, w))
    ref = arr.add("cnn_ref", _ref(model.reference_frame, model.scale),
                  "ref_cnn[p] = RN32(1000 I0[p] / fsum(I0)), docs/arithmetic.md section 2")
    ops = [{"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_CNN", "name": "preprocess", "torch": None,
            "in": 0, "out": bufs[0], "ref": ref, "scale": float_literal(np.float32(model.scale)),
            "layout": "PWFSREC_LAYOUT_FULL" if model.layout == "full" else "PWFSREC_LAYOUT_QUADRANTS",
            "geom": dict(g, c=c_in), "flux": _flux_plane(model, prefix)}]
    cur, cur_kind, cur_c, vi = 0, "tensor", c_in, 0
    layers = model.layers
    i = 0
    while i < len(layers):
        lay = layers[i]
        nm = c_name(lay.name)
        if lay.type == "conv2d":
            fuse = i + 1 < len(layers) and layers[i + 1].type == "relu"
            out = 1 - cur
            fmt = formats[i]
            w16 = None
            if fmt[0] == BF16X2:
                try:
                    tabs = L.conv_bf16_weights(lay.weight, lay.bias)
                except ValueError as e:           # bf16 range
                    raise InputError(f"{os.path.join(model.dir, 'manifest.json')}: layer {lay.name!r}: {e}") from None
                cin2 = tabs["cin_even"]
                pad_note = f", channel {lay.cin} the +0 padding" if cin2 != lay.cin else ""
                wo = arr.add(f"{nm}_w_oihw", tabs["w_oihw"],
                             f"{lay.name}: [cout][cin'][k][k], cin' = {cin2}: bf16 values widened{pad_note}")
                wb = arr.add(f"{nm}_w_blocked", tabs["w_blocked"],
                             f"{lay.name}: channel groups {L.channel_groups(lay.cout)}, [cin'][k][k][group], bf16 values")
                w16 = arr.add(f"{nm}_w_bf16x2", tabs["w_bf16x2"],
                              f"{lay.name}: channel groups {L.channel_groups(lay.cout)}, [cin'/2][k][k][group] "
                              f"words: bf16 of channel 2j low, 2j+1 high")
                b = (arr.add(f"{nm}_bias", tabs["bias"], f"{lay.name} (subnormals stored as +0)")
                     if lay.bias is not None else None)
            else:
                wo = arr.add(f"{nm}_w_oihw", lay.weight, f"{lay.name}: [cout][cin][k][k]")
                wb = arr.add(f"{nm}_w_blocked", L.conv_blocked(lay.weight),
                             f"{lay.name}: channel groups {L.channel_groups(lay.cout)}, [cin][k][k][group]")
                b = arr.add(f"{nm}_bias", lay.bias, lay.name) if lay.bias is not None else None
            nxt = i + 2 if fuse else i + 1
            consumer = f"{layers[nxt].type} {layers[nxt].name!r}" if nxt < len(layers) else "the output"
            offs, masks = L.tile_list(g, supports[i])
            n_sup = int(supports[i].sum())
            sup = (f"support: {n_sup} of {h * w} pixels ({100.0 * n_sup / (h * w):.1f} %), "
                   f"{offs.size} 16-pixel tiles ({L.LANES * offs.size / max(n_sup, 1):.3f} x its pixels in lanes)")
            to = arr.add(f"{nm}_tile_offset", offs, f"{lay.name} {sup}: plane offset of each tile")
            tm = arr.add(f"{nm}_tile_mask", masks, f"{lay.name} {sup}: bit l set = pixel offset + l is computed")
            ops.append({"tpl": "op_conv2d", "type": "PWFSREC_OP_CONV2D", "name": lay.name,
                        "torch": lay.torch, "in": bufs[cur], "out": bufs[out], "geom": dict(g, c=lay.cout),
                        "cin": lay.cin, "cout": lay.cout, "kernel": lay.kernel, "pad": lay.pad,
                        "relu": int(fuse), "w_oihw": wo, "w_blocked": wb, "bias": b, "tile_offset": to,
                        "tile_mask": tm, "n_tiles": int(offs.size), "support": sup,
                        "relu_name": layers[i + 1].name if fuse else None,
                        # bf16 generation only: the fp32 op stays as it was (byte-identical C; the
                        # fields' zero defaults are F32, F32, NULL)
                        "in_format": fmt[0] if conv_precision == "bf16" else None, "out_format": fmt[1],
                        "w_bf16x2": w16,
                        "format_note": _format_note(fmt, lay, consumer) if conv_precision == "bf16" else None})
            cur, cur_c = out, lay.cout
            i += 2 if fuse else 1
            continue
        if lay.type == "relu":
            at = bufs[cur] if cur_kind == "tensor" else vecs[vi]
            count = cur_c * g["plane_stride"] if cur_kind == "tensor" else L.align(cur_c)
            ops.append({"tpl": "op_relu", "type": "PWFSREC_OP_RELU", "name": lay.name, "torch": lay.torch,
                        "in": at, "out": at, "count": count})
        elif lay.type == "pupil_gather" or (lay.type == "linear" and cur_kind == "tensor"):
            # a linear straight after a tensor reads it flattened: an implicit gather of every pixel
            idx = lay.indices if lay.type == "pupil_gather" else np.arange(cur_c * h * w, dtype=np.int32)
            gname = lay.name if lay.type == "pupil_gather" else lay.name + "_flatten"
            tab = arr.add(f"{c_name(gname)}_index", L.padded_offsets(idx, dict(g, c=cur_c)),
                          f"{gname}: offsets into the padded tensor, manifest order")
            ops.append({"tpl": "op_gather", "type": "PWFSREC_OP_GATHER", "name": gname, "torch": lay.torch,
                        "in": bufs[cur], "out": vecs[0], "index": tab, "n": int(idx.size)})
            cur_kind, vi, cur_c = "vector", 0, int(idx.size)
            if lay.type == "pupil_gather":
                i += 1
                continue
        if lay.type == "linear":
            try:
                blocked, nb = L.rows16(lay.weight, storage)
            except ValueError as e:           # storage range
                raise InputError(f"{os.path.join(model.dir, 'manifest.json')}: layer {lay.name!r}: {e}") from None
            wn = arr.add(f"{nm}_w_rows16", blocked, f"{lay.name}: [{nb}][{lay.n_in}][16] {storage}")
            b = arr.add(f"{nm}_bias", lay.bias, lay.name) if lay.bias is not None else None
            ops.append({"tpl": "op_linear", "type": "PWFSREC_OP_LINEAR", "name": lay.name,
                        "torch": lay.torch, "in": vecs[vi], "out": vecs[1 - vi], "n_in": lay.n_in,
                        "n_out": lay.n_out, "n_blocks": nb, "wtype": _wtype(storage), "w_rows16": wn,
                        "lin_bias": b})
            vi, cur_c = 1 - vi, lay.n_out
        i += 1
    return {"ops": ops, "out": ops[-1]["out"], "n_out": model.n_modes, "end": end}


def _wtype(storage):
    return {"fp32": "PWFSREC_W_F32", "fp16": "PWFSREC_W_F16", "bf16": "PWFSREC_W_BF16"}[storage]


def _plan_linear(kind, calib, arr, storage, base):
    """The linear paths work above `base`, the end of the CNN's region: the CNN keeps the zero halos
    of its padded tensors between calls, so nothing else may write there."""
    r = getattr(calib, "reconstructor_" + kind)
    n_modes, n_in = r.shape
    blocked, nb = L.rows16(r, storage)
    x_off = L.align(base)
    out_off = x_off + L.align(n_in)
    wn = arr.add(f"{kind}_R_rows16", blocked, f"reconstructor_{kind}.npy: [{nb}][{n_in}][16] {storage}")
    if kind == "frame":
        s0 = math.fsum(calib.reference_frame.astype(np.float64).reshape(-1))
        ref = arr.add("frame_ref", (calib.reference_frame.astype(np.float64) / s0).astype(np.float32),
                      "ref_frame[p] = RN32(I0[p] / fsum(I0)), docs/arithmetic.md section 2")
        pre = {"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_FRAME", "name": "preprocess_frame",
               "torch": None, "in": 0, "out": x_off, "ref": ref, "scale": float_literal(np.float32(1.0)),
               "geom": {"c": 1, "h": calib.reference_frame.shape[0], "w": calib.reference_frame.shape[1],
                        "halo": 0, "row_stride": calib.reference_frame.shape[1], "plane_stride": 0}}
    else:
        ref = arr.add("slopes_ref", calib.reference_slopes, "reference_slopes.npy [Sx..., Sy...]")
        valid = arr.add("slopes_valid", calib.valid_pixels, "valid_pixels.npy [4][n_valid], pupils I1..I4")
        pre = {"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_SLOPES", "name": "preprocess_slopes",
               "torch": None, "in": 0, "out": x_off, "ref": ref, "valid": valid,
               "n_valid": calib.n_valid, "scale": float_literal(np.float32(1.0))}
    lin = {"tpl": "op_linear", "type": "PWFSREC_OP_LINEAR", "name": f"reconstructor_{kind}", "torch": None,
           "in": x_off, "out": out_off, "n_in": n_in, "n_out": n_modes, "n_blocks": nb,
           "wtype": _wtype(storage), "w_rows16": wn, "lin_bias": None}
    tables = {"R": wn, "wtype": _wtype(storage), "ref": pre["ref"], "valid": pre.get("valid")}
    return {"ops": [pre, lin], "out": out_off, "n_out": n_modes, "end": out_off + nb * 16, "tables": tables}


def options_line(prefix, storage, saturation_adu, conv_precision="fp32", gate=None):
    """The generator's options as the header, pwfsrec_model.options and the build hash state them.
    conv=bf16 and gate_rss_nm=LO,HI are appended only when given, so builds without them keep their
    hashes."""
    line = f"prefix={prefix} storage={storage} saturation_adu={int(saturation_adu)}"
    if conv_precision == "bf16":
        line += " conv=bf16"
    if gate is not None:
        line += " gate_rss_nm=" + ":".join(f"{lo:g},{hi:g}" for lo, hi in gate)
    return line


def make_build_hash(model_sha, calib_sha, options):
    """Identity of one generated build: generator version, model, calibration, options."""
    return hashlib.sha256("\n".join([GENERATOR_VERSION, model_sha, calib_sha or "-", options]).encode()).hexdigest()


def generate(model_dir, calib_dir, out_dir, prefix="pwfsnet", storage="fp32", saturation_adu=65535,
             conv_precision="fp32", gate=None):
    """gate: None, or (lo_nm, hi_nm) (or the --gate-rss-nm text) for the hybrid_gated path."""
    check_prefix(prefix)
    if gate is not None and not isinstance(gate, tuple):
        gate = parse_gate(gate)
    elif gate is not None and gate and not isinstance(gate[0], tuple):
        gate = (tuple(gate),)
    if storage not in ("fp32", "fp16", "bf16"):
        raise InputError(f"--storage must be fp32, fp16 or bf16, not {storage!r}")
    if conv_precision not in ("fp32", "bf16"):
        raise InputError(f"--conv-precision must be fp32 or bf16, not {conv_precision!r}")
    if not (1 <= int(saturation_adu) <= 65536):
        raise InputError(f"--saturation-adu must be in 1..65536, not {saturation_adu}")
    model = load_model(model_dir)
    calib = load_calibration(calib_dir, (model.frame_h, model.frame_w)) if calib_dir else None
    if calib is not None and model.calibration_fingerprint is not None:
        why = fingerprint_mismatch(model.calibration_fingerprint, calib_dir)
        if why:
            raise InputError(f"{calib_dir} is not the calibration {model_dir} was trained on: {why}; "
                             f"give its CALIB, or recompute it with `make calibrate` from this tree "
                             f"(the same KL basis on every machine)")
    arr = Arrays(prefix)
    programs = {"cnn": _plan_cnn(model, arr, storage, prefix, conv_precision)}
    if calib is not None:
        for kind in ("slopes", "frame"):
            try:
                programs[kind] = _plan_linear(kind, calib, arr, storage, programs["cnn"]["end"])
            except ValueError as e:           # storage range
                raise InputError(f"{calib_dir}: reconstructor_{kind}: {e}") from None
    base = model.linear_base
    if base is not None and calib is not None:
        programs["slopes_gc"] = plan_slopes_gc(base, calib, programs["slopes"]["tables"], arr, storage,
                                               programs["cnn"]["end"], model_dir, calib_dir)
        if base.cnn_output == "residual":
            programs["hybrid"] = plan_hybrid(programs["slopes_gc"], programs["cnn"])
            if gate is not None:
                programs["hybrid_gated"] = plan_gated(programs["hybrid"], programs["slopes_gc"], gate, base, arr)
    if gate is not None and "hybrid_gated" not in programs:
        raise InputError(f"--gate-rss-nm needs a hybrid path: a model with a residual network "
                         f"(cnn_output \"residual\") and a calibration ({model_dir})")
    ws_floats = max(p["end"] for p in programs.values())
    options = options_line(prefix, storage, saturation_adu, conv_precision, gate)
    build_hash = make_build_hash(model.model_hash, calib.calib_hash if calib else None, options)
    ctx = {
        "prefix": prefix, "PREFIX": prefix.upper(), "version": GENERATOR_VERSION, "options": options,
        "model": model, "calib": calib, "programs": programs, "arrays": arr, "storage": storage,
        "workspace_bytes": 4 * ws_floats, "saturation_adu": int(saturation_adu), "build_hash": build_hash,
        "name_literal": c_string(model.name), "c_string": c_string, "flux": programs["cnn"]["ops"][0]["flux"],
        "n_modes": {k: programs[k]["n_out"] if k in programs else 0 for k in PATHS}, "paths": PATHS,
        "gain_flux": next((o for o in programs["slopes_gc"]["ops"] if o["tpl"] == "op_gain" and o["n_flux_bins"] > 1),
                          None) if "slopes_gc" in programs else None,
        "gain_shape": next((o for o in programs["slopes_gc"]["ops"] if o["tpl"] == "op_gain" and o["shape"]),
                           None) if "slopes_gc" in programs else None,
    }
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    files = {
        f"{prefix}.h": env.get_template("model.h.j2").render(**ctx),
        f"{prefix}.c": env.get_template("model.c.j2").render(**ctx),
        f"{prefix}_weights.S": env.get_template("weights.S.j2").render(**ctx),
    }
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, text in files.items():
        written += _write_if_changed(os.path.join(out_dir, name), text.encode())
    written += _write_if_changed(os.path.join(out_dir, f"{prefix}_weights.bin"), arr.blob_bytes())
    return {"files": sorted(list(files) + [f"{prefix}_weights.bin"]), "written": written,
            "model_sha256": model.model_hash, "build_hash": build_hash, "workspace_bytes": 4 * ws_floats,
            "blob_bytes": len(arr.blob_bytes())}


def _write_if_changed(path, data):
    if os.path.isfile(path):
        with open(path, "rb") as f:
            if f.read() == data:
                return []
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return [os.path.basename(path)]
