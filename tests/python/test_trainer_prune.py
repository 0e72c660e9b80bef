"""pwfs_trainer.prune: narrowing an exported model to fewer filters per conv block (the warm start of
a smaller network). Filters that carry nothing (dead: zero taps and bias, so ReLU(0) = 0; or unread:
the next conv's taps on them are zero) must go first and leave the function exactly as it was; the
narrowed model must be a valid model of the narrower shape that the trainer can start from."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pwfs_codegen.random_model import write_model
from pwfs_formats import load_exported, load_model
from pwfs_trainer import export
from pwfs_trainer.model import ModelConfig, PWFSNet
from pwfs_trainer.prune import importance, prune_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
GEOM = dict(det_px=40, pupil_px=16, offset_px=10)


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A 6-filter quadrant model whose conv1 filter 2 is dead and conv2 filter 4 unread (and conv2's
    filter 0 unread by conv3 too): pruning to 4 must drop exactly those (2 per hidden conv)."""
    d = tmp_path_factory.mktemp("prune")
    write_model(str(d / "m"), 21, layout="quadrants", channels=6, blocks=3, kernel=3, n_modes=9, **GEOM)
    manifest, arrays = load_exported(d / "m")
    w = {n: np.array(a) for n, a in arrays.items()}
    w["conv1.weight.npy"][2], w["conv1.bias.npy"][2] = 0.0, 0.0      # dead: ReLU(0) = 0 everywhere
    w["conv2.weight.npy"][:, 5] = 0.0                                 # conv1 filter 5 unread by conv2
    w["conv2.weight.npy"][4], w["conv2.bias.npy"][4] = 0.0, 0.0      # conv2 filter 4 dead
    w["conv3.weight.npy"][:, 0] = 0.0                                 # conv2 filter 0 unread
    w["conv3.weight.npy"][1], w["conv3.bias.npy"][1] = 0.0, 0.0
    w["conv4.weight.npy"][:, 3] = 0.0                                 # conv3 filters 1 and 3 carry nothing
    from pwfs_formats import write_model as write_exported
    write_exported(str(d / "m"), manifest, w)
    return d


def frames(n=5, seed=3):
    rng = np.random.default_rng(seed)
    return rng.uniform(50.0, 400.0, (n, GEOM["det_px"], GEOM["det_px"]))


def test_importance_is_the_product_of_in_and_out_norms():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 3, 3, 3)), rng.normal(size=(2, 4, 3, 3))
    want = [np.abs(a[j]).sum() * np.abs(b[:, j]).sum() for j in range(4)]
    assert np.allclose(importance(a, b), want, rtol=1e-12)


def test_dropping_filters_that_carry_nothing_keeps_the_function(wide, tmp_path):
    kept = prune_model(wide / "m", 4, tmp_path / "n")
    assert kept == {"conv1": [0, 1, 3, 4], "conv2": [1, 2, 3, 5], "conv3": [0, 2, 4, 5]}
    m = load_model(tmp_path / "n")                       # shapes chained through the layers, checked
    convs = [layer for layer in m.layers if layer.type == "conv2d"]
    assert [(c.cin, c.cout) for c in convs] == [(4, 4), (4, 4), (4, 4), (4, 1)]
    f = frames()
    want, got = export.numpy_forward(wide / "m", f), export.numpy_forward(tmp_path / "n", f)
    assert np.abs(want).max() > 0
    assert np.allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    # the rest of the model is the original's, and the manifest says where it came from
    a, b = load_exported(wide / "m")[1], load_exported(tmp_path / "n")[1]
    for name in ("fc.weight.npy", "mask_indices.npy", "reference_frame.npy"):
        assert np.array_equal(a[name], b[name])
    pv = load_exported(tmp_path / "n")[0]["provenance"]["pruned_from"]
    assert pv["channels"] == 4 and pv["model_sha256"] == export.model_hash(wide / "m")


def test_a_narrower_cut_changes_the_function_and_warm_starts_the_narrower_network(wide, tmp_path):
    prune_model(wide / "m", 3, tmp_path / "n3")
    f = frames()
    want, got = export.numpy_forward(wide / "m", f), export.numpy_forward(tmp_path / "n3", f)
    assert not np.allclose(got, want, rtol=1e-6)          # a live filter went: another function
    m = load_model(tmp_path / "n3")
    cfg = ModelConfig(in_channels=4, height=20, width=20, channels=3, depth=3, kernel=3,
                      n_mask=int(m.layers[-2].indices.size), n_modes=9, layout="quadrants")
    net = PWFSNet(cfg, torch.from_numpy(m.layers[-2].indices.astype(np.int64)))
    assert export.init_from_exported(net, str(tmp_path / "n3")) == export.model_hash(tmp_path / "n3")
    x = export.split_quadrants(f * (1000.0 / f.sum(axis=(1, 2), keepdims=True))
                               - 1000.0 * m.reference_frame / m.reference_frame.sum())
    y = net(torch.from_numpy(x.astype(np.float32))).detach().double().numpy()
    assert np.abs(y - got).max() <= 1e-5 * np.abs(got).max()


@pytest.mark.parametrize("channels", ["0", "7"])
def test_a_width_it_cannot_take_is_one_line_and_writes_nothing(wide, tmp_path, channels):
    out = tmp_path / "n"
    r = subprocess.run([sys.executable, "-m", "pwfs_trainer.prune", "--model", str(wide / "m"),
                        "--channels", channels, "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "--channels must be in 1..6" in r.stderr
    assert not out.exists() and not (tmp_path / "n.tmp").exists()
