"""Training on several noiseless datasets with fresh noise and the residual target, on real pwfs-sim
output (the conftest's reduced-grid calibration): the gains fitted before training travel in the
checkpoint and the export (linear_base, cnn_output), the validation RSS is base + network's, a
resumed run is the uninterrupted one, and every new option refuses bad input with one line,
a non-zero exit and nothing written."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_evaluation.__main__ import main as evaluate_main
from pwfs_formats import referenced_npy
from pwfs_trainer import data, export, gains, noise, train as T

N_MODES = 30


@pytest.fixture(scope="module")
def sets(sim, calib, tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_residual")
    mk = lambda name, n, seed, *extra: sim.run(  # noqa: E731
        "dataset", "--calib", calib.path, "--out", root / name, "--frames", n, "--seed", seed,
        "--threads", 2, *extra)
    mk("tr18", 96, 41, "--magnitude", 8, "--fvalue", 1.8, "--save-noiseless")
    mk("tr22", 96, 42, "--magnitude", 8, "--fvalue", 2.2, "--save-noiseless")
    mk("val", 64, 43, "--magnitude", 8, "--save-noiseless")
    mk("noisy_only", 32, 44, "--magnitude", 8)
    mk("other_det", 32, 45, "--magnitude", 8, "--save-noiseless", "--em-gain", 200)
    return root


def cfg(**kw):
    base = dict(layout="quadrants", channels=2, depth=1, kernel=3, n_modes=N_MODES, batch_size=32,
                lr=3e-3, max_epochs=2, threads=2, target="residual", fresh_noise=True, mag_min=7.5,
                mag_max=10.5, gain_bins=3)
    return T.check_config(T.TrainConfig(**dict(base, **kw)))


def test_concat_reads_rows_across_sets(sets, calib):
    cal = data.open_calibration(calib.path)
    a, b = (data.open_dataset(sets / n, cal, "noiseless") for n in ("tr18", "tr22"))
    cat = data.Concat([a, b])
    idx = np.array([0, 5, 95, 96, 100, 191])
    whole = np.concatenate([np.asarray(a.frames), np.asarray(b.frames)])
    assert len(cat) == 192 and np.array_equal(cat.rows("frames", idx), whole[idx])
    assert np.array_equal(cat.rows("coeffs", idx)[:, 0], np.concatenate([a.coeffs, b.coeffs])[idx, 0])
    assert isinstance(a.frames, np.memmap)                   # nothing loaded whole
    assert len(data.Concat([a, b], 100)) == 100
    assert cat.describe()["metadata_sha256"] != a.describe()["metadata_sha256"]
    assert data.Concat([a]).describe() == a.describe()


def test_noise_is_a_function_of_the_seed(sets, calib):
    frac = torch.from_numpy(np.load(sets / "tr18" / "frames_noiseless.npy")[:4])
    det = noise.Detector.from_metadata(json.loads((sets / "tr18" / "metadata.json").read_text()))
    a, ma = noise.noisy_batch(frac, det, (7.5, 10.5), 5)
    b, mb = noise.noisy_batch(frac, det, (7.5, 10.5), 5)
    c, mc = noise.noisy_batch(frac, det, (7.5, 10.5), 6)
    assert torch.equal(a, b) and torch.equal(ma, mb) and not torch.equal(a, c)
    assert ((ma >= 7.5) & (ma <= 10.5)).all() and len(set(ma.tolist())) == 4
    assert torch.equal(noise.noisy_batch(frac, det, (9.0, 9.0), 7)[1], torch.full((4,), 9.0, dtype=torch.float64))
    # Brighter star, more ADU: the total counts scale with 10^(-0.4 m).
    tot = a.double().sum((1, 2))
    order = torch.argsort(ma)
    assert (torch.diff(tot[order]) < 0).all()


@pytest.fixture(scope="module")
def residual_run(sets, calib, tmp_path_factory):
    run = tmp_path_factory.mktemp("residual_run") / "run"
    st = T.train(cfg(), [sets / "tr18", sets / "tr22"], sets / "val", calib.path, str(run), progress=False)
    return run, st


def test_residual_run_checkpoint_export(sets, calib, tmp_path, residual_run):
    c = cfg()
    run, st = residual_run
    assert st["status"] == "done" and len(st["curves"]) == 2
    ck = torch.load(run / "best.pt", weights_only=False)
    lb = ck["linear_base"]
    edges, g = np.array(lb["scheduled"]["edges"]), np.array(lb["scheduled"]["gains"])
    assert g.shape == (3, N_MODES) and edges.shape == (2,) and (np.diff(edges) > 0).all() and edges[0] > 0
    assert lb["n_fit"] == 192 and lb["fit_rss_nm"]["scheduled"] < lb["fit_rss_nm"]["linear"]
    assert ck["provenance"]["train"]["n_frames"] == 192 and len(ck["provenance"]["train"]["sets"]) == 2

    # The validation RSS is base + network: with the network's output zeroed it is the base's alone.
    cal = data.open_calibration(calib.path)
    va = data.open_dataset(sets / "val", cal, "noisy")
    lin = gains.SlopesLinear(calib.path, N_MODES)
    table = gains.GainTable.from_state(lb["scheduled"])
    base = table.apply(lin(torch.from_numpy(np.asarray(va.frames, np.float32)))).numpy()
    y = np.array(va.coeffs[:, :N_MODES], np.float32)
    _, model = export.load_checkpoint(str(run / "best.pt"))
    pre = data.Preprocess.from_state(ck["preprocess"])
    x = pre(va.frames[:])
    amp = torch.autocast("cpu", enabled=False)
    mse, rss = T.validate(model, x, y, c, torch.device("cpu"), amp, base)
    assert rss == pytest.approx(ck["val_rss_nm"], rel=1e-5)
    with torch.no_grad():
        model.fc.weight.zero_()
    _, rss0 = T.validate(model, x, y, c, torch.device("cpu"), amp, base)
    assert rss0 == pytest.approx(np.sqrt(((base - y).astype(np.float64) ** 2).sum(1)).mean(), rel=1e-6)

    # Export: the linear base exactly as docs/model-format.md has it, the gains in the hash.
    man = export.export_model(str(run / "best.pt"), str(tmp_path / "model"), onnx=False)
    assert man["linear_base"] == {"reconstructor": "slopes", "n_modes": N_MODES,
                                  "rss_edges_nm": [float(e) for e in edges], "gains": "linear_gains.npy"}
    assert man["cnn_output"] == "residual"
    keys = list(man)
    assert keys.index("linear_base") == keys.index("n_modes") + 1
    saved = np.load(tmp_path / "model" / "linear_gains.npy")
    assert saved.dtype == np.float32 and np.array_equal(saved, g.astype(np.float32))
    assert referenced_npy(man)[-1] == "linear_gains.npy"
    h = export.model_hash(tmp_path / "model")
    np.save(tmp_path / "model" / "linear_gains.npy", saved * np.float32(1.001))
    assert export.model_hash(tmp_path / "model") != h
    np.save(tmp_path / "model" / "linear_gains.npy", saved)
    # NumPy hybrid = NumPy base + NumPy network, and the base matches the torch one.
    frames = np.asarray(va.frames[:8])
    nb = export.numpy_linear_base(tmp_path / "model", calib.path, frames)
    assert np.abs(nb - base[:8]).max() < 1e-3 * np.abs(base[:8]).max()
    full = export.numpy_forward(tmp_path / "model", frames, calib_dir=calib.path)
    assert np.allclose(full - export.numpy_forward(tmp_path / "model", frames), nb, atol=1e-9)


def test_resume_replays_the_fresh_noise(sets, calib, tmp_path):
    c = cfg(max_epochs=2)
    dirs = [sets / "tr18", sets / "tr22"]
    T.train(c, dirs, sets / "val", calib.path, str(tmp_path / "a"), progress=False)
    T.train(T.TrainConfig(**dict(vars(c), max_steps=5)), dirs, sets / "val", calib.path, str(tmp_path / "b"),
            progress=False)
    st = T.train(c, dirs, sets / "val", calib.path, str(tmp_path / "b"), progress=False)
    assert st["status"] == "done"
    wa = torch.load(tmp_path / "a" / "ckpt.pt", weights_only=False)["model"]
    wb = torch.load(tmp_path / "b" / "ckpt.pt", weights_only=False)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # Another seed draws other noise: other weights.
    T.train(cfg(seed=1, max_epochs=1), dirs, sets / "val", calib.path, str(tmp_path / "c"), progress=False)
    T.train(cfg(seed=0, max_epochs=1), dirs, sets / "val", calib.path, str(tmp_path / "d"), progress=False)
    wc = torch.load(tmp_path / "c" / "ckpt.pt", weights_only=False)["model"]
    wd = torch.load(tmp_path / "d" / "ckpt.pt", weights_only=False)["model"]
    assert not torch.equal(wc["fc.weight"], wd["fc.weight"])


BAD = [
    (["--target=delta"], "--target must be modes or residual"),
    (["--gain_bins=0"], "--gain_bins"),
    (["--gain_bins=five"], "--gain_bins=five: not a int"),
    (["--mag_min=9", "--mag_max=8"], "magnitude range"),
    (["--mag_max=31"], "magnitude range"),
    (["--fresh_noise=maybe"], "expected true or false"),
    (["--fresh_noise=true", "--scaling=pixel"], "fixed scale only"),
    (["--fresh_noise=true", "--frames=noisy"], "not with --frames=noisy"),
    (["--flux_max=0"], "--flux_max must be finite and > 0"),
    (["--flux_input=true", "--fresh_noise=false", "--frames=noiseless"], "reads the flux of noisy frames"),
    (["--gain_fit_mag=40"], "--gain_fit_mag"),
    (["--flux_input=false"], "--flux_weight weighs by the flux plane"),
    (["--init_from=/nonexistent"], "not an exported model directory"),
    (["--gain_flux_bins=0"], "--gain_flux_bins (0)"),
    (["--gain_fit_decay=0"], "--gain_fit_decay must be in (0, 1]"),
    (["--gain_fit_decay=1.5"], "--gain_fit_decay must be in (0, 1]"),
    (["--gain_fit_mag=8"], "--gain_flux_bins > 1 fits gains over a range of fluxes"),
    (["--gain_flux_bins=4", "--gain_fit_mag=0", "--mag_min=8", "--mag_max=8"],
     "--gain_flux_bins > 1 fits gains over a range of fluxes"),
]


def _main(argv, capsys):
    try:
        rc = T.main(argv)
    except SystemExit as e:
        return (e.code if isinstance(e.code, int) else 1), str(e.code) if not isinstance(e.code, int) else ""
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("opts,phrase", BAD)
def test_bad_options(sets, calib, tmp_path, capsys, opts, phrase):
    out = tmp_path / "run"
    rc, err = _main(["--config", "ship", "--train", str(sets / "tr18"), "--val", str(sets / "val"),
                     "--calib", str(calib.path), "--out", str(out), "--no-progress", *opts], capsys)
    assert rc != 0 and phrase in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("train_dirs,phrase", [
    (["noisy_only"], "missing frames_noiseless.npy"),
    (["tr18", "other_det"], "different detectors"),
    (["tr18", "tr18"], "given twice"),
])
def test_bad_training_sets(sets, calib, tmp_path, capsys, train_dirs, phrase):
    out = tmp_path / "run"
    rc, err = _main(["--config", "ship", "--train", *[str(sets / d) for d in train_dirs],
                     "--val", str(sets / "val"), "--calib", str(calib.path), "--out", str(out),
                     "--no-progress", f"--n_modes={N_MODES}"], capsys)
    assert rc == 2 and phrase in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_ship_preset():
    s = T.load_config("ship")
    m8 = T.load_config("ship_m8")
    cpu = T.load_config("cpu")
    assert s.target == "residual" and s.fresh_noise and (s.mag_min, s.mag_max) == (7.5, 10.5)
    assert s.flux_input and s.flux_weight and s.flux_ref_mag == 8.0 and s.gain_fit_mag == 0.0
    assert (s.gain_flux_bins, s.gain_bins, s.gain_fit_decay, s.gain_fit_draws) == (4, 8, 0.99, 2)
    assert s.init_from == "models/hybrid_quadrant" and (ROOT / s.init_from / "manifest.json").is_file()
    own = ("target", "fresh_noise", "mag_min", "mag_max", "max_epochs", "flux_input", "flux_ref_mag",
           "flux_weight", "gain_flux_bins", "gain_bins", "gain_fit_decay", "gain_fit_draws", "init_from", "lr")
    assert s.max_epochs == 15 and s.lr == 3e-4    # what the released model trained, so make reproduce repeats it
    assert {k: v for k, v in vars(s).items() if k not in own} == {k: v for k, v in vars(cpu).items() if k not in own}
    # The magnitude-8 model the shipped one starts from: the cpu preset with fresh noise at m8.
    assert m8.target == "residual" and m8.fresh_noise and (m8.mag_min, m8.mag_max) == (8.0, 8.0)
    assert not m8.flux_input and m8.gain_flux_bins == 1 and m8.init_from == "" and m8.max_epochs == 14
    assert {k: v for k, v in vars(m8).items() if k not in own} == {k: v for k, v in vars(cpu).items() if k not in own}
    # The closed-loop recipe: the ship preset with the base's gains fitted nearly noiseless (m4, one
    # flux bin: optical gain, no shrinkage) and the network at bright magnitudes, from the default model.
    lp = T.load_config("loop")
    assert (lp.gain_fit_mag, lp.gain_flux_bins, lp.mag_min, lp.mag_max) == (4.0, 1, 5.0, 7.0)
    assert lp.init_from == "models/hybrid_quadrant_flux" and (ROOT / lp.init_from / "manifest.json").is_file()
    loop_own = ("mag_min", "mag_max", "gain_fit_mag", "gain_flux_bins", "init_from", "lr", "max_epochs")
    assert {k: v for k, v in vars(lp).items() if k not in loop_own} == \
        {k: v for k, v in vars(s).items() if k not in loop_own}
    # The default model's recipe: the ship preset with a shape axis in the base, from the parent.
    sh = T.load_config("ship_shape")
    assert (sh.gain_shape_bins, sh.gain_shape_from, sh.max_epochs) == (4, 100, 8) and s.gain_shape_bins == 1
    assert sh.init_from == "models/hybrid_quadrant_flux" and (ROOT / sh.init_from / "manifest.json").is_file()
    shape_own = ("gain_shape_bins", "gain_shape_from", "init_from", "max_epochs")
    assert {k: v for k, v in vars(sh).items() if k not in shape_own} == \
        {k: v for k, v in vars(s).items() if k not in shape_own}
    d = T.load_config("demo")
    assert d.target == "modes" and not d.fresh_noise


def test_evaluate_gain_baselines(sets, calib, tmp_path, residual_run):
    """The evaluation's gain baselines: the residual model's own tables, its CNN as base + network; for a
    plain model, tables fitted on its training set's linear_slopes.npy."""
    run, _ = residual_run
    model = tmp_path / "model"
    export.export_model(str(run / "best.pt"), str(model), onnx=False)
    ck = torch.load(run / "best.pt", weights_only=False)
    va = data.open_dataset(sets / "val", data.open_calibration(calib.path), "noisy")
    frames, y = np.asarray(va.frames[:]), np.asarray(va.coeffs[:, :N_MODES], np.float64)
    lin = gains.SlopesLinear(calib.path, N_MODES)
    chat = lin(torch.from_numpy(frames.astype(np.float32))).numpy()
    res = lambda est: float(np.sqrt(((est - y) ** 2).sum(1)).mean())  # noqa: E731
    want = {"gain_sched": res(gains.GainTable.from_state(ck["linear_base"]["scheduled"]).apply(chat)),
            "gain_mode": res(gains.GainTable.from_state(ck["linear_base"]["per_mode"]).apply(chat)),
            "cnn": res(export.numpy_forward(model, frames, calib_dir=calib.path))}
    for extra in (["--run", str(run)], []):          # from the checkpoint, and from the manifest alone
        out = tmp_path / f"report{len(extra)}"
        assert evaluate_main(["--model", str(model), "--calib", str(calib.path), "--test", str(sets / "val"),
                              "--out", str(out), "--no-cache", "--no-c", "--no-ridge", *extra]) == 0
        m = json.loads((out / "metrics.json").read_text())
        got = m["tests"]["val"]["mean_residual_nm"]
        assert got["gain_sched"] == pytest.approx(want["gain_sched"], rel=1e-5)
        assert got["cnn"] == pytest.approx(want["cnn"], rel=1e-4)
        assert m["tests"]["val"]["ratio_cnn_over_gain_sched"]["all"] == pytest.approx(got["cnn"] / got["gain_sched"])
        if extra:
            assert got["gain_mode"] == pytest.approx(want["gain_mode"], rel=1e-5)
            assert "linear_base" in m["gain_baselines"]
        report = (out / "report.md").read_text()
        assert "linear + scheduled gains" in report and "vs scheduled gains" in report
    # A plain model trained on noisy frames: both tables fitted on its training set's estimates.
    plain = tmp_path / "plain"
    T.train(cfg(target="modes", fresh_noise=False, max_epochs=1), sets / "tr18", sets / "val", calib.path,
            str(plain), progress=False)
    export.export_model(str(plain / "best.pt"), str(tmp_path / "plain_model"), onnx=False)
    out = tmp_path / "report_plain"
    assert evaluate_main(["--model", str(tmp_path / "plain_model"), "--run", str(plain), "--calib", str(calib.path),
                          "--test", str(sets / "val"), "--out", str(out), "--no-cache", "--no-c", "--no-ridge"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    tr = data.open_dataset(sets / "tr18", data.open_calibration(calib.path), "noisy")
    t5 = gains.fit_gains(np.asarray(tr.linear_slopes[:, :N_MODES]), np.asarray(tr.coeffs[:, :N_MODES]), 3)
    assert m["tests"]["val"]["mean_residual_nm"]["gain_sched"] == pytest.approx(res(t5.apply(chat)), rel=1e-5)
    assert "fitted on the 96 frames" in m["gain_baselines"]


@pytest.mark.slow
def test_ddp_fresh_noise_matches_one_process(sets, calib, tmp_path):
    """Each rank draws the whole global batch's noise and keeps its share: two processes learn what
    one does (fresh noise, residual target)."""
    import os
    import subprocess
    c = cfg(threads=1)
    dirs = [sets / "tr18", sets / "tr22"]
    one = T.train(c, dirs, sets / "val", calib.path, str(tmp_path / "one"), progress=False)
    torchrun = Path(sys.executable).with_name("torchrun")
    keys = ("layout", "channels", "depth", "kernel", "n_modes", "batch_size", "lr", "max_epochs", "threads",
            "target", "fresh_noise", "mag_min", "mag_max", "gain_bins")
    args = [f"--{k}={getattr(c, k)}" for k in keys]
    subprocess.run([str(torchrun), "--nproc_per_node=2", "--master_port=29633", "-m", "pwfs_trainer.train",
                    "--config", "paper", "--train", *map(str, dirs), "--val", str(sets / "val"),
                    "--calib", str(calib.path), "--out", str(tmp_path / "two"), "--no-progress", *args],
                   check=True, cwd=ROOT, capture_output=True, timeout=300, env=dict(os.environ))
    two = json.loads((tmp_path / "two" / "log.json").read_text())["state"]
    assert two["status"] == "done" and two["global_step"] == one["global_step"]
    for a, b in zip(one["curves"], two["curves"]):
        assert b["val_mse"] == pytest.approx(a["val_mse"], rel=1e-3)
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-3)
