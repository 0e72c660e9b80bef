"""The trainer on real pwfs-sim output (a reduced grid, seconds to simulate): the files the simulator
writes open, the calibration check uses its ids, the masks fit its valid pixels, and a short training
run exports a model whose NumPy forward matches torch. Skipped when build/bin/pwfs-sim is not built."""
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import data, export
from pwfs_trainer.train import TrainConfig, train

SIM = Path(os.environ.get("PWFS_SIM", ROOT / "build" / "bin" / "pwfs-sim"))
# 48 px pupil, 40 x 40 detector with 16 px pupil images, 100 KL modes: ~1 s to calibrate.
GRID = ["--pupil-px", "48", "--fft-px", "120", "--detector-px", "40", "--pupil-det-px", "16",
        "--pupil-offset-det-px", "10", "--n-modes", "100", "--dm-act-across", "16",
        "--field-stop-ld", "36"]   # the default 103.4 lambda/D stop needs a larger pupil grid
pytestmark = pytest.mark.skipif(not SIM.exists(), reason=f"{SIM} not built (make build/bin/pwfs-sim)")
torch.set_num_threads(2)


def sim(*args):
    subprocess.run([str(SIM), *args, "--threads", "2"], check=True, capture_output=True, timeout=300)


@pytest.fixture(scope="module")
def simdirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_sim")
    sim("calibrate", "--out", str(root / "calib"), *GRID)
    sim("calibrate", "--out", str(root / "calib_mono"), *GRID, "--n-lambda", "1")
    sim("dataset", "--calib", str(root / "calib"), "--out", str(root / "train"), "--frames", "256",
        "--magnitude", "8", "--seed", "1")
    sim("dataset", "--calib", str(root / "calib"), "--out", str(root / "val"), "--frames", "64",
        "--magnitude", "8", "--seed", "2")
    return root


def test_sim_files_and_masks(simdirs):
    calib = data.open_calibration(simdirs / "calib")
    ds = data.open_dataset(simdirs / "train", calib)
    assert ds.frames.dtype == np.uint16 and ds.frames.shape == (256, 40, 40)
    assert ds.coeffs.shape == (256, 100) and ds.linear_slopes.shape == (256, 100)
    n_valid = calib.valid_pixels.shape[1]
    assert n_valid == calib.metadata["n_valid"]
    assert len(data.mask_indices(calib.valid_pixels, (40, 40), "full")) == 4 * n_valid
    # The four pupil images share one valid-pixel pattern: the quadrant union is one pupil's worth.
    assert len(data.mask_indices(calib.valid_pixels, (40, 40), "quadrants")) == n_valid
    x = data.Preprocess(calib.reference_frame, "full")(ds.frames[:4])
    assert np.isfinite(x).all() and abs(float(x.sum())) < 1e-2 * np.abs(x).sum()  # dI sums to ~0
    # Another calibration (monochromatic) is refused by its calibration_id.
    with pytest.raises(data.CalibrationMismatch, match="simulated with calibration"):
        data.open_dataset(simdirs / "train", data.open_calibration(simdirs / "calib_mono"))


def test_sim_train_and_export(simdirs, tmp_path):
    cfg = TrainConfig(layout="quadrants", channels=4, depth=1, n_modes=100, batch_size=32, lr=3e-3,
                      max_epochs=2)
    st = train(cfg, simdirs / "train", simdirs / "val", simdirs / "calib", str(tmp_path / "run"),
               progress=False)
    assert st["status"] == "done" and st["curves"][-1]["val_mse"] < st["curves"][0]["val_mse"] * 1.5
    man = export.export_model(str(tmp_path / "run" / "best.pt"), str(tmp_path / "model"))
    calib = data.open_calibration(simdirs / "calib")
    assert man["provenance"]["calibration_id"] == calib.metadata["calibration_id"]
    frames = np.load(simdirs / "val" / "frames.npy")[:4]
    ck, model = export.load_checkpoint(str(tmp_path / "run" / "best.pt"))
    with torch.no_grad():
        y = model(torch.from_numpy(data.Preprocess.from_state(ck["preprocess"])(frames))).double().numpy()
    y_np = export.numpy_forward(tmp_path / "model", frames)
    assert np.abs(y_np - y).max() <= 1e-5 * np.abs(y_np).max()
