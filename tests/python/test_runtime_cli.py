"""The default build (`make`: build/bin/pwfs-reconstruct and the model linked into libpwfsrec) against
the independent NumPy golden model, bit for bit, on every path and thread count; the CNN against a
PyTorch float64 forward of the same manifest; --info against the generated header and the generator's
hashes; the CLI's bad-input handling. PWFS_BUILD names another build tree (default build/)."""
import json
import os
import re
import shlex
import subprocess

import numpy as np
import pytest
import torch

from pwfs_codegen.golden import Golden
from pwfs_codegen.golden_vectors import synthetic_frames
from pwfs_codegen.linear_base import parse_gate

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUILD = os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build"))
CLI = os.path.join(BUILD, "bin", "pwfs-reconstruct")


@pytest.fixture(scope="module")
def default_build(tmp_path_factory):
    args_file = os.path.join(BUILD, "generated", ".args")
    if not (os.path.isfile(CLI) and os.path.isfile(args_file)):
        pytest.fail("the default build is missing: run `make generate && make` first")
    a = shlex.split(open(args_file).read())
    opts = dict(zip(a[::2], a[1::2]))
    d = tmp_path_factory.mktemp("cli")
    gate = parse_gate(opts["--gate-rss-nm"]) if "--gate-rss-nm" in opts else None
    opts["gate"] = gate
    g = Golden(opts["--model"], opts["--calib"], opts["--storage"], int(opts["--saturation-adu"]),
               opts.get("--conv-precision", "fp32"), gate)
    i0 = np.load(os.path.join(opts["--calib"], "reference_frame.npy"))
    frames = synthetic_frames(i0, 3, 21, int(opts["--saturation-adu"]), g.calib["valid"])[:3]
    np.save(d / "frames.npy", frames)
    return {"dir": d, "golden": g, "frames": frames, "model": opts["--model"], "opts": opts}


def run_cli(*args):
    return subprocess.run([CLI, *map(str, args)], capture_output=True, text=True)


@pytest.mark.parametrize("path", ["cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"])
def test_cli_is_bit_exact_with_the_golden_model(default_build, path):
    d, g = default_build["dir"], default_build["golden"]
    if not g.has_path(path):             # a model without linear_base (or not residual): a clear refusal
        out = d / f"{path}_none.npy"
        r = run_cli("--frames", d / "frames.npy", "--out", out, "--path", path)
        assert r.returncode == 2 and not out.exists()
        assert r.stderr.strip().startswith(f"pwfs-reconstruct: --path {path}: this model was generated without "
                                           f"that path"), r.stderr
        return
    want, st = getattr(g, path)(default_build["frames"])
    assert all(s == "OK" for s in st)
    for threads in ("1", "2"):
        out = d / f"{path}_{threads}.npy"
        r = run_cli("--frames", d / "frames.npy", "--out", out, "--path", path, "--threads", threads)
        assert r.returncode == 0, r.stderr
        got = np.load(out)
        assert got.dtype == np.float32 and got.shape == want.shape
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32)), \
            f"{np.sum(got != want)} of {got.size} modes differ ({path}, {threads} threads)"


def torch_forward(model_dir, frames):
    """PyTorch float64 forward straight from the manifest (x = I/sum(I)*scale - scale*I0/sum(I0), and
    the flux plane when the model has one)."""
    m = json.load(open(os.path.join(model_dir, "manifest.json")))
    ld = lambda n: torch.from_numpy(np.load(os.path.join(model_dir, n)).astype(np.float64))  # noqa: E731
    i0 = ld(m["preprocess"]["reference_frame"])
    s = m["preprocess"]["scale"]
    f = torch.from_numpy(frames.astype(np.float64))
    x = f * (s / f.sum(dim=(1, 2), keepdim=True)) - s * i0 / i0.sum()
    n, hh, ww = x.shape
    if m["input"]["layout"] == "full":
        t = x[:, None]
    else:
        h, w = hh // 2, ww // 2
        t = x.reshape(n, 2, h, 2, w).permute(0, 1, 3, 2, 4).reshape(n, 4, h, w)
    fc = m["input"].get("flux_channel")
    if fc:                  # the flux plane, sqrt(F / total) capped (docs/model-format.md)
        v = torch.clamp(torch.sqrt(fc["reference_total_adu"] / f.sum(dim=(1, 2))), max=fc["max"])
        t = torch.cat([t, v[:, None, None, None].expand(n, 1, *t.shape[2:])], dim=1)
    for L in m["layers"]:
        if L["type"] == "conv2d":
            t = torch.nn.functional.conv2d(t, ld(L["weight"]), ld(L["bias"]) if L["bias"] else None,
                                           padding=L["padding"])
        elif L["type"] == "relu":
            t = torch.relu(t)
        elif L["type"] == "pupil_gather":
            t = t.reshape(n, -1)[:, torch.from_numpy(np.load(os.path.join(model_dir, L["indices"])).astype(np.int64))]
        elif L["type"] == "linear":
            t = torch.nn.functional.linear(t.reshape(n, -1), ld(L["weight"]), ld(L["bias"]) if L["bias"] else None)
    return t.numpy()


def test_cnn_agrees_with_pytorch_float64(default_build):
    d = default_build["dir"]
    r = run_cli("--frames", d / "frames.npy", "--out", d / "cnn_t.npy", "--path", "cnn", "--threads", "2")
    assert r.returncode == 0, r.stderr
    got = np.load(d / "cnn_t.npy").astype(np.float64)
    ref = torch_forward(default_build["model"], default_build["frames"])
    rel = np.abs(got - ref).max() / np.abs(ref).max()
    o = default_build["opts"]
    # fp32 arithmetic: float32 rounding; bf16 weights or convs (the library's default build): a few
    # units of bf16's 2^-8 (the bits themselves are the golden model's, test above)
    reduced = o["--storage"] != "fp32" or o.get("--conv-precision", "fp32") != "fp32"
    assert rel < (2e-2 if reduced else 1e-5), rel
    assert rel > 0              # float32 vs float64: exactly equal would mean the test compares nothing


def test_cli_bad_input(default_build, tmp_path):
    frames = default_build["frames"].copy()
    frames[1, 5, 5] = 65535                       # saturated
    frames[2] = 0                                 # no flux
    np.save(tmp_path / "bad.npy", frames)
    out = tmp_path / "m.npy"
    r = run_cli("--frames", tmp_path / "bad.npy", "--out", out)
    assert r.returncode == 2 and not out.exists()
    assert r.stderr.strip() == f"pwfs-reconstruct: {tmp_path / 'bad.npy'}: frame 1: frame has a saturated pixel"
    r = run_cli("--frames", tmp_path / "bad.npy", "--out", out, "--status-out", tmp_path / "st.npy")
    assert r.returncode == 0, r.stderr
    st, y = np.load(tmp_path / "st.npy"), np.load(out)
    assert st.tolist() == [0, 10, 11]
    assert np.all(np.isfinite(y[0])) and np.all(np.isnan(y[1:]))
    np.save(tmp_path / "wrong.npy", np.zeros((2, 10, 10), np.uint16))
    r = run_cli("--frames", tmp_path / "wrong.npy", "--out", out)
    h, w = default_build["frames"].shape[1:]
    assert r.returncode == 2 and f"expected uint16 or float32 [N, {h}, {w}]" in r.stderr
    r = run_cli("--frames", tmp_path / "bad.npy", "--out", out, "--threads", "3")
    assert r.returncode == 2 and "--threads must be 1 or 2" in r.stderr
    r = run_cli("--frames", tmp_path / "bad.npy", "--out", out, "--path", "nope")
    assert r.returncode == 2 and "--path must be cnn, slopes, frame, slopes_gc, hybrid or hybrid_gated" in r.stderr


def test_cli_unknown_option_and_missing_value():
    for args in (["--bogus"], ["--frames", "f.npy", "--bogus", "x"]):
        r = run_cli(*args)
        assert r.returncode == 2
        assert r.stderr.splitlines()[0] == "pwfs-reconstruct: unknown option --bogus", r.stderr
    r = run_cli("--frames")
    assert r.returncode == 2 and r.stderr.splitlines()[0] == "pwfs-reconstruct: missing value after --frames"


def test_info_is_the_identity_of_the_generated_build(default_build):
    """--info: one JSON object with the hashes the generated header states (and the generator computes
    from the build's model, calibration and options), the paths with their modes, the ABI, the kernels."""
    from pwfs_codegen.generate import make_build_hash, options_line
    from pwfs_codegen.manifest import calib_hash, model_hash
    o = default_build["opts"]
    r = run_cli("--info")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    info = json.loads(r.stdout)
    header = open(os.path.join(BUILD, "generated", o["--prefix"] + ".h")).read()
    stated = lambda pat: re.search(pat, header).group(1)  # noqa: E731
    assert info["model_sha256"] == stated(r"\* model: .*, sha256 ([0-9a-f]{64})") == model_hash(o["--model"])
    assert info["calib_sha256"] == stated(r"\* calibration: sha256 ([0-9a-f]{64})") == calib_hash(o["--calib"])
    assert info["build_hash"] == stated(r"\* build hash: ([0-9a-f]{64})")
    assert info["options"] == stated(r"\* options: (.*)") == options_line(o["--prefix"], o["--storage"],
                                                                           o["--saturation-adu"],
                                                                           o.get("--conv-precision", "fp32"),
                                                                           o["gate"])
    assert info["build_hash"] == make_build_hash(info["model_sha256"], info["calib_sha256"], info["options"])
    assert info["model_name"] == json.load(open(os.path.join(o["--model"], "manifest.json")))["name"]
    defines = {k.lower(): int(v) for k, v in re.findall(r"#define \w+_N_MODES_(\w+) (\d+)", header)}
    assert info["paths"] == {k: n for k, n in defines.items() if n} and "cnn" in info["paths"]
    abi = re.search(r"#define PWFSREC_MODEL_ABI (\d+)u", open(os.path.join(ROOT, "runtime_c", "include",
                                                                           "pwfsrec_model.h")).read()).group(1)
    assert info["abi"] == int(abi)
    assert info["kernels"]["cpu"][0] == "ref" and info["kernels"]["selected"] in info["kernels"]["cpu"]
    forced = json.loads(run_cli("--info", "--kernels", "ref").stdout)
    assert forced["kernels"]["selected"] == "ref" and forced["build_hash"] == info["build_hash"]
    r = run_cli("--info", "--frames", default_build["dir"] / "frames.npy")
    assert r.returncode == 2 and r.stdout == "" and "--info reads no frames" in r.stderr
