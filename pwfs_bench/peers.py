"""The peers: OpenBLAS cblas_sgemv on the calibration's matrices (pwfs-bench-openblas), ONNX Runtime and
PyTorch on the same models, each engine timed in its own process (`pwfs_bench/bench.py peer`, peer_main)."""
import json
import os
import sys
import time

import numpy as np

from pwfs_formats import read_manifest

from .models import manifest_module, preprocess, shipped_onnx
from .stats import nearest_rank, summarize, unpreempted
from .system import read_stat, steal_between
from .util import load_json, log, run_json

# The peer subprocess is this command line's `peer` subcommand.
CLI = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench.py")


def ort_session(ort, model, threads):
    """An ONNX Runtime CPU session as every engine peer runs it: intra-op threads, one inter-op thread,
    sequential, all graph optimisations."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"]), so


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
        sess, so = ort_session(ort, a.onnx_out, a.threads)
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

        manifest = read_manifest(a.model)
        onnx_path = os.path.join(a.model, "model.onnx")
        if os.path.isfile(onnx_path):
            info["onnx"] = "model.onnx beside manifest.json (pwfs_trainer/export.py)"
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
                    from pwfs_trainer.export import write_onnx

                    write_onnx(a.model, onnx_path)
                    info["onnx"] = f"pwfs_trainer.export.write_onnx (torch.onnx.export failed: {type(e).__name__})"
            else:
                info["onnx"] = "torch.onnx.export of the manifest's module (cached)"
        sess, _ = ort_session(ort, onnx_path, a.threads)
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



class PeerRuns:
    """Methods of bench.Bench (they use its command line self.a, folders self.out and self.raw, the
    ring self.ring_path and the C kernels' outputs self.checks): each peer's entry in self.peers and
    its histogram in self.hist."""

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
        run_json([sys.executable, CLI, "peer", "--engine", engine, "--model", model_dir,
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

