"""What a run writes: latency.json, the log-scale histograms (hist_<family>.png) and latency.md
(tables, floors, targets, notes) from the run's document."""
import json
import os

import numpy as np

from .stats import HIST_EDGES_US


def write(doc, out):
    """latency.json (whole, or not at all), the PNGs, then latency.md; -> the PNGs' names."""
    tmp = os.path.join(out, "latency.json.tmp")
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, os.path.join(out, "latency.json"))
    pngs = plots(doc, out)
    with open(os.path.join(out, "latency.md"), "w") as f:
        f.write(render_md(doc, pngs))
    return pngs


def plots(doc, out):
    """One PNG per kernel family: every build and thread count of it and its peers; a missing
    matplotlib is a note in latency.md (the JSON is written by then)."""
    kernels, peers, hist = doc["kernels"], doc["peers"], doc["histograms"]["series"]
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError as ex:
        doc["notes"].append(f"no PNGs: {ex}")
        return []
    edges = np.asarray(HIST_EDGES_US)
    centers = np.sqrt(edges[:-1] * edges[1:])
    groups = {
        "cnn_paper": ["onnxruntime_cnn_paper", "torch_cnn_paper"],
        "cnn_quadrant": ["onnxruntime_cnn_quadrant", "torch_cnn_quadrant"],
        "shipped": ["onnxruntime_shipped"],
        "mvm_slopes": [n for n in peers if n.startswith("openblas_sgemv_slopes")],
        "mvm_frame": [n for n in peers if n.startswith("openblas_sgemv_frame")],
    }
    pngs = []
    for fam, fam_peers in groups.items():
        names = [n for n in kernels if kernels[n]["kernel"] == fam] + [p for p in fam_peers if p in peers]
        if not names:
            continue
        fig, ax = plt.subplots(figsize=(9, 5.2), dpi=110)
        for n in names:
            c = np.asarray(hist[n]["counts"], float)
            c[c == 0] = np.nan
            e = kernels.get(n) or peers.get(n)
            lbl = f"{n} (p50 {e['p50_us']:.0f}, max {e['max_us']:.0f} us, n={e['calls']})"
            ls = "--" if n in peers else ("-" if n.endswith("_2t") or n.startswith("shipped") else ":")
            ax.step(centers, c, where="mid", ls=ls, lw=1.3, label=lbl)
        fl = [(kernels[n]["floor_us"], "bf16-conv" if kernels[n].get("conv_precision") == "bf16" else "fp32")
              for n in names if n in kernels and (n.endswith(("fp32_2t", "bf16c_2t")) or n.startswith("shipped"))]
        for f, what in fl:
            ax.axvline(f, color="k", lw=0.8, alpha=0.6, ls="-" if what == "fp32" else "-.")
            ax.text(f, 0.98, f"{what} floor, 2 cores ", rotation=90, va="top", ha="right", fontsize=7,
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
        p = os.path.join(out, f"hist_{fam}.png")
        fig.savefig(p)
        plt.close(fig)
        pngs.append(os.path.basename(p))
    return pngs


def _dtype(k):
    """The dtype column: the storage, and the bf16 convs where the build has them."""
    return k["dtype"] + (" + bf16 convs" if k.get("conv_precision") == "bf16" else "")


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
        L.append(f"| {n} | {_dtype(k)} | {k['threads']} | {k['calls']:,} | {k['p50_us']:,.1f} | {k['p90_us']:,.1f} | "
                 f"{k['p99_us']:,.1f} | {k['p999_us']:,.1f} | {k['p9999_us']:,.1f} | {k['max_us']:,.1f} | "
                 f"{k['floor_us']:,.1f} ({k['floor_kind'][0]}) | {k['p50_over_floor']:.2f} | {_fmt(k['steal_pct'], 2)} | "
                 f"{k['rusage']['involuntary_ctxsw']:,} |")
    L += ["", "steal %: the hypervisor's steal ticks over all CPUs during the kernel's measured calls (/proc/stat); "
          "preempted: involuntary context switches of the bench process in that time (getrusage).",
          "", "floor = max(bandwidth floor, compute floor) for the same number of cores: (b) the best pass of a "
          "plain read loop over a buffer of the kernel's weight bytes, (c) FLOPs / (best measured single-core peak "
          "x threads): the bf16 convs' FLOPs (MFLOP bf16 convs, counting cin rounded up to even) at the VDPBF16PS "
          "peak (the FMA peak on a CPU without AVX512_BF16), all others at the FMA peak; the FLOPs count each conv "
          "at its support pixels only (MFLOP dense: at every pixel, for comparison; pwfs_bench/README.md). Both "
          "for every kernel:", "",
          "| kernel | dtype | thr | weight bytes | MFLOP | MFLOP bf16 convs | MFLOP dense | bandwidth floor us | x | "
          "compute floor us | x |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, k in doc["kernels"].items():
        L.append(f"| {n} | {_dtype(k)} | {k['threads']} | {k['bytes']:,} | {k['flops'] / 1e6:,.1f} | "
                 f"{k.get('flops_conv_bf16', 0) / 1e6:,.1f} | {k['flops_dense'] / 1e6:,.1f} | "
                 f"{k['bandwidth_floor_us']:,.1f} | {k['p50_over_bandwidth_floor']:.2f} | {k['compute_floor_us']:,.1f} | "
                 f"{k['p50_over_compute_floor']:.2f} |")
    shs = [(n, doc["kernels"][n]) for n in ("shipped", "shipped_fp32") if n in doc["kernels"]]
    if shs:
        sh = shs[0][1]
        ort = doc["peers"].get("onnxruntime_shipped")
        L += ["", "## The shipped reconstructor (the default model as an RTC calls it)", "",
              f"`{sh['model_dir']}` ({sh['model']}, {sh['input_layout']} input, cnn_output {sh['cnn_output']}) on "
              f"`{sh['calib']}`, path **{sh['path']}**, 2 threads: raw uint16 frame in, modes out; `shipped` as the "
              "library builds it (`STORAGE`, `CONV_PRECISION`: by default every conv after the first and the "
              "weights in bf16, docs/arithmetic.md section 4b), `shipped_fp32` generated in fp32 (the reference "
              "variant). Floor = the fp32 convs' FLOPs at the FMA "
              "peak + the bf16 convs' at the VDPBF16PS peak (the FMA peak without AVX512_BF16) + the weight bytes "
              "(the slopes reconstructor rows the hybrid reads included) at the read bandwidth, the ops running "
              "one after the other.", "",
              "| entry | path | dtype | kernels | calls | p50 us | p99.9 us | p99.9 unpreempted us | preempted | "
              "floor us (fp32 convs + bf16 convs + weights) | p50 / floor | ONNX Runtime p50 us | C / ORT (p50) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for n, e in shs:
            L.append(f"| {n} | {e['path']} | {_dtype(e)} | {e['kernels_variant']} | {e['calls']:,} | {e['p50_us']:,.1f} | "
                     f"{e['p999_us']:,.1f} | {_fmt(e['p999_unpreempted_us'])} | "
                     f"{100 * (e['preempted_fraction'] or 0):.2f} % | {e['floor_us']:,.1f} "
                     f"({e['floor_convs_fp32_compute_us']:,.1f} + {e['floor_convs_bf16_compute_us']:,.1f} + "
                     f"{e['floor_weights_bandwidth_us']:,.1f}) | {e['p50_over_floor']:.2f} | "
                     f"{_fmt(ort['p50_us']) if ort else '-'} | {_fmt(e.get('c_over_onnxruntime_p50'), 3)} |")
        b = doc["kernels"].get("shipped")
        if b and "max_abs_diff_vs_fp32_nm" in b:
            L += ["", f"shipped's modes against shipped_fp32's on the first ring frames: max |diff| "
                  f"{b['max_abs_diff_vs_fp32_nm']:.3g} nm."]
        if ort:
            ov = ort.get("session_run_overhead") or {}
            L += ["", f"ONNX Runtime peer (fp32, the same model for both entries): {ort.get('onnx', '')}; timed "
                  f"from Python around `sess.run` of the raw frame (an empty `sess.run` costs "
                  f"{_fmt(ov.get('p50_us'))} us p50 here); max |diff| vs the C path "
                  f"{ort.get('max_abs_diff_vs_c_nm', float('nan')):.2g} nm (|modes| up to "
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
        L.append("Sum of the ops' medians against the median of a whole sequence (timed in the same rounds): "
                 + "; ".join(f"{fam} {sum(o['p50_ns'] for o in d['ops']) / 1e3:,.1f} / {d['total_p50_ns'] / 1e3:,.1f} us"
                             for fam, d in doc["layers_1t"].items()) + ".")
        L.append("")
    L += ["## Floors (measured in this run)", ""]
    for i, r in enumerate(doc["floors"]["fma"]):
        isa = {"avx512": "AVX-512, 16 independent zmm accumulators",
               "avx2": "AVX2 + FMA, 12 independent ymm accumulators"}.get(r.get("isa"), r.get("isa"))
        L.append(f"- FMA peak ({'start' if i == 0 else 'end'} of the run; {isa}): "
                 f"CPU 0 {r['cpu0']['best_gflops']:.1f} GFLOP/s best ({r['cpu0']['median_gflops']:.1f} median), CPU 1 "
                 f"{r['cpu1']['best_gflops']:.1f} ({r['cpu1']['median_gflops']:.1f}), both at once "
                 f"{r['both_concurrent']['best_gflops']:.1f} ({r['both_concurrent']['median_gflops']:.1f}).")
    for i, r in enumerate(doc["floors"].get("dpbf16", [])):
        L.append(f"- VDPBF16PS peak ({'start' if i == 0 else 'end'} of the run; AVX512_BF16, 16 independent zmm "
                 f"accumulators, 64 FLOPs per instruction): CPU 0 {r['cpu0']['best_gflops']:.1f} GFLOP/s best "
                 f"({r['cpu0']['median_gflops']:.1f} median), CPU 1 {r['cpu1']['best_gflops']:.1f} "
                 f"({r['cpu1']['median_gflops']:.1f}), both at once {r['both_concurrent']['best_gflops']:.1f} "
                 f"({r['both_concurrent']['median_gflops']:.1f}).")
    L.append(f"- Compute floors use the best single-core value x threads: FMA {m['fma_peak_gflops_per_core']:.1f} GFLOP/s "
             f"per core, {m['fma_peak_gflops_2_cores']:.1f} on 2 cores; "
             + (f"VDPBF16PS {m['dpbf16_peak_gflops_per_core']:.1f} per core, {m['dpbf16_peak_gflops_2_cores']:.1f} "
                "on 2 cores (the bf16 convs)." if m.get("dpbf16_peak_gflops_per_core")
                else "no AVX512_BF16: the bf16 convs at the FMA peak (2 FMAs per channel pair)."))
    L += ["", "Read loop (floor = best pass of the better of two patterns: one sequential stream per thread, or 8 "
          "interleaved streams per thread, each for half the time):", "",
          "| read buffer | threads | pattern | passes | best us | GB/s (best) | median us | GB/s (median) | p99 us |",
          "|---|---|---|---|---|---|---|---|---|"]
    for key, r in sorted(doc["floors"]["bandwidth"].items(), key=lambda kv: (kv[1]["bytes"], kv[1]["threads"])):
        L.append(f"| {r['bytes'] / 1e6:,.2f} MB | {r['threads']} | {r.get('pattern', '')} | {r['passes']:,} | {r['min_ns'] / 1e3:,.1f} | "
                 f"{r['best_gbps']:.1f} | {r['median_ns'] / 1e3:,.1f} | {r['median_gbps']:.1f} | {r['p99_ns'] / 1e3:,.1f} |")
    L += ["", "## Targets (pwfs_bench/targets.py; this run, 2 threads unless stated)", ""]
    for t in doc["targets"]:
        mark = "PASS" if t["pass"] is True else "FAIL" if t["pass"] is False else "NOT TESTED"
        L.append(f"- **{mark}** {t['target']}: {t['detail']}")
    if doc["bit_exact"]:
        L += ["", "## Bit-exactness of the MVM builds in this run", ""]
        for n, r in doc["bit_exact"].items():
            L.append(f"- {n}: {'bit-exact' if r['bit_exact'] else 'NOT bit-exact'} against pwfs_codegen/golden.py on "
                     f"{r['frames']} ring frames ({r['mismatches']} differing values)")
    L += ["", "## Histograms", ""] + [f"![{p}]({p})" for p in pngs]
    L += ["", "## Notes", "",
          "- A shared 2-core VM: other users' jobs and the hypervisor (steal column) preempt the bench; tails (p99.9 "
          "and beyond, max) measure this machine's noise as much as the kernels. pwfs_bench/README.md lists what an "
          "integrator sets up to bring the worst case down."]
    L += [f"- {n}" for n in doc["notes"]]
    return "\n".join(L) + "\n"

