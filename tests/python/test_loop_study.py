"""The closed-loop study (pwfs_loop/study.py) on the reduced grid (conftest's `calib`: 48 px pupil, 100 KL
modes) with a small random model (paths slopes, slopes_gc, hybrid, cnn, frame) built into its own
runtime .so: 2 conditions (seeing 0.6" and 1.0" at magnitude 8) x 2 reconstructors (slopes, hybrid)
x 2 gains, runs of a few dozen steps. Checks the table against the runs, the best-gain choice, the
pairing of the runs (the same turbulence for every reconstructor and gain), resuming (a second
study runs nothing; a missing run alone is redone, on 2 jobs, to the same numbers) and refusals."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PY = sys.executable

from pwfs_loop.study import best_gain
from pwfs_loop.study_results import NOISE_BLOCKS, compare, paired_se, targets

STUDY = [PY, "-m", "pwfs_loop.study"]
GRID = {"seeing_arcsec": [0.6, 1.0], "magnitudes": [8], "reconstructors": ["slopes", "hybrid"], "gains": [0.3, 0.6],
        "transient_s": 0.015, "duration_s": 0.03, "scan_duration_s": 0.02, "probe_steps": 3}


def run(*args, check=True):
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([*map(str, args)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} exited {r.returncode}:\n{r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="module")
def small(calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("studymodel")
    run(PY, "-m", "pwfs_codegen.random_model", "--out", d / "model", "--calib", calib.path, "--seed", 4, "--channels", 4,
        "--blocks", 2, "--kernel", 3, "--n-modes", 20, "--detector-px", 40, "--pupil-px", 16, "--offset-px", 10,
        "--linear-base", 2, "--residual")
    run(PY, "-m", "pwfs_codegen", "generate", "--model", d / "model", "--calib", calib.path, "--out", d / "gen",
        "--prefix", "g_study")
    so = d / "lib" / "libpwfsrec.so"
    run("make", "-s", "loop-so", "build/lib/libpwfsloop_sim.so", f"LOOP_GEN_DIR={d / 'gen'}",
        "LOOP_GEN_PREFIX=g_study", f"LOOP_SO={so}")
    cfg = {"calib": str(calib.path), "runtime_so": str(so), "atmosphere": {"screen_px": 128}}
    (d / "loop.json").write_text(json.dumps(cfg))
    (d / "study.json").write_text(json.dumps(dict(GRID, loop_config=str(d / "loop.json"))))
    return {"dir": d, "study_cfg": d / "study.json", "so": so}


def study_cmd(small, out, *extra, config=None):
    return [*STUDY, "--out", out, "--config", config or small["study_cfg"], *extra]


@pytest.fixture(scope="module")
def study(small, tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "s"
    r = run(*study_cmd(small, out))
    return {"out": out, "first": r, "results": json.loads((out / "results.json").read_text())}


def summ(d):
    return json.loads((d / "summary.json").read_text())


def test_study_runs_every_run_and_tabulates_them(study):
    out, res, err = study["out"], study["results"], study["first"].stderr
    # the cost probe and the expected time come before the runs
    assert "cost per step (3-step probe)" in err and "expected wall time" in err
    assert err.index("expected wall time") < err.index("[scan 1/8]") and "[scan 8/8]" in err and "[run 4/4]" in err
    assert ("8 scan runs of 35 steps + 4 runs of 45 steps; to run: 8 of 8 scan runs, at most 4 of 4 runs "
            "(their gains come from the scan)") in err
    scans = sorted(p.relative_to(out).as_posix() for p in out.glob("runs/scan/*/*") if (p / "summary.json").is_file())
    mains = sorted(p.relative_to(out).as_posix() for p in out.glob("runs/main/*/*") if (p / "summary.json").is_file())
    assert scans == [f"runs/scan/seeing{s}_mag8/{r}_g{g}" for s in ("0.6", "1") for r in ("hybrid", "slopes")
                     for g in ("0.3", "0.6")]
    assert len(mains) == 4
    assert res["reconstructors"] == ["slopes", "hybrid"] and res["linear"] == ["slopes"] and res["neural"] == ["hybrid"]
    assert res["steps"] == 45 and res["transient_steps"] == 15 and res["scan_steps"] == 35
    assert [(c["seeing_arcsec"], c["magnitude"]) for c in res["conditions"]] == [(0.6, 8.0), (1.0, 8.0)]
    md = (out / "results.md").read_text()
    for c in res["conditions"]:
        for name, row in c["reconstructors"].items():
            s = summ(out / row["run"])
            r = s["reconstructors"][name]
            # the table holds the main run's numbers, at the reconstructor's best gain for that seeing
            assert row["gain"] == res["best_gains"][f"{c['seeing_arcsec']:g}"][name] == s["config"]["controller"]["gain"]
            assert row["strehl_h_long"] == r["strehl_h_long"] and row["residual_nm_mean"] == r["residual_nm_mean"]
            assert row["diverged"] == r["diverged"] and s["config"]["steps"] == 45
            assert s["config"]["atmosphere"]["seeing_arcsec"] == c["seeing_arcsec"]
            assert 0 < row["strehl_h_long"] <= 1 and row["residual_nm_mean"] > 0
            assert (f"| {c['seeing_arcsec']:g} | 8 | {c['open_loop_nm']:.0f} | {name} | {row['gain']:g} | "
                    f"{row['strehl_h_long']:.3f} | {row['residual_nm_mean']:.1f} |") in md
        v = c["neural_vs_linear"]["hybrid"]
        sh, sl = c["reconstructors"]["hybrid"]["strehl_h_long"], c["reconstructors"]["slopes"]["strehl_h_long"]
        assert v["better_linear"] == "slopes" and v["strehl_ratio"] == pytest.approx(sh / sl, rel=1e-12)
        assert v["neural_ge_linear"] == (sh >= sl)
        assert f"| hybrid | {sh:.3f} | slopes | {sl:.3f} | {sh / sl:.3f} | {'yes' if sh >= sl else 'no'} |" in md
        # the paired error comes from the two runs' per-step Strehl after the transient
        per = {n: np.load(out / c["reconstructors"][n]["run"] / f"{n}_strehl_h.npy")[15:] for n in ("hybrid", "slopes")}
        assert v["strehl_diff"] == sh - sl
        assert v["strehl_diff_se"] == paired_se(per["hybrid"], per["slopes"])
        if v["strehl_diff_se"] is not None:
            assert v["strehl_diff_se"] > 0
            assert v["neural_ge_linear_within_noise"] == (sh - sl > -2 * v["strehl_diff_se"])
    # the slopes loop closes (the random network does not): Strehl falls with seeing
    sl = [c["reconstructors"]["slopes"]["strehl_h_long"] for c in res["conditions"]]
    assert sl[0] > sl[1] and not any(c["reconstructors"]["slopes"]["diverged"] for c in res["conditions"])
    for f in ("strehl_vs_seeing.png", "gain_scan.png"):
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.rglob(".*") if ".tmp-" in p.name]


def test_best_gain_is_the_scan_maximum(study):
    out, res = study["out"], study["results"]
    for s in ("0.6", "1"):
        for name in ("slopes", "hybrid"):
            by = {g: summ(out / f"runs/scan/seeing{s}_mag8/{name}_g{g:g}")["reconstructors"][name] for g in (0.3, 0.6)}
            stable = {g: r for g, r in by.items() if not r["diverged"]} or by
            want = max(stable, key=lambda g: stable[g]["strehl_h_long"])
            assert res["best_gains"][s][name] == want
            assert res["scan"][s][name][f"{want:g}"]["strehl_h_long"] == by[want]["strehl_h_long"]


def test_best_gain_rule():
    r = lambda sr, res, div=False: {"strehl_h_long": sr, "residual_nm_mean": res, "diverged": div}  # noqa: E731
    assert best_gain({0.2: r(0.5, 100), 0.4: r(0.7, 90), 0.6: r(0.6, 95)}) == 0.4
    assert best_gain({0.2: r(0.5, 100), 0.4: r(0.9, 50, True)}) == 0.2           # a diverged run is never best
    assert best_gain({0.2: r(0.1, 900, True), 0.4: r(0.3, 800, True)}) == 0.4    # unless every run diverged
    assert best_gain({0.2: r(0.5, 100), 0.4: r(0.5, 90), 0.6: r(0.5, 90)}) == 0.4  # ties: residual, then gain
    assert best_gain({0.3: r(float("nan"), float("nan")), 0.5: r(0.01, 1000)}) == 0.5
    rows = {"slopes": {"strehl_h_long": 0.4, "diverged": True}, "slopes_gc": {"strehl_h_long": 0.5, "diverged": False},
            "hybrid": {"strehl_h_long": 0.6, "diverged": False}}
    v = compare(rows, ["slopes", "slopes_gc"], ["hybrid"])["hybrid"]
    assert v["better_linear"] == "slopes_gc" and v["strehl_ratio"] == pytest.approx(1.2) and v["neural_ge_linear"]
    assert v["linear_diverged_neural_stable"] == ["slopes"]
    # a linear loop that diverged late, with more Strehl over its run than the converged one, is not
    # the better linear loop; where every linear loop diverged, the highest Strehl is
    rows["slopes"]["strehl_h_long"] = 0.55
    assert compare(rows, ["slopes", "slopes_gc"], ["hybrid"])["hybrid"]["better_linear"] == "slopes_gc"
    rows["slopes_gc"]["diverged"] = True
    assert compare(rows, ["slopes", "slopes_gc"], ["hybrid"])["hybrid"]["better_linear"] == "slopes"


def test_paired_se_is_the_batch_means_error():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 0.9, 1000)
    # white per-step differences: the error of the mean is sigma / sqrt(n) (within the batch-means
    # estimate's own spread, ~25 % with 10 blocks)
    se = paired_se(base + 0.01 + rng.normal(0, 0.002, 1000), base)
    assert 0.6 * 0.002 / np.sqrt(1000) < se < 1.4 * 0.002 / np.sqrt(1000)
    # correlated differences (AR(1), 20-step correlation): several times the white-noise figure,
    # which is what a per-step standard error would wrongly give
    e = np.zeros(1000)
    for k in range(1, 1000):
        e[k] = 0.95 * e[k - 1] + rng.normal(0, 0.002)
    se = paired_se(base + e, base)
    assert se > 3 * e.std() / np.sqrt(1000)
    # the same loop twice: no difference, no error
    assert paired_se(base, base) == 0.0
    # a loop that stopped early (NaN steps), different lengths, too few steps: unknown
    stopped = base.copy()
    stopped[600:] = np.nan
    assert paired_se(stopped, base) is None and paired_se(base[:500], base) is None
    assert paired_se(base[:2 * NOISE_BLOCKS - 1], base[:2 * NOISE_BLOCKS - 1]) is None


def test_within_noise_judges_by_the_paired_error():
    rows = {"slopes": {"strehl_h_long": 0.9000, "diverged": False}, "hybrid": {"strehl_h_long": 0.8999, "diverged": False}}
    tight = compare(rows, ["slopes"], ["hybrid"], lambda n, lin: 0.00001)["hybrid"]
    loose = compare(rows, ["slopes"], ["hybrid"], lambda n, lin: 0.0001)["hybrid"]
    unknown = compare(rows, ["slopes"], ["hybrid"], lambda n, lin: None)["hybrid"]
    assert not tight["neural_ge_linear"] and not loose["neural_ge_linear"]
    assert tight["strehl_diff"] == pytest.approx(-0.0001, abs=1e-12) and loose["strehl_diff_se"] == 0.0001
    assert not tight["neural_ge_linear_within_noise"] and loose["neural_ge_linear_within_noise"]
    assert not unknown["neural_ge_linear_within_noise"]      # no error known: the strict comparison
    cond = lambda v: {"magnitude": 8, "seeing_arcsec": 1.0, "neural_vs_linear": {"hybrid": v},  # noqa: E731
                      "reconstructors": {"slopes": {"diverged": False}, "hybrid": {"diverged": False}}}
    assert targets([cond(loose)], ["hybrid"])["hybrid"]["ge_linear_within_noise_everywhere"]
    assert not targets([cond(loose)], ["hybrid"])["hybrid"]["ge_linear_everywhere"]
    assert not targets([cond(tight)], ["hybrid"])["hybrid"]["ge_linear_within_noise_everywhere"]


def test_targets_worst_converging_seeing():
    def cond(s, m, lin, hyb, slopes_div=False, gc_div=False):
        rows = {"slopes": {"strehl_h_long": lin, "diverged": slopes_div},
                "slopes_gc": {"strehl_h_long": lin - 0.01, "diverged": gc_div},
                "hybrid": {"strehl_h_long": hyb, "diverged": False}}
        return {"seeing_arcsec": s, "magnitude": m, "reconstructors": rows,
                "neural_vs_linear": compare(rows, ["slopes", "slopes_gc"], ["hybrid"])}
    cs = [cond(1.0, 8, 0.8, 0.81), cond(2.0, 8, 0.3, 0.36), cond(3.0, 8, 0.05, 0.2, True, True),
          cond(1.0, 10, 0.7, 0.69), cond(2.0, 10, 0.2, 0.2, slopes_div=True)]
    t = targets(cs, ["hybrid"])["hybrid"]
    assert not t["ge_linear_everywhere"]                       # 0.69 < 0.7 at 1", m10
    w8, w10 = t["worst_converging_seeing"]["8"], t["worst_converging_seeing"]["10"]
    assert w8["seeing_arcsec"] == 2.0 and w8["strehl_ratio"] == pytest.approx(1.2) and w8["meets_ratio"]
    # at 2", m10 slopes diverged but slopes_gc converged: still a converging seeing, and the ratio is
    # against the converged loop (0.2 / 0.19), not the diverged one's higher Strehl before it ran away
    assert w10["seeing_arcsec"] == 2.0 and w10["better_linear"] == "slopes_gc"
    assert w10["strehl_ratio"] == pytest.approx(0.2 / 0.19) and not w10["meets_ratio"]
    assert targets(cs[:3], ["hybrid"])["hybrid"]["ge_linear_everywhere"]


def test_runs_are_paired(study):
    out = study["out"]
    for s, mag in (("0.6", 8), ("1", 8)):
        dirs = [out / f"runs/main/seeing{s}_mag{mag}/{d.name}" for d in (out / f"runs/main/seeing{s}_mag{mag}").iterdir()]
        dirs += list((out / f"runs/scan/seeing{s}_mag{mag}").iterdir())
        assert len(dirs) == 6
        # every reconstructor and gain: the same turbulence (a run stops where its loop diverged; a
        # scan run is shorter than a main run)
        ref = max((np.load(d / "open_loop_nm.npy") for d in dirs), key=lambda o: np.isfinite(o).sum())
        assert ref.shape == (45,) and np.all(np.isfinite(ref))
        for d in dirs:
            o = np.load(d / "open_loop_nm.npy")
            n = int(np.isfinite(o).sum())
            assert n >= 35 or summ(d)["reconstructors"][d.name.split("_g")[0]]["diverged"]
            assert np.array_equal(o[:n], ref[:n]) and np.all(np.isnan(o[n:]))
        seeds = {summ(d)["config"]["seed"] for d in dirs}
        assert seeds == {1}
    # one seed for every seeing: the same screens scaled by r0^(-5/6)
    a = np.load(out / "runs/main/seeing0.6_mag8/slopes_g" f"{study['results']['best_gains']['0.6']['slopes']:g}" / "open_loop_nm.npy")
    b = np.load(out / "runs/main/seeing1_mag8/slopes_g" f"{study['results']['best_gains']['1']['slopes']:g}" / "open_loop_nm.npy")
    assert a.shape == (45,) and np.allclose(b / a, (1.0 / 0.6) ** (5 / 6), rtol=1e-4)
    # a main run repeats the scan run of its gain over the scan's steps (same seed, same transient)
    g = study["results"]["best_gains"]["0.6"]["slopes"]
    m = np.load(out / f"runs/main/seeing0.6_mag8/slopes_g{g:g}/slopes_residual_nm.npy")
    s = np.load(out / f"runs/scan/seeing0.6_mag8/slopes_g{g:g}/slopes_residual_nm.npy")
    assert s.shape == (35,) and np.array_equal(m[:35], s)


def test_second_study_runs_nothing_and_a_missing_run_is_redone(small, study):
    out = study["out"]
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    r = run(*study_cmd(small, out))
    assert "to run: 0 of 8 scan runs, 0 of 4 runs" in r.stderr and " 1/" not in r.stderr
    assert "cost per step" not in r.stderr
    assert "(0 runs made, 12 complete before)" in r.stderr
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before
    # remove one main run and one scan run (whose gain is not the best): exactly those two are redone,
    # on two processes, and the results are the same bytes
    res = study["results"]
    g = res["best_gains"]["1"]["hybrid"]
    other = [x for x in (0.3, 0.6) if x != g][0]
    main_run = out / f"runs/main/seeing1_mag8/hybrid_g{g:g}"
    scan_run = out / f"runs/scan/seeing0.6_mag8/slopes_g{other:g}"
    old_res = (main_run / "hybrid_residual_nm.npy").read_bytes()
    for d in (main_run, scan_run):
        for f in d.iterdir():
            f.unlink()
        d.rmdir()
    r = run(*study_cmd(small, out, "--jobs", "2"))
    assert "to run: 1 of 8 scan runs, at most 4 of 4 runs" in r.stderr
    assert "[scan 1/1]" in r.stderr and "[run 1/1]" in r.stderr and "(2 runs made, 10 complete before)" in r.stderr
    assert (main_run / "hybrid_residual_nm.npy").read_bytes() == old_res
    assert (out / "results.json").read_text() == json.dumps(res, indent=2) + "\n"


def test_dry_run_writes_nothing(small, tmp_path):
    out = tmp_path / "dry"
    r = run(*study_cmd(small, out, "--dry-run"))
    assert "expected wall time" in r.stderr and not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == []
    # auto: pwfs-loop's choice (this residual model's cnn path is a correction alone); no probe: no estimate
    r = run(*study_cmd(small, out, "--reconstructors", "auto", "--probe-steps", "0", "--dry-run"))
    assert "reconstructors slopes, slopes_gc, hybrid;" in r.stderr and "expected wall time" not in r.stderr
    assert "2 seeing x 1 magnitudes, 2 gains; 12 scan runs of 35 steps + 6 runs of 45 steps" in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("what", ["unknown_key", "empty_seeing", "gain_range", "bad_rec", "missing_path",
                                  "bad_flag", "too_short", "loop_key", "other_calib", "not_a_study"])
def test_bad_study_config_one_line_nonzero_nothing_written(small, tmp_path, what):
    cfg, extra = json.loads(small["study_cfg"].read_text()), []
    if what == "unknown_key":
        cfg["gian"] = [0.3]
    elif what == "empty_seeing":
        cfg["seeing_arcsec"] = []
    elif what == "gain_range":
        extra = ["--gains", "0.3,2.5"]
    elif what == "bad_rec":
        extra = ["--reconstructors", "slopes,magic"]
    elif what == "missing_path":
        cfg["loop"] = {"runtime_so": os.path.join(ROOT, "build", "nowhere", "libpwfsrec.so")}
    elif what == "bad_flag":
        extra = ["--seeing", "0.6,fast"]
    elif what == "too_short":
        cfg["duration_s"] = 0.0001
    elif what == "loop_key":
        cfg["loop"] = {"controller": {"gian": 0.3}}
    elif what == "other_calib":
        cfg["loop"] = {"runtime_so": os.path.join(ROOT, "build", "lib", "libpwfsrec.so")}   # built for another one
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    out = tmp_path / "out"
    if what == "not_a_study":
        out.mkdir()
        (out / "keep.txt").write_text("x")
    r = run(*study_cmd(small, out, *extra, config=tmp_path / "c.json"), check=False)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pwfs-loop-study: "), r.stderr
    assert {"unknown_key": "gian", "empty_seeing": "seeing_arcsec", "gain_range": "2.5", "bad_rec": "magic",
            "missing_path": "nowhere", "bad_flag": "fast", "too_short": "less than one frame",
            "loop_key": "controller.gian", "other_calib": "another calibration",
            "not_a_study": "not an earlier"}[what] in lines[0]
    if what == "not_a_study":
        assert [p.name for p in out.iterdir()] == ["keep.txt"]
    else:
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["c.json"] + (["out"] if what == "not_a_study" else []))


def test_committed_study_configs_load():
    """Every study config shipped beside study.json is valid, down to its loop overrides: a renamed key
    or a value out of range fails here, not hours into a run."""
    from pwfs_loop.config import load
    from pwfs_loop.study_config import STUDY_FILE, load_study
    files = sorted(STUDY_FILE.parent.glob("study_*.json"))
    assert files, "no pwfs_loop/study_*.json"
    for f in files:
        st = load_study(f)
        cfg = load(st["loop_config"], {"seed": st["seed"]}, user=st["loop"])
        assert cfg["dm"]["stroke_nm"] > 0
    bad = load_study(STUDY_FILE.parent / "study_bad_seeing.json")
    assert bad["seeing_arcsec"] == [2.0, 2.5] and bad["magnitudes"] == [8.0]
    assert load(None, user=bad["loop"])["dm"]["stroke_nm"] == 30000.0
