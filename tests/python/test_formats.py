"""pwfs_formats: the writer and the readers agree, and every bad input is one FormatError line
naming the file."""
import json
import os
import sys

import numpy as np
import pytest

import pwfs_formats as pf
from pwfs_codegen.random_calib import write_calibration
from pwfs_codegen.random_model import write_model
from pwfs_formats import quadrant


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("formats")
    write_calibration(str(root / "cal"), 3, det_px=40, pupil_px=16, offset_px=10, n_modes=24)
    write_model(str(root / "m"), 4, "quadrants", channels=4, blocks=1, kernel=3, n_modes=20, calib=str(root / "cal"),
                linear_base=2, residual=True, flux_channel=True)
    return root


def _copy(src, dst):
    os.makedirs(dst)
    for f in os.listdir(src):
        with open(os.path.join(src, f), "rb") as a, open(os.path.join(dst, f), "wb") as b:
            b.write(a.read())
    return dst


def test_round_trip(small, tmp_path):
    man, arrays = pf.load_exported(small / "m")
    out = pf.write_model(str(tmp_path / "w"), man, arrays)
    for f in os.listdir(small / "m"):
        assert (small / "m" / f).read_bytes() == open(os.path.join(out, f), "rb").read(), f
    assert pf.model_hash(out) == pf.model_hash(small / "m")
    m = pf.load_model(out)
    assert (m.layout, m.input, m.frame_channels, m.n_modes) == ("quadrants", (5, 20, 20), 4, 20)
    assert m.linear_base.cnn_output == "residual" and m.linear_base.gains.shape == (2, 20)
    assert m.flux_channel.k == np.float32(m.flux_channel.reference_total_adu / m.scale)
    assert [L.type for L in m.layers] == ["conv2d", "relu", "conv2d", "pupil_gather", "linear"]
    assert m.model_hash == pf.model_hash(out) and pf.referenced_npy(man)[0] == "reference_frame.npy"
    mtime = os.path.getmtime(os.path.join(out, "manifest.json"))
    pf.write_model(out, man, arrays)                             # unchanged: left alone
    assert os.path.getmtime(os.path.join(out, "manifest.json")) == mtime and not os.path.exists(out + ".tmp")


def test_calibration_readers(small):
    c = pf.load_calibration(str(small / "cal"), (40, 40))
    assert c.n_modes == 24 and c.reconstructor_frame.shape == (24, 1600)
    assert c.calib_hash == pf.calib_hash(str(small / "cal"))
    cal = pf.open_calibration(small / "cal")
    assert cal.metadata_sha256 == pf.sha256_file(small / "cal" / "metadata.json")
    assert cal.params == cal.metadata["params"] and cal.metadata_sha256 in cal.identities
    assert pf.params({"fvalue": 2.0}) == {}                      # the documented layout only


def test_quadrant_layout_numpy_and_torch():
    x = np.arange(2 * 6 * 4, dtype=np.float32).reshape(2, 6, 4)
    q = quadrant.to_layout(x, "quadrants")
    assert q.shape == (2, 4, 3, 2) and np.array_equal(q[1, 2], x[1, 3:, :2]) and np.array_equal(q[0, 1], x[0, :3, 2:])
    torch = pytest.importorskip("torch")
    assert np.array_equal(quadrant.to_layout(torch.from_numpy(x), "quadrants").numpy(), q)
    valid = np.array([[0], [5], [20], [23]])                     # one pixel per quadrant of the 6 x 4 frame
    assert quadrant.pupil_indices(valid, (6, 4), "quadrants").tolist() == [0, 3, 4, 5]
    with pytest.raises(ValueError, match="even frame sides"):
        quadrant.to_layout(x[:, :5], "quadrants")


def _bad_model(small, tmp_path, change):
    d = _copy(small / "m", tmp_path / "bad")
    change(d)
    with pytest.raises(pf.FormatError) as e:
        pf.load_model(d)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def _edit(fn):
    def change(d):
        p = os.path.join(d, "manifest.json")
        m = json.load(open(p))
        fn(m)
        json.dump(m, open(p, "w"))
    return change


@pytest.mark.parametrize("change, phrase, file", [
    (lambda d: os.remove(os.path.join(d, "manifest.json")), "does not exist", "manifest.json"),
    (lambda d: open(os.path.join(d, "manifest.json"), "w").write("{"), "not valid JSON", "manifest.json"),
    (lambda d: os.remove(os.path.join(d, "conv1.weight.npy")), "does not exist", "conv1.weight.npy"),
    (lambda d: np.save(os.path.join(d, "conv1.bias.npy"), np.zeros(4, np.float64)), "is float64, expected float32",
     "conv1.bias.npy"),
    (lambda d: np.save(os.path.join(d, "conv1.bias.npy"), np.zeros(5, np.float32)), "has shape (5,)", "conv1.bias.npy"),
    (lambda d: np.save(os.path.join(d, "fc.weight.npy"), np.full((20, 3), np.nan, np.float32)), "has shape",
     "fc.weight.npy"),
    (lambda d: np.save(os.path.join(d, "mask_indices.npy"), np.array([0, 10 ** 6], np.int32)), "indices must lie in",
     "manifest.json"),
    (lambda d: open(os.path.join(d, "reference_frame.npy"), "wb").write(b"junk"), "cannot read", "reference_frame.npy"),
    (_edit(lambda m: m["layers"].__setitem__(1, {"type": "gelu", "name": "g"})), "unsupported layer type 'gelu'",
     "manifest.json"),
    (_edit(lambda m: m.update(format="onnx")), "'format' must be", "manifest.json"),
    (_edit(lambda m: m.update(version=2)), "unsupported version 2", "manifest.json"),
    (_edit(lambda m: m["layers"][0].update(weight="../x.npy")), "plain '<name>.npy'", "manifest.json"),
    (_edit(lambda m: m["linear_base"].update(rss_edges_nm=[5.0, 3.0])), "strictly ascending", "manifest.json"),
    (_edit(lambda m: m.update(cnn_output="delta")), "cnn_output must be", "manifest.json"),
    (_edit(lambda m: m["input"]["flux_channel"].update(max=-1)), "flux_channel.max", "manifest.json"),
])
def test_bad_model(small, tmp_path, change, phrase, file):
    msg = _bad_model(small, tmp_path, change)
    assert phrase in msg and file in msg, msg


def test_model_hash_names_a_missing_tensor(small, tmp_path):
    d = _copy(small / "m", tmp_path / "h")
    os.remove(os.path.join(d, "linear_gains.npy"))
    with pytest.raises(pf.FormatError, match="manifest.json: 'linear_gains.npy' is not"):
        pf.model_hash(d)


def test_hash_changes_with_any_byte(small, tmp_path):
    d = _copy(small / "m", tmp_path / "x")
    h = pf.model_hash(d)
    g = np.load(os.path.join(d, "linear_gains.npy"))
    g[0, 0] += 1
    np.save(os.path.join(d, "linear_gains.npy"), g)
    assert pf.model_hash(d) != h


@pytest.mark.parametrize("change, phrase, file", [
    (lambda d: os.remove(os.path.join(d, "reconstructor_frame.npy")), "reconstructor_frame.npy is missing", None),
    (lambda d: np.save(os.path.join(d, "valid_pixels.npy"), np.zeros((4, 3), np.int64)), "is int64, expected int32",
     "valid_pixels.npy"),
    (lambda d: np.save(os.path.join(d, "reference_slopes.npy"), np.zeros(3, np.float32)), "has shape (3,)",
     "reference_slopes.npy"),
])
def test_bad_calibration(small, tmp_path, change, phrase, file):
    d = _copy(small / "cal", tmp_path / "cal")
    change(d)
    with pytest.raises(pf.FormatError) as e:
        pf.load_calibration(d)
    assert phrase in str(e.value) and "\n" not in str(e.value) and (file or str(d)) in str(e.value)


def test_bad_metadata(small, tmp_path):
    d = _copy(small / "cal", tmp_path / "cal")
    open(os.path.join(d, "metadata.json"), "w").write("[1,")
    with pytest.raises(pf.FormatError, match="metadata.json: not valid JSON"):
        pf.open_calibration(d)
    os.remove(os.path.join(d, "metadata.json"))
    with pytest.raises(FileNotFoundError, match="not a calibration directory"):
        pf.open_calibration(d)


def test_dataset_checks(tmp_path):
    from pwfs_trainer import synth
    cal = synth.write_calibration(str(tmp_path / "cal"), n_modes=6, seed=0)
    ds = synth.write_dataset(str(tmp_path / "ds"), cal, 8, seed=1)
    c = pf.open_calibration(cal)
    d = pf.open_dataset(ds, c)
    assert len(d) == 8 and d.frames_kind == "noisy" and d.params == d.metadata["params"]
    np.save(os.path.join(ds, "rss_nm.npy"), np.zeros(3, np.float32))
    with pytest.raises(pf.FormatError, match="rss_nm.npy has 3 rows, frames have 8"):
        pf.open_dataset(ds, c)
    os.remove(os.path.join(ds, "coeffs.npy"))
    with pytest.raises(pf.MissingFile, match="missing coeffs.npy"):
        pf.open_dataset(ds)


def test_no_torch_or_jinja2():
    import subprocess
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None; sys.modules['jinja2'] = None; "
                        "import pwfs_formats"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
