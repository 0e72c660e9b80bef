"""The C kernels, timed by pwfs-bench: the ring of frames they read, one entry per kernel, storage
and thread count with its floors, the shipped reconstructor, the op-by-op profile and the MVM
builds' bit-exactness against pwfs_codegen/golden.py."""
import os
import subprocess

import numpy as np

from pwfs_formats import calibration_array, read_manifest

from .stats import summarize, unpreempted
from .util import ROOT, load_json, log, run_json

STORAGES = ("fp32", "fp16", "bf16")
# name, model (paper|quad), runtime path
FAMILIES = (("cnn_paper", "paper", "cnn"), ("cnn_quadrant", "quad", "cnn"),
            ("mvm_slopes", "paper", "slopes"), ("mvm_frame", "paper", "frame"))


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
        i0 = calibration_array(calib, "reference_frame").astype(np.float64)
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



def _linear_base_entry(lb):
    """The shipped entry's linear base: its modes and gain tables (flux bins x RSS bins, with the two
    counts too when linear_base.flux_scale_edges makes flux bins; rss_edges_nm is then one list of
    RSS edges per flux bin; with linear_base.shape_edges flux x shape x RSS bins, each count, and
    the shape axis' first mode)."""
    edges = lb["rss_edges_nm"]
    if lb.get("shape_edges") is not None:
        n_flux = len(lb["flux_scale_edges"]) + 1 if lb.get("flux_scale_edges") else 1
        cell = edges[0][0] if n_flux > 1 else edges[0]           # one (flux, shape) cell's RSS edges
        n_shape, n_rss = len(edges[0] if n_flux > 1 else edges), len(cell) + 1
        return {"n_modes": lb["n_modes"], "gain_tables": n_flux * n_shape * n_rss, "flux_bins": n_flux,
                "shape_bins": n_shape, "shape_from_mode": lb["shape_from_mode"], "rss_bins": n_rss}
    if not lb.get("flux_scale_edges"):
        return {"n_modes": lb["n_modes"], "gain_tables": len(edges) + 1}
    n_flux, n_rss = len(lb["flux_scale_edges"]) + 1, len(edges[0]) + 1
    return {"n_modes": lb["n_modes"], "gain_tables": n_flux * n_rss, "flux_bins": n_flux, "rss_bins": n_rss}


class KernelRuns:
    """Methods of bench.Bench (they use its command line self.a, raw folder self.raw, ring self.ring_path,
    the floors of system.FloorRuns and, for the shipped entry, the ONNX Runtime peer of
    peers.PeerRuns): each kernel's entry in self.kernels, its histogram in self.hist, its first
    outputs' file in self.checks."""

    def run_kernel(self, fam, model_id, path, storage, threads, cost, name=None, calls=None, max_seconds=None,
                   ring_path=None, conv_precision="fp32"):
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
        comp_floor = self.compute_floor_us(cost, threads)      # bf16 convs at their peak, the rest at the FMA one
        floor = max(bw_floor, comp_floor)
        e = {"kernel": fam, "threads": threads, "dtype": storage, "conv_precision": conv_precision, "path": path}
        e.update(stats)
        e.update({
            "floor_us": round(floor, 3), "floor_kind": "bandwidth" if bw_floor >= comp_floor else "compute",
            "bandwidth_floor_us": round(bw_floor, 3), "compute_floor_us": round(comp_floor, 3),
            "p50_over_floor": round(stats["p50_us"] / floor, 3),
            "p50_over_bandwidth_floor": round(stats["p50_us"] / bw_floor, 3),
            "p50_over_compute_floor": round(stats["p50_us"] / comp_floor, 3),
            "bytes": int(cost["bytes"]), "bytes_stored": int(cost["bytes_stored"]), "flops": int(cost["flops"]),
            "flops_dense": int(cost["flops_dense"]), "flops_conv": int(cost["flops_conv"]),
            "flops_conv_bf16": int(cost["flops_conv_bf16"]),
            # the peaks this entry's compute floor used: the best measured so far (the machine's
            # final figures may be higher: the FMA and VDPBF16PS loops run again at the end)
            "floor_peaks_gflops_per_core": {"fma": round(self.peak_per_core(), 3),
                                            "bf16_convs": round(self.bf16_conv_peak_per_core(), 3)},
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

    def refloor_shipped(self):
        """The shipped entries' conv floors at the run's final peaks: each peak is the best of every
        measurement of it, and the one after the kernels may beat the one before them."""
        for e, cost in getattr(self, "shipped_entries", []):
            self._shipped_floor(e, cost)

    def _shipped_floor(self, e, cost):
        """floor_us = the fp32 convs at the FMA peak + the bf16 convs at the VDPBF16PS peak (the FMA
        peak where the CPU lacks AVX512_BF16) + the weights at the read bandwidth, on 2 cores."""
        bw = self.bandwidth(cost["bytes"], 2)
        bw_floor = bw["min_ns"] * cost["bytes"] / bw["bytes"] * 1e-3
        conv32, conv16 = self.convs_floor_us(cost, 2)
        floor = conv32 + conv16 + bw_floor
        e["floor_peaks_gflops_per_core"] = {"fma": round(self.peak_per_core(), 3),
                                            "bf16_convs": round(self.bf16_conv_peak_per_core(), 3)}
        e.update({"floor_us": round(floor, 3), "floor_convs_compute_us": round(conv32 + conv16, 3),
                  "floor_convs_fp32_compute_us": round(conv32, 3), "floor_convs_bf16_compute_us": round(conv16, 3),
                  "floor_weights_bandwidth_us": round(bw_floor, 3), "p50_over_floor": round(e["p50_us"] / floor, 3)})
        return floor

    def run_shipped(self, models):
        """kernels["shipped"] and kernels["shipped_fp32"]: the default model as an RTC calls it, raw uint16
        frame -> modes on 2 threads, its hybrid path when it has one (else cnn), as the library builds it
        (bs_lib: its STORAGE and CONV_PRECISION, bf16 convs and weights by default) and in fp32 (bs_fp32,
        the reference variant); a build's conv precision is read from its bf16-conv FLOPs. floor = its
        convs at their peaks plus its weight bytes (the slopes rows the hybrid reads included) at the
        read bandwidth, the ops running one after the other. Then the ONNX Runtime peer of the same
        frame -> modes work (one peer: the same model), against which both get their C / ORT ratio."""
        a = self.a
        man = read_manifest(a.shipped_model)
        residual = man.get("linear_base") is not None and man.get("cnn_output") == "residual"
        self.shipped_entries = []
        ring_path = None
        for name, mid in (("shipped", a.shipped_id), ("shipped_fp32", a.shipped_fp32_id)):
            if mid not in models:
                self.notes.append(f"{name}: {mid} not linked into {a.bin}")
                continue
            paths = models[mid]["paths"]
            if residual and "hybrid" not in paths:
                raise SystemExit(f"bench: {a.shipped_model} is a residual model but {mid} has no hybrid path "
                                 "(generated without a calibration?)")
            path = "hybrid" if "hybrid" in paths else "cnn"
            if ring_path is None:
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
            conv_precision = "bf16" if cost.get("flops_conv_bf16", 0) > 0 else "fp32"
            e = self.run_kernel("shipped", mid, path, paths[path]["storage"], 2, cost, name=name,
                                calls=a.shipped_calls, max_seconds=a.shipped_max_seconds, ring_path=ring_path,
                                conv_precision=conv_precision)
            floor = self._shipped_floor(e, cost)
            u = e["unpreempted"] or {}
            e.update({
                "floor_kind": "sum: fp32 convs at the FMA peak + bf16 convs at the "
                              + ("VDPBF16PS" if self.dpbf16_peak_per_core() else "FMA (no AVX512_BF16: 2 FMAs per pair)")
                              + " peak + weights at the read bandwidth",
                "p999_unpreempted_us": u.get("p999_us"),
                "preempted_fraction": round(u.get("calls_preempted", 0) / e["calls"], 6) if u else None,
                "model_dir": os.path.relpath(a.shipped_model, ROOT), "calib": os.path.relpath(a.shipped_calib, ROOT),
                "cnn_output": man.get("cnn_output", "modes"), "input_layout": man["input"]["layout"],
                "linear_base": (_linear_base_entry(man["linear_base"]) if residual else None),
            })
            self.shipped_entries.append((e, cost))
            log(f"{name} ({path}): floor {floor:.1f} us = convs {e['floor_convs_fp32_compute_us']:.1f} (fp32) + "
                f"{e['floor_convs_bf16_compute_us']:.1f} (bf16) + weights {e['floor_weights_bandwidth_us']:.1f} us "
                f"(x{e['p50_over_floor']:.2f}); p99.9 unpreempted {e['p999_unpreempted_us']} us, preempted "
                f"{e['preempted_fraction']}")
        if "shipped_fp32" in self.kernels and "shipped" in self.checks and os.path.isfile(self.checks["shipped"]) \
                and os.path.isfile(self.checks.get("shipped_fp32", "")):
            # the reduced precision's effect on the modes, on the ring's first frames (docs/arithmetic.md 4b)
            got, ref = np.load(self.checks["shipped"]), np.load(self.checks["shipped_fp32"])
            k = min(len(got), len(ref))
            self.kernels["shipped"]["max_abs_diff_vs_fp32_nm"] = float(
                np.max(np.abs(got[:k].astype(np.float64) - ref[:k])))
        if ring_path is None:
            return
        try:
            self.engine("onnxruntime", "shipped", a.shipped_model, name="onnxruntime_shipped", ring_path=ring_path,
                        c_check="shipped_fp32" if "shipped_fp32" in self.checks else "shipped",
                        extra=["--shipped-calib", a.shipped_calib])
            p = self.peers["onnxruntime_shipped"]
            for name in ("shipped", "shipped_fp32"):
                e = self.kernels.get(name)
                if e is None:
                    continue
                e["c_over_onnxruntime_p50"] = round(e["p50_us"] / p["p50_us"], 4)
                log(f"{name}: C / ONNX Runtime (p50) = {e['c_over_onnxruntime_p50']:.3f}")
            if "shipped" in self.kernels:
                p["c_over_ort_p50"] = self.kernels["shipped"]["c_over_onnxruntime_p50"]
            if "shipped_fp32" in self.kernels:
                p["c_fp32_over_ort_p50"] = self.kernels["shipped_fp32"]["c_over_onnxruntime_p50"]
        except (RuntimeError, subprocess.SubprocessError) as ex:
            self.notes.append(f"onnxruntime on the shipped model failed: {ex}")
            log(f"onnxruntime on the shipped model failed: {ex}")

    def bit_exact(self, calib):
        """MVM outputs on the first ring frames against pwfs_codegen/golden.py (the contract), per storage."""
        try:
            from pwfs_codegen.golden import Golden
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
                log(f"{n}: {'bit-exact' if ok else 'NOT bit-exact'} vs pwfs_codegen/golden.py on {len(got)} frames")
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
            if o.get("bf16_conv"):          # its own instruction's peak (the FMA one without AVX512_BF16)
                o["bf16_peak_fraction"] = round(o["gflops"] / self.bf16_conv_peak_per_core(), 3)
        self.layer_profiles[fam] = d
        log(f"layers {fam}: " + ", ".join(f"{o['name']} {o['p50_us']:.0f} us" for o in d["ops"]))

