"""Smoke run of `make bench` (pwfs_bench/): a few hundred calls per kernel into build/bench-smoke, then only
the shape of its output is checked: latency.json parses and has the keys pwfs_bench/README.md lists (machine,
kernels, peers, histograms), latency.md and the histogram PNGs exist; the shipped entry (the smoke's
stand-in for a released model: codegen's random quadrant CNN with a linear base and a residual
output) ran the hybrid path and its ONNX Runtime peer computes the same modes. Never a timing
assertion. PWFS_BUILD names another build tree (default build/)."""
import json
import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUILD = os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build"))
OUT = os.path.join(BUILD, "bench-smoke")
KERNEL_KEYS = ("threads", "dtype", "p50_us", "p90_us", "p99_us", "p999_us", "p9999_us", "max_us", "floor_us",
               "bytes", "flops", "calls")
PEER_KEYS = ("threads", "p50_us", "p99_us", "p999_us", "p9999_us", "max_us", "calls")


@pytest.fixture(scope="module")
def smoke():
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
    build = [f"BUILD={BUILD}"] if "PWFS_BUILD" in os.environ else []
    r = subprocess.run(["make", "--no-print-directory", "-C", ROOT, "bench-smoke", *build, f"BENCH_SMOKE_OUT={OUT}"],
                       capture_output=True, text=True, env=env, timeout=1800)
    assert r.returncode == 0, f"make bench-smoke failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    with open(os.path.join(OUT, "latency.json")) as f:
        return json.load(f)


def test_json_has_the_issue_5_schema(smoke):
    assert {"machine", "kernels", "peers", "histograms"} <= set(smoke)
    assert smoke["machine"]["cpus_online"] >= 1 and "openblas_corenames" in smoke["machine"]
    assert "steal_whole_run" in smoke["machine"]
    families = {k["kernel"] for k in smoke["kernels"].values()}
    assert families == {"cnn_paper", "cnn_quadrant", "mvm_slopes", "mvm_frame", "shipped"}
    for name, k in smoke["kernels"].items():
        for key in KERNEL_KEYS:
            assert key in k, f"{name} lacks {key}"
        assert k["threads"] in (1, 2) and k["dtype"] in ("fp32", "fp16", "bf16")
        assert k["conv_precision"] in ("fp32", "bf16")
        assert all(isinstance(k[q], (int, float)) for q in KERNEL_KEYS[2:])
    for dtype in ("fp32", "fp16", "bf16"):
        for threads in (1, 2):
            assert f"mvm_slopes_{dtype}_{threads}t" in smoke["kernels"]
    for threads in (1, 2):
        assert f"cnn_paper_bf16c_{threads}t" in smoke["kernels"]
    assert {"shipped", "shipped_fp32"} <= set(smoke["kernels"])


def test_bf16_conv_entries_and_floors(smoke):
    """The bf16-conv builds (bp_bf16c, and bs_lib: the library's default --conv-precision bf16 --storage
    bf16) count their bf16
    convs' FLOPs apart (flops_conv_bf16 > 0, only the first conv left in fp32: flops_conv > 0), the fp32
    builds have none; every compute floor is the fp32 FLOPs at the FMA peak plus the bf16 convs' at the
    VDPBF16PS peak, measured (floors.dpbf16) exactly where the CPU has AVX512_BF16, else the FMA peak."""
    m, K = smoke["machine"], smoke["kernels"]
    has_bf16 = "avx512_bf16" in m["cpu_flags"]
    assert ("dpbf16" in smoke["floors"]) == has_bf16
    assert (m["dpbf16_peak_gflops_per_core"] is not None) == has_bf16
    fma = m["fma_peak_gflops_per_core"]
    dp = m["dpbf16_peak_gflops_per_core"] if has_bf16 else fma
    if has_bf16:
        runs = smoke["floors"]["dpbf16"]
        assert len(runs) == 2 and all(r["isa"] == "avx512bf16" for r in runs)
        assert dp == pytest.approx(max(max(r["cpu0"]["best_gflops"], r["cpu1"]["best_gflops"]) for r in runs),
                                   abs=0.01)
        assert dp > 0
    else:
        assert any("AVX512_BF16" in n for n in smoke["notes"])
    for name, k in K.items():
        bf16 = name.startswith("cnn_paper_bf16c_") or name == "shipped"
        assert k["conv_precision"] == ("bf16" if bf16 else "fp32"), name
        assert k["floor_us"] > 0 and k["compute_floor_us"] > 0, name
        if bf16:
            assert k["flops_conv_bf16"] > 0 and k["flops_conv"] > 0 and k["dtype"] == "bf16", name
        else:
            assert k["flops_conv_bf16"] == 0, name
        # the peaks known when the entry ran (the run's final ones, in machine, can only be higher)
        pk = k["floor_peaks_gflops_per_core"]
        assert 0 < pk["fma"] <= fma + 0.01 and 0 < pk["bf16_convs"] <= dp + 0.01, name
        assert pk["bf16_convs"] > pk["fma"] if has_bf16 else pk["bf16_convs"] == pk["fma"], name
        if name.startswith("shipped"):      # refloored at the final peaks
            assert pk == {"fma": pytest.approx(fma, abs=0.01), "bf16_convs": pytest.approx(dp, abs=0.01)}, name
            continue
        want = ((k["flops"] - k["flops_conv_bf16"]) / pk["fma"] + k["flops_conv_bf16"] / pk["bf16_convs"]) \
            / k["threads"] * 1e-3
        assert k["compute_floor_us"] == pytest.approx(want, rel=2e-3, abs=2e-3), name
    # the same paper network: its first conv's FLOPs stay fp32, the rest move to the bf16 count (an odd
    # cin counted rounded up to even, so never fewer)
    p32, p16 = K["cnn_paper_fp32_2t"], K["cnn_paper_bf16c_2t"]
    assert p16["flops_conv"] < p32["flops_conv"] <= p16["flops_conv"] + p16["flops_conv_bf16"]
    assert p16["kernels_variant"] == ("avx512bf16" if has_bf16 else p32["kernels_variant"])


def test_peers_and_histograms(smoke):
    # OpenBLAS is forced to SkylakeX only on a CPU with AVX-512 (elsewhere its kernels would not run).
    skylakex = ["openblas_sgemv_slopes_skylakex"] if "avx512f" in smoke["machine"]["cpu_flags"] else []
    for name in ["openblas_sgemv_slopes", *skylakex, "onnxruntime_cnn_paper", "torch_cnn_paper",
                 "onnxruntime_cnn_quadrant", "torch_cnn_quadrant"]:
        assert name in smoke["peers"], name
        for key in PEER_KEYS:
            assert key in smoke["peers"][name], f"{name} lacks {key}"
    assert smoke["peers"]["openblas_sgemv_slopes"]["corename"]
    h = smoke["histograms"]
    n_bins = len(h["edges_us"]) - 1
    for name in list(smoke["kernels"]) + list(smoke["peers"]):
        s = h["series"][name]
        assert len(s["counts"]) == n_bins
        entry = smoke["kernels"].get(name) or smoke["peers"][name]
        assert sum(s["counts"]) == entry["calls"]


def test_report_and_plots_exist(smoke):
    md = open(os.path.join(OUT, "latency.md")).read()
    assert "## Targets" in md and "## Kernels" in md
    for t in ("paper CNN fp32: median <= 600 us", "paper CNN bf16 convs + bf16 storage: median <= 600 us",
              "shipped: median <= 150 us", "shipped, fp32 build: median <= 150 us",
              "shipped: p99.9 unpreempted <= 250 us", "shipped: >= 6 x faster than ONNX Runtime (median)",
              "shipped: tails p99.9 <= 1.5 x median"):
        assert t in md, t
    for fam in ("cnn_paper", "cnn_quadrant", "mvm_slopes", "mvm_frame", "shipped"):
        p = os.path.join(OUT, f"hist_{fam}.png")
        assert os.path.getsize(p) > 1000
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_layer_profiles_add_up(smoke):
    """The op-by-op profile covers every op of each fp32 kernel: its FLOPs and weight bytes add up to
    the kernel's (same counting rules), its ops' medians to that of the whole sequence."""
    prof = smoke["layers_1t"]
    assert set(prof) == {"cnn_paper", "cnn_quadrant", "mvm_slopes", "mvm_frame"}
    for fam, d in prof.items():
        k = smoke["kernels"][f"{fam}_fp32_1t"]
        ops = d["ops"]
        assert d["threads"] == 1 and len(ops) >= 2
        assert sum(o["flops"] for o in ops) == pytest.approx(k["flops"], rel=1e-9)
        assert sum(o["flops_dense"] for o in ops) == pytest.approx(k["flops_dense"], rel=1e-9)
        # timed in sequence: the ops' medians add up to about the median of a whole sequence. A
        # factor of 2 and not a tight tolerance: this is a unit test on a shared machine, where each
        # op's median drifts on its own under load (20 % failed beside other jobs); the bench's
        # report, not this test, states how close they are. The FLOP sums above catch a lost op; this
        # catches timers that measure something other than the ops.
        assert d["method"] == "in sequence" and all(o["p50_ns"] > 0 for o in ops)
        assert 0.5 * d["total_p50_ns"] <= sum(o["p50_ns"] for o in ops) <= 2.0 * d["total_p50_ns"]
        assert ops[-1]["bytes"] == pytest.approx(k["bytes_stored"] if "bytes_stored" in k else k["bytes"], rel=0.05)
    names = [o["name"] for o in prof["cnn_paper"]["ops"]]
    assert names[0] == "preprocess" and sum(n.startswith("conv") for n in names) == 4


def test_unpreempted_tails_partition_the_calls(smoke):
    """Every C kernel and OpenBLAS run flags each call preempted or not: the two groups add up to the
    calls, and the unpreempted statistics are those of a subset (never beyond the whole run's max)."""
    entries = list(smoke["kernels"].items()) + [(n, p) for n, p in smoke["peers"].items() if n.startswith("openblas")]
    assert entries
    for name, e in entries:
        u = e["unpreempted"]
        assert u is not None, name
        assert 0 <= u["calls_preempted"] <= e["calls"]
        if u["calls_preempted"] < e["calls"]:
            assert u["calls"] + u["calls_preempted"] == e["calls"]
            assert u["max_us"] <= e["max_us"] and u["p50_us"] <= u["p999_us"] <= u["max_us"]
    assert "## Tails with and without preemption" in open(os.path.join(OUT, "latency.md")).read()


@pytest.mark.parametrize("name", ["shipped", "shipped_fp32"])
def test_shipped_entry(smoke, name):
    """kernels["shipped"] (as the library builds it: --conv-precision bf16 --storage bf16) and
    kernels["shipped_fp32"] (the same model in fp32): the smoke's default model is a residual model with a linear base, so the hybrid path ran,
    on 2 threads, the requested calls; its statistics, preemption counts and floor hold together (the
    floor is the convs' compute floor, fp32 and bf16 parts, plus the weights' bandwidth floor, the
    weights counting the slopes rows the hybrid reads)."""
    e = smoke["kernels"][name]
    assert e["path"] == "hybrid" and e["kernel"] == "shipped" and e["threads"] == 2
    assert e["cnn_output"] == "residual" and e["input_layout"] == "quadrants"
    assert e["linear_base"] == {"n_modes": 400, "gain_tables": 4}
    assert e["calls"] == smoke["run"]["calls_shipped"] == 300 and e["failed_calls"] == 0
    assert e["min_us"] <= e["p50_us"] <= e["p999_us"] <= e["max_us"]
    u = e["unpreempted"]
    assert 0 <= u["calls_preempted"] <= e["calls"]
    assert e["preempted_fraction"] == pytest.approx(u["calls_preempted"] / e["calls"], abs=1e-6)
    if u["calls_preempted"] < e["calls"]:
        assert e["p999_unpreempted_us"] == u["p999_us"]
        assert u["p50_us"] <= e["p999_unpreempted_us"] <= e["max_us"]
    assert 0 < e["floor_convs_compute_us"] and 0 < e["floor_weights_bandwidth_us"]
    assert e["floor_us"] == pytest.approx(e["floor_convs_compute_us"] + e["floor_weights_bandwidth_us"], abs=2e-3)
    assert e["floor_convs_compute_us"] == pytest.approx(
        e["floor_convs_fp32_compute_us"] + e["floor_convs_bf16_compute_us"], abs=2e-3)
    assert e["p50_over_floor"] == pytest.approx(e["p50_us"] / e["floor_us"], rel=1e-2)
    peak = smoke["machine"]["fma_peak_gflops_per_core"]
    dp = smoke["machine"]["dpbf16_peak_gflops_per_core"] or peak
    assert e["floor_convs_fp32_compute_us"] == pytest.approx(e["flops_conv"] / (2 * peak) * 1e-3, rel=1e-3)
    assert e["floor_convs_bf16_compute_us"] == pytest.approx(e["flops_conv_bf16"] / (2 * dp) * 1e-3, rel=1e-3,
                                                             abs=1e-3)
    assert sum(smoke["histograms"]["series"][name]["counts"]) == e["calls"]
    ort = smoke["peers"]["onnxruntime_shipped"]
    assert e["c_over_onnxruntime_p50"] == pytest.approx(e["p50_us"] / ort["p50_us"], rel=1e-3)
    if name == "shipped":
        # the same model: the bf16 convs and weights move the modes by rounding only (random weights: a
        # loose bound)
        assert e["flops_conv_bf16"] > 0 and e["dtype"] == "bf16" and e["conv_precision"] == "bf16"
        assert 0 <= e["max_abs_diff_vs_fp32_nm"] <= 0.05 * ort["max_abs_c_nm"]
        return
    # weights: the quadrant CNN's (4 x 16 x 25 + 2 x 16 x 16 x 25 + 16 x 25 conv weights, biases, the fc)
    # plus 400 rows of the 5616 slopes, plus one gain table and the three edges
    cnn = smoke["kernels"]["cnn_quadrant_fp32_2t"]
    assert e["bytes"] == cnn["bytes"] + 4 * (400 * 5616 + 400 + 3)
    # FLOPs: the same convs (same architecture and mask, so the same support), the slopes (4 per valid
    # pixel), the MVM, the gain schedule (3 per mode) and the add
    assert e["flops_conv"] == cnn["flops_conv"] > 0
    assert e["flops"] == cnn["flops"] + 4 * 2808 + 2 * 400 * 5616 + 3 * 400 + 400
    peak = smoke["machine"]["fma_peak_gflops_per_core"]
    assert e["floor_convs_compute_us"] == pytest.approx(e["flops_conv"] / (2 * peak) * 1e-3, rel=1e-3)
    assert sum(smoke["histograms"]["series"]["shipped_fp32"]["counts"]) == e["calls"]


def test_shipped_onnxruntime_peer(smoke):
    """peers["onnxruntime_shipped"]: one ONNX graph from the raw frame to the modes (preprocessing,
    network, slopes MVM, gain schedule, add) gives the C hybrid's modes to float32 rounding, and the
    entry carries the C / ORT ratio of the medians."""
    e, p = smoke["kernels"]["shipped"], smoke["peers"]["onnxruntime_shipped"]
    assert p["path"] == "hybrid" and p["threads"] == 2 and p["calls"] == 10
    assert "write_onnx" in p["onnx"] and "gain schedule" in p["onnx"]
    assert p["min_us"] <= p["p50_us"] <= p["max_us"]
    assert p["c_over_ort_p50"] == pytest.approx(e["p50_us"] / p["p50_us"], rel=1e-3)
    assert e["c_over_onnxruntime_p50"] == p["c_over_ort_p50"]
    assert p["max_abs_c_nm"] > 1.0
    assert p["max_abs_diff_vs_c_nm"] <= 1e-4 * p["max_abs_c_nm"]
    assert 0 < p["session_run_overhead"]["p50_us"] < p["p50_us"]
    md = open(os.path.join(OUT, "latency.md")).read()
    assert "## The shipped reconstructor" in md
    assert "| shipped | hybrid | bf16 + bf16 convs |" in md and "| shipped_fp32 | hybrid | fp32 |" in md


@pytest.mark.parametrize("flux_bins", [1, 3])
def test_shipped_onnx_of_a_flux_binned_linear_base(tmp_path, flux_bins):
    """pwfs_bench.models.shipped_onnx on a small residual model whose linear base has flux bins (nested
    rss_edges_nm, gains [F, B, n]) and on one without: ONNX Runtime gives the golden hybrid's modes
    to float32 rounding on frames in every gain table the golden model uses; no smoke run needed."""
    import numpy as np
    import onnxruntime as ort

    from pwfs_bench.models import shipped_onnx
    from pwfs_codegen.golden import Golden
    from pwfs_codegen.golden_vectors import synthetic_frames
    from pwfs_codegen.random_calib import write_calibration
    from pwfs_codegen.random_model import write_model
    write_calibration(str(tmp_path / "cal"), 21, n_modes=14, det_px=40, pupil_px=16, offset_px=10)
    write_model(str(tmp_path / "m"), 22, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(tmp_path / "cal"),
                linear_base=2, residual=True, flux_bins=flux_bins)
    info = shipped_onnx(str(tmp_path / "m"), str(tmp_path / "cal"), str(tmp_path / "s.onnx"))
    assert info["path"] == "hybrid" and ("3 x 2-table (flux x RSS)" in info["onnx"]) == (flux_bins == 3)
    g = Golden(str(tmp_path / "m"), str(tmp_path / "cal"))
    frames = synthetic_frames(np.load(tmp_path / "cal" / "reference_frame.npy"), 6, 0, 65535, g.calib["valid"])
    want, st = g.hybrid(frames)
    _, table, _ = g.slopes_gc_tables(frames)
    ok = np.flatnonzero(st == "OK")
    assert len(set(table[ok].tolist())) >= (4 if flux_bins == 3 else 2)
    sess = ort.InferenceSession(str(tmp_path / "s.onnx"), providers=["CPUExecutionProvider"])
    for i in ok:
        y = sess.run(None, {"frame": frames[i]})[0][0]
        assert np.allclose(y, want[i], rtol=1e-4, atol=1e-4 * np.abs(want[i]).max()), i


@pytest.mark.parametrize("flux_bins", [1, 2])
def test_shipped_onnx_of_a_shape_axis_linear_base(tmp_path, flux_bins):
    """The same with a shape axis (shape_from_mode, shape_edges; gains [(F,) S, B, n]), the base
    fitted and exported by the trainer (test_trainer_gains.write_shape_model): ONNX Runtime gives the
    golden hybrid's modes to float32 rounding on frames in every cell the golden model uses."""
    import numpy as np
    import onnxruntime as ort

    from pwfs_bench.models import shipped_onnx
    from pwfs_codegen.golden import Golden
    from test_trainer_gains import write_shape_model
    mdir, cal, frames, _, _ = write_shape_model(tmp_path, flux_bins)
    info = shipped_onnx(str(mdir), str(cal), str(tmp_path / "s.onnx"))
    assert info["path"] == "hybrid" and f"{flux_bins} x 2 x 2-table (flux x shape from mode 4 x RSS)" in info["onnx"]
    from pwfs_bench.kernels import _linear_base_entry
    from pwfs_formats import load_exported
    assert _linear_base_entry(load_exported(mdir)[0]["linear_base"]) == {
        "n_modes": 10, "gain_tables": 4 * flux_bins, "flux_bins": flux_bins, "shape_bins": 2, "shape_from_mode": 4,
        "rss_bins": 2}
    g = Golden(str(mdir), str(cal))
    frames = frames[:40]
    want, st = g.hybrid(frames)
    _, table, _ = g.slopes_gc_tables(frames)
    ok = np.flatnonzero(st == "OK")
    assert len(set((table[ok] // 2).tolist())) == 2 * flux_bins          # every (flux, shape) cell
    sess = ort.InferenceSession(str(tmp_path / "s.onnx"), providers=["CPUExecutionProvider"])
    for i in ok:
        y = sess.run(None, {"frame": frames[i]})[0][0]
        assert np.allclose(y, want[i], rtol=1e-4, atol=1e-4 * np.abs(want[i]).max()), i
