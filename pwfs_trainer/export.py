"""Exports a trained checkpoint to the model format (docs/model-format.md, version 1) and to ONNX.

    python -m pwfs_trainer.export --ckpt RUN/best.pt --out MODEL_DIR [--name NAME] [--no-onnx] [--calib DIR]

MODEL_DIR gets manifest.json (with the fingerprint of the calibration it was trained on,
pwfs_codegen/fingerprint.py), the tensors as .npy (BatchNorm folded into the convs), and model.onnx
(the same network from the same arrays; input x float32 [batch, C, H, W] = the preprocessed frame,
output modes [batch, n_modes]). Deterministic: the same checkpoint gives byte-identical files (no
timestamps; provenance comes from the checkpoint, not from the time of export).
A network trained on the residual of the gain-scheduled slopes estimate (train.py target=residual)
also gets linear_gains.npy and the manifest's "linear_base" and "cnn_output": "residual"; its ONNX
graph is the network alone (the residual).
The format itself (reading, writing, model_hash) is pwfs_formats'; also here is a plain NumPy
forward of an exported model, the reference the tests and the evaluation hold the other paths against.
"""
import argparse
import os
import sys

import numpy as np
import torch

from pwfs_codegen.fingerprint import fingerprint
from pwfs_formats import FORMAT, VERSION, calibration_array, load_exported, model_hash, sha256_file, write_model  # noqa: F401
from pwfs_formats.quadrant import split as split_quadrants

from .model import ModelConfig, PWFSNet
from .config import RUN_CONTROL


def fold_batchnorm(conv, bn):
    """Conv weight (O, I, k, k) and bias (O,) with an eval-mode BatchNorm after it folded in:
    y = g (conv(x) + b - mean) / sqrt(var + eps) + beta. Computed in float64, rounded once."""
    w = conv.weight.detach().double()
    b = conv.bias.detach().double() if conv.bias is not None else torch.zeros(w.shape[0], dtype=torch.float64)
    if bn is not None:
        s = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)   # (O,)
        w = w * s[:, None, None, None]
        b = (b - bn.running_mean.double()) * s + bn.bias.detach().double()
    return w.float().contiguous().numpy(), b.float().numpy()


def load_checkpoint(path):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = PWFSNet(ModelConfig(**ck["model_args"]))
    model.load_state_dict(ck["model"])
    return ck, model.eval()


def export_model(ckpt_path, out_dir, name=None, onnx=True, calib_dir=None):
    ck, model = load_checkpoint(ckpt_path)
    cfg = model.cfg
    calib_fp = calibration_fingerprint(ck, calib_dir, cfg.n_modes)
    if ck["preprocess"]["scaling"] != "fixed":
        raise ValueError(f"{ckpt_path}: {ck['preprocess']['scaling']}-wise scaling cannot be exported; "
                         f"model format v1 carries only the fixed scale (train with scaling=fixed)")
    name = name or ("paper_cnn" if cfg.layout == "full" else "quadrant_cnn")
    tensors = {"reference_frame.npy": np.asarray(ck["preprocess"]["reference_frame"], np.float32)}
    layers = []
    convs = [(blk.conv, blk.bn, f"blocks.{i}.conv") for i, blk in enumerate(model.blocks)]
    convs.append((model.proj, None, "proj"))
    for i, (conv, bn, tname) in enumerate(convs, 1):
        w, b = fold_batchnorm(conv, bn)
        tensors[f"conv{i}.weight.npy"], tensors[f"conv{i}.bias.npy"] = w, b
        layers.append({"name": f"conv{i}", "type": "conv2d", "in_channels": int(w.shape[1]),
                       "out_channels": int(w.shape[0]), "kernel": int(w.shape[2]),
                       "padding": (int(w.shape[2]) - 1) // 2, "weight": f"conv{i}.weight.npy",
                       "bias": f"conv{i}.bias.npy",
                       "torch": tname + (" + " + tname.replace("conv", "bn") if bn is not None else "")})
        if i < len(convs):
            layers.append({"name": f"relu{i}", "type": "relu"})
    tensors["mask_indices.npy"] = model.mask.indices.numpy().astype(np.int32)
    layers.append({"name": "mask", "type": "pupil_gather", "indices": "mask_indices.npy", "torch": "mask"})
    tensors["fc.weight.npy"] = model.fc.weight.detach().float().contiguous().numpy()
    layers.append({"name": "fc", "type": "linear", "in_features": cfg.n_mask,
                   "out_features": cfg.n_modes, "weight": "fc.weight.npy", "bias": None, "torch": "fc"})
    pv = ck["provenance"]
    manifest = {
        "format": FORMAT, "version": VERSION, "name": name,
        "input": dict({"layout": cfg.layout, "channels": cfg.in_channels, "height": cfg.height,
                       "width": cfg.width},
                      **({"flux_channel": dict(ck["preprocess"]["flux_channel"])}
                         if ck["preprocess"].get("flux_channel") else {})),
        "preprocess": {"scale": float(ck["preprocess"]["scale"]), "reference_frame": "reference_frame.npy"},
        "layers": layers,
        "n_modes": cfg.n_modes,
        "calibration_fingerprint": calib_fp,
        "provenance": {
            "dataset_metadata_sha256": pv["train"]["metadata_sha256"],
            "validation_metadata_sha256": pv["val"]["metadata_sha256"],
            "calibration_sha256": pv["calibration"]["sha256"],    # of its metadata.json
            "calibration_id": pv["calibration"].get("id"),        # pwfs-sim's own name for it
            # Run control (threads, step limits) does not change the result, so it stays out: an
            # interrupted-and-resumed run exports the same bytes as an uninterrupted one.
            "train_config": {k: v for k, v in ck["config"].items() if k not in RUN_CONTROL},
            "code_version": pv.get("code_version_at_start", pv["code_version"]),
            "torch_version": pv["torch_version"],
            "best_epoch": ck.get("epoch"), "val_rss_nm": ck.get("val_rss_nm"),
        },
    }
    manifest = with_linear_base(manifest, ck, tensors, cfg.n_modes)
    write_model(out_dir, manifest, tensors,
                finish=(lambda tmp: write_onnx(tmp, os.path.join(tmp, "model.onnx"))) if onnx else None)
    return manifest


def calibration_fingerprint(ck, calib_dir, n_modes):
    """The fingerprint (pwfs_codegen/fingerprint.py) of the calibration the checkpoint was trained on:
    calib_dir, or the directory the training run recorded; refused when its metadata.json is not
    the one training saw."""
    rec = ck["provenance"]["calibration"]
    d = calib_dir or rec.get("dir")
    meta = os.path.join(d or "", "metadata.json")
    if not d or not os.path.isfile(meta):
        raise ValueError(f"the calibration the model was trained on ({d}) is not there; give it with --calib")
    if sha256_file(meta) != rec["sha256"]:
        raise ValueError(f"{d} is not the calibration the model was trained on (its metadata.json differs)")
    return fingerprint(d, n_modes)


def with_linear_base(manifest, ck, tensors, n_modes):
    """A network trained on the residual of the gain-scheduled slopes estimate (train.py
    target=residual) carries its base: "linear_base" (the gain table linear_gains.npy, float32
    [B, n_modes], and the B-1 RSS bin edges; with a flux axis "flux_scale_edges", [F, B, n_modes]
    gains and one row of RSS edges per flux bin; with a shape axis "shape_from_mode" and
    "shape_edges" (one row per flux bin), one more level of RSS edges and gains [(F,) S, B, n_modes])
    and "cnn_output": "residual", right after "n_modes"."""
    lb = ck.get("linear_base")
    if ck["config"].get("target", "modes") != "residual" or not lb:
        return manifest
    sched = lb["scheduled"]
    g = np.asarray(sched["gains"], np.float32)
    edges = np.asarray(sched["edges"], np.float64)
    fe, se = sched.get("flux_edges"), sched.get("shape_edges")
    lead = (() if fe is None else (len(fe) + 1,))
    if se is not None:
        se = np.asarray(se, np.float64)
        if se.shape[:-1] != lead or se.shape[-1] < 1:
            raise ValueError(f"the checkpoint's shape edges {se.shape} do not fit its gain table {g.shape}")
        lead += (se.shape[-1] + 1,)
    want = lead + (edges.shape[-1] + 1, n_modes)
    if g.shape != want or edges.shape[:-1] != lead or lb["n_modes"] != n_modes:
        raise ValueError(f"the checkpoint's gain table {g.shape} does not fit {n_modes} modes")
    tensors["linear_gains.npy"] = g
    base = {"reconstructor": "slopes", "n_modes": n_modes}
    if fe is not None:
        base["flux_scale_edges"] = [float(np.float32(e)) for e in fe]
    if se is not None:
        base["shape_from_mode"] = int(sched["shape_from"])
        base["shape_edges"] = se.tolist()
    base.update({"rss_edges_nm": edges.tolist(), "gains": "linear_gains.npy"})
    out = {}
    for k, v in manifest.items():
        out[k] = v
        if k == "n_modes":
            out["linear_base"] = base
            out["cnn_output"] = "residual"
    return out


def write_onnx(model_dir, path):
    """ONNX (opset 17) built directly from the exported arrays, so it is the exported model."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    manifest, arrays = load_exported(model_dir)
    inp = manifest["input"]
    nodes, inits, cur = [], [], "x"
    for layer in manifest["layers"]:
        n, t = layer["name"], layer["type"]
        if t == "conv2d":
            ins = [cur, n + ".weight"]
            inits.append(numpy_helper.from_array(arrays[layer["weight"]], n + ".weight"))
            if layer["bias"]:
                ins.append(n + ".bias")
                inits.append(numpy_helper.from_array(arrays[layer["bias"]], n + ".bias"))
            p, k = layer["padding"], layer["kernel"]
            nodes.append(helper.make_node("Conv", ins, [n], name=n, kernel_shape=[k, k],
                                          pads=[p, p, p, p], strides=[1, 1]))
        elif t == "relu":
            nodes.append(helper.make_node("Relu", [cur], [n], name=n))
        elif t == "pupil_gather":
            inits.append(numpy_helper.from_array(arrays[layer["indices"]].astype(np.int64), n + ".indices"))
            nodes.append(helper.make_node("Flatten", [cur], [n + ".flat"], name=n + ".flatten", axis=1))
            nodes.append(helper.make_node("Gather", [n + ".flat", n + ".indices"], [n], name=n, axis=1))
        elif t == "linear":
            ins = [cur, n + ".weight"]
            inits.append(numpy_helper.from_array(arrays[layer["weight"]], n + ".weight"))
            if layer["bias"]:
                ins.append(n + ".bias")
                inits.append(numpy_helper.from_array(arrays[layer["bias"]], n + ".bias"))
            nodes.append(helper.make_node("Gemm", ins, [n], name=n, transB=1))   # x W^T (+ b)
        else:
            raise ValueError(f"unknown layer type {t!r}")
        cur = n
    nodes.append(helper.make_node("Identity", [cur], ["modes"], name="output"))
    graph = helper.make_graph(
        nodes, manifest["name"],
        [helper.make_tensor_value_info("x", TensorProto.FLOAT,
                                       ["batch", inp["channels"], inp["height"], inp["width"]])],
        [helper.make_tensor_value_info("modes", TensorProto.FLOAT, ["batch", manifest["n_modes"]])],
        inits)
    m = helper.make_model(graph, producer_name="pwfs-trainer", opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8                       # opset 17's IR; older runtimes load it too
    helper.set_model_props(m, {"pwfs_model_hash": model_hash(model_dir)})
    onnx.checker.check_model(m)
    with open(path, "wb") as f:
        f.write(m.SerializeToString())


def numpy_linear_base(model_dir, calib_dir, frames):
    """The gain-scheduled slopes estimate (N, n_modes) float64 of raw frames (N, H, W) from an exported
    model's linear_base (None when it has none): docs/optics.md slopes, rows 0..n-1 of the
    calibration's reconstructor_slopes.npy, bin b = number of edges <= the estimate's RSS (within the
    flux bin of the frame's slopes scale RN32(n_valid / valid-pixel sum) when it has flux_scale_edges,
    and within the shape bin of its high-order share when it has shape_edges)."""
    manifest, arrays = load_exported(model_dir)
    lb = manifest.get("linear_base")
    if lb is None:
        return None
    load = lambda n: calibration_array(calib_dir, n)  # noqa: E731
    valid, ref = load("valid_pixels").astype(np.int64), load("reference_slopes")
    r = load("reconstructor_slopes")[:lb["n_modes"]].astype(np.float64)
    f = np.asarray(frames, np.float64).reshape(len(frames), -1)
    i1, i2, i3, i4 = (f[:, valid[k]] for k in range(4))
    n = (i1 + i2 + i3 + i4).mean(1, keepdims=True)
    s = np.concatenate([(i1 - i2 + i4 - i3) / n, (i1 - i4 + i2 - i3) / n], 1) - ref
    chat = s @ r.T
    g = arrays[lb["gains"]].astype(np.float64)
    edges = np.asarray(lb["rss_edges_nm"], np.float64)
    fe, q = lb.get("flux_scale_edges"), lb.get("shape_edges")
    if fe is None:
        fb, edges, g = np.zeros(len(f), np.int64), edges[None], g[None]
        q = None if q is None else [q]
    else:
        scale = np.float32(valid.shape[1]) / (i1 + i2 + i3 + i4).sum(1).astype(np.float32)
        fb = (scale[:, None] >= np.asarray(fe, np.float32)[None, :]).sum(1)
    if q is None:                       # one shape bin per flux bin
        sb, edges, g = np.zeros(len(f), np.int64), edges[:, None], g[:, None]
    else:                               # shape bin: hi2 >= q^2 rss2, as gains.GainTable.apply
        q2 = np.asarray(q, np.float64)[fb] ** 2
        hi2, rss2 = (chat[:, lb["shape_from_mode"]:] ** 2).sum(1), (chat ** 2).sum(1)
        sb = (hi2[:, None] >= q2 * rss2[:, None]).sum(1)
    b = (np.sqrt((chat ** 2).sum(1))[:, None] >= edges[fb, sb]).sum(1)
    return chat * g[fb, sb, b]


def numpy_forward(model_dir, frames, calib_dir=None):
    """Raw frames (N, H, W) -> modes (N, n_modes), float64, straight from the manifest: the reference
    for the PyTorch, ONNX and C paths (no torch here). A residual network's output is added to its
    linear base when calib_dir is given (else the network's own output)."""
    manifest, arrays = load_exported(model_dir)
    scale = manifest["preprocess"]["scale"]
    i0 = arrays[manifest["preprocess"]["reference_frame"]].astype(np.float64)
    f = np.asarray(frames, dtype=np.float64)
    x = f * (scale / f.sum(axis=(1, 2), keepdims=True)) - scale * i0 / i0.sum()       # (N, H, W)
    n = x.shape[0]
    if manifest["input"]["layout"] == "quadrants":
        x = split_quadrants(x)
    else:
        x = x[:, None]                                                                 # (N, C, H, W)
    fc = manifest["input"].get("flux_channel")
    if fc:                                     # the flux plane, sqrt(F / total) capped (model-format.md)
        v = np.minimum(np.sqrt(fc["reference_total_adu"] / f.sum(axis=(1, 2))), fc["max"])
        x = np.concatenate([x, np.broadcast_to(v[:, None, None, None], (n, 1) + x.shape[2:])], axis=1)
    for layer in manifest["layers"]:
        t = layer["type"]
        if t == "conv2d":
            wt = arrays[layer["weight"]].astype(np.float64)                             # (O, I, k, k)
            k, p = layer["kernel"], layer["padding"]
            xp = np.pad(x, ((0, 0), (0, 0), (p, p), (p, p)))
            hh, ww = x.shape[2], x.shape[3]
            y = np.zeros((n, wt.shape[0], hh, ww))
            for dy in range(k):
                for dx in range(k):
                    y += np.einsum("nchw,oc->nohw", xp[:, :, dy:dy + hh, dx:dx + ww], wt[:, :, dy, dx])
            if layer["bias"]:
                y += arrays[layer["bias"]].astype(np.float64)[None, :, None, None]
            x = y
        elif t == "relu":
            x = np.maximum(x, 0.0)
        elif t == "pupil_gather":
            x = x.reshape(n, -1)[:, arrays[layer["indices"]]]                          # (N, n_mask)
        elif t == "linear":
            x = x @ arrays[layer["weight"]].astype(np.float64).T
            if layer["bias"]:
                x = x + arrays[layer["bias"]].astype(np.float64)
    if calib_dir is not None and manifest.get("cnn_output") == "residual":
        x = x + numpy_linear_base(model_dir, calib_dir, frames)
    return x


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.export", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="a training checkpoint, normally RUN/best.pt")
    ap.add_argument("--out", required=True)
    ap.add_argument("--name", default=None)
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--calib", default=None,
                    help="the calibration the model was trained on (default: the directory the run recorded)")
    a = ap.parse_args(argv)
    try:
        m = export_model(a.ckpt, a.out, a.name, onnx=not a.no_onnx, calib_dir=a.calib)
    except (ValueError, FileNotFoundError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    print(f"export: {m['name']} ({m['input']['layout']}, {m['n_modes']} modes) -> {a.out}, "
          f"hash {model_hash(a.out)[:16]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())


def init_from_exported(model, model_dir):
    """Load an exported model's weights into a fresh PWFSNet of the same architecture (a warm start):
    conv{i} -> blocks[i-1].conv (the last conv -> proj), fc -> fc. The network's first conv may see
    more input channels than the exported one (a flux plane added): the extra channels' taps start at
    zero, so the warm-started network computes the exported one's function. Returns the model hash.
    ValueError (one line) when the architectures or pupil masks differ."""
    manifest, arrays = load_exported(model_dir)
    convs = [layer for layer in manifest["layers"] if layer["type"] == "conv2d"]
    fcs = [layer for layer in manifest["layers"] if layer["type"] == "linear"]
    gathers = [layer for layer in manifest["layers"] if layer["type"] == "pupil_gather"]
    targets = [blk.conv for blk in model.blocks] + [model.proj]
    if any(blk.bn is not None for blk in model.blocks):
        raise ValueError(f"--init_from {model_dir}: a warm start needs batchnorm off (the export folded it)")
    if len(convs) != len(targets) or len(fcs) != 1 or len(gathers) != 1:
        raise ValueError(f"--init_from {model_dir}: {len(convs)} convs and {len(fcs)} linear layers, "
                         f"this network has {len(targets)} convs and 1")
    idx = np.asarray(arrays[gathers[0]["indices"]]).ravel()
    if not np.array_equal(idx, model.mask.indices.cpu().numpy()):
        raise ValueError(f"--init_from {model_dir}: its pupil mask differs from this calibration's")
    with torch.no_grad():
        for i, (layer, conv) in enumerate(zip(convs, targets)):
            w, b = arrays[layer["weight"]], arrays[layer["bias"]]
            o, cin, kh, kw = conv.weight.shape
            if (w.shape[0], w.shape[2], w.shape[3]) != (o, kh, kw) or w.shape[1] > cin or \
                    (i > 0 and w.shape[1] != cin) or b.shape != (o,):
                raise ValueError(f"--init_from {model_dir}: {layer['name']} is {tuple(w.shape)}, this "
                                 f"network's is {tuple(conv.weight.shape)}")
            conv.weight.zero_()
            conv.weight[:, :w.shape[1]] = torch.from_numpy(np.asarray(w, np.float32))
            conv.bias.copy_(torch.from_numpy(np.asarray(b, np.float32)))
        w = arrays[fcs[0]["weight"]]
        if w.shape != tuple(model.fc.weight.shape):
            raise ValueError(f"--init_from {model_dir}: fc is {tuple(w.shape)}, this network's is "
                             f"{tuple(model.fc.weight.shape)}")
        model.fc.weight.copy_(torch.from_numpy(np.asarray(w, np.float32)))
    return model_hash(model_dir)
