"""Smoke run of `make bench` (bench/): a few hundred calls per kernel into build/bench-smoke, then only
the shape of its output is checked: latency.json parses and has the keys issue 5 gives (machine,
kernels, peers, histograms), latency.md and the histogram PNGs exist. Never a timing assertion."""
import json
import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(ROOT, "build", "bench-smoke")
KERNEL_KEYS = ("threads", "dtype", "p50_us", "p90_us", "p99_us", "p999_us", "p9999_us", "max_us", "floor_us",
               "bytes", "flops", "calls")
PEER_KEYS = ("threads", "p50_us", "p99_us", "p999_us", "p9999_us", "max_us", "calls")


@pytest.fixture(scope="module")
def smoke():
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
    r = subprocess.run(["make", "--no-print-directory", "-C", ROOT, "bench-smoke", f"BENCH_SMOKE_OUT={OUT}"],
                       capture_output=True, text=True, env=env, timeout=1800)
    assert r.returncode == 0, f"make bench-smoke failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    with open(os.path.join(OUT, "latency.json")) as f:
        return json.load(f)


def test_json_has_the_issue_5_schema(smoke):
    assert {"machine", "kernels", "peers", "histograms"} <= set(smoke)
    assert smoke["machine"]["cpus_online"] >= 1 and "openblas_corenames" in smoke["machine"]
    assert "steal_whole_run" in smoke["machine"]
    families = {k["kernel"] for k in smoke["kernels"].values()}
    assert families == {"cnn_paper", "cnn_quadrant", "mvm_slopes", "mvm_frame"}
    for name, k in smoke["kernels"].items():
        for key in KERNEL_KEYS:
            assert key in k, f"{name} lacks {key}"
        assert k["threads"] in (1, 2) and k["dtype"] in ("fp32", "fp16", "bf16")
        assert all(isinstance(k[q], (int, float)) for q in KERNEL_KEYS[2:])
    for dtype in ("fp32", "fp16", "bf16"):
        for threads in (1, 2):
            assert f"mvm_slopes_{dtype}_{threads}t" in smoke["kernels"]


def test_peers_and_histograms(smoke):
    for name in ("openblas_sgemv_slopes", "openblas_sgemv_slopes_skylakex", "onnxruntime_cnn_paper",
                 "torch_cnn_paper", "onnxruntime_cnn_quadrant", "torch_cnn_quadrant"):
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
    for fam in ("cnn_paper", "cnn_quadrant", "mvm_slopes", "mvm_frame"):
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
