"""make bench: latency of the generated kernels against OpenBLAS, ONNX Runtime, PyTorch and the floors.

    python pwfs_bench/bench.py --out DIR --bin pwfs-bench --openblas-bin pwfs-bench-openblas \
        --paper-model DIR --quad-model DIR --calib DIR [--frames-from frames.npy] [--calls N] ...
    python pwfs_bench/bench.py peer --engine onnxruntime|torch --model DIR --ring RING.npy ...   (internal)

Writes DIR/latency.json ({"machine", "kernels", "peers", "floors", "targets", "histograms", ...}),
DIR/latency.md (tables, floors, the latency targets as PASS/FAIL lines) and DIR/hist_<kernel>.png
(log-scale latency histograms). The C kernels are timed by pwfs_bench/pwfs_bench.c (one process per kernel
and thread count), the OpenBLAS peer by pwfs_bench/bench_openblas.c, ONNX Runtime and PyTorch each in a
subprocess of this script. This file is the command line and the order of the run; the parts are
kernels.py, peers.py (models.py: the peers' models), system.py (the machine and the floors),
stats.py, targets.py and report.py. pwfs_bench/README.md says what is measured and how to read it.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Run as a script, this file's folder heads sys.path, where its modules (stats, util, ...) would
# shadow top-level names: the clone's root replaces it, and the package is imported from there.
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [ROOT] + [p for p in sys.path if os.path.abspath(p or os.curdir) not in (HERE, ROOT)]

from pwfs_bench.kernels import FAMILIES, STORAGES, KernelRuns, make_ring  # noqa: E402
from pwfs_bench.peers import PeerRuns, peer_main  # noqa: E402
from pwfs_bench.report import write  # noqa: E402
from pwfs_bench.stats import HIST_EDGES_US  # noqa: E402
from pwfs_bench.system import FloorRuns, library_versions, machine_info, read_stat, steal_between  # noqa: E402
from pwfs_bench.targets import targets  # noqa: E402
from pwfs_bench.util import log, run_json  # noqa: E402


class Bench(FloorRuns, KernelRuns, PeerRuns):
    """One run: the command line, the folders, and what the parts add (kernels, peers, histograms,
    floors, notes), then the document the report is written from."""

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

    def run(self):
        a = self.a
        t_start = time.time()
        stat0 = read_stat()
        machine = machine_info()
        lst = json.loads(run_json([a.bin, "list"])[0])
        models = {m["id"]: m for m in lst["models"]}
        machine["timer_overhead_ns"] = lst.get("timer_overhead_ns")
        if not lst["avx512"]:
            self.notes.append("this CPU has no AVX-512: the kernels ran their AVX2 variants (the widest it runs) "
                              "and the floors are AVX2 loops")
        if "avx512_bf16" in machine["cpu_flags"]:
            self.floors["dpbf16"] = []
        else:
            self.notes.append("this CPU has no AVX512_BF16: the bf16 convs ran as FMAs under FTZ+DAZ (2 per channel "
                              "pair) and their floor is at the FMA peak; no floors.dpbf16")
        paper0 = models[f"{a.paper_prefix}_fp32"]
        h, w = paper0["frame_h"], paper0["frame_w"]
        ring, ring_info = make_ring(h, w, a.ring, a.frames_from, a.calib, seed=5)
        for m in models.values():
            if m["id"] not in (a.shipped_id, a.shipped_fp32_id) and (m["frame_h"], m["frame_w"]) != (h, w):
                raise SystemExit(f"bench: model {m['id']} has a {m['frame_h']}x{m['frame_w']} frame, "
                                 f"the paper model {h}x{w}; one ring serves all")
        self.ring_path = os.path.join(self.raw, "ring.npy")
        self.ring_hw = (h, w)
        np.save(self.ring_path, ring)
        log(f"ring: {len(ring)} frames {h}x{w} ({ring_info['source']}); calls {a.calls} (2 threads), "
            f"{a.calls_1t} (1 thread), warm-up {a.warmup}, per-kernel cap "
            f"{str(a.max_seconds) + ' s' if a.max_seconds > 0 else 'none'}")
        self.fma()
        self.dpbf16()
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
            if fam == "cnn_paper":
                # the same paper model with every conv after the first in bf16 (and bf16 storage)
                mid = a.paper_bf16c_id
                if mid in models and path in models[mid]["paths"]:
                    cost = dict(models[mid]["paths"][path])
                    for threads in (2, 1):
                        self.run_kernel(fam, mid, path, "bf16", threads, cost, name=f"{fam}_bf16c_{threads}t",
                                        conv_precision="bf16")
                else:
                    self.notes.append(f"{fam} bf16c: not built ({mid} not linked or lacks the {path} path)")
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
                # forced core types only where the CPU runs them (OpenBLAS dies of SIGILL otherwise)
                cores = [None] + (["SkylakeX"] if "avx512f" in machine["cpu_flags"] else [])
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
        self.dpbf16()
        self.refloor_shipped()
        checks = self.bit_exact(a.calib)
        machine["loadavg_end"] = list(os.getloadavg())
        machine["steal_whole_run"] = steal_between(stat0, read_stat())
        machine["fma_peak_gflops_per_core"] = round(self.peak_per_core(), 2)
        machine["fma_peak_gflops_2_cores"] = round(2 * self.peak_per_core(), 2)
        dp = self.dpbf16_peak_per_core()
        machine["dpbf16_peak_gflops_per_core"] = round(dp, 2) if dp else None
        machine["dpbf16_peak_gflops_2_cores"] = round(2 * dp, 2) if dp else None
        machine["openblas_corenames"] = sorted({p["corename"] for p in self.peers.values() if "corename" in p})
        machine["openblas_default_corename"] = next((p["corename"] for n, p in self.peers.items()
                                                     if n.startswith("openblas") and not p["coretype_requested"]), None)
        machine.update(library_versions())
        doc = {
            "machine": machine,
            "kernels": self.kernels,
            "peers": self.peers,
            "floors": self.floors,
            "layers_1t": self.layer_profiles,
            "targets": targets(self.kernels, self.peers, a.fifo),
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
        pngs = write(doc, self.out)
        log(f"wrote {os.path.join(self.out, 'latency.json')}, latency.md and {len(pngs)} PNGs "
            f"in {time.time() - t_start:.0f} s")
        return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="pwfs_bench/bench.py", description=__doc__.split("\n")[0])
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
    ap.add_argument("--shipped-id", default="bs_lib",
                    help="its build as the library makes it, linked into --bin (kernels[\"shipped\"])")
    ap.add_argument("--shipped-fp32-id", default="bs_fp32",
                    help="its --conv-precision fp32 --storage fp32 build (kernels[\"shipped_fp32\"])")
    ap.add_argument("--paper-bf16c-id", default="bp_bf16c",
                    help="the paper model's --conv-precision bf16 --storage bf16 build (cnn_paper_bf16c_*)")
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
