"""The peers' models, built from an exported model directory (docs/model-format.md): the torch
module of the manifest, the peers' preprocessed input, and the shipped reconstructor as one ONNX
graph from the raw frame to the modes."""
import math
import os

import numpy as np

from pwfs_formats import calibration_array, load_exported
from pwfs_formats.fields import npy_path
from pwfs_formats.quadrant import split as split_quadrants


def manifest_module(model_dir):
    """A torch module equivalent to the manifest (docs/model-format.md), from its .npy weights."""
    import torch

    m, arrays = load_exported(model_dir)
    ld = lambda n: torch.from_numpy(arrays[n])  # noqa: E731

    class Gather(torch.nn.Module):
        def __init__(self, idx):
            super().__init__()
            self.register_buffer("idx", idx.to(torch.int64))

        def forward(self, x):
            return x.flatten(1).index_select(1, self.idx)

    class Flatten(torch.nn.Module):
        def forward(self, x):
            return x.flatten(1)

    mods, dims4 = [], True
    for L in m["layers"]:
        t = L["type"]
        if t == "conv2d":
            c = torch.nn.Conv2d(L["in_channels"], L["out_channels"], L["kernel"], padding=L["padding"],
                                bias=bool(L.get("bias")))
            with torch.no_grad():
                c.weight.copy_(ld(L["weight"]))
                if L.get("bias"):
                    c.bias.copy_(ld(L["bias"]))
            mods.append(c)
        elif t == "relu":
            mods.append(torch.nn.ReLU())
        elif t == "pupil_gather":
            mods.append(Gather(ld(L["indices"])))
            dims4 = False
        elif t == "linear":
            if dims4:
                mods.append(Flatten())
                dims4 = False
            lin = torch.nn.Linear(L["in_features"], L["out_features"], bias=bool(L.get("bias")))
            with torch.no_grad():
                lin.weight.copy_(ld(L["weight"]))
                if L.get("bias"):
                    lin.bias.copy_(ld(L["bias"]))
            mods.append(lin)
        else:
            raise ValueError(f"unknown layer type {t!r}")
    return torch.nn.Sequential(*mods).eval(), m


def preprocess(model_dir, manifest, ring):
    """x = I (scale / sum I) - scale I0 / sum I0, re-laid per input.layout, and with input.flux_channel
    one more plane of min(sqrt(F / sum I), M) after the frame's: float32 [n, C, H, W]."""
    name = manifest["preprocess"]["reference_frame"]
    i0 = np.load(npy_path(model_dir, name, "preprocess.reference_frame")).astype(np.float64)
    s = float(manifest["preprocess"]["scale"])
    f = ring.astype(np.float64)
    total = f.sum(axis=(1, 2), keepdims=True)
    x = f * (s / total) - s * i0 / i0.sum()
    n = x.shape[0]
    if manifest["input"]["layout"] == "quadrants":
        x = split_quadrants(x)
    else:
        x = x[:, None]
    fc = manifest["input"].get("flux_channel")
    if fc is not None:
        v = np.minimum(np.sqrt(float(fc["reference_total_adu"]) / total[:, 0, 0]), float(fc["max"]))
        x = np.concatenate([x, np.broadcast_to(v[:, None, None, None], (n, 1) + x.shape[2:])], axis=1)
    return np.ascontiguousarray(x, dtype=np.float32)


def shipped_onnx(model_dir, calib, out_path):
    """The shipped reconstructor as one ONNX graph from the raw frame to the modes (uint16 [H, W] in,
    float32 [1, n_modes] out), written to out_path; returns a description of what it holds.

    The network part is model.onnx beside the manifest (pwfs_trainer/export.py) or, without one,
    pwfs_trainer.export.write_onnx of the manifest. Around it, in the same graph: the CNN preprocessing
    (x = I 1000 / sum I - 1000 I0 / sum I0, re-laid per input.layout, and with input.flux_channel
    the plane of min(sqrt((1000 / sum I) (F / 1000)), M) after the frame's) and, for a model with a
    linear_base and cnn_output "residual", the hybrid's linear part (docs/arithmetic.md sections 5-6):
    the slopes of the valid pixels, the first n rows of the calibration's slopes reconstructor, with
    linear_base.flux_scale_edges the flux bin of the slopes' inv_n (1 / mean valid-pixel flux) among
    the flux edges, the estimate's rss2, with linear_base.shape_edges the shape bin of its share in
    modes shape_from_mode..n-1 (hi2 >= RN32(q^2) rss2), its bin among (that flux and shape cell's)
    squared edges, that table's gains, and the sum with the network's output. In float32 ONNX ops, not the runtime's exact chains, so it agrees with the C to rounding."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from pwfs_trainer.export import write_onnx

    m, arrays = load_exported(model_dir)
    net_path = os.path.join(model_dir, "model.onnx")
    if os.path.isfile(net_path):
        what = "network: model.onnx beside manifest.json (pwfs_trainer/export.py)"
    else:
        net_path = out_path + ".net.onnx"
        write_onnx(model_dir, net_path)
        what = "network: pwfs_trainer.export.write_onnx of the manifest"
    net = onnx.load(net_path)
    net_in, net_out = net.graph.input[0].name, net.graph.output[0].name
    i0 = arrays[m["preprocess"]["reference_frame"]].astype(np.float64)
    h, w = i0.shape
    scale = float(m["preprocess"]["scale"])
    ref_cnn = ((scale * i0) / math.fsum(i0.ravel())).astype(np.float32)
    nodes, inits = [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    def node(op, ins, out, **kw):
        nodes.append(helper.make_node(op, ins, [out], name=out, **kw))
        return out

    f = node("Cast", ["frame"], "pre.f", to=TensorProto.FLOAT)
    total = node("ReduceSum", [f], "pre.total", keepdims=0)
    sc = node("Div", [const("pre.scale", np.float32(scale)), total], "pre.sc")
    xc = node("Sub", [node("Mul", [f, sc], "pre.fs"), const("pre.ref_cnn", ref_cnn)], "pre.x")
    fc = m["input"].get("flux_channel")
    frame_x = "cnn.x" if fc is None else "pre.frame_x"
    if m["input"]["layout"] == "quadrants":
        q = node("Reshape", [xc, const("pre.shape4", np.array([2, h // 2, 2, w // 2], np.int64))], "pre.q4")
        q = node("Transpose", [q], "pre.qt", perm=[0, 2, 1, 3])
        node("Reshape", [q, const("pre.shape_in", np.array([1, 4, h // 2, w // 2], np.int64))], frame_x)
    else:
        node("Reshape", [xc, const("pre.shape_in", np.array([1, 1, h, w], np.int64))], frame_x)
    if fc is not None:
        # docs/arithmetic.md section 3 step 6: v = min(sqrt(sc flux_k), flux_max), one plane after the frame's
        k = np.float32(float(fc["reference_total_adu"]) / scale)
        root = node("Sqrt", [node("Mul", [sc, const("pre.flux_k", k)], "pre.flux_s")], "pre.flux_root")
        v = node("Min", [root, const("pre.flux_max", np.float32(fc["max"]))], "pre.flux_v")
        hw = [h, w] if m["input"]["layout"] == "full" else [h // 2, w // 2]
        plane = node("Expand", [v, const("pre.flux_shape", np.array([1, 1] + hw, np.int64))], "pre.flux_plane")
        node("Concat", [frame_x, plane], "cnn.x", axis=1)
    ren = {net_in: "cnn.x", net_out: "cnn.out"}
    for nd in net.graph.node:
        nd.input[:] = [ren.get(x, x) for x in nd.input]
        nd.output[:] = [ren.get(x, x) for x in nd.output]
        nodes.append(nd)
    inits += list(net.graph.initializer)
    lb = m.get("linear_base")
    hybrid = lb is not None and m.get("cnn_output") == "residual"
    if hybrid:
        n = int(lb["n_modes"])
        valid = calibration_array(calib, "valid_pixels").astype(np.int64).reshape(4, -1)
        nv = valid.shape[1]
        ref_s = calibration_array(calib, "reference_slopes").astype(np.float32).reshape(1, 2 * nv)
        r = np.ascontiguousarray(calibration_array(calib, "reconstructor_slopes", mmap=True)[:n],
                                 dtype=np.float32)
        gains = arrays[lb["gains"]].astype(np.float32)
        flat = node("Reshape", [f, const("lb.flat_shape", np.array([-1], np.int64))], "lb.flat")
        a4 = node("Gather", [flat, const("lb.valid", valid)], "lb.a", axis=0)            # [4, nv]: I1..I4
        inv_n = node("Div", [const("lb.nv", np.float32(nv)), node("ReduceSum", [a4], "lb.ssum", keepdims=0)],
                     "lb.inv_n")
        # nx = a1 - a2 + a4 - a3, ny = a1 - a4 + a2 - a3 (integers, exact in float32)
        nxy = node("MatMul", [const("lb.comb", np.array([[1, -1, -1, 1], [1, 1, -1, -1]], np.float32)), a4],
                   "lb.nxy")
        nxy = node("Reshape", [nxy, const("lb.row_shape", np.array([1, 2 * nv], np.int64))], "lb.nxy_row")
        s_ = node("Sub", [node("Mul", [nxy, inv_n], "lb.sn"), const("lb.ref_slopes", ref_s)], "lb.s")
        v = node("Gemm", [s_, const("lb.R", r)], "lb.v", transB=1)                        # [1, n]
        from pwfs_formats.linear_base import edge2_f32, flux_edges_f32

        def count_ge(x, edges, name):
            """#{k : x >= edges[k]} as an int64 scalar (x a scalar, edges a 1-D constant or tensor)."""
            ge = node("Cast", [node("GreaterOrEqual", [x, edges], name + ".ge")], name + ".ge_i", to=TensorProto.INT64)
            return node("ReduceSum", [ge], name, keepdims=0)

        fse = lb.get("flux_scale_edges")
        if lb.get("shape_edges") is not None:
            # shape axis (docs/arithmetic.md section 6): within the flux bin, the share of the
            # estimate's rss2 in modes K..n-1, hi2 >= RN32(q^2) * rss2 per shape edge (one float32
            # multiply, as the C), picks the cell; then that cell's RSS edges and tables
            k_from = int(lb["shape_from_mode"])
            n_flux = 1 if not fse else len(fse) + 1
            n_shape, n_bins = gains.shape[-3], gains.shape[-2]
            q = lb["shape_edges"] if fse else [lb["shape_edges"]]
            se2 = np.stack([edge2_f32(e) for e in q]).astype(np.float32)                 # [F, S-1]
            rss2 = node("ReduceSumSquare", [v], "lb.rss2", keepdims=0)
            hi = node("Slice", [v, const("lb.hi_from", np.array([k_from], np.int64)),
                                const("lb.hi_to", np.array([n], np.int64)),
                                const("lb.hi_axis", np.array([1], np.int64))], "lb.hi")
            hi2 = node("ReduceSumSquare", [hi], "lb.hi2", keepdims=0)
            if fse:
                fb = count_ge(inv_n, const("lb.flux_edges", flux_edges_f32(fse)), "lb.fbin")
                se2_row = node("Gather", [const("lb.shape_edge2", se2), fb], "lb.shape_edge2_row", axis=0)
            else:
                se2_row = const("lb.shape_edge2", se2[0])
            thr = node("Mul", [se2_row, rss2], "lb.shape_thr")
            cell = count_ge(hi2, thr, "lb.sbin")
            if fse:
                cell = node("Add", [node("Mul", [fb, const("lb.ns", np.int64(n_shape))], "lb.fb_ns"), cell], "lb.cell")
            table = cell
            if n_bins > 1:
                edges = lb["rss_edges_nm"] if fse else [lb["rss_edges_nm"]]
                e2 = np.stack([edge2_f32(e) for row in edges for e in row]).astype(np.float32)  # [F*S, B-1]
                e2_row = node("Gather", [const("lb.edge2", e2), cell], "lb.edge2_row", axis=0)
                b = count_ge(rss2, e2_row, "lb.bin")
                cell_nb = node("Mul", [cell, const("lb.nb", np.int64(n_bins))], "lb.cell_nb")
                table = node("Add", [cell_nb, b], "lb.table")
            g = node("Gather", [const("lb.gains", gains.reshape(n_flux * n_shape * n_bins, n)), table], "lb.g", axis=0)
            sched = f"{n_flux} x {n_shape} x {n_bins}-table (flux x shape from mode {k_from} x RSS) "
        elif fse:
            # flux bins: the frame's 1 / mean valid-pixel flux (the slopes' inv_n, from the valid
            # pixels' sum as the C takes it) picks the bin, then that bin's RSS edges and tables
            n_flux, n_bins = gains.shape[0], gains.shape[1]
            fb = count_ge(inv_n, const("lb.flux_edges", flux_edges_f32(fse)), "lb.fbin")
            table = fb
            if n_bins > 1:
                e2 = np.stack([edge2_f32(e) for e in lb["rss_edges_nm"]]).astype(np.float32)
                rss2 = node("ReduceSumSquare", [v], "lb.rss2", keepdims=0)
                e2_row = node("Gather", [const("lb.edge2", e2), fb], "lb.edge2_row", axis=0)
                b = count_ge(rss2, e2_row, "lb.bin")
                table = node("Add", [node("Mul", [fb, const("lb.nb", np.int64(n_bins))], "lb.fb_nb"), b], "lb.table")
            g = node("Gather", [const("lb.gains", gains.reshape(n_flux * n_bins, n)), table], "lb.g", axis=0)
        elif gains.shape[0] > 1:
            e2 = np.asarray(edge2_f32(lb["rss_edges_nm"]), np.float32)
            rss2 = node("ReduceSumSquare", [v], "lb.rss2", keepdims=0)
            b = count_ge(rss2, const("lb.edge2", e2), "lb.bin")
            g = node("Gather", [const("lb.gains", gains), b], "lb.g", axis=0)
        else:
            g = const("lb.gains0", gains[0])
        base = node("Mul", [v, g], "lb.base")
        node("Add", [base, "cnn.out"], "modes")
        what += ("; around it in the same graph: the preprocessing from the raw uint16 frame, the slopes, "
                 f"the MVM on the first {n} rows of reconstructor_slopes.npy, the "
                 + (sched if lb.get("shape_edges") is not None else
                    f"{gains.shape[0]} x {gains.shape[1]}-table (flux x RSS) " if fse else f"{gains.shape[0]}-table ")
                 + "gain schedule and the add (ONNX ops)")
    else:
        node("Identity", ["cnn.out"], "modes")
        what += "; the preprocessing from the raw uint16 frame in the same graph (ONNX ops)"
    if fc is not None:
        what += "; the flux plane (Sqrt, Min, Expand, Concat)"
    graph = helper.make_graph(nodes, m["name"] + "_shipped",
                              [helper.make_tensor_value_info("frame", TensorProto.UINT16, [h, w])],
                              [helper.make_tensor_value_info("modes", TensorProto.FLOAT, [1, m["n_modes"]])],
                              inits)
    opset = next((o.version for o in net.opset_import if o.domain in ("", "ai.onnx")), 17)
    model = helper.make_model(graph, producer_name="pwfs-bench", opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = net.ir_version
    onnx.checker.check_model(model)
    with open(out_path, "wb") as fo:
        fo.write(model.SerializeToString())
    return {"onnx": what, "path": "hybrid" if hybrid else "cnn",
            "input": "raw uint16 frame (preprocessing timed, in the graph)"}

