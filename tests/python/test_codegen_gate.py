"""The gated hybrid (`--gate-rss-nm`, docs/arithmetic.md section 6b): in the golden model the path is
the slopes reconstructor's bits below the lower threshold, the hybrid's from the upper one, and the
section's blend between; its constants are rounded once, as the generator writes them; with one
pair per flux bin each frame takes its bin's thresholds; the generator refuses bad gates in one
line, writes nothing, names the thresholds in the C it writes, and builds without a gate keep
their hashes. The C library's bits against these are the golden sets hyb, hflux and hyb_bf16
(runtime_c/runtime.mk), on every kernel variant and thread count."""
import json
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from pwfs_codegen.generate import make_build_hash, options_line
from pwfs_codegen.golden import Golden, gate_constants as golden_constants, linear_chain, rn32_exact
from pwfs_codegen.golden_vectors import float_frames, synthetic_frames
from pwfs_codegen.fma import fmaf
from pwfs_codegen.linear_base import gate_constants, parse_gate
from pwfs_codegen.random_calib import write_calibration
from pwfs_codegen.random_model import write_model

from test_codegen_gain import ROOT, SMALL

f32 = np.float32


@pytest.fixture(scope="module")
def hyb(tmp_path_factory):
    d = tmp_path_factory.mktemp("gate")
    write_calibration(str(d / "cal"), 31, n_modes=14, **SMALL)
    write_model(str(d / "m"), 32, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(d / "cal"),
                linear_base=3, residual=True, flux_bins=3)
    i0 = np.load(d / "cal" / "reference_frame.npy")
    g = Golden(str(d / "m"), str(d / "cal"))
    u16 = synthetic_frames(i0, 12, 0, 65535, g.calib["valid"])
    return d, u16


def _lin_rss(g, frames):
    s, inv_n, st = g.slopes_vector_scaled(frames)
    lin = linear_chain(g.calib["R_slopes"][: g.linear_base["n"]], s)
    return np.sqrt((lin.astype(np.float64) ** 2).sum(axis=1)), inv_n, st == "OK"


def test_ends_are_the_slopes_and_hybrid_bits_and_the_blend_is_the_formula(hyb):
    d, u16 = hyb
    g0 = Golden(str(d / "m"), str(d / "cal"))
    for frames in (u16, float_frames(u16, 0)):
        rss, _, ok = _lin_rss(g0, frames)
        lo, hi = np.percentile(rss[ok], [30, 70])        # frames on both ends and in between
        g = Golden(str(d / "m"), str(d / "cal"), gate_rss_nm=((lo, hi),))
        y, st, w = g.hybrid_gated_w(frames)
        sl, ss = g.slopes(frames)
        hy, sh = g.hybrid(frames)
        assert np.array_equal(st, sh)
        okg = st == "OK"
        n = y.shape[1]
        below, above = okg & (rss < lo * (1 - 1e-6)), okg & (rss > hi * (1 + 1e-6))
        mid = okg & ~below & ~above & (rss > lo * (1 + 1e-6)) & (rss < hi * (1 - 1e-6))
        assert below.sum() >= 2 and above.sum() >= 2 and mid.sum() >= 2
        # below lo: the slopes path's first n modes, bit for bit; from hi: the hybrid's
        assert np.all(w[below] == 0) and np.all(w[above] == 1)
        assert np.array_equal(y[below].view(np.uint32), sl[below, :n].view(np.uint32))
        assert np.array_equal(y[above].view(np.uint32), hy[above].view(np.uint32))
        # between: w = RN32(RN32(rss2 - lo2) * inv), out = fmaf(w, RN32(net - lin), lin)
        lo2, hi2, inv = golden_constants(lo, hi)
        lin = sl[mid, :n]
        rss2 = np.zeros(mid.sum(), f32)
        for i in range(n):
            rss2 = fmaf(lin[:, i], lin[:, i], rss2)
        want_w = ((rss2 - lo2).astype(f32) * inv).astype(f32)
        assert np.array_equal(w[mid], want_w) and np.all((want_w > 0) & (want_w < 1))
        want = fmaf(np.repeat(want_w[:, None], n, axis=1), (hy[mid] - lin).astype(f32), lin)
        assert np.array_equal(y[mid].view(np.uint32), want.view(np.uint32))
        # a blend: between the two ends, mode by mode (to rounding), and not either of them
        lo_b, hi_b = np.minimum(lin, hy[mid]), np.maximum(lin, hy[mid])
        tol = 1e-6 * np.abs(hi_b) + 1e-30
        assert np.all(y[mid] >= lo_b - tol) and np.all(y[mid] <= hi_b + tol)
        assert not np.array_equal(y[mid], lin) and not np.array_equal(y[mid], hy[mid])


def test_a_switch_has_no_blend(hyb):
    d, u16 = hyb
    g0 = Golden(str(d / "m"), str(d / "cal"))
    rss, _, ok = _lin_rss(g0, u16)
    t = float(np.median(rss[ok]))
    g = Golden(str(d / "m"), str(d / "cal"), gate_rss_nm=((t, t),))
    _, st, w = g.hybrid_gated_w(u16)
    w = w[st == "OK"]
    assert set(np.unique(w).tolist()) == {0.0, 1.0}


def test_constants_are_rounded_once_and_agree_with_the_generator():
    for lo, hi in ((2.0, 8.0), (35.0, 45.0), (0.1, 0.1), (1e-3, 3.0e4), (41.7, 41.700001)):
        a = gate_constants(lo, hi)
        b = golden_constants(lo, hi)
        assert [f32(x).view(np.uint32) for x in a] == [f32(x).view(np.uint32) for x in b]
        lo2, hi2, inv = b
        assert lo2 == rn32_exact(Fraction(lo) ** 2) and hi2 == rn32_exact(Fraction(hi) ** 2)
        if lo2 == hi2:
            assert inv == 0
        else:
            exact = 1 / (Fraction(float(hi2)) - Fraction(float(lo2)))
            assert inv == rn32_exact(exact)
            # the nearest float32: neither neighbour is closer
            for nb in (np.nextafter(inv, f32(0)), np.nextafter(inv, f32(np.inf))):
                assert abs(Fraction(float(inv)) - exact) <= abs(Fraction(float(nb)) - exact)


def test_one_pair_per_flux_bin_takes_each_frames_bin(hyb):
    """With three pairs, each frame's output is the one-pair gate of its flux bin's pair (the bin
    picked as GAIN picks it, from the slopes' inv_n)."""
    d, u16 = hyb
    g0 = Golden(str(d / "m"), str(d / "cal"))
    rss, inv_n, ok = _lin_rss(g0, u16)
    fe = g0.linear_base["flux_edges"]
    fb = (inv_n[:, None] >= fe[None, :]).sum(axis=1)
    assert set(fb[ok].tolist()) == {0, 1, 2}
    med = float(np.median(rss[ok]))
    top = float(rss[ok].max())
    pairs = ((med * 0.5, med * 0.5), (med * 0.8, med * 1.2), (top * 2, top * 4))
    y, st, w = Golden(str(d / "m"), str(d / "cal"), gate_rss_nm=pairs).hybrid_gated_w(u16)
    for b in range(3):
        y1, st1, w1 = Golden(str(d / "m"), str(d / "cal"), gate_rss_nm=(pairs[b],)).hybrid_gated_w(u16)
        sel = (st == "OK") & (fb == b)
        assert sel.any()
        assert np.array_equal(y[sel].view(np.uint32), y1[sel].view(np.uint32)) and np.array_equal(w[sel], w1[sel])
    # the third bin's thresholds are far above every estimate: its frames get the slopes bits
    assert np.all(w[(st == "OK") & (fb == 2)] == 0)


def _gen(d, out, *extra):
    return subprocess.run([sys.executable, "-m", "pwfs_codegen", "generate", "--model", str(d / "m"), "--calib",
                           str(d / "cal"), "--out", str(out), *extra], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("gate, phrase", [
    ("0", "0 < LO <= HI"), ("5,2", "0 < LO <= HI"), ("-1,3", "0 < LO <= HI"), ("a,b", "LO[,HI]"),
    ("1,2,3", "LO[,HI]"), ("inf", "0 < LO <= HI"), ("nan", "0 < LO <= HI"), ("", "LO[,HI]"),
    ("1:2", "2 pairs, but the linear base has 3 flux bin(s)"), ("1e30", "do not fit float32"),
])
def test_bad_gates_give_one_line_and_no_output(hyb, tmp_path, gate, phrase):
    d, _ = hyb
    out = tmp_path / "gen"
    r = _gen(d, out, f"--gate-rss-nm={gate}")
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("codegen: ") and phrase in lines[0], r.stderr
    assert not out.exists()


def test_a_model_without_a_hybrid_path_refuses_a_gate(hyb, tmp_path):
    d, _ = hyb
    write_model(str(tmp_path / "m"), 33, channels=2, blocks=1, kernel=3, n_modes=10, calib=str(d / "cal"),
                linear_base=2)                                  # a base, but no residual network
    (tmp_path / "cal").symlink_to(d / "cal")
    r = _gen(tmp_path, tmp_path / "gen", "--gate-rss-nm", "2,8")
    assert r.returncode == 2 and "needs a hybrid path" in r.stderr and not (tmp_path / "gen").exists()


def test_generated_c_names_the_gate_and_the_hash_covers_it(hyb, tmp_path):
    d, _ = hyb
    assert _gen(d, tmp_path / "a", "--gate-rss-nm", "2,8:3:4,9", "--prefix", "gq").returncode == 0
    assert _gen(d, tmp_path / "b", "--prefix", "gq").returncode == 0
    ca = (tmp_path / "a" / "gq.c").read_text()
    cb = (tmp_path / "b" / "gq.c").read_text()
    assert "PWFSREC_OP_GATE" in ca and "lo,hi (nm) per flux bin: 2,8:3,3:4,9" in ca
    assert ".hybrid_gated = { gq_hybrid_gated_ops" in ca and ".hybrid_gated = { NULL, 0, 0, 0 }" in cb
    assert "gate_rss_nm=2,8:3,3:4,9" in ca and "gate_rss_nm" not in cb
    # without a gate the options line, and so every existing build's hash, is what it was
    assert options_line("gq", "fp32", 65535) == "prefix=gq storage=fp32 saturation_adu=65535"
    h = lambda text: next(ln for ln in text.splitlines() if ".hash_hex" in ln)  # noqa: E731
    assert h(ca) != h(cb)
    assert parse_gate("2,8:3:4,9") == ((2.0, 8.0), (3.0, 3.0), (4.0, 9.0))
    assert make_build_hash("m", "c", options_line("gq", "fp32", 65535, gate=((2.0, 8.0),))) != \
        make_build_hash("m", "c", options_line("gq", "fp32", 65535))
