"""make bench: latency of the generated kernels against OpenBLAS, ONNX Runtime, PyTorch and the floors.

    python bench/bench.py --out DIR --bin pwfs-bench --openblas-bin pwfs-bench-openblas \
        --paper-model DIR --quad-model DIR --calib DIR [--frames-from frames.npy] [--calls N] ...
    python bench/bench.py peer --engine onnxruntime|torch --model DIR --ring RING.npy ...   (internal)

Writes DIR/latency.json ({"machine", "kernels", "peers", "floors", "targets", "histograms", ...}),
DIR/latency.md (tables, floors, the issue-5 targets as PASS/FAIL lines) and DIR/hist_<kernel>.png
(log-scale latency histograms). The C kernels are timed by bench/pwfs_bench.c (one process per kernel
and thread count), the OpenBLAS peer by bench/bench_openblas.c, ONNX Runtime and PyTorch each in a
subprocess of this script. bench/README.md says what is measured and how to read it.
"""
import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

STORAGES = ("fp32", "fp16", "bf16")
# name, model (paper|quad), runtime path
FAMILIES = (("cnn_paper", "paper", "cnn"), ("cnn_quadrant", "quad", "cnn"),
            ("mvm_slopes", "paper", "slopes"), ("mvm_frame", "paper", "frame"))
QUANTILES = (("p50_us", 0.5), ("p90_us", 0.9), ("p99_us", 0.99), ("p999_us", 0.999), ("p9999_us", 0.9999))
# log-scale histogram: 20 bins per decade from 1 us to 1 s; values outside go to the end bins
HIST_EDGES_US = [10.0 ** (k / 20.0) for k in range(0, 121)]


def log(msg):
    print(f"bench: {msg}", file=sys.stderr, flush=True)


# ---- statistics ---------------------------------------------------------------------------------
def nearest_rank(sorted_v, q):
    n = len(sorted_v)
    k = min(n, max(1, math.ceil(q * n)))
    return float(sorted_v[k - 1])


def summarize(lat_ns):
    """Percentiles (nearest rank), min/mean/max in us, and the log-scale histogram counts."""
    v = np.sort(np.asarray(lat_ns, np.float64)) * 1e-3
    out = {q: round(nearest_rank(v, p), 3) for q, p in QUANTILES}
    out.update({"max_us": round(float(v[-1]), 3), "min_us": round(float(v[0]), 3),
                "mean_us": round(float(v.mean()), 3), "std_us": round(float(v.std()), 3), "calls": int(v.size)})
    edges = np.asarray(HIST_EDGES_US)
    counts, _ = np.histogram(np.clip(v, edges[0], edges[-1] * 0.999999), bins=edges)
    hist = {"counts": [int(c) for c in counts], "below_range": int(np.sum(v < edges[0])),
            "above_range": int(np.sum(v >= edges[-1]))}
    return out, hist


def unpreempted(lat, flags_path):
    """Statistics of the calls no involuntary context switch touched (pwfs-bench and
    pwfs-bench-openblas read getrusage before and after each call, outside the timed window)."""
    if not os.path.isfile(flags_path):
        return None
    flags = np.fromfile(flags_path, dtype="u1")
    if len(flags) != len(lat):
        return None
    kept = lat[flags == 0]
    out = {"calls_preempted": int(flags.sum())}
    if len(kept):
        st, _ = summarize(kept)
        out.update({k: st[k] for k in ("calls", "p50_us", "p99_us", "p999_us", "p9999_us", "max_us")})
    return out


def read_stat():
    """{"cpu": (total, steal), "cpu0": ..., ...} from /proc/stat."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if not line.startswith("cpu"):
                    break
                p = line.split()
                v = [int(x) for x in p[1:9]] + [0] * max(0, 8 - len(p[1:9]))
                out[p[0]] = (sum(v[:8]), v[7])
    except OSError:
        pass
    return out


def steal_between(a, b):
    res = {}
    for k in a:
        if k in b:
            tot, st = b[k][0] - a[k][0], b[k][1] - a[k][1]
            res["all" if k == "cpu" else k] = {"steal_ticks": st, "total_ticks": tot,
                                               "steal_pct": round(100.0 * st / tot, 3) if tot else 0.0}
    return res


# ---- machine ------------------------------------------------------------------------------------
def _read(path, default=None):
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return default


def _cmd(args):
    try:
        return subprocess.run(args, capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info():
    cpuinfo = _read("/proc/cpuinfo", "")
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")), None)
    flags = next((ln.split(":", 1)[1].split() for ln in cpuinfo.splitlines() if ln.startswith("flags")), [])
    want = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile",
            "hypervisor")
    mem_kb = next((int(ln.split()[1]) for ln in (_read("/proc/meminfo", "") or "").splitlines()
                   if ln.startswith("MemTotal")), 0)
    gov = _read("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")
    info = {
        "cpu_model": model,
        "cpus_online": os.cpu_count(),
        "cpu_flags": [f for f in want if f in flags],
        "l2_cache": _read("/sys/devices/system/cpu/cpu0/cache/index2/size"),
        "l3_cache": _read("/sys/devices/system/cpu/cpu0/cache/index3/size"),
        "memory_gib": round(mem_kb / 2 ** 20, 1),
        "kernel": platform.release(),
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        "isolated_cpus": _read("/sys/devices/system/cpu/isolated", ""),
        "nohz_full": _read("/sys/devices/system/cpu/nohz_full", ""),
        "cpufreq_governor": gov if gov else "none (no cpufreq in this VM)",
        "sched_rt_runtime_us": _read("/proc/sys/kernel/sched_rt_runtime_us"),
        "memlock_limit": [None if x == resource.RLIM_INFINITY else x for x in resource.getrlimit(resource.RLIMIT_MEMLOCK)],
        "euid": os.geteuid(),
        "compiler": (_cmd([os.environ.get("CC", "cc"), "--version"]) or "").splitlines()[:1],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS",
                                               "OMP_NUM_THREADS", "MKL_NUM_THREADS")},
        "git_commit": _cmd(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"]),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg_start": list(os.getloadavg()),
    }
    info["compiler"] = info["compiler"][0] if info["compiler"] else None
    return info


# ---- frames -------------------------------------------------------------------------------------
def make_ring(h, w, n, frames_from, calib, seed, saturation=65535):
    """n distinct uint16 frames of h x w: real simulator frames when a dataset of that size exists
    (every frame unsaturated and with flux), else Poisson frames around the calibration's reference."""
    if frames_from and os.path.isfile(frames_from):
        f = np.load(frames_from, mmap_mode="r")
        if f.dtype == np.uint16 and f.ndim == 3 and f.shape[1:] == (h, w) and f.shape[0] >= 1:
            idx = np.unique(np.linspace(0, f.shape[0] - 1, min(n, f.shape[0])).astype(np.int64))
            ring = np.ascontiguousarray(f[idx])
            ok = (ring.max(axis=(1, 2)) < saturation) & (ring.reshape(len(ring), -1).sum(axis=1) > 0)
            ring = ring[ok]
            if len(ring) >= 2:
                return ring, {"source": "simulator dataset", "file": os.path.relpath(frames_from, ROOT),
                              "frames": int(len(ring)), "indices": [int(i) for i in idx[ok]]}
    rng = np.random.default_rng(seed)
    i0 = None
    ref = os.path.join(calib, "reference_frame.npy") if calib else None
    if ref and os.path.isfile(ref):
        i0 = np.load(ref).astype(np.float64)
    if i0 is None or i0.shape != (h, w):
        yy, xx = np.mgrid[0:h, 0:w]
        i0 = 1.0 + np.exp(-((yy - h / 2) ** 2 + (xx - w / 2) ** 2) / (0.1 * h * w))
    i0 = np.clip(i0, 0, None) / i0.sum()
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w) - 0.5
    frames = []
    for _ in range(n):
        c = rng.standard_normal(4) * 0.2
        dist = np.clip(1 + c[0] * xx + c[1] * yy + c[2] * xx * yy + c[3] * (xx ** 2 - yy ** 2), 0.05, None)
        adu = rng.poisson(i0 * dist * 1.4e5) * 8 + rng.integers(0, 3, (h, w))      # photons x gain + read noise
        frames.append(np.clip(adu, 0, saturation - 1).astype(np.uint16))
    return np.stack(frames), {"source": "synthetic Poisson frames around the calibration's reference frame",
                              "frames": n, "photons_per_frame": 1.4e5}


# ---- subprocess helpers -------------------------------------------------------------------------
def run_json(args, env=None, timeout=None):
    t0 = time.time()
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, env=env, timeout=timeout)
    if r.stderr.strip():
        for ln in r.stderr.strip().splitlines()[-3:]:
            log("  " + ln)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args[:3]))} ... exited {r.returncode}: {r.stderr.strip()[-500:]}")
    return r.stdout, time.time() - t0


def load_json(path):
    with open(path) as f:
        return json.load(f)


# ---- the peers' worker (ONNX Runtime, PyTorch), one subprocess each ------------------------------
def manifest_module(model_dir):
    """A torch module equivalent to the manifest (docs/model-format.md), from its .npy weights."""
    import torch

    with open(os.path.join(model_dir, "manifest.json")) as f:
        m = json.load(f)
    ld = lambda n: torch.from_numpy(np.load(os.path.join(model_dir, n)))  # noqa: E731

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
    i0 = np.load(os.path.join(model_dir, manifest["preprocess"]["reference_frame"])).astype(np.float64)
    s = float(manifest["preprocess"]["scale"])
    f = ring.astype(np.float64)
    total = f.sum(axis=(1, 2), keepdims=True)
    x = f * (s / total) - s * i0 / i0.sum()
    n, h, w = x.shape
    if manifest["input"]["layout"] == "quadrants":
        x = x.reshape(n, 2, h // 2, 2, w // 2).transpose(0, 1, 3, 2, 4).reshape(n, 4, h // 2, w // 2)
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

    The network part is model.onnx beside the manifest (trainer/export.py) or, without one,
    trainer.export.write_onnx of the manifest. Around it, in the same graph: the CNN preprocessing
    (x = I 1000 / sum I - 1000 I0 / sum I0, re-laid per input.layout, and with input.flux_channel
    the plane of min(sqrt((1000 / sum I) (F / 1000)), M) after the frame's) and, for a model with a
    linear_base and cnn_output "residual", the hybrid's linear part (docs/arithmetic.md sections 5-6):
    the slopes of the valid pixels, the first n rows of the calibration's slopes reconstructor, the
    estimate's rss2, its bin among the squared edges, that bin's gains, and the sum with the network's
    output. In float32 ONNX ops, not the runtime's exact chains, so it agrees with the C to rounding."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from trainer.export import write_onnx

    m = load_json(os.path.join(model_dir, "manifest.json"))
    net_path = os.path.join(model_dir, "model.onnx")
    if os.path.isfile(net_path):
        what = "network: model.onnx beside manifest.json (trainer/export.py)"
    else:
        net_path = out_path + ".net.onnx"
        write_onnx(model_dir, net_path)
        what = "network: trainer.export.write_onnx of the manifest"
    net = onnx.load(net_path)
    net_in, net_out = net.graph.input[0].name, net.graph.output[0].name
    i0 = np.load(os.path.join(model_dir, m["preprocess"]["reference_frame"])).astype(np.float64)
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
        valid = np.load(os.path.join(calib, "valid_pixels.npy")).astype(np.int64).reshape(4, -1)
        nv = valid.shape[1]
        ref_s = np.load(os.path.join(calib, "reference_slopes.npy")).astype(np.float32).reshape(1, 2 * nv)
        r = np.ascontiguousarray(np.load(os.path.join(calib, "reconstructor_slopes.npy"), mmap_mode="r")[:n],
                                 dtype=np.float32)
        gains = np.load(os.path.join(model_dir, lb["gains"])).astype(np.float32)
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
        if gains.shape[0] > 1:
            from codegen.linear_base import edge2_f32

            e2 = np.asarray(edge2_f32(lb["rss_edges_nm"]), np.float32)
            rss2 = node("ReduceSumSquare", [v], "lb.rss2", keepdims=0)
            ge = node("Cast", [node("GreaterOrEqual", [rss2, const("lb.edge2", e2)], "lb.ge")], "lb.ge_i",
                      to=TensorProto.INT64)
            b = node("ReduceSum", [ge], "lb.bin", keepdims=0)
            g = node("Gather", [const("lb.gains", gains), b], "lb.g", axis=0)
        else:
            g = const("lb.gains0", gains[0])
        base = node("Mul", [v, g], "lb.base")
        node("Add", [base, "cnn.out"], "modes")
        what += ("; around it in the same graph: the preprocessing from the raw uint16 frame, the slopes, "
                 f"the MVM on the first {n} rows of reconstructor_slopes.npy, the {gains.shape[0]}-table "
                 "gain schedule and the add (ONNX ops)")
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


def ort_run_overhead(ort, so, shape, xs, calls=2000):
    """What one sess.run from Python costs around no work: an Identity graph on the same uint16 frame
    (p50 and p99 in us), to read the shipped peer's times against."""
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["frame"], ["out"])], "identity",
                          [helper.make_tensor_value_info("frame", TensorProto.UINT16, list(shape))],
                          [helper.make_tensor_value_info("out", TensorProto.UINT16, list(shape))])
    mdl = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    mdl.ir_version = 8
    sess = ort.InferenceSession(mdl.SerializeToString(), so, providers=["CPUExecutionProvider"])
    pc = time.perf_counter_ns
    lat = np.zeros(calls, np.float64)
    for i in range(calls + 200):
        t0 = pc()
        sess.run(None, {"frame": xs[i % len(xs)]})
        if i >= 200:
            lat[i - 200] = pc() - t0
    lat.sort()
    return {"what": "sess.run of an Identity graph on the same frame", "calls": calls,
            "p50_us": round(nearest_rank(lat, 0.5) * 1e-3, 3), "p99_us": round(nearest_rank(lat, 0.99) * 1e-3, 3)}


def peer_main(a):
    """Times one engine on one model: one frame per call from a ring of preprocessed inputs."""
    ring = np.load(a.ring)
    info = {"engine": a.engine, "threads": a.threads, "input": "preprocessed float32 frame (preprocessing not timed)"}
    if a.shipped_calib:
        import onnxruntime as ort

        info.update(shipped_onnx(a.model, a.shipped_calib, a.onnx_out))
        so = ort.SessionOptions()
        so.intra_op_num_threads = a.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(a.onnx_out, so, providers=["CPUExecutionProvider"])
        xs = [np.ascontiguousarray(x) for x in ring]
        info.update({"version": ort.__version__, "intra_op_threads": a.threads,
                     "mode": "CPUExecutionProvider, ORT_ENABLE_ALL, sequential, spinning allowed (default)"})
        info["session_run_overhead"] = ort_run_overhead(ort, so, ring.shape[1:], xs)

        def call(i):
            return sess.run(None, {"frame": xs[i]})[0]

        def to_np(y):
            return y
    elif a.engine == "torch":
        import torch

        torch.set_num_threads(a.threads)
        net, manifest = manifest_module(a.model)
        xs = [torch.from_numpy(x[None]) for x in preprocess(a.model, manifest, ring)]
        info.update({"version": torch.__version__, "mode": "torch.inference_mode, eval, float32",
                     "intra_op_threads": torch.get_num_threads()})

        def call(i):
            with torch.inference_mode():
                return net(xs[i])

        def to_np(y):
            return y.numpy()
    else:
        import onnxruntime as ort

        manifest = load_json(os.path.join(a.model, "manifest.json"))
        onnx_path = os.path.join(a.model, "model.onnx")
        if os.path.isfile(onnx_path):
            info["onnx"] = "model.onnx beside manifest.json (trainer/export.py)"
        else:
            onnx_path = a.onnx_out
            if not os.path.isfile(onnx_path):
                os.makedirs(os.path.dirname(onnx_path), exist_ok=True)
                import torch

                net, _ = manifest_module(a.model)
                inp = manifest["input"]
                dummy = torch.zeros(1, inp["channels"], inp["height"], inp["width"])
                try:
                    torch.onnx.export(net, (dummy,), onnx_path, dynamo=False, opset_version=17, input_names=["x"],
                                      output_names=["modes"])
                    info["onnx"] = "torch.onnx.export (TorchScript exporter, opset 17) of the manifest's module"
                except Exception as e:            # noqa: BLE001 - fall back to the direct ONNX writer
                    from trainer.export import write_onnx

                    write_onnx(a.model, onnx_path)
                    info["onnx"] = f"trainer.export.write_onnx (torch.onnx.export failed: {type(e).__name__})"
            else:
                info["onnx"] = "torch.onnx.export of the manifest's module (cached)"
        so = ort.SessionOptions()
        so.intra_op_num_threads = a.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
        in_name = sess.get_inputs()[0].name
        xs = [x[None] for x in preprocess(a.model, manifest, ring)]
        info.update({"version": ort.__version__, "intra_op_threads": a.threads,
                     "mode": "CPUExecutionProvider, ORT_ENABLE_ALL, sequential, spinning allowed (default)"})

        def call(i):
            return sess.run(None, {in_name: xs[i]})[0]

        def to_np(y):
            return y
    n_ring = len(xs)
    check = np.concatenate([to_np(call(i)) for i in range(min(4, n_ring))]).astype(np.float32)
    np.save(a.check_out, check)
    # warm-up: calls, and at least --warmup-seconds of them (PyTorch runs its first few seconds of
    # single-frame calls ~15x slower on this VM, whatever their number)
    t_w = time.perf_counter()
    i = 0
    while i < a.warmup or time.perf_counter() - t_w < a.warmup_seconds:
        call(i % n_ring)
        i += 1
    info["warmup_calls"] = i
    t_est = time.perf_counter_ns()
    for i in range(5):
        call(i % n_ring)
    est = (time.perf_counter_ns() - t_est) / 5.0
    calls = a.calls
    if a.max_seconds > 0 and est > 0:
        calls = max(min(calls, int(a.max_seconds * 1e9 / est)), min(a.min_calls, a.calls))
    lat = np.zeros(calls, np.uint64)
    s0 = read_stat()
    w0 = time.perf_counter()
    pc = time.perf_counter_ns
    for i in range(calls):
        t0 = pc()
        call(i % n_ring)
        lat[i] = pc() - t0
    w1 = time.perf_counter()
    info.update({"calls": calls, "calls_requested": a.calls, "warmup": a.warmup, "wall_s": round(w1 - w0, 3),
                 "steal": steal_between(s0, read_stat())})
    lat.astype("<u8").tofile(a.raw_out)
    with open(a.json_out, "w") as f:
        json.dump(info, f)
    return 0


# ---- the main run -------------------------------------------------------------------------------
class Bench:
    def __init__(self, a):
        self.a = a
        self.layer_profiles = {}
        self.out = os.path.abspath(a.out)
        self.raw = os.path.join(self.out, "raw")
        os.makedirs(self.raw, exist_ok=True)
        self.kernels, self.peers, self.hist, self.checks = {}, {}, {}, {}
        self.floors = {"fma": [], "bandwidth": {}}
        self.notes = []

    def secs(self, full, smoke):
        return smoke if self.a.smoke else full

    # floors
    def fma(self):
        p = os.path.join(self.raw, f"floor_fma_{len(self.floors['fma'])}.json")
        run_json([self.a.bin, "floor-fma", "--seconds", self.secs(0.5, 0.05), "--json-out", p])
        r = load_json(p)
        r["loadavg"] = list(os.getloadavg())
        self.floors["fma"].append(r)
        log(f"FMA peak: cpu0 {r['cpu0']['best_gflops']:.0f}, cpu1 {r['cpu1']['best_gflops']:.0f}, both at once "
            f"{r['both_concurrent']['best_gflops']:.0f} GFLOP/s (best)")

    def peak_per_core(self):
        """GFLOP/s of one core: the best single-core run of all FMA measurements."""
        return max(max(r["cpu0"]["best_gflops"], r["cpu1"]["best_gflops"]) for r in self.floors["fma"])

    def bandwidth(self, nbytes, threads):
        key = f"{int(nbytes)}_{threads}t"
        if key not in self.floors["bandwidth"]:
            p = os.path.join(self.raw, f"floor_bw_{key}.json")
            run_json([self.a.bin, "floor-bw", "--bytes", int(nbytes), "--threads", threads,
                      "--seconds", self.secs(1.0, 0.05), "--json-out", p])
            r = load_json(p)
            r["loadavg"] = list(os.getloadavg())
            self.floors["bandwidth"][key] = r
            log(f"read bandwidth {nbytes / 1e6:.2f} MB on {threads} thread(s): best {r['min_ns'] / 1e3:.1f} us "
                f"({r['best_gbps']:.1f} GB/s), median {r['median_ns'] / 1e3:.1f} us")
        return self.floors["bandwidth"][key]

    # kernels
    def run_kernel(self, fam, model_id, path, storage, threads, cost, name=None, calls=None, max_seconds=None,
                   ring_path=None):
        name = name or f"{fam}_{storage}_{threads}t"
        if calls is None:
            calls = self.a.calls if threads == 2 else self.a.calls_1t
        base = os.path.join(self.raw, name)
        args = [self.a.bin, "run", "--model", model_id, "--path", path, "--threads", threads,
                "--frames", ring_path or self.ring_path, "--calls", calls, "--warmup", self.a.warmup,
                "--max-seconds", self.a.max_seconds if max_seconds is None else max_seconds,
                "--min-calls", min(self.a.min_calls, calls),
                "--lock", self.a.lock, "--fifo", self.a.fifo, "--raw-out", base + ".u64", "--json-out", base + ".json",
                "--preempt-out", base + ".preempt.u8"]
        args += ["--check-out", base + ".check.npy", "--check-frames", 4]
        run_json(args)
        meta = load_json(base + ".json")
        lat = np.fromfile(base + ".u64", dtype="<u8")
        stats, hist = summarize(lat)
        bw = self.bandwidth(cost["bytes"], threads)
        bw_floor = bw["min_ns"] * cost["bytes"] / bw["bytes"] * 1e-3           # best pass, rounded-up buffer scaled
        comp_floor = cost["flops"] / (self.peak_per_core() * threads) * 1e-3     # flop / (flop/ns) -> us
        floor = max(bw_floor, comp_floor)
        e = {"kernel": fam, "threads": threads, "dtype": storage, "path": path}
        e.update(stats)
        e.update({
            "floor_us": round(floor, 3), "floor_kind": "bandwidth" if bw_floor >= comp_floor else "compute",
            "bandwidth_floor_us": round(bw_floor, 3), "compute_floor_us": round(comp_floor, 3),
            "p50_over_floor": round(stats["p50_us"] / floor, 3),
            "p50_over_bandwidth_floor": round(stats["p50_us"] / bw_floor, 3),
            "p50_over_compute_floor": round(stats["p50_us"] / comp_floor, 3),
            "bytes": int(cost["bytes"]), "bytes_stored": int(cost["bytes_stored"]), "flops": int(cost["flops"]),
            "flops_dense": int(cost["flops_dense"]), "flops_conv": int(cost["flops_conv"]),
            "n_modes": cost["n_modes"], "model": meta["model_name"], "build_hash": meta["build_hash"][:16],
            "calls_requested": meta["calls_requested"], "warmup": meta["warmup"], "ring_frames": meta["ring_frames"],
            "failed_calls": meta["failed_calls"], "kernels_variant": meta["kernels"],
            "worker_pinned": meta["worker_pinned"], "caller_pinned_cpu": 0, "memory_locked": meta["memory_locked"],
            "worker_sched_fifo": meta["worker_sched_fifo"], "caller_sched_fifo": meta["caller_sched_fifo"],
            "steal_pct": meta["steal"].get("all", {}).get("steal_pct"), "steal": meta["steal"],
            "rusage": meta["rusage"], "wall_s": meta["wall_s"], "loadavg": [round(x, 2) for x in os.getloadavg()],
            "unpreempted": unpreempted(lat, base + ".preempt.u8"),
        })
        if threads == 1:
            e["worker_pinned"] = None
        self.kernels[name] = e
        self.hist[name] = hist
        self.checks[name] = base + ".check.npy"
        log(f"{name}: {stats['calls']} calls, p50 {stats['p50_us']:.1f} us, p99.9 {stats['p999_us']:.1f} us, "
            f"max {stats['max_us']:.1f} us, floor {floor:.1f} us ({e['floor_kind']}), x{e['p50_over_floor']:.2f}")
        return e

    def run_shipped(self, models):
        """kernels["shipped"]: the default model as an RTC calls it, raw uint16 frame -> modes on 2
        threads, its hybrid path when it has one (else cnn); floor = its convs at the FMA peak plus
        its weight bytes (the slopes rows the hybrid reads included) at the read bandwidth, the ops
        running one after the other. Then the ONNX Runtime peer of the same frame -> modes work."""
        a = self.a
        mid = a.shipped_id
        if mid not in models:
            self.notes.append(f"shipped: {mid} not linked into {a.bin}")
            return
        man = load_json(os.path.join(a.shipped_model, "manifest.json"))
        residual = man.get("linear_base") is not None and man.get("cnn_output") == "residual"
        paths = models[mid]["paths"]
        if residual and "hybrid" not in paths:
            raise SystemExit(f"bench: {a.shipped_model} is a residual model but {mid} has no hybrid path "
                             "(generated without a calibration?)")
        path = "hybrid" if "hybrid" in paths else "cnn"
        h, w = models[mid]["frame_h"], models[mid]["frame_w"]
        if os.path.realpath(a.shipped_calib) == os.path.realpath(a.calib) and (h, w) == self.ring_hw:
            ring_path = self.ring_path
        else:
            ring, info = make_ring(h, w, a.ring, a.frames_from, a.shipped_calib, seed=5)
            ring_path = os.path.join(self.raw, "ring_shipped.npy")
            np.save(ring_path, ring)
            self.notes.append(f"shipped: its own ring of {info['frames']} frames ({info['source']}, "
                              f"calibration {os.path.relpath(a.shipped_calib, ROOT)})")
        self.shipped_ring = ring_path
        cost = dict(paths[path])
        e = self.run_kernel("shipped", mid, path, models[mid]["paths"][path]["storage"], 2, cost, name="shipped",
                            calls=a.shipped_calls, max_seconds=a.shipped_max_seconds, ring_path=ring_path)
        bw = self.bandwidth(cost["bytes"], 2)
        bw_floor = bw["min_ns"] * cost["bytes"] / bw["bytes"] * 1e-3
        conv_floor = cost["flops_conv"] / (self.peak_per_core() * 2) * 1e-3
        floor = conv_floor + bw_floor
        u = e["unpreempted"] or {}
        e.update({
            "floor_us": round(floor, 3), "floor_kind": "sum: convs at the FMA peak + weights at the read bandwidth",
            "floor_convs_compute_us": round(conv_floor, 3), "floor_weights_bandwidth_us": round(bw_floor, 3),
            "p50_over_floor": round(e["p50_us"] / floor, 3),
            "p999_unpreempted_us": u.get("p999_us"),
            "preempted_fraction": round(u.get("calls_preempted", 0) / e["calls"], 6) if u else None,
            "model_dir": os.path.relpath(a.shipped_model, ROOT), "calib": os.path.relpath(a.shipped_calib, ROOT),
            "cnn_output": man.get("cnn_output", "modes"), "input_layout": man["input"]["layout"],
            "linear_base": ({"n_modes": man["linear_base"]["n_modes"],
                             "gain_tables": len(man["linear_base"]["rss_edges_nm"]) + 1} if residual else None),
        })
        log(f"shipped ({path}): floor {floor:.1f} us = convs {conv_floor:.1f} + weights {bw_floor:.1f} us "
            f"(x{e['p50_over_floor']:.2f}); p99.9 unpreempted {e['p999_unpreempted_us']} us, preempted "
            f"{e['preempted_fraction']}")
        try:
            self.engine("onnxruntime", "shipped", a.shipped_model, name="onnxruntime_shipped", ring_path=ring_path,
                        c_check="shipped", extra=["--shipped-calib", a.shipped_calib])
            p = self.peers["onnxruntime_shipped"]
            p["c_over_ort_p50"] = round(e["p50_us"] / p["p50_us"], 4)
            e["c_over_onnxruntime_p50"] = p["c_over_ort_p50"]
            log(f"shipped: C / ONNX Runtime (p50) = {p['c_over_ort_p50']:.3f}")
        except (RuntimeError, subprocess.SubprocessError) as ex:
            self.notes.append(f"onnxruntime on the shipped model failed: {ex}")
            log(f"onnxruntime on the shipped model failed: {ex}")

    def bit_exact(self, calib):
        """MVM outputs on the first ring frames against codegen/golden.py (the contract), per storage."""
        try:
            from codegen.golden import Golden
        except ImportError as ex:
            self.notes.append(f"bit-exactness not checked: {ex}")
            return {}
        res = {}
        ring = np.load(self.ring_path)
        for storage in STORAGES:
            g = Golden(calib_dir=calib, storage=storage)
            for fam, path in (("mvm_slopes", "slopes"), ("mvm_frame", "frame")):
                n = f"{fam}_{storage}_2t"
                if n not in self.checks or not os.path.isfile(self.checks[n]):
                    continue
                got = np.load(self.checks[n])
                want, st = getattr(g, path)(ring[:len(got)])
                ok = bool(all(s == "OK" for s in st) and np.array_equal(got.view(np.uint32), want.view(np.uint32)))
                res[n] = {"bit_exact": ok, "frames": int(len(got)),
                          "mismatches": int(np.sum(got.view(np.uint32) != want.view(np.uint32)))}
                self.kernels[n]["bit_exact_vs_golden"] = ok
                log(f"{n}: {'bit-exact' if ok else 'NOT bit-exact'} vs codegen/golden.py on {len(got)} frames")
        return res

    def layers(self, fam, model_id, path):
        """Where one call's time goes, op by op, on one thread (pwfs-bench layers)."""
        out = os.path.join(self.raw, f"layers_{fam}.json")
        run_json([self.a.bin, "layers", "--model", model_id, "--path", path, "--frames", self.ring_path,
                  "--calls", 30 if self.a.smoke else 300, "--json-out", out])
        d = load_json(out)
        peak = self.peak_per_core()
        for o in d["ops"]:
            o["p50_us"] = round(o["p50_ns"] / 1e3, 2)
            o["fma_peak_fraction"] = round(o["gflops"] / peak, 3) if peak and o["flops"] else None
        self.layer_profiles[fam] = d
        log(f"layers {fam}: " + ", ".join(f"{o['name']} {o['p50_us']:.0f} us" for o in d["ops"]))

    # peers
    def openblas(self, which, matrix, coretype):
        name = f"openblas_sgemv_{which}" + (f"_{coretype.lower()}" if coretype else "")
        base = os.path.join(self.raw, name)
        env = dict(os.environ)
        if coretype:
            env["OPENBLAS_CORETYPE"] = coretype
        env.pop("OPENBLAS_NUM_THREADS", None)
        calls = self.a.peer_calls if which == "slopes" else max(1, self.a.peer_calls // 10)
        run_json([self.a.openblas_bin, "--matrix", matrix, "--calls", calls, "--warmup", max(20, self.a.warmup // 5),
                  "--threads", 2, "--max-seconds", self.a.max_seconds, "--min-calls", min(self.a.min_calls, calls),
                  "--lock", self.a.lock, "--fifo", self.a.fifo, "--raw-out", base + ".u64", "--json-out", base + ".json",
                  "--preempt-out", base + ".preempt.u8"], env=env)
        meta = load_json(base + ".json")
        lat = np.fromfile(base + ".u64", dtype="<u8")
        stats, hist = summarize(lat)
        e = {"peer": "openblas cblas_sgemv", "threads": meta["threads"], "dtype": "fp32", "matrix": f"{meta['m']}x{meta['n']}"}
        e.update(stats)
        e.update({"corename": meta["corename"], "config": meta["config"], "env": meta["env"],
                  "coretype_requested": coretype, "calls_requested": meta["calls_requested"],
                  "input": "ring of 64 precomputed vectors (slopes / dI not timed)",
                  "steal_pct": meta["steal"].get("all", {}).get("steal_pct"), "wall_s": meta["wall_s"],
                  "loadavg": [round(x, 2) for x in os.getloadavg()],
                  "unpreempted": unpreempted(lat, base + ".preempt.u8")})
        self.peers[name] = e
        self.hist[name] = hist
        log(f"{name}: {meta['corename']}, {stats['calls']} calls, p50 {stats['p50_us']:.1f} us, "
            f"p99.9 {stats['p999_us']:.1f} us, max {stats['max_us']:.1f} us")

    def engine(self, engine, fam, model_dir, name=None, ring_path=None, c_check=None, extra=()):
        name = name or f"{'onnxruntime' if engine == 'onnxruntime' else 'torch'}_{fam}"
        base = os.path.join(self.raw, name)
        onnx_name = (name if extra else os.path.basename(model_dir.rstrip("/"))) + ".onnx"
        run_json([sys.executable, os.path.abspath(__file__), "peer", "--engine", engine, "--model", model_dir,
                  "--ring", ring_path or self.ring_path, "--threads", 2, "--calls", self.a.slow_calls,
                  "--warmup", self.secs(20, 3), "--warmup-seconds", self.secs(5.0, 0.5),
                  "--max-seconds", self.a.max_seconds,
                  "--min-calls", min(self.a.min_calls, self.a.slow_calls), "--raw-out", base + ".u64",
                  "--json-out", base + ".json", "--check-out", base + ".check.npy",
                  "--onnx-out", os.path.join(self.out, "onnx", onnx_name), *extra])
        meta = load_json(base + ".json")
        stats, hist = summarize(np.fromfile(base + ".u64", dtype="<u8"))
        e = {"peer": engine, "kernel": fam, "threads": meta["threads"], "dtype": "fp32"}
        e.update(stats)
        meta.pop("calls", None)
        steal = meta.pop("steal", {})
        e.update(meta)
        e["steal_pct"] = steal.get("all", {}).get("steal_pct")
        e["loadavg"] = [round(x, 2) for x in os.getloadavg()]
        c_check = self.checks.get(c_check or f"{fam}_fp32_2t")
        if c_check and os.path.isfile(c_check):
            got, ref = np.load(base + ".check.npy"), np.load(c_check)
            k = min(len(got), len(ref))
            e["max_abs_diff_vs_c_nm"] = float(np.max(np.abs(got[:k].astype(np.float64) - ref[:k])))
            e["max_abs_c_nm"] = float(np.max(np.abs(ref[:k])))
        self.peers[name] = e
        self.hist[name] = hist
        log(f"{name}: {stats['calls']} calls, p50 {stats['p50_us']:.1f} us, p99.9 {stats['p999_us']:.1f} us, "
            f"max {stats['max_us']:.1f} us")

    # everything
    def run(self):
        a = self.a
        t_start = time.time()
        stat0 = read_stat()
        machine = machine_info()
        lst = json.loads(run_json([a.bin, "list"])[0])
        models = {m["id"]: m for m in lst["models"]}
        machine["timer_overhead_ns"] = lst.get("timer_overhead_ns")
        if not lst["avx512"]:
            self.notes.append("this CPU has no AVX-512: the kernels ran their reference (_ref) variants and the "
                              "FMA-peak floor could not be measured")
        paper0 = models[f"{a.paper_prefix}_fp32"]
        h, w = paper0["frame_h"], paper0["frame_w"]
        ring, ring_info = make_ring(h, w, a.ring, a.frames_from, a.calib, seed=5)
        for m in models.values():
            if m["id"] != a.shipped_id and (m["frame_h"], m["frame_w"]) != (h, w):
                raise SystemExit(f"bench: model {m['id']} has a {m['frame_h']}x{m['frame_w']} frame, "
                                 f"the paper model {h}x{w}; one ring serves all")
        self.ring_path = os.path.join(self.raw, "ring.npy")
        self.ring_hw = (h, w)
        np.save(self.ring_path, ring)
        log(f"ring: {len(ring)} frames {h}x{w} ({ring_info['source']}); calls {a.calls} (2 threads), "
            f"{a.calls_1t} (1 thread), warm-up {a.warmup}, per-kernel cap "
            f"{str(a.max_seconds) + ' s' if a.max_seconds > 0 else 'none'}")
        self.fma()
        model_dirs = {"paper": a.paper_model, "quad": a.quad_model}
        for fam, which, path in FAMILIES:
            for storage in STORAGES:
                mid = f"{a.paper_prefix if which == 'paper' else a.quad_prefix}_{storage}"
                if mid not in models or path not in models[mid]["paths"]:
                    self.notes.append(f"{fam} {storage}: not built ({mid} lacks the {path} path)")
                    continue
                cost = dict(models[mid]["paths"][path])
                for threads in (2, 1):
                    self.run_kernel(fam, mid, path, storage, threads, cost)
                if storage == "fp32":
                    self.layers(fam, mid, path)
            if fam.startswith("cnn"):
                for engine in ("onnxruntime", "torch"):
                    try:
                        self.engine(engine, fam, model_dirs[which])
                    except (RuntimeError, subprocess.SubprocessError) as ex:
                        self.notes.append(f"{engine} on {fam} failed: {ex}")
                        log(f"{engine} on {fam} failed: {ex}")
            else:
                which_m = "slopes" if path == "slopes" else "frame"
                matrix = os.path.join(a.calib, f"reconstructor_{which_m}.npy")
                cores = [None, "SkylakeX"]
                if "avx512_bf16" in machine["cpu_flags"]:
                    cores.append("Cooperlake")
                for ct in cores:
                    try:
                        self.openblas(which_m, matrix, ct)
                    except (RuntimeError, subprocess.SubprocessError) as ex:
                        self.notes.append(f"OpenBLAS ({ct or 'default'}) on {fam} failed: {ex}")
                        log(f"OpenBLAS ({ct or 'default'}) on {fam} failed: {ex}")
        self.run_shipped(models)
        self.fma()
        checks = self.bit_exact(a.calib)
        machine["loadavg_end"] = list(os.getloadavg())
        machine["steal_whole_run"] = steal_between(stat0, read_stat())
        machine["fma_peak_gflops_per_core"] = round(self.peak_per_core(), 2)
        machine["fma_peak_gflops_2_cores"] = round(2 * self.peak_per_core(), 2)
        machine["openblas_corenames"] = sorted({p["corename"] for p in self.peers.values() if "corename" in p})
        machine["openblas_default_corename"] = next((p["corename"] for n, p in self.peers.items()
                                                     if n.startswith("openblas") and not p["coretype_requested"]), None)
        try:
            import onnxruntime
            machine["onnxruntime"] = onnxruntime.__version__
        except ImportError:
            pass
        try:
            import torch
            machine["torch"] = torch.__version__
        except ImportError:
            pass
        targets = self.targets()
        doc = {
            "machine": machine,
            "kernels": self.kernels,
            "peers": self.peers,
            "floors": self.floors,
            "layers_1t": self.layer_profiles,
            "targets": targets,
            "bit_exact": checks,
            "run": {"ring": ring_info, "calls_2t": a.calls, "calls_1t": a.calls_1t, "warmup": a.warmup,
                    "max_seconds_per_kernel": a.max_seconds, "peer_calls": a.peer_calls, "slow_calls": a.slow_calls,
                    "lock_memory": bool(a.lock), "sched_fifo": a.fifo, "smoke": bool(a.smoke),
                    "paper_model": os.path.relpath(a.paper_model, ROOT), "quad_model": os.path.relpath(a.quad_model, ROOT),
                    "calib": os.path.relpath(a.calib, ROOT), "calls_shipped": a.shipped_calls,
                    "shipped_model": os.path.relpath(a.shipped_model, ROOT), "wall_s": round(time.time() - t_start, 1),
                    "percentiles": "nearest rank over the measured calls (warm-up excluded)"},
            "notes": self.notes,
            "histograms": {"edges_us": [round(x, 4) for x in HIST_EDGES_US], "series": self.hist},
        }
        tmp = os.path.join(self.out, "latency.json.tmp")
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, os.path.join(self.out, "latency.json"))
        pngs = self.plots()
        with open(os.path.join(self.out, "latency.md"), "w") as f:
            f.write(render_md(doc, pngs))
        log(f"wrote {os.path.join(self.out, 'latency.json')}, latency.md and {len(pngs)} PNGs "
            f"in {time.time() - t_start:.0f} s")
        return 0

    # targets of issue 5 section 2, judged on this run's 2-thread numbers (every call counted)
    def targets(self):
        K, P, T = self.kernels, self.peers, []

        def add(name, ok, detail):
            T.append({"target": name, "pass": None if ok is None else bool(ok), "detail": detail})

        def best_openblas(which):
            c = [p for n, p in P.items() if n.startswith(f"openblas_sgemv_{which}")]
            return min(c, key=lambda p: p["p50_us"]) if c else None

        s32 = K.get("mvm_slopes_fp32_2t")
        ob = best_openblas("slopes")
        if s32:
            add("slopes MVM fp32: median <= 1.15 x bandwidth floor", s32["p50_over_bandwidth_floor"] <= 1.15,
                f"median {s32['p50_us']:.1f} us, floor {s32['bandwidth_floor_us']:.1f} us "
                f"(x{s32['p50_over_bandwidth_floor']:.2f})")
            if ob:
                add("slopes MVM fp32: median below OpenBLAS's (best core type)", s32["p50_us"] < ob["p50_us"],
                    f"{s32['p50_us']:.1f} us vs OpenBLAS {ob['corename']} {ob['p50_us']:.1f} us")
                add("slopes MVM fp32: p99.9 <= 1/3 of OpenBLAS's p99.9", s32["p999_us"] <= ob["p999_us"] / 3,
                    f"{s32['p999_us']:.1f} us vs OpenBLAS {ob['corename']} {ob['p999_us']:.1f} us / 3 = "
                    f"{ob['p999_us'] / 3:.1f} us" + unpreempted_detail(s32, ob))
            for st in ("fp16", "bf16"):
                r = K.get(f"mvm_slopes_{st}_2t")
                if r:
                    be = r.get("bit_exact_vs_golden")
                    add(f"slopes MVM {st}: median <= 0.6 x fp32 median, bit-exact to golden",
                        (r["p50_us"] <= 0.6 * s32["p50_us"]) and be is True,
                        f"{r['p50_us']:.1f} us = x{r['p50_us'] / s32['p50_us']:.2f} of fp32; bit-exact on the ring "
                        f"frames vs codegen/golden.py: {be}")
        c = K.get("cnn_paper_fp32_2t")
        ort = P.get("onnxruntime_cnn_paper")
        if c:
            add("paper CNN fp32: median <= 1.3 x compute floor", c["p50_over_compute_floor"] <= 1.3,
                f"median {c['p50_us']:.1f} us, compute floor {c['compute_floor_us']:.1f} us "
                f"(x{c['p50_over_compute_floor']:.2f})")
            if ort:
                add("paper CNN fp32: >= 5 x faster than ONNX Runtime (median)", ort["p50_us"] >= 5 * c["p50_us"],
                    f"ONNX Runtime {ort['p50_us']:.1f} us / {c['p50_us']:.1f} us = x{ort['p50_us'] / c['p50_us']:.2f}")
        q = K.get("cnn_quadrant_fp32_2t")
        ortq = P.get("onnxruntime_cnn_quadrant")
        if q:
            add("quadrant CNN fp32: median <= 500 us on 2 cores", q["p50_us"] <= 500.0, f"median {q['p50_us']:.1f} us")
            if ortq:
                add("quadrant CNN fp32: >= 3 x faster than ONNX Runtime (median)", ortq["p50_us"] >= 3 * q["p50_us"],
                    f"ONNX Runtime {ortq['p50_us']:.1f} us / {q['p50_us']:.1f} us = x{ortq['p50_us'] / q['p50_us']:.2f}")
        for fam in ("cnn_paper", "cnn_quadrant"):
            k2, k1 = K.get(f"{fam}_fp32_2t"), K.get(f"{fam}_fp32_1t")
            if k2 and k1:
                add(f"{fam} fp32: 2 threads >= 1.8 x faster than 1 thread (median)", k1["p50_us"] >= 1.8 * k2["p50_us"],
                    f"{k1['p50_us']:.1f} us / {k2['p50_us']:.1f} us = x{k1['p50_us'] / k2['p50_us']:.2f}")
        if K:
            any_k = next(iter(K.values()))
            add("real-time set-up: threads pinned, memory prefaulted and locked", bool(any_k["memory_locked"]) and
                all(k["worker_pinned"] in (True, None) for k in K.values()) and
                all(k["rusage"]["minor_faults"] == 0 and k["rusage"]["major_faults"] == 0 for k in K.values()),
                "caller on CPU 0, worker on CPU 1; mlockall " + ("yes" if any_k["memory_locked"] else "no") +
                "; page faults during the measured calls: " +
                str(sum(k["rusage"]["minor_faults"] + k["rusage"]["major_faults"] for k in K.values())))
            add("real-time set-up: SCHED_FIFO", any_k["worker_sched_fifo"] if self.a.fifo > 0 else None,
                ("requested at priority %d: worker %s, caller %s" % (self.a.fifo, any_k["worker_sched_fifo"],
                                                                      any_k["caller_sched_fifo"]))
                if self.a.fifo > 0 else "not requested (BENCH_FIFO=0: on this shared 2-core VM two SCHED_FIFO "
                                        "spinners would starve the other users' work); make bench BENCH_FIFO=80")
        return T

    def plots(self):
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            import matplotlib.ticker
        except ImportError as ex:
            self.notes.append(f"no PNGs: {ex}")
            return []
        edges = np.asarray(HIST_EDGES_US)
        centers = np.sqrt(edges[:-1] * edges[1:])
        groups = {
            "cnn_paper": ["onnxruntime_cnn_paper", "torch_cnn_paper"],
            "cnn_quadrant": ["onnxruntime_cnn_quadrant", "torch_cnn_quadrant"],
            "shipped": ["onnxruntime_shipped"],
            "mvm_slopes": [n for n in self.peers if n.startswith("openblas_sgemv_slopes")],
            "mvm_frame": [n for n in self.peers if n.startswith("openblas_sgemv_frame")],
        }
        out = []
        for fam, peers in groups.items():
            names = [n for n in self.kernels if self.kernels[n]["kernel"] == fam] + [p for p in peers if p in self.peers]
            if not names:
                continue
            fig, ax = plt.subplots(figsize=(9, 5.2), dpi=110)
            for n in names:
                c = np.asarray(self.hist[n]["counts"], float)
                c[c == 0] = np.nan
                e = self.kernels.get(n) or self.peers.get(n)
                lbl = f"{n} (p50 {e['p50_us']:.0f}, max {e['max_us']:.0f} us, n={e['calls']})"
                ls = "--" if n in self.peers else ("-" if n.endswith("_2t") or n == "shipped" else ":")
                ax.step(centers, c, where="mid", ls=ls, lw=1.3, label=lbl)
            fl = [self.kernels[n]["floor_us"] for n in names if n in self.kernels and (n.endswith("fp32_2t") or
                                                                                        n == "shipped")]
            for f in fl:
                ax.axvline(f, color="k", lw=0.8, alpha=0.6)
                ax.text(f, 0.98, "fp32 floor, 2 cores ", rotation=90, va="top", ha="right", fontsize=7,
                        transform=ax.get_xaxis_transform())
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel("latency per call, us (log scale; 20 bins per decade)")
            ax.set_ylabel("calls per bin (log scale)")
            ax.set_title(f"{fam}: raw frame in -> modes out (peers dashed; 1 thread dotted)")
            ax.grid(True, which="both", alpha=0.25)
            ax.legend(fontsize=6.5, loc="upper right")
            fig.tight_layout()
            p = os.path.join(self.out, f"hist_{fam}.png")
            fig.savefig(p)
            plt.close(fig)
            out.append(os.path.basename(p))
        return out


def unpreempted_detail(ours, peer):
    a, b = ours.get("unpreempted"), peer.get("unpreempted")
    if not a or not b or "p999_us" not in a or "p999_us" not in b:
        return ""
    return (f"; over the calls no context switch touched ({a['calls_preempted']:,} and {b['calls_preempted']:,} "
            f"preempted calls left out): {a['p999_us']:.1f} vs {b['p999_us']:.1f} us")


def _fmt(v, nd=1):
    return "-" if v is None else (f"{v:,.{nd}f}" if isinstance(v, float) else str(v))


def render_md(doc, pngs):
    m, run = doc["machine"], doc["run"]
    L = ["# Latency benchmark (`make bench`)", ""]
    sw = m["steal_whole_run"].get("all", {})
    L += [f"Run {m['date_utc']}, commit {m['git_commit']}, {m['cpu_model']} ({m['cpus_online']} CPUs, L3 {m['l3_cache']}, "
          f"{m['memory_gib']} GiB), kernel {m['kernel']}, clocksource {m['clocksource']}, governor: {m['cpufreq_governor']}, "
          f"isolated CPUs: {m['isolated_cpus'] or 'none'}.",
          f"Load average at start {', '.join(f'{x:.2f}' for x in m['loadavg_start'])}, at end "
          f"{', '.join(f'{x:.2f}' for x in m['loadavg_end'])}; steal time over the whole run: "
          f"{sw.get('steal_pct', 0):.2f} % ({sw.get('steal_ticks', 0)} of {sw.get('total_ticks', 0)} ticks).",
          f"Frames: a ring of {run['ring']['frames']} distinct uint16 frames ({run['ring']['source']}), the next one "
          f"each call. Calls: {run['calls_2t']:,} per kernel on 2 threads, {run['calls_1t']:,} on 1 thread "
          f"(after {run['warmup']:,} warm-up calls)"
          + (f", capped at about {run['max_seconds_per_kernel']} s per kernel (the `calls` column says how many ran)"
             if run["max_seconds_per_kernel"] else "") + ".",
          f"Models: paper `{run['paper_model']}`, quadrant `{run['quad_model']}`, calibration `{run['calib']}`. "
          f"Percentiles: {run['percentiles']}. Timer: CLOCK_MONOTONIC around each call, "
          f"{(m.get('timer_overhead_ns') or {}).get('p50', '?')} ns per pair of reads (median). "
          f"Environment: " + ", ".join(f"{k}={v if v is not None else '(unset)'}" for k, v in m["env"].items()) +
          f". Run time {run['wall_s']:.0f} s."
          + (" **Smoke run (few calls): the numbers mean nothing.**" if run["smoke"] else ""), ""]
    L += ["## Kernels (pwfsrec_reconstruct: raw uint16 frame in, modes out)", "",
          "| kernel | dtype | thr | calls | p50 us | p90 | p99 | p99.9 | p99.99 | max | floor us | p50 / floor | steal % | preempted |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, k in doc["kernels"].items():
        L.append(f"| {k['kernel']} | {k['dtype']} | {k['threads']} | {k['calls']:,} | {k['p50_us']:,.1f} | {k['p90_us']:,.1f} | "
                 f"{k['p99_us']:,.1f} | {k['p999_us']:,.1f} | {k['p9999_us']:,.1f} | {k['max_us']:,.1f} | "
                 f"{k['floor_us']:,.1f} ({k['floor_kind'][0]}) | {k['p50_over_floor']:.2f} | {_fmt(k['steal_pct'], 2)} | "
                 f"{k['rusage']['involuntary_ctxsw']:,} |")
    L += ["", "steal %: the hypervisor's steal ticks over all CPUs during the kernel's measured calls (/proc/stat); "
          "preempted: involuntary context switches of the bench process in that time (getrusage).",
          "", "floor = max(bandwidth floor, compute floor) for the same number of cores: (b) the best pass of a "
          "plain read loop over a buffer of the kernel's weight bytes, (c) FLOPs / (best measured single-core FMA "
          "peak x threads), the FLOPs counting each conv at its support pixels only (MFLOP dense: at every pixel, "
          "for comparison; bench/README.md). Both for every kernel:", "",
          "| kernel | dtype | thr | weight bytes | MFLOP | MFLOP dense | bandwidth floor us | x | compute floor us | x |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for n, k in doc["kernels"].items():
        L.append(f"| {k['kernel']} | {k['dtype']} | {k['threads']} | {k['bytes']:,} | {k['flops'] / 1e6:,.1f} | "
                 f"{k['flops_dense'] / 1e6:,.1f} | "
                 f"{k['bandwidth_floor_us']:,.1f} | {k['p50_over_bandwidth_floor']:.2f} | {k['compute_floor_us']:,.1f} | "
                 f"{k['p50_over_compute_floor']:.2f} |")
    sh = doc["kernels"].get("shipped")
    if sh:
        ort = doc["peers"].get("onnxruntime_shipped")
        L += ["", "## The shipped reconstructor (the default model as an RTC calls it)", "",
              f"`{sh['model_dir']}` ({sh['model']}, {sh['input_layout']} input, cnn_output {sh['cnn_output']}) on "
              f"`{sh['calib']}`, path **{sh['path']}**, {sh['dtype']}, 2 threads: raw uint16 frame in, modes out. "
              "Floor = the convs' FLOPs at the FMA peak + the weight bytes (the slopes reconstructor rows the hybrid "
              "reads included) at the read bandwidth, the ops running one after the other.", "",
              "| path | calls | p50 us | p99.9 us | p99.9 unpreempted us | preempted | floor us (convs + weights) | "
              "p50 / floor | ONNX Runtime p50 us | C / ORT (p50) |", "|---|---|---|---|---|---|---|---|---|---|",
              f"| {sh['path']} | {sh['calls']:,} | {sh['p50_us']:,.1f} | {sh['p999_us']:,.1f} | "
              f"{_fmt(sh['p999_unpreempted_us'])} | {100 * (sh['preempted_fraction'] or 0):.2f} % | "
              f"{sh['floor_us']:,.1f} ({sh['floor_convs_compute_us']:,.1f} + {sh['floor_weights_bandwidth_us']:,.1f}) | "
              f"{sh['p50_over_floor']:.2f} | {_fmt(ort['p50_us']) if ort else '-'} | "
              f"{_fmt(ort['c_over_ort_p50'], 3) if ort else '-'} |"]
        if ort:
            ov = ort.get("session_run_overhead") or {}
            L += ["", f"ONNX Runtime peer: {ort.get('onnx', '')}; timed from Python around `sess.run` of the raw "
                  f"frame (an empty `sess.run` costs {_fmt(ov.get('p50_us'))} us p50 here); max |diff| vs the C "
                  f"path {ort.get('max_abs_diff_vs_c_nm', float('nan')):.2g} nm (|modes| up to "
                  f"{ort.get('max_abs_c_nm', float('nan')):.3g} nm)."]
    L += ["", "## Peers (same matrices, same model, same run)", "",
          "| peer | threads | calls | p50 us | p90 | p99 | p99.9 | p99.99 | max | what ran |", "|---|---|---|---|---|---|---|---|---|---|"]
    for n, p in doc["peers"].items():
        what = (f"corename {p['corename']}, OPENBLAS_CORETYPE={p['env'].get('OPENBLAS_CORETYPE')}, {p['matrix']}"
                if "corename" in p else f"{p['peer']} {p.get('version', '')}, {p.get('onnx', p.get('mode', ''))}")
        if "max_abs_diff_vs_c_nm" in p:
            what += f"; max |diff| vs the C kernel {p['max_abs_diff_vs_c_nm']:.2g} nm (|modes| up to {p['max_abs_c_nm']:.3g})"
        L.append(f"| {n} | {p['threads']} | {p['calls']:,} | {p['p50_us']:,.1f} | {p['p90_us']:,.1f} | {p['p99_us']:,.1f} | "
                 f"{p['p999_us']:,.1f} | {p['p9999_us']:,.1f} | {p['max_us']:,.1f} | {what} |")
    L += ["", "OpenBLAS and the two engines get their inputs ready-made (a ring of 64 vectors / preprocessed frames); "
          "the kernels' times include validation and preprocessing of the raw frame. ONNX Runtime and PyTorch are "
          "timed from Python (`time.perf_counter_ns` around one call).", ""]
    rows = [(n, e) for n, e in list(doc["kernels"].items()) + list(doc["peers"].items())
            if e.get("unpreempted") and "p999_us" in e["unpreempted"] and e.get("threads") == 2]
    if rows:
        L += ["## Tails with and without preemption (2 threads)", "",
              "A call is preempted when the process's involuntary context switches (getrusage, every thread; read "
              "before and after each call, outside its timed window) moved during it. The targets count every call; "
              "this table separates the tail the guest OS's preemptions explain from the rest (the hypervisor, the "
              "memory system, the kernel itself).", "",
              "| kernel / peer | calls | preempted | p99.9 all | p99.9 unpreempted | p99.99 unpreempted | max unpreempted |",
              "|---|---|---|---|---|---|---|"]
        for n, e in rows:
            u = e["unpreempted"]
            L.append(f"| {n} | {e['calls']:,} | {u['calls_preempted']:,} | {e['p999_us']:,.1f} | {u['p999_us']:,.1f} | "
                     f"{u['p9999_us']:,.1f} | {u['max_us']:,.1f} |")
        L.append("")
    if doc.get("layers_1t"):
        L += ["## Where the time goes (fp32, 1 thread, op by op)", "",
              "`pwfs-bench layers`: the ops of one call run in sequence on one thread, each timed on its own "
              "(`pwfsrec_debug_run_ops`), so each meets the caches the ops before it left; the median per op over "
              "the rounds (the first op includes the frame validation). FMA peak fraction = the op's FLOPs per "
              "second over the single-core peak; GB/s = weight bytes per second.", "",
              "| kernel | op | us | share | GFLOP/s | of FMA peak | weight GB/s |", "|---|---|---|---|---|---|---|"]
        for fam, d in doc["layers_1t"].items():
            tot = sum(o["p50_ns"] for o in d["ops"]) or 1
            for o in d["ops"]:
                fr = o.get("fma_peak_fraction")
                L.append(f"| {fam} | {o['name']} | {o['p50_us']:,.1f} | {100 * o['p50_ns'] / tot:.0f} % | "
                         f"{o['gflops']:.1f} | {'' if fr is None else f'{100 * fr:.0f} %'} | "
                         f"{o['gbps']:.1f} |")
        L.append("")
    L += ["## Floors (measured in this run)", ""]
    for i, r in enumerate(doc["floors"]["fma"]):
        L.append(f"- FMA peak ({'start' if i == 0 else 'end'} of the run; AVX-512, 16 independent accumulators): "
                 f"CPU 0 {r['cpu0']['best_gflops']:.1f} GFLOP/s best ({r['cpu0']['median_gflops']:.1f} median), CPU 1 "
                 f"{r['cpu1']['best_gflops']:.1f} ({r['cpu1']['median_gflops']:.1f}), both at once "
                 f"{r['both_concurrent']['best_gflops']:.1f} ({r['both_concurrent']['median_gflops']:.1f}).")
    L.append(f"- Compute floors use the best single-core value x threads: {m['fma_peak_gflops_per_core']:.1f} GFLOP/s "
             f"per core, {m['fma_peak_gflops_2_cores']:.1f} on 2 cores.")
    L += ["", "Read loop (floor = best pass of the better of two patterns: one sequential stream per thread, or 8 "
          "interleaved streams per thread, each for half the time):", "",
          "| read buffer | threads | pattern | passes | best us | GB/s (best) | median us | GB/s (median) | p99 us |",
          "|---|---|---|---|---|---|---|---|---|"]
    for key, r in sorted(doc["floors"]["bandwidth"].items(), key=lambda kv: (kv[1]["bytes"], kv[1]["threads"])):
        L.append(f"| {r['bytes'] / 1e6:,.2f} MB | {r['threads']} | {r.get('pattern', '')} | {r['passes']:,} | {r['min_ns'] / 1e3:,.1f} | "
                 f"{r['best_gbps']:.1f} | {r['median_ns'] / 1e3:,.1f} | {r['median_gbps']:.1f} | {r['p99_ns'] / 1e3:,.1f} |")
    L += ["", "## Targets (issue 5 section 2; this run, 2 threads unless stated)", ""]
    for t in doc["targets"]:
        mark = "PASS" if t["pass"] is True else "FAIL" if t["pass"] is False else "NOT TESTED"
        L.append(f"- **{mark}** {t['target']}: {t['detail']}")
    if doc["bit_exact"]:
        L += ["", "## Bit-exactness of the MVM builds in this run", ""]
        for n, r in doc["bit_exact"].items():
            L.append(f"- {n}: {'bit-exact' if r['bit_exact'] else 'NOT bit-exact'} against codegen/golden.py on "
                     f"{r['frames']} ring frames ({r['mismatches']} differing values)")
    L += ["", "## Histograms", ""] + [f"![{p}]({p})" for p in pngs]
    L += ["", "## Notes", "",
          "- A shared 2-core VM: other users' jobs and the hypervisor (steal column) preempt the bench; tails (p99.9 "
          "and beyond, max) measure this machine's noise as much as the kernels. bench/README.md lists what an "
          "integrator sets up to bring the worst case down."]
    L += [f"- {n}" for n in doc["notes"]]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(prog="bench/bench.py", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    pp = sub.add_parser("peer")
    pp.add_argument("--engine", choices=("onnxruntime", "torch"), required=True)
    pp.add_argument("--model", required=True)
    pp.add_argument("--ring", required=True)
    pp.add_argument("--threads", type=int, default=2)
    pp.add_argument("--calls", type=int, default=1000)
    pp.add_argument("--warmup", type=int, default=20)
    pp.add_argument("--warmup-seconds", type=float, default=5.0)
    pp.add_argument("--max-seconds", type=float, default=0)
    pp.add_argument("--min-calls", type=int, default=100)
    pp.add_argument("--raw-out", required=True)
    pp.add_argument("--json-out", required=True)
    pp.add_argument("--check-out", required=True)
    pp.add_argument("--onnx-out", required=True)
    pp.add_argument("--shipped-calib", default=None,
                    help="onnxruntime only: the whole frame -> modes graph (shipped_onnx) on this calibration")
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "peer":
        return peer_main(ap.parse_args(argv))
    ap.add_argument("--out", required=True)
    ap.add_argument("--bin", required=True)
    ap.add_argument("--openblas-bin", required=True)
    ap.add_argument("--paper-model", required=True)
    ap.add_argument("--quad-model", required=True)
    ap.add_argument("--calib", required=True)
    ap.add_argument("--paper-prefix", default="bp")
    ap.add_argument("--quad-prefix", default="bq")
    ap.add_argument("--frames-from", default=None, help="a simulator dataset's frames.npy (uint16)")
    ap.add_argument("--ring", type=int, default=64)
    ap.add_argument("--calls", type=int, default=100000, help="measured calls per kernel on 2 threads")
    ap.add_argument("--calls-1t", type=int, default=None, help="on 1 thread (default: --calls)")
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--max-seconds", type=float, default=0, help="cap per kernel and peer (0: none)")
    ap.add_argument("--min-calls", type=int, default=2000, help="floor of the cap")
    ap.add_argument("--peer-calls", type=int, default=20000, help="OpenBLAS calls (the frame matrix: a tenth)")
    ap.add_argument("--slow-calls", type=int, default=1000, help="ONNX Runtime and PyTorch calls")
    ap.add_argument("--lock", type=int, default=1)
    ap.add_argument("--fifo", type=int, default=0)
    ap.add_argument("--shipped-model", required=True, help="the default model's directory (manifest.json)")
    ap.add_argument("--shipped-calib", required=True, help="its calibration")
    ap.add_argument("--shipped-id", default="bs_fp32", help="its build linked into --bin")
    ap.add_argument("--shipped-calls", type=int, default=100000, help="measured calls of the shipped entry")
    ap.add_argument("--shipped-max-seconds", type=float, default=0, help="cap for the shipped entry (0: none)")
    ap.add_argument("--smoke", action="store_true", help="short floors (for make test)")
    a = ap.parse_args(argv)
    if a.calls_1t is None:
        a.calls_1t = a.calls
    for p in (a.bin, a.openblas_bin):
        if not (os.path.isfile(p) and os.access(p, os.X_OK)):
            raise SystemExit(f"bench: {p}: not built (make bench builds it)")
    return Bench(a).run()


if __name__ == "__main__":
    sys.exit(main())
