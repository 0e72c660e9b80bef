"""The gain-scheduled linear base (docs/model-format.md `linear_base`, `cnn_output`) and its two paths
(docs/arithmetic.md section 6): the golden model's GAIN bin selection on constructed cases, the exact
squares of the edges, the hybrid as slopes_gc + cnn, one-line errors for bad manifests, the model
hash over the gains, and the generated wrappers of a B = 1 (plain gain) model through the C library.

The C check links against `$PWFS_BUILD/lib/libpwfsrec_core.a` (default build/, made by `make`)."""
import json
import os
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from codegen.golden import Golden, edge_squares, gain_schedule, rn32_exact
from codegen.linear_base import edge2_f32
from codegen.manifest import model_hash
from codegen.random_calib import write_calibration
from codegen.random_model import write_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUILD = os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build"))
SMALL = dict(det_px=40, pupil_px=16, offset_px=10)
f32 = np.float32


def codegen(*args):
    return subprocess.run([sys.executable, "-m", "codegen", *map(str, args)], cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module")
def hyb(tmp_path_factory):
    d = tmp_path_factory.mktemp("gc")
    write_calibration(str(d / "cal"), 21, n_modes=14, **SMALL)
    write_model(str(d / "m"), 22, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(d / "cal"),
                linear_base=5, residual=True)
    return d


# -- GAIN in the golden model ------------------------------------------------------------------------
def test_bin_selection_at_an_edge_just_below_and_one_table():
    v = np.array([[3.0, 4.0], [3.0, 4.0], [1.0, 1.0]], f32)       # rss2 = 25, 25, 2 (exact)
    gains = np.array([[1, 1], [2, 2], [4, 4]], f32)
    edge2 = np.array([2.0, 25.0], f32)                             # rss2 == edge: the upper bin
    out, b = gain_schedule(v, edge2, gains)
    assert b.tolist() == [2, 2, 1]
    assert out.tolist() == [[12, 16], [12, 16], [2, 2]]
    below = np.array([np.nextafter(f32(2), f32(0)), np.nextafter(f32(25), f32(99))], f32)
    assert gain_schedule(v, below, gains)[1].tolist() == [1, 1, 1]   # 25 just below the edge above it
    just = np.array([2.0, np.nextafter(f32(25), f32(0))], f32)
    assert gain_schedule(v, just, gains)[1].tolist() == [2, 2, 1]
    # B = 1: no edges, one per-mode gain; out = RN32(g * v), one multiply
    g1 = np.array([[f32(1.1), f32(0.7)]], f32)
    out, b = gain_schedule(v, np.zeros(0, f32), g1)
    assert b.tolist() == [0, 0, 0]
    assert np.array_equal(out, (g1[0][None, :] * v).astype(f32))
    # the chain is sequential fmaf from +0 in increasing i: 2^24 then three 1s stays 2^24 (each
    # 2^24 + 1 ties to even), below the edge 2^24 + 2; the same squares in the other order reach
    # 3 + 2^24 -> 2^24 + 4, above it (and so would an exact or f64 sum, 2^24 + 3)
    e = np.array([f32(2 ** 24 + 2)], f32)
    w = np.array([[2 ** 12, 1, 1, 1], [1, 1, 1, 2 ** 12]], f32)
    assert gain_schedule(w, e, np.ones((2, 4), f32))[1].tolist() == [0, 1]


def test_edge_squares_are_rounded_once():
    # a frame's rss2 is reached exactly by the edge sqrt(rss2): RN32(e^2) == rss2
    r = np.random.default_rng(0).uniform(1, 1e6, 200).astype(f32)
    e = np.sqrt(r.astype(np.float64))
    assert np.array_equal(edge_squares(e), r) and np.array_equal(edge2_f32(e), r)
    # near-midpoint cases, where float32(e * e) in f64 rounds twice and ties the wrong way
    rng = np.random.default_rng(1)
    hard, naive_wrong = [], 0
    for _ in range(20000):
        f = f32(rng.uniform(1, 4))
        mid = (float(f) + float(np.nextafter(f, f32(8)))) / 2          # exact float32 midpoint, in f64
        for cand in (np.sqrt(mid), np.nextafter(np.sqrt(mid), 0), np.nextafter(np.sqrt(mid), 9)):
            if cand * cand == mid and Fraction(float(cand)) ** 2 != Fraction(mid):
                hard.append(float(cand))
    assert len(hard) > 20, len(hard)
    truth = np.array([rn32_exact(Fraction(x) ** 2) for x in hard], f32)
    naive = np.array([f32(x * x) for x in hard], f32)
    naive_wrong = int(np.sum(naive != truth))
    assert naive_wrong > len(hard) // 4            # the cases are hard: the naive route fails often
    assert np.array_equal(edge_squares(hard), truth)
    assert np.array_equal(edge2_f32(hard), truth)  # the generator's route (round to odd) agrees


def test_hybrid_is_slopes_gc_plus_cnn(hyb):
    g = Golden(str(hyb / "m"), str(hyb / "cal"))
    from codegen.golden_vectors import float_frames, synthetic_frames
    i0 = np.load(hyb / "cal" / "reference_frame.npy")
    u16 = synthetic_frames(i0, 6, 0, 65535, g.calib["valid"])   # the frames the edges were placed on
    for frames in (u16, float_frames(u16, 0)):
        h, sh = g.hybrid(frames)
        a, sa = g.slopes_gc(frames)
        c, sc = g.cnn(frames)
        ok = sh == "OK"
        assert ok.sum() >= 6
        assert np.array_equal(ok, (sa == "OK") & (sc == "OK"))
        want = (a[ok] + c[ok]).astype(f32)                   # one float32 add per mode
        assert want.dtype == f32 and np.array_equal(h[ok].view(np.uint32), want.view(np.uint32))
        assert not np.array_equal(h[ok], a[ok]) and not np.array_equal(h[ok], c[ok])
    # every bin is used by some frame, so the composition covers them all
    s, st = g.slopes_vector(u16)
    from codegen.golden import linear_chain
    lin = linear_chain(g.calib["R_slopes"][:10], s[st == "OK"])
    assert set(gain_schedule(lin, g.linear_base["edge2"], g.linear_base["gains"])[1].tolist()) == set(range(5))


# -- bad manifests --------------------------------------------------------------------------------
def _edit(hyb, tmp_path, edit):
    d = tmp_path / "bad"
    write_model(str(d), 22, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                linear_base=5, residual=True)
    m = json.loads((d / "manifest.json").read_text())
    edit(m, d)
    (d / "manifest.json").write_text(json.dumps(m))
    return d


def _gains(d, a):
    np.save(d / "linear_gains.npy", np.asarray(a))


@pytest.mark.parametrize("edit, phrase", [
    (lambda m, d: m["linear_base"]["rss_edges_nm"].reverse(), "rss_edges_nm must be strictly ascending"),
    (lambda m, d: m["linear_base"]["rss_edges_nm"].__setitem__(0, -1.0), "edges must be finite and > 0"),
    (lambda m, d: m["linear_base"].update(rss_edges_nm="12"), "must be a list of numbers"),
    (lambda m, d: _gains(d, np.ones((4, 10), f32)), "has shape (4, 10), expected (5, 10)"),
    (lambda m, d: _gains(d, np.full((5, 10), np.nan, f32)), "linear_gains.npy holds NaN or Inf"),
    (lambda m, d: _gains(d, np.ones((5, 10), np.float64)), "is float64, expected float32"),
    (lambda m, d: m["linear_base"].update(gains="nope.npy"), "does not exist"),
    (lambda m, d: m["linear_base"].update(reconstructor="frame"), "linear_base.reconstructor must be \"slopes\""),
    (lambda m, d: m.pop("linear_base"), "cnn_output \"residual\" needs a linear_base"),
    (lambda m, d: m.update(cnn_output="delta"), "cnn_output must be \"modes\" or \"residual\""),
    (lambda m, d: (m["linear_base"].update(n_modes=8), _gains(d, np.ones((5, 8), f32))),
     "linear_base.n_modes is 8 but the network predicts 10"),
    (lambda m, d: (m.pop("cnn_output"), m["linear_base"].update(n_modes=15), _gains(d, np.ones((5, 15), f32))),
     "linear_base.n_modes is 15 but the calibration"),
])
def test_bad_linear_base_gives_one_line_and_no_output(hyb, tmp_path, edit, phrase):
    d = _edit(hyb, tmp_path, edit)
    out = tmp_path / "gen"
    r = codegen("generate", "--model", d, "--calib", hyb / "cal", "--out", out)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("codegen: ") and phrase in lines[0], r.stderr
    assert not out.exists()


def test_old_manifests_stay_valid_and_the_paths_follow_the_keys(hyb, tmp_path):
    for extra, want in (({}, set()), ({"linear_base": 1}, {"SLOPES_GC"}), ({"linear_base": 1, "residual": 1},
                                                                          {"SLOPES_GC", "HYBRID"})):
        d = tmp_path / f"m{len(want)}"
        write_model(str(d), 22, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                    linear_base=5 if extra else 0, residual="residual" in extra)
        r = codegen("generate", "--model", d, "--calib", hyb / "cal", "--out", d / "gen")
        assert r.returncode == 0, r.stderr
        h = (d / "gen" / "pwfsnet.h").read_text()
        for p in ("SLOPES_GC", "HYBRID"):
            n = int(h.split(f"PWFSNET_N_MODES_{p} ")[1].split()[0])
            assert (n == 10) == (p in want), (p, n)
        assert ("pwfsnet_reconstruct_hybrid(" in h) == ("HYBRID" in want)
    # without a calibration the linear base is checked but no path is made
    r = codegen("generate", "--model", hyb / "m", "--out", tmp_path / "nocal")
    assert r.returncode == 0, r.stderr
    assert "PWFSNET_N_MODES_HYBRID 0" in (tmp_path / "nocal" / "pwfsnet.h").read_text()


def test_model_hash_covers_the_gains_in_both_copies(hyb, tmp_path):
    import shutil
    d = tmp_path / "h"
    shutil.copytree(hyb / "m", d)
    h0 = model_hash(str(d))
    g = np.load(d / "linear_gains.npy")
    g[2, 3] = np.nextafter(g[2, 3], f32(9))
    np.save(d / "linear_gains.npy", g)
    h1 = model_hash(str(d))
    assert h1 != h0
    from trainer.export import model_hash as trainer_hash
    assert trainer_hash(str(d)) == h1 and trainer_hash(str(hyb / "m")) == h0


# -- the generated wrappers of a B = 1 model and of a hybrid one, through the C library ----------------
WRAPPERS_C = r"""
#include <stdio.h>
#include "a_net.h"
#include "b_net.h"
static a_net_ctx ca;
static b_net_ctx cb;
int main(int argc, char **argv)
{
    (void)argc;
    static uint16_t frame[A_NET_FRAME_PIXELS];
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(frame, 2, A_NET_FRAME_PIXELS, f) != A_NET_FRAME_PIXELS) return 3;
    fclose(f);
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.idle = PWFSREC_IDLE_YIELD;
    float ya[A_NET_N_MODES_SLOPES_GC], yb[B_NET_N_MODES_SLOPES_GC], yh[B_NET_N_MODES_HYBRID];
    if (a_net_init(&ca, &o) || b_net_init(&cb, &o)) return 4;
    if (a_net_reconstruct_slopes_gc(&ca, frame, ya) || b_net_reconstruct_slopes_gc(&cb, frame, yb) ||
        b_net_reconstruct_hybrid(&cb, frame, yh)) return 5;
    if (A_NET_N_MODES_HYBRID != 0 || pwfsrec_n_modes(&a_net_model, PWFSREC_PATH_HYBRID) != 0) return 6;
    if (pwfsrec_reconstruct((pwfsrec_ctx *)&ca, &a_net_model, PWFSREC_PATH_HYBRID, frame, yh) != PWFSREC_E_PATH) return 7;
    if (pwfsrec_n_modes(&b_net_model, PWFSREC_PATH_HYBRID) != B_NET_N_MODES_HYBRID) return 8;
    a_net_shutdown(&ca); b_net_shutdown(&cb);
    fwrite(ya, 4, A_NET_N_MODES_SLOPES_GC, stdout);
    fwrite(yb, 4, B_NET_N_MODES_SLOPES_GC, stdout);
    fwrite(yh, 4, B_NET_N_MODES_HYBRID, stdout);
    return 0;
}
"""


def test_generated_wrappers_one_gain_table_and_hybrid_in_c(hyb, tmp_path):
    core = os.path.join(BUILD, "lib", "libpwfsrec_core.a")
    if not os.path.isfile(core):
        pytest.fail(f"{core} is missing: run make first")
    one = tmp_path / "one"
    write_model(str(one), 23, channels=2, blocks=1, kernel=3, n_modes=12, calib=str(hyb / "cal"), linear_base=1)
    assert json.loads((one / "manifest.json").read_text())["linear_base"]["rss_edges_nm"] == []
    objs = []
    for prefix, m in (("a_net", one), ("b_net", hyb / "m")):
        r = codegen("generate", "--model", m, "--calib", hyb / "cal", "--out", tmp_path / "gen", "--prefix", prefix)
        assert r.returncode == 0, r.stderr
        for src in (f"{prefix}.c", f"{prefix}_weights.S"):
            o = tmp_path / (src + ".o")
            subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                            f"-I{ROOT}/runtime_c/include", f"-Wa,-I{tmp_path / 'gen'}", "-c",
                            str(tmp_path / "gen" / src), "-o", str(o)], check=True)
            objs.append(str(o))
    assert ".edge2 = NULL" in (tmp_path / "gen" / "a_net.c").read_text()
    (tmp_path / "main.c").write_text(WRAPPERS_C)
    exe = tmp_path / "w"
    subprocess.run(["gcc", "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    f"-I{ROOT}/runtime_c/include", f"-I{tmp_path / 'gen'}", str(tmp_path / "main.c"), *objs,
                    core, "-lm", "-pthread", "-o", str(exe)], check=True)
    frame = np.random.default_rng(0).poisson(40, (40, 40)).astype(np.uint16)
    frame.tofile(tmp_path / "frame.bin")
    r = subprocess.run([str(exe), str(tmp_path / "frame.bin")], capture_output=True)
    assert r.returncode == 0, r.returncode
    y = np.frombuffer(r.stdout, np.float32)
    ga, _ = Golden(str(one), str(hyb / "cal")).slopes_gc(frame[None])
    gb = Golden(str(hyb / "m"), str(hyb / "cal"))
    want = np.concatenate([ga[0], gb.slopes_gc(frame[None])[0][0], gb.hybrid(frame[None])[0][0]])
    assert y.size == 12 + 10 + 10
    assert np.array_equal(y.view(np.uint32), want.view(np.uint32))
