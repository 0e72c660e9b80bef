"""The closed loop end to end on the reduced grid (conftest's `calib`: 48 px pupil, 100 KL modes) with a
small random model generated for it (paths cnn, slopes, frame, slopes_gc, hybrid), built into its own
runtime .so by `make loop-so`: convergence, determinism across thread counts, divergence detection,
reconstructor errors holding the DM, and bad configurations refused before anything is written."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PY = sys.executable
LOOP = [PY, "-m", "pwfs_loop"]


def run(*args, check=True):
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([*map(str, args)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} exited {r.returncode}:\n{r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="module")
def small(calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("loopmodel")
    run(PY, "-m", "pwfs_codegen.random_model", "--out", d / "model", "--calib", calib.path, "--seed", 4, "--channels", 4,
        "--blocks", 2, "--kernel", 3, "--n-modes", 20, "--detector-px", 40, "--pupil-px", 16, "--offset-px", 10,
        "--linear-base", 2, "--residual")
    run(PY, "-m", "pwfs_codegen", "generate", "--model", d / "model", "--calib", calib.path, "--out", d / "gen",
        "--prefix", "g_loop")
    so = d / "lib" / "libpwfsrec.so"
    run("make", "-s", "loop-so", "build/lib/libpwfsloop_sim.so", f"LOOP_GEN_DIR={d / 'gen'}",
        "LOOP_GEN_PREFIX=g_loop", f"LOOP_SO={so}")
    cfg = {"calib": str(calib.path), "runtime_so": str(so), "steps": 40, "transient_steps": 15,
           "atmosphere": {"screen_px": 128}}
    (d / "cfg.json").write_text(json.dumps(cfg))
    return {"dir": d, "cfg": d / "cfg.json", "so": so, "calib": calib}


def loop(small, out, *extra, check=True):
    return run(*LOOP, "--out", out, "--config", small["cfg"], *extra, check=check)


def summary(out):
    return json.loads((out / "summary.json").read_text())


def test_slopes_loop_closes_and_reports(small, tmp_path):
    out = tmp_path / "run"
    loop(small, out, "--reconstructors", "slopes,slopes_gc,cnn", "--magnitude", 8)
    s = summary(out)
    assert set(s["reconstructors"]) == {"slopes", "slopes_gc", "cnn"}
    r = s["reconstructors"]["slopes"]
    ol = s["open_loop_nm_mean"]
    assert not r["diverged"] and r["error_frames"] == 0
    # closed loop beats open loop by far; Strehl in (0, 1] and consistent with the residual:
    # long exposure <= mean instantaneous (jitter only lowers it) and within Marechal's reach
    assert r["residual_nm_mean"] < 0.5 * ol
    res = np.load(out / "slopes_residual_nm.npy")
    sr = np.load(out / "slopes_strehl_h.npy")
    assert res.shape == (40,) and np.all(np.isfinite(res)) and res[-1] < 0.5 * res[0]
    assert 0 < r["strehl_h_long"] <= r["strehl_h_mean"] + 1e-12 <= 1
    marechal = np.exp(-(2 * np.pi * res[15:] / 1650.0) ** 2)
    assert np.all(sr[15:] >= 0.9 * marechal - 0.02)      # the FFT PSF, not Marechal, yet close to it
    assert r["latency_us_p50"] > 0 and r["modes_controlled"] == 100
    # modes the network does not predict come from the slopes path
    assert s["reconstructors"]["cnn"]["modes_from_path"] == 20
    assert s["reconstructors"]["cnn"]["modes_from_slopes"] == 80
    assert s["config"]["steps"] == 40 and s["config"]["wfs"]["magnitude"] == 8
    for f in ("residual.png", "latency.png", "open_loop_nm.npy"):
        assert (out / f).is_file()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]   # no temporary left


def _gated_so(small, gate, name):
    """The small model generated again with `--gate-rss-nm gate` (adds hybrid_gated), in its own .so."""
    d = small["dir"]
    run(PY, "-m", "pwfs_codegen", "generate", "--model", d / "model", "--calib", small["calib"].path,
        "--out", d / f"gen_{name}", "--prefix", "g_loop", "--gate-rss-nm", gate)
    so = d / f"lib_{name}" / "libpwfsrec.so"
    run("make", "-s", "loop-so", f"LOOP_GEN_DIR={d / f'gen_{name}'}", "LOOP_GEN_PREFIX=g_loop", f"LOOP_SO={so}")
    return so


def test_gated_loop_is_the_slopes_loop_when_closed_and_the_hybrid_loop_when_open(small, tmp_path):
    """hybrid_gated in the loop: with thresholds above every estimate it is the slopes reconstructor
    (the same residual at every step, bit for bit, as the slopes loop on the same turbulence and
    noise), with thresholds below every estimate the hybrid; `auto` runs it once the model has it."""
    for gate, twin in (("1e6", "slopes"), ("1e-3", "hybrid")):
        so = _gated_so(small, gate, twin)
        out = tmp_path / twin
        loop(small, out, "--runtime-so", so, "--reconstructors", "auto", "--magnitude", 8)
        s = summary(out)
        assert list(s["reconstructors"]) == ["slopes", "slopes_gc", "hybrid", "hybrid_gated"]
        a = np.load(out / "hybrid_gated_residual_nm.npy")
        assert np.array_equal(a, np.load(out / f"{twin}_residual_nm.npy"))
        other = "hybrid" if twin == "slopes" else "slopes"
        assert not np.array_equal(a, np.load(out / f"{other}_residual_nm.npy"))
        assert s["reconstructors"]["hybrid_gated"]["modes_from_path"] == 20


def test_deterministic_for_a_seed_with_one_or_two_threads(small, tmp_path):
    a, b = tmp_path / "t1", tmp_path / "t2"
    loop(small, a, "--threads", 1, "--seed", 7, "--reconstructors", "slopes,hybrid")
    loop(small, b, "--threads", 2, "--seed", 7, "--reconstructors", "slopes,hybrid")
    for name in ("slopes", "hybrid"):
        for k in ("residual_nm", "strehl_h", "status", "saturated", "dm_rms_nm"):
            assert (a / f"{name}_{k}.npy").read_bytes() == (b / f"{name}_{k}.npy").read_bytes(), (name, k)
    sa, sb = summary(a), summary(b)
    timing = ("latency_us_p50", "latency_us_p99", "latency_us_max", "wfs_frame_ms_mean", "step_ms_mean")
    for name in sa["reconstructors"]:
        for k in timing:
            sa["reconstructors"][name].pop(k), sb["reconstructors"][name].pop(k)
    assert sa["reconstructors"] == sb["reconstructors"]
    c = tmp_path / "s8"
    loop(small, c, "--seed", 8, "--reconstructors", "slopes")
    assert (a / "slopes_residual_nm.npy").read_bytes() != (c / "slopes_residual_nm.npy").read_bytes()


def test_divergence_is_detected(small, tmp_path):
    d = small["dir"]
    cfg = json.loads(small["cfg"].read_text())
    cfg["controller"] = {"gain": 1.9}                    # 2-frame delay: unstable above ~1
    cfg["divergence"] = {"residual_nm": 250.0, "consecutive_steps": 5}   # the stable loop settles at ~175 nm
    (d / "unstable.json").write_text(json.dumps(cfg))
    out = tmp_path / "div"
    run(*LOOP, "--out", out, "--config", d / "unstable.json", "--reconstructors", "slopes")
    r = summary(out)["reconstructors"]["slopes"]
    assert r["diverged"] and "residual above" in r["divergence_reason"] and r["diverged_at_step"] < 40
    cfg["controller"] = {"gain": 0.4}
    cfg["divergence"] = {"residual_nm": 1e4, "consecutive_steps": 3}
    cfg["dm"] = {"stroke_nm": 50.0}                      # far below the turbulence's peak OPD
    (d / "stroke.json").write_text(json.dumps(cfg))
    run(*LOOP, "--out", out, "--config", d / "stroke.json", "--reconstructors", "slopes")
    r = summary(out)["reconstructors"]["slopes"]
    assert r["diverged"] and "stroke" in r["divergence_reason"] and r["stroke_saturated_steps"] >= 3


def test_reconstructor_errors_hold_the_dm(small, tmp_path):
    out = tmp_path / "sat"
    loop(small, out, "--magnitude", -6, "--reconstructors", "slopes")   # every frame saturates
    r = summary(out)["reconstructors"]["slopes"]
    assert r["error_frames"] == 40 and list(r["errors"].values()) == [40]
    assert "saturat" in list(r["errors"])[0]
    assert np.all(np.load(out / "slopes_dm_rms_nm.npy") == 0)          # the DM never moved
    assert np.all(np.load(out / "slopes_status.npy") == 10)


@pytest.mark.parametrize("what", ["unknown_key", "range", "choice", "no_calib", "other_calib", "bad_rec", "bad_flag"])
def test_bad_config_one_line_nonzero_nothing_written(small, tmp_path, what):
    d = tmp_path
    cfg = json.loads(small["cfg"].read_text())
    extra = []
    if what == "unknown_key":
        cfg["controller"] = {"gian": 0.3}
    elif what == "range":
        cfg["controller"] = {"delay_frames": 0}
    elif what == "choice":
        cfg["wfs"] = {"noise_streams": "row"}
    elif what == "no_calib":
        cfg["calib"] = str(d / "nowhere")
    elif what == "other_calib":
        cfg["runtime_so"] = os.path.join(ROOT, "build", "lib", "libpwfsrec.so")   # built for another one
    elif what == "bad_rec":
        extra = ["--reconstructors", "slopes,magic"]
    else:
        extra = ["--seeing", "-1"]
    (d / "c.json").write_text(json.dumps(cfg))
    out = d / "out"
    r = run(*LOOP, "--out", out, "--config", d / "c.json", *extra, check=False)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pwfs-loop: "), r.stderr
    assert {"unknown_key": "gian", "range": "delay_frames", "choice": "noise_streams", "no_calib": "nowhere", "other_calib": "another calibration",
            "bad_rec": "magic", "bad_flag": "seeing"}[what] in lines[0]
    assert not out.exists() and [p.name for p in d.iterdir()] == ["c.json"]
