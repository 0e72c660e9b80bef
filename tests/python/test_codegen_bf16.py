"""--conv-precision bf16 (docs/arithmetic.md section 4b): the golden model's bf16 step S and bf16
rounding against cases measured on AMD Zen 5 (VDPBF16PS, VCVTNEPS2BF16), its bf16 conv chain against
a slow scalar reference written here from the definition (Python fractions), the generator's bf16
tables (rounding, layouts, padding, bias flush) against the golden model's own rounding, fp32
generation unchanged, and the refusals."""
import json
import math
import os
import shutil
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from pwfs_codegen import layout as L
from pwfs_codegen.generate import generate, make_build_hash, options_line
from pwfs_codegen.golden import Golden, bf16_step, conv2d_chain_bf16, round_bf16, round_bf16_weights
from pwfs_codegen.manifest import InputError
from pwfs_codegen.random_model import write_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def f32(v):
    return np.float32(v)


def bits(v):
    return int(np.asarray(v, np.float32).reshape(()).view(np.uint32))


def from_bits(u):
    return np.array([u], np.uint32).view(np.float32)[0]


E = 2.0 ** -63
# (acc, (w_lo, x_lo), (w_hi, x_hi), result bits): one VDPBF16PS lane, acc + hi product, then + lo
# product, each step rounded by S; measured on AMD EPYC Zen 5. A missing product is +0 * +0.
Z = (0.0, 0.0)
STEP_CASES = [
    (1.0, (2.0 ** -24, 1.0), (2.0 ** -24, 1.0), 0x3F800000),
    (1.0, (1.5 * 2.0 ** -24, 1.0), (2.0 ** -24, 1.0), 0x3F800001),      # hi first: its tie goes to 1
    (1.0, (2.0 ** -24, 1.0), (1.5 * 2.0 ** -24, 1.0), 0x3F800002),
    (1.0, (2.0 ** 30, 1.0), (-(2.0 ** 30), 1.0), 0x00000000),
    (2.0 ** -30, (2.0 ** 30, 1.0), (-(2.0 ** 30), 1.0), 0x00000000),
    (0.0, (E, E), Z, 0x00800000),
    (0.0, (E, E), (-1.5 * E, E), 0x80000000),
    (-0.0, (0.0, 1.0), (0.0, 1.0), 0x00000000),
    (-0.0, (-0.0, 1.0), (-0.0, 1.0), 0x80000000),
    (0.0, (-0.0, 1.0), (-0.0, 1.0), 0x00000000),
    (0.0, (2.0 ** -64, E), (2.0 ** -64, E), 0x00000000),              # each step's 2^-127 is flushed
    (2.0 ** -126, (2.0 ** -64, E), Z, 0x00C00000),                    # a subnormal product is exact
    (float(from_bits(0x00800001)), Z, (1.5 * 2.0 ** -75, -(2.0 ** -74)), 0x00000000),  # fmaf: 2^-126
    (float(from_bits(0x00800001)), Z, (1.25 * 2.0 ** -75, -(2.0 ** -74)), 0x00800000),
    (float(from_bits(0x00800001)), Z, (1.75 * 2.0 ** -75, -(2.0 ** -74)), 0x00000000),
    (float(from_bits(0x7F7FFFFF)), Z, (2.0 ** 103, 1.0), 0x7F800000),
    (-1.0, Z, (2.0 ** -25, 1.0), 0xBF800000),
    (1.0 + 2.0 ** -23, Z, (2.0 ** -24, 1.0), 0x3F800002),
    (0.0, (2.0 ** 127, 2.0), Z, 0x7F800000),
    (0.0, (2.0 ** 127, 2.0), (-(2.0 ** 127), 2.0), 0xFF800000),       # hi first overflows to -inf
]


@pytest.mark.parametrize("acc, lo, hi, want", STEP_CASES)
def test_bf16_step_reproduces_vdpbf16ps(acc, lo, hi, want):
    for v in (*lo, *hi):                     # the operands are bf16 values
        assert round_bf16(f32(v)) == f32(v) or v == 0
    a = bf16_step(f32(acc), f32(hi[0]), f32(hi[1]))
    a = bf16_step(a, f32(lo[0]), f32(lo[1]))
    assert bits(a) == want, f"{bits(a):#010x} != {want:#010x}"
    assert bits(scalar_step(scalar_step(f32(acc), hi[0], hi[1]), lo[0], lo[1])) == want


# fp32 bits -> bf16 bits, measured with VCVTNEPS2BF16 (Zen 5)
CONVERT_CASES = [
    (bits(1 + 2.0 ** -8), 0x3F80), (bits(1 + 1.5 * 2.0 ** -8), 0x3F81), (bits(1 + 2.0 ** -9 + 2.0 ** -20), 0x3F80),
    (bits(2.0 ** -130), 0x0000), (bits(-(2.0 ** -130)), 0x8000), (0x007FFFFF, 0x0000), (0x00808000, 0x0080),
    (0x00818000, 0x0082), (0x7F7FFFFF, 0x7F80), (0x80000000, 0x8000), (0xFFC12345, 0xFFC1), (0x7F800001, 0x7FC0),
]


@pytest.mark.parametrize("u, want", CONVERT_CASES)
def test_bf16_conversion_reproduces_vcvtneps2bf16(u, want):
    v = np.array([u], np.uint32).view(np.float32)
    assert int(L.f32_to_bf16_bits(v)[0]) == want                       # the generator's (integer) rule
    g = round_bf16(v)[0]                                               # the golden model's own
    if np.isnan(v[0]):
        assert np.isnan(g)                   # payloads are not modelled (never reach an OK output)
    else:
        assert bits(g) == want << 16


# ---- a slow scalar reference of the bf16 chain, from the definition, in exact rationals ------------
def rn24_unbounded(q):
    """q (Fraction, != 0) rounded to nearest even at 24 significant bits, any exponent."""
    s = -1 if q < 0 else 1
    a = abs(q)
    e = a.numerator.bit_length() - a.denominator.bit_length()
    if a < Fraction(2) ** e:
        e -= 1                               # 2^e <= a < 2^(e+1)
    unit = Fraction(2) ** (e - 23)
    m, rem = divmod(a, unit)
    if rem > unit / 2 or (rem == unit / 2 and m % 2 == 1):
        m += 1
    return s * m * unit


def scalar_step(acc, w, x):
    """S(acc + w x) on Python numbers: exact, one rounding, then the flush; IEEE signs of zeros."""
    acc, w, x = float(acc), float(w), float(x)
    if math.isinf(acc):
        return f32(acc)
    p = Fraction(w) * Fraction(x)
    q = Fraction(acc) + p
    if q == 0:
        pz = math.copysign(0.0, w) * math.copysign(1.0, x)      # the product's signed zero
        neg = math.copysign(1.0, acc) < 0 and math.copysign(1.0, pz) < 0 if p == 0 else False
        return f32(-0.0 if neg else 0.0)
    r = rn24_unbounded(q)
    if abs(r) < Fraction(2) ** -126:
        return f32(-0.0 if r < 0 else 0.0)
    if abs(r) >= Fraction(2) ** 128:
        return f32(math.copysign(math.inf, r))
    return f32(float(r))


def scalar_conv_bf16(x, w, bias, pad):
    n, cin, h, wd = x.shape
    cout, _, k, _ = w.shape
    ce = cin + cin % 2
    out = np.zeros((n, cout, h, wd), np.float32)
    for b in range(n):
        for co in range(cout):
            for y in range(h):
                for xx in range(wd):
                    acc = f32(0.0)
                    if bias is not None:
                        acc = bias[co] if abs(float(bias[co])) >= 2.0 ** -126 or bias[co] == 0 else f32(0.0)
                    for j in range(ce // 2):
                        for ky in range(k):
                            for kx in range(k):
                                for ci in (2 * j + 1, 2 * j):
                                    yy, xs = y + ky - pad, xx + kx - pad
                                    inside = ci < cin and 0 <= yy < h and 0 <= xs < wd
                                    v = x[b, ci, yy, xs] if inside else 0.0
                                    wt = w[co, ci, ky, kx] if ci < cin else 0.0
                                    acc = scalar_step(acc, wt, v)
                    out[b, co, y, xx] = acc
    return out


@pytest.mark.parametrize("cin, k, seed", [(3, 3, 1), (4, 1, 2), (5, 3, 3)])
def test_golden_bf16_chain_matches_the_scalar_reference(cin, k, seed):
    rng = np.random.default_rng(seed)
    cout, h, w = 3, 4, 5
    x = round_bf16(rng.standard_normal((2, cin, h, w)).astype(np.float32))
    x[0, 0, 0, 0] = -0.0
    x[1, 0, 1, 1] = f32(2.0 ** -63)                                   # products near the flush
    wt = round_bf16_weights(rng.standard_normal((cout, cin, k, k)).astype(np.float32))
    wt[0, 0, 0, 0] = f32(2.0 ** -64)
    bias = rng.standard_normal(cout).astype(np.float32)
    bias[1] = from_bits(0x80000005)                                    # a subnormal bias: +0
    got = conv2d_chain_bf16(x, wt, bias, (k - 1) // 2)
    want = scalar_conv_bf16(x, wt, bias, (k - 1) // 2)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    got0 = conv2d_chain_bf16(x, wt, None, (k - 1) // 2)
    assert np.array_equal(got0.view(np.uint32), scalar_conv_bf16(x, wt, None, (k - 1) // 2).view(np.uint32))


def edge_values():
    """float32 values around bf16's rounding edges: ties either way, subnormals, the overflow edge."""
    u = [0x3F808000, 0x3F818000, 0x3F808001, 0x3F807FFF, 0xBF808000, 0x00000001, 0x807FFFFF, 0x00800000,
         0x00808000, 0x00818000, 0x7F7F7FFF, 0x7F7F8000 - 1, 0xFF7F7FFF, 0x80000000, 0x00000000, 0x3DCCCCCD]
    return np.array(u, np.uint32).view(np.float32)


def test_generator_bf16_weights_agree_with_the_golden_rounding():
    rng = np.random.default_rng(5)
    w = np.concatenate([rng.standard_normal(4000).astype(np.float32) * np.float32(10.0) ** rng.integers(-40, 38, 4000),
                        rng.standard_normal(2000).astype(np.float32), edge_values()]).astype(np.float32)
    w = w[np.isfinite(w)]
    gen = L.bf16_bits_to_f32(L.f32_to_bf16_bits(w))
    gold = round_bf16_weights(w)
    assert np.array_equal(gen.view(np.uint32), gold.view(np.uint32))
    for over in (np.float32(2.0 ** 128 - 2.0 ** 119), np.float32(-(2.0 ** 128 - 2.0 ** 119))):
        with pytest.raises(ValueError, match="rounds to infinity"):
            L.conv_bf16_weights(np.full((1, 1, 1, 1), over, np.float32), None)
        with pytest.raises(ValueError, match="rounds to infinity"):
            round_bf16_weights(np.array([over]))
    ok = np.float32(from_bits(0x7F7F7FFF))                             # just below: rounds down
    assert L.conv_bf16_weights(np.full((1, 1, 1, 1), ok, np.float32), None)["w_oihw"][0, 0, 0, 0] == \
        from_bits(0x7F7F0000)


@pytest.mark.parametrize("cout, cin", [(13, 13), (4, 4), (1, 5), (3, 1)])
def test_generator_bf16_tables_layout(cout, cin):
    rng = np.random.default_rng(cout * 100 + cin)
    k = 3
    w = rng.standard_normal((cout, cin, k, k)).astype(np.float32)
    w.reshape(-1)[:3] = [from_bits(0x00000003), from_bits(0x80400000), -0.0]     # subnormals, -0
    bias = rng.standard_normal(cout).astype(np.float32)
    bias[0] = from_bits(0x80000001)
    if cout > 1:
        bias[1] = -0.0
    t = L.conv_bf16_weights(w, bias)
    ce = cin + cin % 2
    assert t["cin_even"] == ce and t["w_oihw"].shape == (cout, ce, k, k) and t["w_oihw"].dtype == np.float32
    assert np.array_equal(t["w_oihw"][:, :cin].view(np.uint32), round_bf16_weights(w).view(np.uint32))
    assert np.all(t["w_oihw"][:, cin:].view(np.uint32) == 0)                       # padding channel +0
    assert bits(t["w_oihw"][0, 0, 0, 0]) == 0 and bits(t["w_oihw"][0, 0, 0, 1]) == 0x80000000   # flushed
    assert np.array_equal(t["w_blocked"], L.conv_blocked(t["w_oihw"]))
    # decode w_bf16x2: per channel group [cin'/2][k][k][group], low = channel 2j, high = 2j + 1
    words, c0, pos = t["w_bf16x2"], 0, 0
    assert words.dtype == np.uint32 and words.size == cout * ce * k * k // 2
    for g in L.channel_groups(cout):
        blk = words[pos:pos + ce // 2 * k * k * g].reshape(ce // 2, k, k, g)
        lo = L.bf16_bits_to_f32((blk & 0xFFFF).astype(np.uint16))
        hi = L.bf16_bits_to_f32((blk >> 16).astype(np.uint16))
        ref = t["w_oihw"][c0:c0 + g].transpose(1, 2, 3, 0)                           # [cin'][k][k][g]
        assert np.array_equal(lo.view(np.uint32), ref[0::2].view(np.uint32))
        assert np.array_equal(hi.view(np.uint32), ref[1::2].view(np.uint32))
        pos += blk.size
        c0 += g
    assert pos == words.size
    assert bits(t["bias"][0]) == 0                                                   # subnormal -> +0
    if cout > 1:
        assert bits(t["bias"][1]) == 0x80000000                                      # -0 stays
    assert np.array_equal(t["bias"][2:], bias[2:])
    assert L.conv_bf16_weights(w, None)["bias"] is None


# ---- the generator on whole models ---------------------------------------------------------------
@pytest.fixture(scope="module")
def quad(tmp_path_factory):
    d = tmp_path_factory.mktemp("bf16")
    write_model(str(d / "m"), 6, layout="quadrants", channels=5, blocks=2, kernel=3, n_modes=8,
                det_px=32, pupil_px=12, offset_px=8, proj_relu=True, flux_channel=True)
    return d


def _c_text(out, prefix="pwfsnet"):
    return open(os.path.join(out, prefix + ".c")).read()


def test_fp32_generation_is_unchanged_and_bf16_is_marked(quad, tmp_path):
    a = generate(str(quad / "m"), None, str(tmp_path / "a"))
    b = generate(str(quad / "m"), None, str(tmp_path / "b"), conv_precision="fp32")
    c = generate(str(quad / "m"), None, str(tmp_path / "c"), conv_precision="bf16")
    ta, tc = _c_text(tmp_path / "a"), _c_text(tmp_path / "c")
    assert ta == _c_text(tmp_path / "b") and a["build_hash"] == b["build_hash"]
    line = "prefix=pwfsnet storage=fp32 saturation_adu=65535"
    assert options_line("pwfsnet", "fp32", 65535) == options_line("pwfsnet", "fp32", 65535, "fp32") == line
    assert options_line("pwfsnet", "fp32", 65535, "bf16") == line + " conv=bf16"
    assert f'.options = "{line}"' in ta and "in_format" not in ta and "bf16x2" not in ta
    assert a["build_hash"] == make_build_hash(a["model_sha256"], None, line)
    assert c["build_hash"] == make_build_hash(c["model_sha256"], None, line + " conv=bf16") != a["build_hash"]
    assert f'.options = "{line} conv=bf16"' in tc
    # formats: conv1 F32 -> BF16X2, conv2 BF16X2 -> BF16X2, conv3 (proj) BF16X2 -> F32
    fm = [(ln.split(".in_format = ")[1].split(",")[0], ln.split(".out_format = ")[1].split(",")[0])
          for ln in tc.splitlines() if ".in_format = " in ln]
    assert fm == [("PWFSREC_T_F32", "PWFSREC_T_BF16X2"), ("PWFSREC_T_BF16X2", "PWFSREC_T_BF16X2"),
                  ("PWFSREC_T_BF16X2", "PWFSREC_T_F32")]
    assert tc.count(".w_bf16x2 = NULL") == 1 and "pwfsnet_conv2_w_bf16x2[" in tc and "pwfsnet_conv1_w_bf16x2" not in tc
    assert "static const uint32_t pwfsnet_conv3_w_bf16x2[" in tc     # cout 1, cin' 6: 3 x 9 words
    assert "pwfsnet_conv3_w_bf16x2[27] __attribute__((aligned(64)))" in tc


def test_bf16_generated_c_compiles(quad, tmp_path):
    generate(str(quad / "m"), None, str(tmp_path / "g"), prefix="gq", conv_precision="bf16")
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    r = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I", os.path.join(ROOT, "runtime_c", "include"),
                        "-I", str(tmp_path / "g"), "-c", str(tmp_path / "g" / "gq.c"), "-o", str(tmp_path / "gq.o")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _edit_manifest(src, dst, edit):
    shutil.copytree(src, dst)
    p = os.path.join(dst, "manifest.json")
    m = json.load(open(p))
    edit(m)
    json.dump(m, open(p, "w"))


def test_refusals(quad, tmp_path):
    # a standalone ReLU on a tensor that bf16 would store as channel pairs
    def double_relu(m):
        i = next(i for i, lay in enumerate(m["layers"]) if lay["type"] == "relu")
        m["layers"].insert(i + 1, {"name": "relu_again", "type": "relu"})
    _edit_manifest(quad / "m", tmp_path / "r", double_relu)
    generate(str(tmp_path / "r"), None, str(tmp_path / "ok"))                       # fp32: fine
    with pytest.raises(InputError, match="relu_again.*--conv-precision fp32"):
        generate(str(tmp_path / "r"), None, str(tmp_path / "no"), conv_precision="bf16")
    # a weight of a bf16 conv that rounds to infinity in bf16 (conv1's is fine: it stays fp32)
    m = json.load(open(quad / "m" / "manifest.json"))
    conv2 = [lay for lay in m["layers"] if lay["type"] == "conv2d"][1]
    shutil.copytree(quad / "m", tmp_path / "big")
    wp = tmp_path / "big" / conv2["weight"]
    w = np.load(wp)
    w[0, 1, 0, 0] = np.float32(3.4e38)
    np.save(wp, w)
    generate(str(tmp_path / "big"), None, str(tmp_path / "ok2"))
    with pytest.raises(InputError, match=r"conv2.*weight \[0, 1, 0, 0\].*rounds to infinity"):
        generate(str(tmp_path / "big"), None, str(tmp_path / "no2"), conv_precision="bf16")
    with pytest.raises(InputError, match="conv-precision"):
        generate(str(quad / "m"), None, str(tmp_path / "no3"), conv_precision="fp16")
    r = subprocess.run([sys.executable, "-m", "pwfs_codegen", "generate", "--model", str(tmp_path / "r"), "--out",
                        str(tmp_path / "no4"), "--conv-precision", "bf16"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "relu_again" in r.stderr


def test_golden_bf16_model_differs_from_fp32_a_little(quad):
    """The bf16 golden model on a whole quadrant model: conv1 keeps the fp32 chain (the same values),
    the output moves by bf16-sized amounts, and fp32 is what it was."""
    from pwfs_codegen.golden_vectors import synthetic_frames
    g32, g16 = Golden(str(quad / "m")), Golden(str(quad / "m"), conv_precision="bf16")
    i0 = np.load(quad / "m" / "reference_frame.npy")
    fr = synthetic_frames(i0, 3, 0, 65535)[:3]
    a1, _ = g32.cnn(fr, upto=2)
    b1, _ = g16.cnn(fr, upto=2)
    assert np.array_equal(a1, b1)
    y32, s32 = g32.cnn(fr)
    y16, s16 = g16.cnn(fr)
    assert list(s32) == list(s16) == ["OK"] * 3
    rel = np.abs(y16 - y32).max() / np.abs(y32).max()
    assert 0 < rel < 0.05
