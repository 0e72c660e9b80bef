"""The flux input plane (docs/model-format.md, input.flux_channel) on the trainer's side: its value
is sqrt(F / total) capped, the same in NumPy (evaluation, export) and torch (training), F is the
expected total of a flat frame at the reference magnitude, and a trained network's export carries
the plane so that the NumPy forward of the manifest is the torch network."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
from pwfs_trainer import data, export, noise, train as T

FLUX = {"reference_total_adu": 1.25e6, "max": 4.0}


def test_flux_value_is_sqrt_of_the_flux_ratio_capped():
    total = np.array([1.25e6, 1.25e6 / 10 ** 0.8, 1.25e6 / 100, 3e5, 1, 2 ** 40], np.float64)
    v = data.flux_value(total, 1000.0, FLUX)
    exact = np.minimum(np.sqrt(FLUX["reference_total_adu"] / total), FLUX["max"])
    assert v.dtype == np.float32
    assert np.all(np.abs(v - exact) <= 4 * np.spacing(exact.astype(np.float32)))
    assert v[0] == pytest.approx(1.0, abs=1e-6) and v[1] == pytest.approx(10 ** 0.4, rel=1e-6)
    assert v[2] == 4.0 and v[4] == 4.0                       # 5 magnitudes fainter: capped at max
    assert v[5] == pytest.approx(np.sqrt(1.25e6 / 2 ** 40), rel=1e-6)


def test_numpy_and_torch_planes_agree(calib):
    cal = data.open_calibration(calib.path)
    rng = np.random.default_rng(3)
    frames = rng.poisson(cal.reference_frame * np.array([1.25e6, 2e5, 2e4])[:, None, None]).astype(np.uint16)
    pre = data.Preprocess(cal.reference_frame, "quadrants", flux_channel=FLUX)
    x = pre(frames)
    h, w = cal.frame_shape
    assert x.shape == (3, 5, h // 2, w // 2) and x.dtype == np.float32
    plain = data.Preprocess(cal.reference_frame, "quadrants")(frames)
    assert np.array_equal(x[:, :4], plain)
    v = data.flux_value(frames.reshape(3, -1).sum(1), 1000.0, FLUX)
    assert np.array_equal(x[:, 4], np.broadcast_to(v[:, None, None], (3, h // 2, w // 2)))
    assert len(set(v.tolist())) == 3
    xt = T.Inputs(pre, "cpu")(torch.from_numpy(frames.astype(np.float32))).numpy()
    assert np.array_equal(xt[:, 4], x[:, 4])                  # the plane bit for bit
    assert np.abs(xt[:, :4] - x[:, :4]).max() <= 1e-6 * np.abs(x[:, :4]).max()
    # The state travels in checkpoints; an old checkpoint's state (no key) means no plane.
    st = pre.state_dict()
    assert data.Preprocess.from_state(st).flux_channel == FLUX
    del st["flux_channel"]
    assert data.Preprocess.from_state(st)(frames).shape[1] == 4
    with pytest.raises(ValueError, match="finite and > 0"):
        data.Preprocess(cal.reference_frame, "quadrants", flux_channel={"reference_total_adu": -1, "max": 4})


def test_flux_weight_divides_each_frame_loss_by_its_flux_squared():
    c = T.TrainConfig(flux_input=True, flux_weight=True, sample_weights=False)
    pred, y = torch.zeros(3, 4), torch.ones(3, 4) * torch.tensor([[1.0], [2.0], [3.0]])
    x = torch.ones(3, 5, 6, 6)
    x[:, 4] = torch.tensor([1.0, 2.0, 4.0])[:, None, None]
    per = T.frame_loss(pred, y, torch.zeros(3), c, T.flux_of(x, c))
    assert torch.allclose(per, torch.tensor([1.0, 4.0 / 4.0, 9.0 / 16.0]))
    assert T.flux_of(x, T.TrainConfig(flux_input=True)) is None
    assert torch.allclose(T.frame_loss(pred, y, torch.zeros(3), T.TrainConfig(sample_weights=False)),
                          torch.tensor([1.0, 4.0, 9.0]))


@pytest.fixture(scope="module")
def flux_sets(sim, calib, tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer_flux")
    for name, seed in (("tr", 61), ("val", 62)):
        sim.run("dataset", "--calib", calib.path, "--out", root / name, "--frames", 64, "--seed", seed,
                "--threads", 2, "--magnitude", 8, "--save-noiseless")
    return root


def test_flux_reference_is_the_mean_total_at_the_reference_magnitude(flux_sets, calib):
    cal = data.open_calibration(calib.path)
    meta = json.loads((flux_sets / "val" / "metadata.json").read_text())
    det = noise.Detector.from_metadata(meta)
    f8 = T.flux_reference_adu(det, cal, 8.0)
    dark = det.dark_e * cal.reference_frame.size * det.em_gain / det.e_per_adu     # no star, ADU
    assert T.flux_reference_adu(det, cal, 10.5) - dark == pytest.approx((f8 - dark) * 0.1, rel=1e-9)
    # The frames' mean total is the flat frame's less the light a wavefront moves out of the field
    # stop: below F, within a few tens of percent.
    totals = np.load(flux_sets / "val" / "frames.npy").reshape(64, -1).sum(1)
    assert 0.6 * f8 < totals.mean() < 1.02 * f8


def test_flux_run_exports_the_plane(flux_sets, calib, tmp_path):
    c = T.check_config(T.TrainConfig(layout="quadrants", channels=2, depth=1, kernel=3, n_modes=20,
                                     batch_size=32, lr=3e-3, max_epochs=1, threads=2, target="residual",
                                     fresh_noise=True, mag_min=7.5, mag_max=10.5, gain_bins=2,
                                     flux_input=True, flux_weight=True, gain_fit_mag=8.0))
    st = T.train(c, [flux_sets / "tr"], flux_sets / "val", calib.path, str(tmp_path / "run"), progress=False)
    assert st["status"] == "done"
    ck = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    assert ck["model_args"]["in_channels"] == 5 and ck["preprocess"]["flux_channel"]["max"] == 4.0
    man = export.export_model(str(tmp_path / "run" / "best.pt"), str(tmp_path / "model"), onnx=False)
    fc = man["input"]["flux_channel"]
    assert man["input"]["channels"] == 5 and man["layers"][0]["in_channels"] == 5
    assert fc == ck["preprocess"]["flux_channel"] and fc["reference_total_adu"] > 0
    # The manifest's NumPy forward is the torch network on the same frames, at two fluxes: the
    # plane reaches the network (the outputs differ when only the flux changes).
    _, model = export.load_checkpoint(str(tmp_path / "run" / "best.pt"))
    pre = data.Preprocess.from_state(ck["preprocess"])
    frames = np.load(flux_sets / "val" / "frames.npy")[:4]
    for f in (frames, (frames // 8).astype(np.uint16)):
        with torch.no_grad():
            yt = model(torch.from_numpy(pre(f))).double().numpy()
        yn = export.numpy_forward(tmp_path / "model", f)
        assert np.abs(yt - yn).max() <= 1e-4 * max(np.abs(yn).max(), 1e-3)
    with torch.no_grad():
        x = torch.from_numpy(pre(frames))
        x2 = x.clone()
        x2[:, 4] *= 2
        assert not torch.allclose(model(x), model(x2))
