"""The evaluation (`python -m pwfs_evaluation`, `make evaluate`) on tiny synthetic problems:
numbers a hand can check (a constant-output model, a linear baseline growing with x), metrics.json's
schema, the crossover, refusals with exit status 2 and an untouched output directory, the checkpoint
path with ridge and its cache, compared runs (f-value robustness, sample-weight ablation), a stand-in
C CLI (agreement, a disagreement flagged with exit 1, a build of another model, one without --info
and a header of another build refused), and the real
build/bin/pwfs-reconstruct where it is built (skipped otherwise)."""
import json
import os
import shlex
import stat
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
from pwfs_evaluation.__main__ import main as evaluate_main
from pwfs_evaluation.metrics import rss_residual, strehl_gain, window_stats
from pwfs_evaluation.models import frame_reconstructor_numpy
from pwfs_evaluation.records import TOLERANCE_NM, TOLERANCE_REDUCED_REL
from pwfs_trainer import data, export, ridge, synth
from pwfs_trainer.train import TrainConfig, train

torch.set_num_threads(2)
N_MODES = 8                 # the models' modes; the synthetic calibration has 10
SMALL = dict(channels=4, depth=1, n_modes=N_MODES, batch_size=32, lr=1e-2, threads=2, max_epochs=2)
N_TEST = 200


def _write_extras(calib):
    """What pwfs-sim's calibration has and pwfs_trainer.synth's lacks: KL modes and pupil (maps figure),
    the linear reconstructors and reference slopes (full-frame baseline, codegen's calibration hash)."""
    meta = json.load(open(os.path.join(calib, "metadata.json")))
    m = meta["n_modes"]
    p = 16
    yy, xx = (np.mgrid[0:p, 0:p] + 0.5 - p / 2) / (p / 2)
    pupil = (np.hypot(xx, yy) <= 1).astype(np.uint8)
    rng = np.random.default_rng(5)
    kl = rng.normal(size=(m, p, p)) * pupil
    np.save(os.path.join(calib, "pupil.npy"), pupil)
    np.save(os.path.join(calib, "kl_modes.npy"), kl.astype(np.float32))
    d = np.load(os.path.join(calib, "interaction_frame.npy")).astype(np.float64)        # (H*W, m)
    i0 = np.load(os.path.join(calib, "reference_frame.npy")).astype(np.float64)
    np.save(os.path.join(calib, "reconstructor_frame.npy"), (np.linalg.pinv(d / i0.sum())).astype(np.float32))
    nv = np.load(os.path.join(calib, "valid_pixels.npy")).shape[1]
    np.save(os.path.join(calib, "reference_slopes.npy"), np.zeros(2 * nv, np.float32))
    np.save(os.path.join(calib, "reconstructor_slopes.npy"), np.zeros((m, 2 * nv), np.float32))


def _handmade(test_dir):
    """x uniform on 0..200 nm, truth 0 in the first modes, linear = x / 4 in mode 0: the linear
    residual is exactly x / 4."""
    x = np.linspace(0, 200, N_TEST).astype(np.float32)
    c = np.load(os.path.join(test_dir, "coeffs.npy"))
    c[:, :N_MODES] = 0
    lin = np.zeros_like(c)
    lin[:, 0] = 0.25 * x
    np.save(os.path.join(test_dir, "coeffs.npy"), c)
    np.save(os.path.join(test_dir, "rss_nm.npy"), x)
    np.save(os.path.join(test_dir, "linear_slopes.npy"), lin)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    calib = synth.write_calibration(str(root / "calib"), n_modes=10, seed=0)
    _write_extras(calib)
    d = {"root": root, "calib": calib}
    d["train"] = synth.write_dataset(str(root / "sets" / "train_m8_p2.0"), calib, 256, seed=1)
    d["val"] = synth.write_dataset(str(root / "sets" / "val_m8_p2.0"), calib, 64, seed=2)
    d["train22"] = synth.write_dataset(str(root / "sets" / "train_m8_p2.2"), calib, 256, seed=4, fvalue=2.2)
    tests = root / "tests"
    for mag, fv, seed in ((8, 2.0, 3), (10, 2.0, 6), (8, 2.2, 7)):
        synth.write_dataset(str(tests / f"test_m{mag}_p{fv}"), calib, N_TEST, seed=seed, magnitude=mag, fvalue=fv)
    d["tests"] = str(tests)
    hand = synth.write_dataset(str(root / "hand" / "test_m8_p2.0"), calib, N_TEST, seed=3)
    _handmade(hand)
    d["hand"] = hand
    # The main run, exported; an unweighted run on the same data; one trained on f-value 2.2.
    for name, tr, kw in (("main", d["train"], {}), ("unweighted", d["train"], {"sample_weights": False}),
                         ("p22", d["train22"], {})):
        train(TrainConfig(**{**SMALL, **kw}), tr, d["val"], calib, str(root / "runs" / name), progress=False)
    d["run"] = str(root / "runs" / "main")
    d["model"] = str(root / "model")
    export.export_model(os.path.join(d["run"], "best.pt"), d["model"], onnx=False)
    # A constant-output model: every conv weight 0, the projection's bias 1, fc rows 0 and 1 summing
    # to 3 and 4 over the mask: output (3, 4, 0, ...) for every frame, a residual of 5 nm on `hand`.
    const = str(root / "const_model")
    export.export_model(os.path.join(d["run"], "best.pt"), const, onnx=False)
    man = json.load(open(os.path.join(const, "manifest.json")))
    for L in man["layers"]:
        if L["type"] == "conv2d":
            for k in ("weight", "bias"):
                a = np.load(os.path.join(const, L[k]))
                np.save(os.path.join(const, L[k]), np.zeros_like(a))
    proj = [L for L in man["layers"] if L["type"] == "conv2d"][-1]
    np.save(os.path.join(const, proj["bias"]), np.ones(1, np.float32))
    fc = np.zeros((N_MODES, man["layers"][-1]["in_features"]), np.float32)
    fc[0], fc[1] = 3.0 / fc.shape[1], 4.0 / fc.shape[1]
    np.save(os.path.join(const, "fc.weight.npy"), fc)
    d["const"] = const
    return d


def evaluate(world, out, *extra, model=None, tests=None, run=True):
    args = ["--model", model or world["model"], "--calib", world["calib"], "--out", str(out), "--no-cache"]
    if run:
        args += ["--run", world["run"]]
    for t in (tests or [world["tests"]]):
        args += ["--test", t]
    return evaluate_main(args + list(extra))


def metrics(out):
    return json.load(open(os.path.join(out, "metrics.json")))


# ---------------------------------------------------------------------------------------------------

def test_handmade_numbers_and_schema(world, tmp_path):
    out = tmp_path / "report"
    assert evaluate(world, out, "--no-c", "--no-ridge", model=world["const"], tests=[world["hand"]], run=False) == 0
    m = metrics(out)
    x = np.linspace(0, 200, N_TEST).astype(np.float32).astype(np.float64)
    sel = (x >= 145) & (x <= 155)
    h = m["headline"]
    assert h["magnitude"] == 8 and h["window_nm"] == [145, 155] and h["n"] == int(sel.sum())
    assert h["cnn_nm"]["mean"] == pytest.approx(5.0, abs=1e-4) and h["cnn_nm"]["std"] == pytest.approx(0, abs=1e-4)
    assert h["linear_nm"]["mean"] == pytest.approx(0.25 * x[sel].mean(), rel=1e-6)
    assert h["linear_nm"]["std"] == pytest.approx(0.25 * x[sel].std(), rel=1e-5)
    assert h["ridge_nm"] == {"mean": None, "std": None}
    # Crossover: the moving average of x / 4 meets 5 at x = 20 (uniform x: the window's mean x is its
    # middle frame's, so the moving average of x / 4 is x / 4 again).
    assert m["crossover_nm"]["8"] == pytest.approx(20.0, abs=1e-3)
    assert m["crossover_nm"]["9"] is None and m["crossover_nm"]["10"] is None
    g = strehl_gain(150, h["linear_nm"]["mean"], 5.0)
    assert m["strehl_h_band"]["efficiency_gain"] == pytest.approx(g["efficiency_gain"], rel=1e-4)
    assert m["c_vs_torch_max_nm"] is None and m["c_vs_torch_ok"] is None
    assert m["model"]["params"] > 0 and m["model"]["hash"] == export.model_hash(world["const"])
    ds = m["datasets"]["test_m8_p2.0"]
    assert ds["metadata_sha256"] == data.sha256_file(os.path.join(world["hand"], "metadata.json"))
    assert ds["magnitude"] == 8 and ds["fvalue"] == 2.0 and ds["n_frames"] == N_TEST
    report = open(out / "report.md").read()
    assert "| linear, slopes (simulator) |" in report and "71 +/- 9" in report and "44 +/- 11" in report
    assert "5.0 +/- 0.0" in report
    for f in ("residual_vs_rms.png", "error_by_mode.png", "single_modes.png", "flux_fraction.png",
              "cumulative_energy.png", "wavefront_maps.png"):
        assert (out / f).stat().st_size > 1000, f
        assert f in m["figures"]
    assert "f-value robustness" in m["not_drawn"] and "make reproduce" in m["not_drawn"]["f-value robustness"]
    # The full-frame baseline (NumPy without the C library) is there.
    assert m["headline"]["frame_nm"]["mean"] is not None


def test_checkpoint_ridge_compares(world, tmp_path):
    out = tmp_path / "report"
    rc = evaluate(world, out, "--no-c", "--compare", f"unweighted={world['root']}/runs/unweighted",
                  "--compare", f"p2.2={world['root']}/runs/p22")
    assert rc == 0
    m = metrics(out)
    assert m["model"]["source"] == "checkpoint" and m["model"]["train_magnitude"] == 8
    assert m["model"]["train_fvalue"] == 2.0 and m["model"]["sample_weights"] is True
    # The PyTorch output from the checkpoint is the exported model's (NumPy float64 forward).
    cal = data.open_calibration(world["calib"])
    t8 = os.path.join(world["tests"], "test_m8_p2.0")
    ds = data.open_dataset(t8, cal)
    want = export.numpy_forward(world["model"], ds.frames[:])
    res = rss_residual(want, ds.coeffs, N_MODES)
    x = np.asarray(ds.rss_nm, np.float64)
    assert m["tests"]["test_m8_p2.0"]["mean_residual_nm"]["cnn"] == pytest.approx(res.mean(), rel=1e-4)
    assert m["headline"]["cnn_nm"]["mean"] == pytest.approx(window_stats(x, res)["mean"], rel=1e-4)
    # Ridge: fitted on the run's training set, alpha picked on its validation set, cached in the run.
    rpath = os.path.join(world["run"], f"ridge_n{N_MODES}.npz")
    assert os.path.isfile(rpath) and m["ridge"]["n_train"] == 256 and m["ridge"]["form"] == "dual"
    assert m["headline"]["ridge_nm"]["mean"] is not None
    r = ridge.Ridge.load(rpath)
    pr = r.predict(ds.frames, cal)
    assert m["tests"]["test_m8_p2.0"]["mean_residual_nm"]["ridge"] == pytest.approx(
        rss_residual(pr, ds.coeffs, N_MODES).mean(), rel=1e-6)
    mtime = os.path.getmtime(rpath)
    assert evaluate(world, tmp_path / "again", "--no-c", "--max-frames", "50") == 0
    assert os.path.getmtime(rpath) == mtime                       # the cached fit was reused
    # Compared runs: the f-value robustness and ablation figures and numbers.
    assert "fvalue_robustness.png" in m["figures"] and "weighting_ablation.png" in m["figures"]
    assert m["fvalue_robustness"] and m["weighting_ablation"][0]["test"] == "test_m8_p2.0"
    rob = {r["sample_weights"]: r for r in m["fvalue_robustness"]}
    assert rob[True]["trained_fvalues"] == [2.0, 2.2] and rob[True]["tested_fvalues"] == [2.0, 2.2]
    # A model trained on one f-value is still shown on the other (how it fares off its slope).
    assert rob[False]["trained_fvalues"] == [2.0]
    assert rob[False]["window_150_nm"]["model p2.0 on test p2.2"]["mean"] is not None
    assert set(m["crossover_nm"]) >= {"8", "9", "10"} and m["crossover_nm"]["9"] is None
    assert m["datasets"]["train"]["metadata_sha256"] == data.sha256_file(os.path.join(world["train"], "metadata.json"))
    assert "train:p2.2" in m["datasets"] and m["datasets"]["train:p2.2"]["fvalue"] == 2.2
    assert "training_curves.png" in m["figures"]
    assert metrics(tmp_path / "again")["tests"]["test_m8_p2.0"]["n"] == 50


def test_ridge_primal_equals_dual(world):
    """The two closed forms give the same map (more pixels than frames vs fewer)."""
    cal = data.open_calibration(world["calib"])
    tr = data.open_dataset(world["train"], cal)
    dual = ridge.fit(tr, cal, N_MODES, max_train=200, alpha=1e-3)     # 200 frames < ~400 px
    assert dual.info["form"] == "dual"
    x = ridge.features(tr.frames[:200], cal, dual.pixels)
    xc = x - x.mean(0)
    y = np.asarray(tr.coeffs[:200, :N_MODES], np.float64)
    lam = dual.lam
    w = np.linalg.solve(xc.T @ xc + lam * np.eye(xc.shape[1]), xc.T @ (y - y.mean(0)))   # primal
    np.testing.assert_allclose(dual.weight, w, rtol=1e-6, atol=1e-8 * np.abs(w).max())


def test_refusals_leave_output_alone(world, tmp_path, capsys):
    out = tmp_path / "report"
    out.mkdir()
    (out / "keep").write_text("old report")
    other = synth.write_calibration(str(tmp_path / "other_calib"), n_modes=10, seed=9)
    cases = [
        (dict(model=str(tmp_path / "missing")), "no manifest.json"),
        (dict(tests=[str(tmp_path / "nothing")]), "no such test dataset"),
        (dict(tests=[str(world["root"] / "sets")]), "no test_m"),
    ]
    for kw, msg in cases:
        assert evaluate(world, out, "--no-c", **kw) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
    # A dataset of another calibration, and a model of another calibration.
    foreign = synth.write_dataset(str(tmp_path / "foreign"), other, 30, seed=1)
    assert evaluate(world, out, "--no-c", tests=[foreign]) == 2
    assert "simulated with calibration" in capsys.readouterr().err
    assert evaluate_main(["--model", world["model"], "--calib", other, "--test", foreign, "--out", str(out), "--no-c"]) == 2
    # (the model records its calibration's fingerprint, which decides: pwfs_codegen/fingerprint.py)
    assert "is not the calibration model" in capsys.readouterr().err
    # A run that does not export to the model.
    assert evaluate(world, out, "--no-c", model=world["const"]) == 2
    assert "does not export" in capsys.readouterr().err
    assert (out / "keep").read_text() == "old report"
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    # A good run replaces the whole directory, leaving nothing beside it.
    assert evaluate(world, out, "--no-c", "--no-ridge", "--max-frames", "40") == 0
    assert not (out / "keep").exists() and (out / "report.md").exists()
    assert sorted(os.listdir(tmp_path)) == ["foreign", "other_calib", "report"]


# ---------------------------------------------------------------------------------------------------
# The C part, with a stand-in CLI (NumPy only, so it starts fast): --info gives the identity JSON of
# pwfs-reconstruct --info, --path cnn the exported model's NumPy float64 forward (precomputed by the
# test, plus an optional offset), --path frame the NumPy full-frame reconstructor (precomputed),
# --path slopes the simulator's slopes.

FAKE_CLI = r'''#!{python}
import json, os, sys
import numpy as np
if sys.argv[1:] == ["--info"] and {info!r} is not None:
    print(json.dumps({info!r}))
    sys.exit(0)
a = dict(zip(sys.argv[1::2], sys.argv[2::2]))
if "--frames" not in a:
    sys.exit("pwfs-reconstruct: unknown option " + sys.argv[1])
n = len(np.load(a["--frames"], mmap_mode="r"))
if a["--path"] == "slopes":
    m = np.load(os.path.join(os.path.dirname(a["--frames"]), "linear_slopes.npy"))
else:
    m = np.load(os.path.join({pre!r}, a["--path"] + ".npy"))
    m = m + (float(os.environ.get("FAKE_CLI_OFFSET", "0")) if a["--path"] == "cnn" else 0)
np.save(a["--out"], m[:n].astype(np.float32))
np.save(a["--status-out"], np.zeros(n, np.int32))
'''


def _fake_build(world, tmp_path, model_dir, test_dir, with_info=True):
    from pwfs_codegen.manifest import calib_hash
    bh = "ab" * 32
    bindir, inc, pre = tmp_path / "b" / "bin", tmp_path / "b" / "include", tmp_path / "b" / "pre"
    for d in (bindir, inc, pre):
        d.mkdir(parents=True)
    frames = np.load(os.path.join(test_dir, "frames.npy"))
    np.save(pre / "cnn.npy", export.numpy_forward(world["model"], frames))
    np.save(pre / "frame.npy", frame_reconstructor_numpy(world["calib"], frames, 10))
    options = "prefix=pwfsnet storage=fp32 saturation_adu=65535"
    info = {"model_name": "fake", "model_sha256": export.model_hash(model_dir), "calib_sha256": calib_hash(world["calib"]),
            "build_hash": bh, "options": options, "abi": 5, "paths": {"cnn": N_MODES, "slopes": 10, "frame": 10}}
    cli = bindir / "pwfs-reconstruct"
    cli.write_text(FAKE_CLI.format(python=sys.executable, info=info if with_info else None, pre=str(pre)))
    cli.chmod(cli.stat().st_mode | stat.S_IXUSR)
    (inc / "pwfsnet.h").write_text(
        f"/* pwfsnet.h -- generated\n * model: fake, sha256 {info['model_sha256']}\n"
        f" * calibration: sha256 {info['calib_sha256']}\n * options: {options}\n * build hash: {bh}\n */\n")
    return str(cli)


def test_c_path_with_a_stand_in_cli(world, tmp_path, monkeypatch, capsys):
    t8 = [os.path.join(world["tests"], "test_m8_p2.0")]
    cli = _fake_build(world, tmp_path, world["model"], t8[0])
    out = tmp_path / "report"
    assert evaluate(world, out, "--cli", cli, "--no-ridge", tests=t8) == 0
    m = metrics(out)
    assert m["cnn_output"] == "C library" and m["c_vs_torch_ok"] is True
    assert m["c_vs_torch_max_nm"] < 1e-3 and m["c_vs_torch_max_coeff_nm"] < 1e-3
    assert m["slopes_c_vs_simulator"]["max_coeff_nm"] == 0.0
    assert m["c_library"]["build_hash"] == "ab" * 32
    assert "**PASS**" in open(out / "report.md").read()
    # 0.05 nm on mode 0 of every frame: flagged in the report and by the exit status.
    monkeypatch.setenv("FAKE_CLI_OFFSET", "0.05")
    assert evaluate(world, out, "--cli", cli, "--no-ridge", tests=t8) == 1
    m = metrics(out)
    assert m["c_vs_torch_ok"] is False and m["c_vs_torch_max_coeff_nm"] == pytest.approx(0.05, abs=1e-3)
    assert "DISAGREE" in open(out / "report.md").read() and "DISAGREE" in capsys.readouterr().err
    # A build of another model is refused, as is one that cannot say what it holds (no --info), and
    # a header given with --c-header that is not its build's.
    assert evaluate(world, out, "--cli", _fake_build(world, tmp_path / "x", world["const"], t8[0]), tests=t8) == 2
    assert "is built from model fake" in capsys.readouterr().err
    old = _fake_build(world, tmp_path / "old", world["model"], t8[0], with_info=False)
    assert evaluate(world, out, "--cli", old, tests=t8) == 2
    assert "cannot tell which model it was built from" in capsys.readouterr().err
    other_header = os.path.join(os.path.dirname(os.path.dirname(_fake_build(world, tmp_path / "y", world["const"], t8[0]))),
                                "include", "pwfsnet.h")
    assert evaluate(world, out, "--cli", cli, "--c-header", other_header, "--no-ridge", tests=t8) == 2
    assert "is not the header of" in capsys.readouterr().err
    monkeypatch.setenv("FAKE_CLI_OFFSET", "0")
    header = os.path.join(os.path.dirname(os.path.dirname(cli)), "include", "pwfsnet.h")
    assert evaluate(world, out, "--cli", cli, "--c-header", header, "--no-ridge", tests=t8) == 0
    assert evaluate(world, out, "--cli", str(tmp_path / "none"), tests=t8) == 2
    assert "not built" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------
# The real C library, where it is built: its CNN against PyTorch on frames of its own calibration.

BUILD = os.path.join(ROOT, "build")
CLI = os.path.join(BUILD, "bin", "pwfs-reconstruct")
ARGS = os.path.join(BUILD, "generated", ".args")


def _build_opts():
    if not (os.path.isfile(CLI) and os.path.isfile(ARGS)):
        return None
    a = shlex.split(open(ARGS).read())
    o = dict(zip(a[::2], a[1::2]))
    if not all(os.path.isfile(os.path.join(o.get(k, ""), f)) for k, f in
               (("--model", "manifest.json"), ("--calib", "metadata.json"))):
        return None
    return o


@pytest.mark.skipif(_build_opts() is None, reason="no built pwfs-reconstruct with its model and calibration "
                                                  "(make generate && make)")
def test_real_c_library_agrees_with_torch(tmp_path):
    from pwfs_codegen.golden_vectors import synthetic_frames
    o = _build_opts()
    cal = data.open_calibration(o["--calib"])
    if not os.path.isfile(os.path.join(o["--calib"], "metadata.json")) or cal.id is None:
        pytest.skip("the build's calibration is not a pwfs-sim calibration")
    n_all = int(cal.metadata.get("n_modes") or np.load(os.path.join(o["--calib"], "reconstructor_slopes.npy"),
                                                       mmap_mode="r").shape[0])
    frames = synthetic_frames(cal.reference_frame, 24, 7, int(o["--saturation-adu"]), cal.valid_pixels)
    n = len(frames)
    d = tmp_path / "test_m8_p2.0"
    d.mkdir()
    np.save(d / "frames.npy", frames)
    rng = np.random.default_rng(0)
    np.save(d / "coeffs.npy", np.zeros((n, n_all), np.float32))
    np.save(d / "rss_nm.npy", rng.uniform(0, 200, n).astype(np.float32))
    np.save(d / "rms_nm.npy", rng.uniform(0, 200, n).astype(np.float32))
    json.dump({"kind": "pwfs-dataset", "calibration": {"id": cal.id}, "magnitude": 8,
               "params": {"fvalue": 2.0}, "seed": 7}, open(d / "metadata.json", "w"))
    out = tmp_path / "report"
    rc = evaluate_main(["--model", o["--model"], "--calib", o["--calib"], "--test", str(d), "--out", str(out),
                  "--cli", CLI, "--no-ridge", "--no-cache"])
    assert rc == 0
    m = metrics(out)
    # fp32: every frame within TOLERANCE_NM; a reduced-precision build against PyTorch with its roundings,
    # within TOLERANCE_NM + a fraction of each frame's RSS (these synthetic frames' modes are ~200 nm)
    rel = m["c_vs_torch_tolerance_rel"]
    reduced = (o["--storage"], o.get("--conv-precision", "fp32")) != ("fp32", "fp32")
    assert rel == (TOLERANCE_REDUCED_REL if reduced else 0.0)
    assert m["c_vs_torch_ok"] is True and m["c_vs_torch_max_nm"] < TOLERANCE_NM + rel * 500.0
    # The edge frames (no flux, saturated, no flux in the pupils) are left out, and said so.
    kept = m["tests"]["test_m8_p2.0"]["n"]
    assert n - 5 <= kept <= n - 3 and any("without a valid output" in s for s in m["tests"]["test_m8_p2.0"]["notes"])
