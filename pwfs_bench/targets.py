"""The latency targets, judged on one run's 2-thread numbers (every call counted): a
PASS, FAIL or NOT TESTED line each, with the numbers behind it."""


def targets(kernels, peers, fifo):
    """[{"target", "pass", "detail"}] from the kernels' and peers' entries; fifo: the SCHED_FIFO priority
    the run requested (0: none)."""
    K, P, T = kernels, peers, []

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
                    f"frames vs pwfs_codegen/golden.py: {be}")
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
    # the full-frame target, on the fp32 build and on the bf16-conv one
    for key, label in (("cnn_paper_fp32_2t", "fp32"), ("cnn_paper_bf16c_2t", "bf16 convs + bf16 storage")):
        k = K.get(key)
        if k:
            add(f"paper CNN {label}: median <= 600 us on 2 cores", k["p50_us"] <= 600.0,
                f"median {k['p50_us']:.1f} us (floor {k['floor_us']:.1f} us, {k['floor_kind']})")
    ort_s = P.get("onnxruntime_shipped")
    for key, label in (("shipped", "shipped"), ("shipped_fp32", "shipped, fp32 build")):
        e = K.get(key)
        if e:
            shipped_targets(add, e, ort_s, label)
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
        add("real-time set-up: SCHED_FIFO", any_k["worker_sched_fifo"] if fifo > 0 else None,
            ("requested at priority %d: worker %s, caller %s" % (fifo, any_k["worker_sched_fifo"],
                                                                 any_k["caller_sched_fifo"]))
            if fifo > 0 else "not requested (BENCH_FIFO=0: on this shared 2-core VM two SCHED_FIFO "
                             "spinners would starve the other users' work); make bench BENCH_FIFO=80")
    return T


def shipped_targets(add, e, ort, label):
    """The issue's targets of the shipped reconstructor (2 threads, raw frame -> modes): median <= 150 us,
    p99.9 over the unpreempted calls <= 250 us, >= 6 x faster than ONNX Runtime on the same work (median),
    tails: p99.9 <= 1.5 x median (every call counted; the unpreempted ratio beside it)."""
    p50 = e["p50_us"]
    add(f"{label}: median <= 150 us", p50 <= 150.0,
        f"median {p50:.1f} us, floor {e['floor_us']:.1f} us (x{e['p50_over_floor']:.2f}), kernels {e['kernels_variant']}")
    pu = e.get("p999_unpreempted_us")
    add(f"{label}: p99.9 unpreempted <= 250 us", None if pu is None else pu <= 250.0,
        "no unpreempted calls" if pu is None else
        f"p99.9 over the {e['unpreempted'].get('calls', 0):,} unpreempted calls {pu:.1f} us "
        f"({100 * (e['preempted_fraction'] or 0):.2f} % of calls preempted)")
    if ort:
        add(f"{label}: >= 6 x faster than ONNX Runtime (median)", ort["p50_us"] >= 6 * p50,
            f"ONNX Runtime {ort['p50_us']:.1f} us / {p50:.1f} us = x{ort['p50_us'] / p50:.2f}")
    else:
        add(f"{label}: >= 6 x faster than ONNX Runtime (median)", None, "no ONNX Runtime peer in this run")
    add(f"{label}: tails p99.9 <= 1.5 x median", e["p999_us"] <= 1.5 * p50,
        f"p99.9 {e['p999_us']:.1f} us = x{e['p999_us'] / p50:.2f} of the median"
        + (f"; unpreempted x{pu / p50:.2f}" if pu is not None else ""))


def unpreempted_detail(ours, peer):
    a, b = ours.get("unpreempted"), peer.get("unpreempted")
    if not a or not b or "p999_us" not in a or "p999_us" not in b:
        return ""
    return (f"; over the calls no context switch touched ({a['calls_preempted']:,} and {b['calls_preempted']:,} "
            f"preempted calls left out): {a['p999_us']:.1f} vs {b['p999_us']:.1f} us")

