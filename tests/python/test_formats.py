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


@pytest.fixture(scope="module")
def shaped(small, tmp_path_factory):
    """Two models with the gain schedule's shape axis on the small calibration: "f" with 2 flux
    bins x 2 shape bins x 2 RSS bins, "s" with 3 shape bins x 2 RSS bins and no flux axis."""
    root = tmp_path_factory.mktemp("shaped")
    kw = dict(channels=2, blocks=1, kernel=3, n_modes=20, calib=str(small / "cal"), linear_base=2, residual=True,
              shape_from=12, edge_frames=24)
    write_model(str(root / "f"), 5, flux_bins=2, shape_bins=2, **kw)
    write_model(str(root / "s"), 6, shape_bins=3, **kw)
    return root


def test_shape_axis_reads_and_old_models_keep_the_defaults(small, shaped):
    lb = pf.load_model(small / "m").linear_base
    assert (lb.n_shape_bins, lb.shape_from, lb.shape_edges, lb.shape_edge2) == (1, 0, None, None)
    f = pf.load_model(shaped / "f").linear_base
    assert (f.n_flux_bins, f.n_shape_bins, f.n_bins, f.shape_from) == (2, 2, 2, 12)
    assert f.gains.shape == (2, 2, 2, 20) and f.edge2.shape == (2, 2, 1) and f.shape_edge2.shape == (2, 1)
    assert f.shape_edge2.dtype == np.float32 and f.shape_edge2[1, 0] == lb_sq(f.shape_edges[1][0])
    s = pf.load_model(shaped / "s").linear_base
    assert (s.n_flux_bins, s.n_shape_bins, s.flux_edges) == (1, 3, None)
    assert s.gains.shape == (3, 2, 20) and s.edge2.shape == (3, 1) and s.shape_edge2.shape == (2,)


def lb_sq(q):
    from pwfs_formats.linear_base import edge2_f32
    return edge2_f32([q])[0]


def _lb(fn):
    return _edit(lambda m: fn(m["linear_base"]))


SH = "manifest.json: linear_base"


@pytest.mark.parametrize("which, change, phrase", [
    ("f", _lb(lambda b: b.pop("shape_from_mode")), f"{SH}: shape_from_mode and shape_edges go together, but shape_from_mode is missing"),
    ("s", _lb(lambda b: b.pop("shape_edges")), "go together, but shape_edges is missing"),
    ("f", _lb(lambda b: b.update(shape_from_mode=0)), f"{SH}.shape_from_mode must be an integer in 1 .. n_modes - 1 = 19, not 0"),
    ("f", _lb(lambda b: b.update(shape_from_mode=20)), "shape_from_mode must be an integer in 1 .. n_modes - 1 = 19, not 20"),
    ("f", _lb(lambda b: b.update(shape_from_mode=True)), "shape_from_mode must be an integer in 1 .. n_modes - 1"),
    ("f", _lb(lambda b: b.update(shape_from_mode=12.0)), "shape_from_mode must be an integer in 1 .. n_modes - 1"),
    ("f", _lb(lambda b: b.update(shape_edges=[0.5])), f"{SH}.shape_edges must be a list of 2 lists of shape edges"),
    ("f", _lb(lambda b: b.update(shape_edges=[[0.5]])), "shape_edges must be a list of 2 lists of shape edges"),
    ("f", _lb(lambda b: b["shape_edges"][1].append(0.99)), "every flux bin needs the same number of shape edges"),
    ("f", _lb(lambda b: b.update(shape_edges=[[], []])), f"{SH}.shape_edges[0] must be a non-empty list of numbers"),
    ("f", _lb(lambda b: b["shape_edges"][1].__setitem__(0, 1.0)), f"{SH}.shape_edges[1][0] is 1.0: shape edges must lie in (0, 1)"),
    ("f", _lb(lambda b: b["shape_edges"][0].__setitem__(0, 0)), "shape_edges[0][0] is 0: shape edges must lie in (0, 1)"),
    ("f", _lb(lambda b: b["shape_edges"][0].__setitem__(0, "0.5")), "shape_edges[0] must be a non-empty list of numbers"),
    ("s", _lb(lambda b: b["shape_edges"].reverse()), f"{SH}.shape_edges must be strictly ascending"),
    ("s", _lb(lambda b: b["shape_edges"].__setitem__(0, -0.5)), "shape_edges[0] is -0.5: shape edges must lie in (0, 1)"),
    ("s", _lb(lambda b: b["shape_edges"].__setitem__(0, 1e-30)), "shape_edges[0] = 1e-30: its square in float32 (0.0)"),
    ("s", _lb(lambda b: b.update(shape_edges=[0.5, 0.5 + 2.0 ** -40])), "shape_edges[1] = 0.5"),
    ("s", _lb(lambda b: b.update(shape_edges=[[0.3, 0.6]])), f"{SH}.shape_edges is a list of lists (one per flux bin) but there is no"),
    ("f", _lb(lambda b: b.update(rss_edges_nm=b["rss_edges_nm"][0])), f"{SH}.rss_edges_nm[0] must be a list of 2 lists of RSS edges (one per shape bin"),
    ("f", _lb(lambda b: b.update(rss_edges_nm=b["rss_edges_nm"][:1])), f"{SH}.rss_edges_nm must be a list of 2 lists (one per flux bin) of 2 lists"),
    ("f", _lb(lambda b: b["rss_edges_nm"][1][1].append(1e4)), f"{SH}.rss_edges_nm: every shape bin needs the same number of RSS edges"),
    ("f", _lb(lambda b: b["rss_edges_nm"][1][0].__setitem__(0, -1.0)), f"{SH}.rss_edges_nm[1][0][0] is -1.0"),
    ("s", _lb(lambda b: b.update(rss_edges_nm=[1.0])), f"{SH}.rss_edges_nm must be a list of 3 lists of RSS edges"),
    ("s", _lb(lambda b: b["rss_edges_nm"].pop()), "rss_edges_nm must be a list of 3 lists of RSS edges"),
    ("s", _lb(lambda b: b["rss_edges_nm"][2].__setitem__(0, 0)), f"{SH}.rss_edges_nm[2][0] is 0: edges must be finite and > 0"),
    ("s", lambda d: np.save(os.path.join(d, "linear_gains.npy"), np.ones((2, 20), np.float32)), "has shape (2, 20), expected (3, 2, 20)"),
    ("f", lambda d: np.save(os.path.join(d, "linear_gains.npy"), np.ones((2, 2, 20), np.float32)), "expected (2, 2, 2, 20)"),
])
def test_bad_shape_axis(shaped, tmp_path, which, change, phrase):
    d = _copy(shaped / which, tmp_path / "bad")
    change(d)
    with pytest.raises(pf.FormatError) as e:
        pf.load_model(d)
    msg = str(e.value)
    assert "\n" not in msg and phrase in msg, msg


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
