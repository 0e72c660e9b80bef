"""The flux input plane (docs/model-format.md `input.flux_channel`, docs/arithmetic.md section 3 step 6):
the golden model's plane value against an independent float64 sqrt(F / total) and its cap, the
golden network input, one-line refusals of bad manifests, the generated constants, and the bench's
ONNX graph of a flux model against the golden hybrid. Bit-exactness of the C runtime against the
golden model is the golden sets' job (`quad` and `hyb` have a flux plane: runtime_c/runtime.mk)."""
import json
import math

import numpy as np
import pytest

from pwfs_codegen.golden import Golden, flux_plane_value
from pwfs_codegen.golden_vectors import float_frames, synthetic_frames
from pwfs_codegen.random_calib import write_calibration
from pwfs_codegen.random_model import write_model
from test_codegen import ROOT, SMALL, assert_refused, codegen

f32 = np.float32


@pytest.fixture(scope="module")
def flux(tmp_path_factory):
    d = tmp_path_factory.mktemp("flux")
    write_calibration(str(d / "cal"), 31, n_modes=14, **SMALL)
    write_model(str(d / "m"), 32, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(d / "cal"),
                linear_base=1, residual=True, flux_channel=True)    # one gain table: no frame near an edge
    write_model(str(d / "q"), 33, layout="quadrants", channels=3, blocks=1, kernel=3, n_modes=10,
                calib=str(d / "cal"), flux_channel=True, flux_max=2.5)
    i0 = np.load(d / "cal" / "reference_frame.npy")
    u16 = synthetic_frames(i0, 6, 0, 65535, np.load(d / "cal" / "valid_pixels.npy"))
    return {"dir": d, "u16": u16, "f32": float_frames(u16, 0)}


def _manifest(path):
    return json.loads((path / "manifest.json").read_text())


def test_random_model_writes_the_flux_channel(flux):
    m, q = _manifest(flux["dir"] / "m"), _manifest(flux["dir"] / "q")
    assert m["input"]["channels"] == 2 and q["input"]["channels"] == 5
    assert m["layers"][0]["in_channels"] == 2 and q["layers"][0]["in_channels"] == 5
    i0 = np.load(flux["dir"] / "cal" / "reference_frame.npy").astype(np.float64)
    fc = m["input"]["flux_channel"]
    assert fc["max"] == 4.0 and q["input"]["flux_channel"]["max"] == 2.5
    assert fc["reference_total_adu"] == pytest.approx(1.37e5 * i0.sum(), rel=1e-5)   # magnitude 8's total


@pytest.mark.parametrize("model", ["m", "q"])
@pytest.mark.parametrize("kind", ["u16", "f32"])
def test_plane_value_is_sqrt_of_the_flux_ratio_capped(flux, model, kind):
    """v against float64: sqrt(F / total) to the f32 roundings of the contract (F / 1000, the total,
    1000 / total, the product and the root: each 2^-24 relative at most, halved through the root
    for the four before it, so 3 * 2^-24 in all), exactly M where that exceeds M. The golden frames
    give values well below 1, near 1 (never exactly: a total is never exactly F) and at the cap."""
    g = Golden(str(flux["dir"] / model))
    fc = _manifest(flux["dir"] / model)["input"]["flux_channel"]
    frames = flux[kind]
    v, st = g.flux_values(frames)
    ok = st == "OK"
    assert v.dtype == f32 and ok.sum() >= 6
    flat = frames.reshape(len(frames), -1).astype(np.float64)
    total = flat.sum(axis=1) if kind == "u16" else np.array([math.fsum(r) for r in flat])
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.sqrt(fc["reference_total_adu"] / total)
    capped = ok & (exact > fc["max"] * (1 + 1e-6))
    free = ok & (exact < fc["max"] * (1 - 1e-6))
    assert capped.any() and free.sum() >= 3
    assert np.all(v[capped] == f32(fc["max"]))
    assert np.all(np.abs(v[free] - exact[free]) <= 3 * 2.0 ** -24 * exact[free])
    assert np.any(v[free] < 0.9) and np.any(np.abs(v[free] - 1) < 0.02) and not np.any(v[free] == 1)


def test_plane_value_edge_cases():
    # the root below the cap, the cap when the root is above it or infinite
    assert float(flux_plane_value(f32(0.5), f32(2), f32(3))) == 1.0
    assert float(flux_plane_value(f32(8), f32(2), f32(3))) == 3.0
    assert float(flux_plane_value(f32(np.inf), f32(2), f32(3))) == 3.0
    # one f32 multiply, then the correctly rounded f32 root (the f64 root of an f32 rounds to it
    # exactly: 53 >= 2 * 24 + 2); not the root of the unrounded product, which differs at times
    rng = np.random.default_rng(5)
    s = (f32(1000) / rng.uniform(1e3, 1e6, 20000).astype(f32)).astype(f32)
    k = f32(116.695)
    v = flux_plane_value(s, k, f32(1e9))
    want = np.array([f32(math.sqrt(float(f32(float(a) * float(k))))) for a in s], f32)
    unrounded = np.array([f32(math.sqrt(float(a) * float(k))) for a in s], f32)
    assert np.array_equal(v, want)
    assert np.sum(unrounded != want) > 10


def test_golden_input_tensor_has_the_plane_last(flux):
    """The network input (`cnn(frames, upto=0)`): the frame's planes as preprocess gives them, then the
    plane of v on every pixel."""
    for model, nplanes in (("m", 1), ("q", 4)):
        g = Golden(str(flux["dir"] / model))
        frames = flux["u16"]
        x, st = g.preprocess(frames, g.cnn_scale, g.ref_cnn)
        ok = st == "OK"
        x = x[ok]
        t, _ = g.cnn(frames, upto=0)
        v = g.flux_values(frames)[0][ok]
        n, h = int(ok.sum()), t.shape[2]
        assert t.shape == (n, nplanes + 1, h, h)
        assert np.array_equal(t[:, -1], np.broadcast_to(v[:, None, None], (n, h, h)))
        frame = t[:, :-1] if nplanes == 1 else t[:, :-1].reshape(n, 2, 2, h, h).transpose(0, 1, 3, 2, 4)
        assert np.array_equal(frame.reshape(n, -1), x)


def _broken(flux, tmp_path, edit):
    d = tmp_path / "bad"
    write_model(str(d), 32, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(flux["dir"] / "cal"),
                flux_channel=True)
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))
    return d


def _fc(**kw):
    return lambda m: m["input"]["flux_channel"].update(**kw)


@pytest.mark.parametrize("edit, phrase", [
    (lambda m: m["input"]["flux_channel"].pop("reference_total_adu"),
     "reference_total_adu must be a finite number > 0, not None"),
    (_fc(reference_total_adu=-5.0), "reference_total_adu must be a finite number > 0, not -5.0"),
    (_fc(reference_total_adu=0), "reference_total_adu must be a finite number > 0, not 0"),
    (_fc(reference_total_adu=float("nan")), "reference_total_adu must be a finite number > 0, not nan"),
    (_fc(reference_total_adu=True), "reference_total_adu must be a finite number > 0, not True"),
    (_fc(reference_total_adu=1e300), "reference_total_adu / preprocess.scale in float32 (inf)"),
    (lambda m: m["input"]["flux_channel"].pop("max"), "input.flux_channel.max must be a finite number > 0, not None"),
    (_fc(max=-1.0), "input.flux_channel.max must be a finite number > 0, not -1.0"),
    (_fc(max=float("inf")), "input.flux_channel.max must be a finite number > 0, not inf"),
    (_fc(max="4"), "input.flux_channel.max must be a finite number > 0, not '4'"),
    (_fc(max=1e-50), "max in float32 (0.0) is not finite and > 0"),
    (_fc(cap=3.0), "input.flux_channel: unknown key 'cap'"),
    (lambda m: m["input"].update(flux_channel=[1, 2]), "input.flux_channel must be an object"),
    (lambda m: m["input"].update(channels=1), "input is 1x40x40 but a full layout of the 40x40 reference frame plus "
                                             "the flux_channel plane is 2x40x40"),
    (lambda m: m["input"].pop("flux_channel"),
     "input is 2x40x40 but a full layout of the 40x40 reference frame is 1x40x40"),
])
def test_bad_flux_channel_gives_one_line_and_no_output(flux, tmp_path, edit, phrase):
    assert_refused(_broken(flux, tmp_path, edit), tmp_path, phrase)


def test_generated_constants(flux, tmp_path):
    """The header names the plane and its constants (exact literals of RN32(F / 1000) and RN32(M)), the
    PRE_CNN ops of the cnn and hybrid paths use them; a model without a flux channel says none."""
    r = codegen("generate", "--model", flux["dir"] / "m", "--calib", flux["dir"] / "cal", "--out", tmp_path / "g",
                "--prefix", "fx")
    assert r.returncode == 0, r.stderr
    h, c = (tmp_path / "g" / "fx.h").read_text(), (tmp_path / "g" / "fx.c").read_text()
    fc = _manifest(flux["dir"] / "m")["input"]["flux_channel"]
    k = float(f32(fc["reference_total_adu"] / 1000.0))
    defs = {ln.split()[1]: ln.split()[2] for ln in h.splitlines() if ln.startswith("#define FX_FLUX")}
    assert defs["FX_FLUX_PLANE"] == "1"
    assert float.fromhex(defs["FX_FLUX_K"].rstrip("f")) == k and defs["FX_FLUX_MAX"] == "0x1p+2f"
    assert c.count(".flux_plane = FX_FLUX_PLANE, .flux_k = FX_FLUX_K, .flux_max = FX_FLUX_MAX,") == 2  # cnn, hybrid
    d = tmp_path / "plain"
    write_model(str(d), 32, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(flux["dir"] / "cal"))
    r = codegen("generate", "--model", d, "--out", tmp_path / "g2", "--prefix", "fy")
    assert r.returncode == 0, r.stderr
    assert "#define FY_FLUX_PLANE 0 " in (tmp_path / "g2" / "fy.h").read_text()
    assert ".flux_plane = 0," in (tmp_path / "g2" / "fy.c").read_text()


def test_bench_onnx_graph_has_the_flux_plane(flux, tmp_path):
    """bench's ONNX Runtime peer graph of a flux hybrid model (raw frame to modes) gives the golden
    hybrid's modes to float32 rounding; without the plane it would not."""
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from pwfs_bench.models import preprocess, shipped_onnx

    model, cal = str(flux["dir"] / "m"), str(flux["dir"] / "cal")
    info = shipped_onnx(model, cal, str(tmp_path / "shipped.onnx"))
    assert info["path"] == "hybrid" and "flux plane" in info["onnx"]
    sess = ort.InferenceSession(str(tmp_path / "shipped.onnx"), providers=["CPUExecutionProvider"])
    g = Golden(model, cal)
    want, st = g.hybrid(flux["u16"])
    ok = np.flatnonzero(st == "OK")
    got = np.concatenate([sess.run(None, {"frame": flux["u16"][i]})[0] for i in ok])
    scale = np.abs(want[ok]).max()
    assert np.abs(got - want[ok]).max() <= 1e-4 * scale
    v = g.flux_values(flux["u16"])[0][ok]
    assert np.any(v == f32(4.0)) and np.any(v < 1)                  # the plane matters on these frames
    m = _manifest(flux["dir"] / "m")
    x = preprocess(model, m, flux["u16"][ok])                        # the torch / ORT peers' input
    assert x.shape[1] == 2 and np.allclose(x[:, 1, 0, 0], v, rtol=1e-6)
    assert np.all(x[:, 1] == x[:, 1, :1, :1])
