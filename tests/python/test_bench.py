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
        assert all(isinstance(k[q], (int, float)) for q in KERNEL_KEYS[2:])
    for dtype in ("fp32", "fp16", "bf16"):
        for threads in (1, 2):
            assert f"mvm_slopes_{dtype}_{threads}t" in smoke["kernels"]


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
        # timed in sequence: the ops' medians add up to about the median of a whole sequence
        assert d["method"] == "in sequence" and all(o["p50_ns"] > 0 for o in ops)
        assert sum(o["p50_ns"] for o in ops) == pytest.approx(d["total_p50_ns"], rel=0.2)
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


def test_shipped_entry(smoke):
    """kernels["shipped"]: the smoke's default model is a residual model with a linear base, so the
    hybrid path ran, on 2 threads, the requested calls; its statistics, preemption counts and floor
    hold together (the floor is the convs' compute floor plus the weights' bandwidth floor, the
    weights counting the slopes rows the hybrid reads)."""
    e = smoke["kernels"]["shipped"]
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
    assert e["p50_over_floor"] == pytest.approx(e["p50_us"] / e["floor_us"], rel=1e-2)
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
    assert sum(smoke["histograms"]["series"]["shipped"]["counts"]) == e["calls"]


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
    assert "## The shipped reconstructor" in md and "| hybrid | 300 |" in md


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
