"""pwfs_trainer/train.py and pwfs_trainer/export.py on a tiny synthetic problem in the simulator's format:
learning, resume after an interruption, export round trip (NumPy and ONNX), determinism, refusals."""
import filecmp
import json
import os
import pickletools
import zipfile

import numpy as np
import pytest
import torch

from pwfs_formats import referenced_npy
from pwfs_trainer import data, export, synth
from pwfs_trainer.train import TrainConfig, load_config, main, train

torch.set_num_threads(2)
# Small enough for ~1 s per epoch on 2 shared cores; lr raised so a few epochs learn something.
SMALL = dict(channels=4, depth=1, n_modes=8, batch_size=32, lr=1e-2, threads=2)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_train")
    calib = synth.write_calibration(str(root / "calib"), n_modes=10, seed=0)
    tr = synth.write_dataset(str(root / "train"), calib, 256, seed=1)
    va = synth.write_dataset(str(root / "val"), calib, 64, seed=2)
    return calib, tr, va


def run(dirs, out, **kw):
    calib, tr, va = dirs
    return train(TrainConfig(**{**SMALL, **kw}), tr, va, calib, str(out), progress=False)


def test_training_reduces_loss(dirs, tmp_path):
    st = run(dirs, tmp_path, max_epochs=4)
    zero_mse = float((np.load(os.path.join(dirs[2], "coeffs.npy"))[:, :8].astype(np.float64) ** 2).mean())
    c = st["curves"]
    assert st["status"] == "done" and len(c) == 4 and st["global_step"] == 4 * 8
    assert c[-1]["train_loss"] < 0.5 * c[0]["train_loss"]
    assert c[-1]["val_mse"] < 0.5 * zero_mse                     # far better than predicting 0
    log = json.load(open(tmp_path / "log.json"))
    assert log["provenance"]["train"]["metadata_sha256"] == data.sha256_file(os.path.join(dirs[1], "metadata.json"))
    assert log["provenance"]["calibration"]["sha256"] and len(log["state"]["curves"]) == 4
    best = torch.load(tmp_path / "best.pt", weights_only=False)
    assert best["model_args"]["n_modes"] == 8 and best["config"]["lr"] == 1e-2
    assert best["val_mse"] == min(r["val_mse"] for r in c)
    # Running the finished run again does nothing.
    assert run(dirs, tmp_path, max_epochs=4)["global_step"] == 32


def test_lr_decays_on_plateau_and_resumes(dirs, tmp_path):
    # lr 0.3 is far too large for this problem, so validation stalls and the plateau rule must fire;
    # patience 1 makes it fire at the first epoch without a better validation MSE.
    kw = dict(lr=0.3, max_epochs=6, patience=6, lr_decay=0.1, lr_patience=1, min_lr=1e-4)
    a = run(dirs, tmp_path / "a", **kw)
    lrs = [r["lr"] for r in a["curves"]]
    assert lrs[0] == 0.3 and min(lrs) < 0.3 and all(x >= 1e-4 for x in lrs)
    for prev, cur in zip(lrs, lrs[1:]):           # only ever decays, by the factor
        assert cur == prev or cur == pytest.approx(max(prev * 0.1, 1e-4))
    b = run(dirs, tmp_path / "b", max_steps=3 * 8 + 2, **kw)      # interrupted mid-epoch 3
    b = run(dirs, tmp_path / "b", **kw)
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in a["curves"]]
    assert strip == [{k: v for k, v in r.items() if k != "seconds"} for r in b["curves"]]


def test_resume_gives_identical_weights(dirs, tmp_path):
    kw = dict(max_epochs=2, batchnorm=True)                      # BN: its buffers must resume too
    a = run(dirs, tmp_path / "a", cache_inputs=False, **kw)      # the cache changes nothing either
    b = run(dirs, tmp_path / "b", max_steps=11, **kw)            # interrupted mid-epoch 1
    assert b["status"] == "stopped" and b["global_step"] == 11 and b["step_in_epoch"] == 3
    b = run(dirs, tmp_path / "b", **kw)                          # resumed
    assert b["status"] == "done"
    ca = torch.load(tmp_path / "a" / "ckpt.pt", weights_only=False)
    cb = torch.load(tmp_path / "b" / "ckpt.pt", weights_only=False)
    for k, v in ca["model"].items():
        assert torch.equal(v, cb["model"][k]), k
    for sa, sb in zip(ca["optimizer"]["state"].values(), cb["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in a["curves"]]
    assert strip == [{k: v for k, v in r.items() if k != "seconds"} for r in b["curves"]]
    # So the exported models are byte-identical too.
    export.export_model(str(tmp_path / "a" / "best.pt"), str(tmp_path / "ma"), onnx=False)
    export.export_model(str(tmp_path / "b" / "best.pt"), str(tmp_path / "mb"), onnx=False)
    assert export.model_hash(tmp_path / "ma") == export.model_hash(tmp_path / "mb")
    # A different config in the same out dir is refused (a smaller epoch bound too).
    with pytest.raises(SystemExit, match="other settings"):
        run(dirs, tmp_path / "b", max_epochs=2, batchnorm=True, lr=2e-2)
    with pytest.raises(SystemExit, match="other settings"):
        run(dirs, tmp_path / "b", max_epochs=1, batchnorm=True)


def test_raising_the_epoch_bound_extends_a_run(dirs, tmp_path):
    """A finished run given a larger max_epochs continues, and ends where a run with that bound from
    the start ends (the schedule does not depend on the bound); the log records the first bound."""
    kw = dict(lr_decay=0.5, lr_patience=1)
    a = run(dirs, tmp_path / "a", max_epochs=3, **kw)
    b = run(dirs, tmp_path / "b", max_epochs=2, **kw)
    assert b["status"] == "done" and len(b["curves"]) == 2
    b = run(dirs, tmp_path / "b", max_epochs=3, **kw)
    assert b["status"] == "done" and len(b["curves"]) == 3
    strip = lambda c: [{k: v for k, v in r.items() if k != "seconds"} for r in c]  # noqa: E731
    assert strip(a["curves"]) == strip(b["curves"])
    ca = torch.load(tmp_path / "a" / "ckpt.pt", weights_only=False)
    cb = torch.load(tmp_path / "b" / "ckpt.pt", weights_only=False)
    assert all(torch.equal(v, cb["model"][k]) for k, v in ca["model"].items())
    assert cb["config"]["max_epochs"] == 3 and cb["provenance"]["extended_from_max_epochs"] == 2



def test_checkpoints_pickle_no_project_class(dirs, tmp_path):
    """A checkpoint holds dicts, lists, tensors and NumPy arrays only: its pickle names no class of the
    project's packages, so moving or renaming a module never stops an old checkpoint from loading."""
    run(dirs, tmp_path, max_epochs=1, batchnorm=True)
    for name in ("ckpt.pt", "best.pt"):
        with zipfile.ZipFile(tmp_path / name) as z:
            pkl = z.read(next(n for n in z.namelist() if n.endswith("/data.pkl")))
        ops = [(op.name, arg) for op, arg, _ in pickletools.genops(pkl)]
        assert not any(op in ("STACK_GLOBAL", "INST", "OBJ") for op, _ in ops), name   # torch's protocol 2
        modules = {arg.split(" ")[0].split(".")[0] for op, arg in ops if op == "GLOBAL"}
        assert modules and modules <= {"torch", "numpy", "collections", "_codecs", "builtins", "copyreg"}, \
            (name, modules)

@pytest.mark.parametrize("layout,bn,fast", [("full", False, False), ("quadrants", True, True)])
def test_export_roundtrip(dirs, tmp_path, layout, bn, fast):
    import onnxruntime as ort
    # fast: trained with bf16 autocast and channels-last; the export is the fp32 weights either way.
    st = run(dirs, tmp_path / "run", max_epochs=1, layout=layout, batchnorm=bn, bf16=fast,
             channels_last=fast)
    assert np.isfinite(st["curves"][0]["val_mse"])
    ckpt = str(tmp_path / "run" / "best.pt")
    man = export.export_model(ckpt, str(tmp_path / "m1"))
    export.export_model(ckpt, str(tmp_path / "m2"))
    # Deterministic: every file byte-identical, ONNX included.
    names = sorted(os.listdir(tmp_path / "m1"))
    assert names == sorted(os.listdir(tmp_path / "m2")) and "model.onnx" in names
    assert filecmp.cmpfiles(tmp_path / "m1", tmp_path / "m2", names, shallow=False)[0] == names
    # Exporting the same model again leaves the files (and their times) alone: no needless regeneration.
    t0 = os.stat(tmp_path / "m1" / "manifest.json").st_mtime_ns
    export.export_model(ckpt, str(tmp_path / "m1"))
    assert os.stat(tmp_path / "m1" / "manifest.json").st_mtime_ns == t0
    # The manifest follows docs/model-format.md; BN is folded away.
    assert man["format"] == "pwfs-model" and man["version"] == 1 and man["n_modes"] == 8
    assert man["input"] == {"layout": layout, "channels": 1 if layout == "full" else 4,
                            "height": 36 if layout == "full" else 18, "width": 36 if layout == "full" else 18}
    assert [l["type"] for l in man["layers"]] == ["conv2d", "relu", "conv2d", "pupil_gather", "linear"]
    assert man["layers"][-1]["bias"] is None
    pv = man["provenance"]
    assert pv["dataset_metadata_sha256"] == data.sha256_file(os.path.join(dirs[1], "metadata.json"))
    assert pv["calibration_sha256"] and pv["train_config"]["layout"] == layout
    for fn in referenced_npy(man):
        a = np.load(tmp_path / "m1" / fn)
        assert a.dtype in (np.float32, np.int32) and a.flags.c_contiguous
    # Plain NumPy forward of the exported arrays, from raw frames, against the torch model.
    ck, model = export.load_checkpoint(ckpt)
    pre = data.Preprocess.from_state(ck["preprocess"])
    frames = np.load(os.path.join(dirs[2], "frames.npy"))[:6]
    with torch.no_grad():
        y_torch = model(torch.from_numpy(pre(frames))).double().numpy()
    y_np = export.numpy_forward(tmp_path / "m1", frames)
    assert np.abs(y_np - y_torch).max() <= 1e-5 * np.abs(y_np).max()
    y_onnx = ort.InferenceSession(str(tmp_path / "m1" / "model.onnx")).run(None, {"x": pre(frames)})[0]
    assert np.abs(y_onnx - y_torch).max() <= 1e-5 * np.abs(y_torch).max()


def test_refusals(dirs, tmp_path, capsys):
    calib, tr, va = dirs
    other = synth.write_calibration(str(tmp_path / "other"), n_modes=10, seed=3)
    rc = main(["--config", "paper", "--train", tr, "--val", va, "--calib", other, "--out",
               str(tmp_path / "run"), "--no-progress", "--n_modes=8"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "calibration" in err and err.startswith("train: dataset")
    # Only fixed scaling fits the model format.
    run(dirs, tmp_path / "fw", max_epochs=1, scaling="frame")
    with pytest.raises(ValueError, match="fixed"):
        export.export_model(str(tmp_path / "fw" / "best.pt"), str(tmp_path / "m"))


def test_config_presets_and_overrides():
    assert load_config("paper").lr == 8e-5 and load_config("paper").batch_size == 256
    d = load_config("demo", ["--lr=2e-3", "--bf16=false", "--max-epochs=3"])
    assert d.layout == "quadrants" and d.lr == 2e-3 and d.bf16 is False and d.max_epochs == 3
    with pytest.raises(SystemExit):
        load_config("paper", ["--no_such=1"])


def test_warm_start_from_an_exported_model(dirs, tmp_path):
    """--init_from: the warm-started network computes the exported model's function (float32 against
    the float64 NumPy forward), a network with one more input plane too (its taps start at zero), and
    another architecture is refused in one line."""
    from pwfs_trainer.model import ModelConfig, PWFSNet
    run(dirs, tmp_path / "run", max_epochs=1)
    export.export_model(str(tmp_path / "run" / "best.pt"), str(tmp_path / "m"), onnx=False)
    ck = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    mcfg = ModelConfig(**ck["model_args"])
    mask = ck["model"]["mask.indices"].numpy()
    va = data.open_dataset(dirs[2], data.open_calibration(dirs[0]))
    frames = np.asarray(va.frames[:8])
    want = export.numpy_forward(str(tmp_path / "m"), frames)
    x = torch.from_numpy(data.Preprocess.from_state(ck["preprocess"])(frames))
    for extra in (0, 1):
        net = PWFSNet(ModelConfig(**{**vars(mcfg), "in_channels": mcfg.in_channels + extra}), mask)
        h = export.init_from_exported(net, str(tmp_path / "m"))
        assert h == export.model_hash(tmp_path / "m")
        xin = torch.cat([x, torch.full_like(x[:, :1], 3.0)], 1) if extra else x
        got = net(xin).detach().double().numpy()
        assert np.abs(got - want).max() <= 1e-5 * max(1.0, np.abs(want).max())
    other = PWFSNet(ModelConfig(**{**vars(mcfg), "channels": mcfg.channels + 1}), mask)
    with pytest.raises(ValueError, match="init_from"):
        export.init_from_exported(other, str(tmp_path / "m"))


def test_bf16_autocast_only_on_bf16_hardware():
    # Emulated bf16 autocast is several times slower than fp32 (7x measured on an AVX2-only CPU), so
    # the presets' bf16 applies only where the CPU has bf16 units.
    from pwfs_trainer.train import native_bf16
    cpu = torch.device("cpu")
    zen3 = "processor\t: 0\nflags\t\t: fpu sse sse2 avx fma avx2\n"
    spr = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
    cpl = "flags : avx512f avx512_bf16\n"
    assert not native_bf16(cpu, zen3) and native_bf16(cpu, spr) and native_bf16(cpu, cpl)
    assert not native_bf16(cpu, "")


def test_warm_start_from_a_wider_model_pruned(dirs, tmp_path):
    """--init_prune: a narrower network starts from the filters of the wider exported model that
    prune.py keeps (written as RUN/init_pruned, byte for byte prune_model's), the provenance names the
    wider model; with lr 0 the trained weights are those filters. Without --init_prune the wider model
    is refused; --init_prune without --init_from is refused before anything is written."""
    from pwfs_trainer.prune import prune_model
    from pwfs_trainer.config import check_config
    run(dirs, tmp_path / "wide", max_epochs=1)
    export.export_model(str(tmp_path / "wide" / "best.pt"), str(tmp_path / "m"), onnx=False)
    run(dirs, tmp_path / "narrow", max_epochs=1, channels=3, init_from=str(tmp_path / "m"), init_prune=True,
        lr=0.0, weight_decay=0.0)
    prune_model(str(tmp_path / "m"), 3, str(tmp_path / "p"))
    for f in os.listdir(tmp_path / "p"):
        assert (tmp_path / "p" / f).read_bytes() == (tmp_path / "narrow" / "init_pruned" / f).read_bytes(), f
    ck = torch.load(tmp_path / "narrow" / "best.pt", weights_only=False)
    assert ck["model"]["blocks.0.conv.weight"].shape[0] == 3
    pruned = np.load(tmp_path / "p" / "conv1.weight.npy")
    assert np.array_equal(ck["model"]["blocks.0.conv.weight"].numpy(), pruned)
    pv = json.load(open(tmp_path / "narrow" / "log.json"))["provenance"]["init_from"]
    assert pv["pruned_from_sha256"] == export.model_hash(tmp_path / "m") and pv["channels"] == 3
    with pytest.raises(SystemExit, match="init_from"):
        run(dirs, tmp_path / "refused", max_epochs=1, channels=3, init_from=str(tmp_path / "m"))
    with pytest.raises(ValueError, match="init_prune"):
        check_config(TrainConfig(**{**SMALL, "init_prune": True}))
