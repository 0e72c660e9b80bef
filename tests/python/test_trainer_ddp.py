"""DDP: two CPU processes under torchrun (gloo) learn what one process learns from the same global
batches: the same curves. Marked slow (~15 s: two torch start-ups on 2 shared cores)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import synth
from pwfs_trainer.train import TrainConfig, train

SMALL = dict(channels=4, depth=1, n_modes=8, batch_size=32, lr=1e-2, max_epochs=2, threads=1)


@pytest.mark.slow
def test_ddp_two_processes_match_one(tmp_path):
    calib = synth.write_calibration(str(tmp_path / "calib"), n_modes=10, seed=0)
    tr = synth.write_dataset(str(tmp_path / "train"), calib, 128, seed=1)
    va = synth.write_dataset(str(tmp_path / "val"), calib, 32, seed=2)
    one = train(TrainConfig(**SMALL), tr, va, calib, str(tmp_path / "one"), progress=False)
    torchrun = Path(sys.executable).with_name("torchrun")
    args = [f"--{k}={v}" for k, v in SMALL.items()]
    subprocess.run([str(torchrun), "--nproc_per_node=2", "--master_port=29631", "-m", "pwfs_trainer.train",
                    "--config", "paper", "--train", tr, "--val", va, "--calib", calib,
                    "--out", str(tmp_path / "two"), "--no-progress", *args],
                   check=True, cwd=ROOT, capture_output=True, timeout=300)
    two = json.load(open(tmp_path / "two" / "log.json"))["state"]
    assert two["status"] == "done" and two["global_step"] == one["global_step"]
    for a, b in zip(one["curves"], two["curves"]):
        # Same batches, same mean gradient; only the order of float sums differs.
        assert b["val_mse"] == pytest.approx(a["val_mse"], rel=1e-3)
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-3)
