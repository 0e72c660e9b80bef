"""What the machine is and what it can do: the CPU, caches, memory, kernel and scheduler settings of
the run, the steal ticks of /proc/stat, and the two hardware floors measured by pwfs-bench (the FMA
peak and the read bandwidth over a buffer of a kernel's weight bytes)."""
import os
import platform
import resource
import subprocess
import time

import numpy as np

from .util import ROOT, load_json, log, run_json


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



def library_versions():
    """The engines' versions, where they import here."""
    out = {}
    try:
        import onnxruntime
        out["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    try:
        import torch
        out["torch"] = torch.__version__
    except ImportError:
        pass
    return out


class FloorRuns:
    """Methods of bench.Bench (they use its command line self.a, raw folder self.raw and secs()):
    the floors, kept in self.floors, measured once per buffer size and thread count."""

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

    def dpbf16(self):
        """floors["dpbf16"], beside floors["fma"] and measured the same way (pwfs-bench floor-dpbf16:
        the VDPBF16PS peak), on a CPU with AVX512_BF16 only: there the bf16 convs run on VDPBF16PS;
        elsewhere floor-dpbf16 refuses, the runtime runs those convs as FMAs and there is no entry."""
        if "dpbf16" not in self.floors:
            return
        p = os.path.join(self.raw, f"floor_dpbf16_{len(self.floors['dpbf16'])}.json")
        run_json([self.a.bin, "floor-dpbf16", "--seconds", self.secs(0.5, 0.05), "--json-out", p])
        r = load_json(p)
        r["loadavg"] = list(os.getloadavg())
        self.floors["dpbf16"].append(r)
        log(f"VDPBF16PS peak: cpu0 {r['cpu0']['best_gflops']:.0f}, cpu1 {r['cpu1']['best_gflops']:.0f}, both at once "
            f"{r['both_concurrent']['best_gflops']:.0f} GFLOP/s (best)")

    def dpbf16_peak_per_core(self):
        """GFLOP/s of one core on the bf16 convs' FLOPs (2 per multiply-add, as everywhere): the best
        single-core VDPBF16PS run where the CPU has AVX512_BF16; else None."""
        runs = self.floors.get("dpbf16")
        if not runs:
            return None
        return max(max(r["cpu0"]["best_gflops"], r["cpu1"]["best_gflops"]) for r in runs)

    def bf16_conv_peak_per_core(self):
        """The peak the bf16 convs' floor uses: VDPBF16PS where the CPU has it, else the FMA peak (the
        emulation does 2 FMAs per channel pair, the 4 FLOPs the pair counts)."""
        return self.dpbf16_peak_per_core() or self.peak_per_core()

    def compute_floor_us(self, cost, threads):
        """FLOPs at the peaks, us on `threads` cores: the bf16 convs' (flops_conv_bf16) at the bf16
        conv peak, everything else (fp32 convs, linears, preprocessing) at the FMA peak."""
        bf16 = cost.get("flops_conv_bf16", 0)
        return ((cost["flops"] - bf16) / self.peak_per_core() + bf16 / self.bf16_conv_peak_per_core()) / threads * 1e-3

    def convs_floor_us(self, cost, threads):
        """The convs alone (the shipped entries' sum floor): (fp32 part, bf16 part), us."""
        return (cost["flops_conv"] / (self.peak_per_core() * threads) * 1e-3,
                cost.get("flops_conv_bf16", 0) / (self.bf16_conv_peak_per_core() * threads) * 1e-3)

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

