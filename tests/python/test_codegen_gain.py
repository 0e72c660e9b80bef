"""The gain-scheduled linear base (docs/model-format.md `linear_base`, `cnn_output`) and its two paths
(docs/arithmetic.md section 6): the golden model's GAIN bin selection on constructed cases, the exact
squares of the edges, the hybrid as slopes_gc + cnn, one-line errors for bad manifests, the model
hash over the gains, and the generated wrappers of a B = 1 (plain gain) model through the C library.
Flux bins (`linear_base.flux_scale_edges`): the golden model's flux bin on constructed cases and as a
composition of unbinned models, one-line errors for each bad key, no flux fields in the C of a model
without them, and flux-binned models through the C library against the golden model.
The shape axis (`linear_base.shape_from_mode`, `shape_edges`): the golden model's shape bin against
an independent Fraction reference (a tie with the rounded product, rss2 = 0, NaN, random rows),
the cell indexing with flux bins, the generated fields (none without the keys), shape-binned models
through the C library, and one-line errors through the generator.

The C check links against `$PWFS_BUILD/lib/libpwfsrec_core.a` (default build/, made by `make`)."""
import json
import os
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from pwfs_codegen.golden import Golden, edge_squares, gain_schedule, rn32_exact
from pwfs_codegen.linear_base import edge2_f32
from pwfs_codegen.manifest import model_hash
from pwfs_codegen.random_calib import write_calibration
from pwfs_codegen.random_model import write_model
from generated_link import link_models

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUILD = os.environ.get("PWFS_BUILD", os.path.join(ROOT, "build"))
SMALL = dict(det_px=40, pupil_px=16, offset_px=10)
f32 = np.float32


def codegen(*args):
    return subprocess.run([sys.executable, "-m", "pwfs_codegen", *map(str, args)], cwd=ROOT, capture_output=True, text=True)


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
    from pwfs_codegen.golden_vectors import float_frames, synthetic_frames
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
    from pwfs_codegen.golden import linear_chain
    lin = linear_chain(g.calib["R_slopes"][:10], s[st == "OK"])
    assert set(gain_schedule(lin, g.linear_base["edge2"], g.linear_base["gains"])[1].tolist()) == set(range(5))


# -- bad manifests --------------------------------------------------------------------------------
def _assert_refused(model_dir, hyb, tmp_path, phrase):
    """The generator refuses the model in one line naming `phrase`, exit status 2, nothing written."""
    out = tmp_path / "gen"
    r = codegen("generate", "--model", model_dir, "--calib", hyb / "cal", "--out", out)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("codegen: ") and phrase in lines[0], r.stderr
    assert not out.exists()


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
    _assert_refused(d, hyb, tmp_path, phrase)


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
    from pwfs_trainer.export import model_hash as trainer_hash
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
    one = tmp_path / "one"
    write_model(str(one), 23, channels=2, blocks=1, kernel=3, n_modes=12, calib=str(hyb / "cal"), linear_base=1)
    assert json.loads((one / "manifest.json").read_text())["linear_base"]["rss_edges_nm"] == []
    exe = link_models(tmp_path, {"a_net": one, "b_net": hyb / "m"}, WRAPPERS_C, "w", hyb / "cal")
    assert ".edge2 = NULL" in (tmp_path / "gen" / "a_net.c").read_text()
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


# -- flux bins (linear_base.flux_scale_edges) ---------------------------------------------------------
def test_flux_bin_selection_at_an_edge_nan_and_per_bin_edges():
    v = np.array([[3.0, 4.0]] * 5, f32)                             # rss2 = 25 for every frame
    gains = np.arange(1, 7, dtype=f32).reshape(3, 2, 1) * np.ones((1, 1, 2), f32)   # table t: t + 1
    edge2 = np.array([[30.0], [25.0], [10.0]], f32)                 # flux bin 0: 25 below its edge
    fe = np.array([0.5, 2.0], f32)
    s = np.array([0.25, 0.5, 1.0, 2.0, np.nan], f32)                # s == edge: the bin above; NaN: bin 0
    out, table = gain_schedule(v, edge2, gains, s, fe)
    assert table.tolist() == [0, 3, 3, 5, 0]
    assert np.array_equal(out, (np.float32(1) + table[:, None].astype(f32)) * v)


def _flux_model(hyb, d, n_flux=3, n_bins=2, seed=24):
    write_model(str(d), seed, channels=3, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                linear_base=n_bins, residual=True, flux_bins=n_flux)
    return json.loads((d / "manifest.json").read_text())


def test_flux_bins_compose_per_frame_and_every_bin_is_hit(hyb, tmp_path):
    """The flux-binned golden slopes_gc is, frame by frame, the unbinned one of the model made of
    that frame's flux bin (its RSS edges and tables), the bin picked from the slopes' inv_n."""
    from pwfs_codegen.golden_vectors import synthetic_frames
    m = _flux_model(hyb, tmp_path / "f")
    lb = m["linear_base"]
    assert len(lb["flux_scale_edges"]) == 2 and [len(e) for e in lb["rss_edges_nm"]] == [1, 1, 1]
    g = Golden(str(tmp_path / "f"), str(hyb / "cal"))
    frames = synthetic_frames(np.load(hyb / "cal" / "reference_frame.npy"), 6, 0, 65535, g.calib["valid"])
    y, table, st = g.slopes_gc_tables(frames)
    ok = st == "OK"
    assert set((table[ok] // 2).tolist()) == {0, 1, 2}           # random_model placed the edges so
    _, inv_n, _ = g.slopes_vector_scaled(frames)
    fe = np.array(lb["flux_scale_edges"], np.float64).astype(f32)
    assert np.array_equal(table[ok] // 2, (inv_n[ok, None] >= fe[None, :]).sum(axis=1))
    gains = np.load(tmp_path / "f" / "linear_gains.npy")
    for fb in range(3):
        d = tmp_path / f"one{fb}"
        import shutil
        shutil.copytree(tmp_path / "f", d)
        m1 = json.loads((d / "manifest.json").read_text())
        m1["linear_base"]["rss_edges_nm"] = lb["rss_edges_nm"][fb]
        del m1["linear_base"]["flux_scale_edges"]
        (d / "manifest.json").write_text(json.dumps(m1))
        np.save(d / "linear_gains.npy", gains[fb])
        y1, st1 = Golden(str(d), str(hyb / "cal")).slopes_gc(frames)
        sel = ok & (table // 2 == fb)
        assert np.array_equal(y[sel].view(np.uint32), y1[sel].view(np.uint32))


def _edit_flux(hyb, tmp_path, edit):
    d = tmp_path / "badf"
    m = _flux_model(hyb, d)
    edit(m, d)
    (d / "manifest.json").write_text(json.dumps(m))
    return d


LB = "linear_base"


@pytest.mark.parametrize("edit, phrase", [
    (lambda m, d: m[LB].update(flux_scale_edges=[]), "linear_base.flux_scale_edges must be a non-empty list"),
    (lambda m, d: m[LB].update(flux_scale_edges="0.1"), "linear_base.flux_scale_edges must be a non-empty list"),
    (lambda m, d: m[LB].update(flux_scale_edges=[True, 0.1]), "linear_base.flux_scale_edges must be a non-empty list"),
    (lambda m, d: m[LB]["flux_scale_edges"].__setitem__(0, -1e-3), "flux_scale_edges[0] is -0.001: flux edges must be finite and > 0"),
    (lambda m, d: m[LB]["flux_scale_edges"].__setitem__(0, 0), "flux_scale_edges[0] is 0: flux edges must be"),
    (lambda m, d: m[LB]["flux_scale_edges"].__setitem__(1, 1e300), "flux_scale_edges[1] = 1e+300: its float32 value (inf)"),
    (lambda m, d: m[LB]["flux_scale_edges"].__setitem__(0, 1e-50), "flux_scale_edges[0] = 1e-50: its float32 value (0.0)"),
    (lambda m, d: m[LB]["flux_scale_edges"].reverse(), "flux_scale_edges[1] = "),
    (lambda m, d: m[LB].update(flux_scale_edges=[0.25, 0.25 + 2.0 ** -40]), "flux_scale_edges[1] = 0.25"),
    (lambda m, d: m[LB].update(rss_edges_nm=m[LB]["rss_edges_nm"][0]), "rss_edges_nm must be a list of 3 lists"),
    (lambda m, d: m[LB].update(rss_edges_nm=m[LB]["rss_edges_nm"][:2]), "rss_edges_nm must be a list of 3 lists"),
    (lambda m, d: m[LB]["rss_edges_nm"][1].append(1e4), "every flux bin needs the same number of RSS edges"),
    (lambda m, d: m[LB]["rss_edges_nm"][2].__setitem__(0, -1.0), "linear_base.rss_edges_nm[2][0] is -1.0"),
    (lambda m, d: m[LB].pop("flux_scale_edges"), "rss_edges_nm is a list of lists (one per flux bin) but there is no"),
    (lambda m, d: _gains(d, np.ones((2, 10), f32)), "has shape (2, 10), expected (3, 2, 10)"),
    (lambda m, d: _gains(d, np.ones((3, 3, 10), f32)), "has shape (3, 3, 10), expected (3, 2, 10)"),
])
def test_bad_flux_bins_give_one_line_and_no_output(hyb, tmp_path, edit, phrase):
    d = _edit_flux(hyb, tmp_path, edit)
    _assert_refused(d, hyb, tmp_path, phrase)


def test_flat_model_generates_no_flux_fields_and_a_flux_model_names_them(hyb, tmp_path):
    """Without flux_scale_edges the GAIN op is written as before the key existed (no flux field:
    n_flux_bins stays 0, which the runtime counts as one flux bin), so existing models generate
    byte-identical C; with it the header names the bin counts and the op uses those names."""
    r = codegen("generate", "--model", hyb / "m", "--calib", hyb / "cal", "--out", tmp_path / "flat")
    assert r.returncode == 0, r.stderr
    c = (tmp_path / "flat" / "pwfsnet.c").read_text()
    h = (tmp_path / "flat" / "pwfsnet.h").read_text()
    assert "flux_edges" not in c and "n_flux_bins" not in c and "GAIN_FLUX_BINS" not in h
    ops = [ln for ln in c.splitlines() if ".u.gain" in ln]
    assert len(ops) == 2 and all(ln.strip() == ".u.gain = { .n_values = 10, .n_bins = 5, .edge2 = "
                                 "pwfsnet_slopes_gc_edge2, .gains = pwfsnet_slopes_gc_gains }," for ln in ops)
    _flux_model(hyb, tmp_path / "f")
    r = codegen("generate", "--model", tmp_path / "f", "--calib", hyb / "cal", "--out", tmp_path / "fg")
    assert r.returncode == 0, r.stderr
    c = (tmp_path / "fg" / "pwfsnet.c").read_text()
    h = (tmp_path / "fg" / "pwfsnet.h").read_text()
    assert "#define PWFSNET_GAIN_FLUX_BINS 3 " in h and "#define PWFSNET_GAIN_RSS_BINS 2 " in h
    assert c.count(".n_flux_bins = PWFSNET_GAIN_FLUX_BINS, .flux_edges = pwfsnet_slopes_gc_flux_edges") == 2
    assert "static const float pwfsnet_slopes_gc_flux_edges[2]" in c
    assert "static const float pwfsnet_slopes_gc_gains[60]" in c and "pwfsnet_slopes_gc_edge2[3]" in c


def test_random_model_flux_bins_need_a_linear_base(tmp_path):
    with pytest.raises(ValueError, match="--flux-bins needs --linear-base"):
        write_model(str(tmp_path / "x"), 1, channels=2, blocks=1, kernel=3, n_modes=4, flux_bins=3)


def _c_matches_golden(hyb, tmp_path, n_frames, cells_a, cells_b):
    """Models a (slopes_gc) and b (slopes_gc and hybrid) in tmp_path, linked into one wrapper and run
    on n_frames golden frames: the frames reach the table cells (table // 2) cells_a and cells_b, and
    every OK frame's outputs are bit for bit the golden models'."""
    from pwfs_codegen.golden_vectors import synthetic_frames
    exe = link_models(tmp_path, {"a_net": tmp_path / "a", "b_net": tmp_path / "b"}, WRAPPERS_C, "w", hyb / "cal")
    ga, gb = Golden(str(tmp_path / "a"), str(hyb / "cal")), Golden(str(tmp_path / "b"), str(hyb / "cal"))
    frames = synthetic_frames(np.load(hyb / "cal" / "reference_frame.npy"), n_frames, 0, 65535, ga.calib["valid"])
    _, ta, sa = ga.slopes_gc_tables(frames)
    _, tb, sb = gb.slopes_gc_tables(frames)
    ok = np.flatnonzero((sa == "OK") & (sb == "OK") & (gb.hybrid(frames)[1] == "OK"))
    assert set((ta[ok] // 2).tolist()) == cells_a and set((tb[ok] // 2).tolist()) == cells_b
    for i in ok:
        frames[i].tofile(tmp_path / "frame.bin")
        r = subprocess.run([str(exe), str(tmp_path / "frame.bin")], capture_output=True)
        assert r.returncode == 0, (i, r.returncode)
        y = np.frombuffer(r.stdout, np.float32)
        want = np.concatenate([ga.slopes_gc(frames[i:i + 1])[0][0], gb.slopes_gc(frames[i:i + 1])[0][0],
                               gb.hybrid(frames[i:i + 1])[0][0]])
        assert np.array_equal(y.view(np.uint32), want.view(np.uint32)), i


def test_flux_binned_models_through_the_c_library_match_the_golden_model(hyb, tmp_path):
    """slopes_gc of a flux-binned model without a network's residual and slopes_gc and hybrid of one
    with it, generated, compiled and run through the library on the golden frames (every flux bin):
    bit for bit the golden model's (the golden set hflux checks the same on every kernel variant)."""
    write_model(str(tmp_path / "a"), 25, channels=2, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                linear_base=2, flux_bins=3)
    _flux_model(hyb, tmp_path / "b")
    _c_matches_golden(hyb, tmp_path, 6, {0, 1, 2}, {0, 1, 2})


# -- the shape axis (linear_base.shape_from_mode, shape_edges) ----------------------------------------
def _rn32s(q):
    """RN32 of the exact rational q of either sign (rn32_exact takes q >= 0)."""
    return -rn32_exact(-q) if q < 0 else rn32_exact(q)


def _chain_exact(xs):
    """An fma chain of x^2 from +0, each step the exact x^2 + acc rounded once (Fraction), in float32."""
    acc = f32(0)
    for x in xs:
        acc = rn32_exact(Fraction(float(x)) ** 2 + Fraction(float(acc)))
    return acc


def _shape_reference(v, k_from, q2, e2, gains):
    """GAIN with a shape axis and no flux axis, row by row, in Fractions: rss2 and hi2 as exact-step
    chains, the threshold RN32(q2 * rss2) of the exact product, the output RN32(g * v) of the exact
    product. q2 [S-1], e2 [S, B-1], gains [S, B, n] -> (out, table)."""
    outs, tables = [], []
    for row in v:
        rss2, hi2 = _chain_exact(row), _chain_exact(row[k_from:])
        sb = sum(float(hi2) >= float(rn32_exact(Fraction(float(q)) * Fraction(float(rss2)))) for q in q2)
        b = sum(float(rss2) >= float(e) for e in e2[sb])
        t = sb * gains.shape[1] + b
        tables.append(t)
        outs.append([_rn32s(Fraction(float(g)) * Fraction(float(x))) for g, x in zip(gains[sb, b], row)])
    return np.array(outs, f32), np.array(tables)


def _tie_square(hi2, rss2):
    """The largest float32 e2 with RN32(e2 * rss2) == hi2, found with exact products: the shape edge
    that hi2 just reaches (the next float32 up rounds above it)."""
    e = rn32_exact(Fraction(float(hi2)) / Fraction(float(rss2)))
    prod = lambda c: rn32_exact(Fraction(float(c)) * Fraction(float(rss2)))  # noqa: E731
    while prod(e) > hi2:
        e = np.nextafter(e, f32(0))
    while prod(np.nextafter(e, f32(1))) <= hi2:
        e = np.nextafter(e, f32(1))
    assert prod(e) == hi2
    return e


def test_shape_bin_at_a_tie_zero_rss_and_nan():
    """hi2 exactly equal to RN32(e2 * rss2) is in the bin above (even where the exact product is
    above hi2: the comparison is with the rounded product); one float32 step up in e2 is below it;
    rss2 = 0 takes the last shape bin; a NaN value makes rss2 NaN and every comparison false."""
    v = np.array([[0.3, 0.7, 1.9, 2.3], [0.3, 0.7, 1.9, 2.3], [0, 0, 0, 0], [np.nan, 1, 1, 1]], f32)
    k = 2
    rss2, hi2 = _chain_exact(v[0]), _chain_exact(v[0][k:])
    tie = _tie_square(hi2, rss2)
    gains = (np.arange(1, 5, dtype=f32).reshape(2, 2, 1) * np.ones((1, 1, 4), f32))   # table t: t + 1
    e2 = np.array([[1e-3], [1e-3]], f32)
    for q2, want_sb in (([tie], 1), ([np.nextafter(tie, f32(1))], 0)):
        q2 = np.array(q2, f32)
        out, table = gain_schedule(v, e2, gains, shape_from=k, shape_edge2=q2)
        ref_out, ref_table = _shape_reference(v[:3], k, q2, e2, gains)
        assert table[:3].tolist() == ref_table.tolist() == [want_sb * 2 + 1, want_sb * 2 + 1, 2]
        assert np.array_equal(out[:3].view(np.uint32), ref_out.view(np.uint32))
        assert table[3] == 0 and np.isnan(out[3, 0]) and out[3, 1:].tolist() == [1, 1, 1]
    assert Fraction(float(tie)) * Fraction(float(rss2)) != Fraction(float(hi2))     # the product was rounded


def test_shape_schedule_matches_the_fraction_reference_on_random_rows():
    """Random rows, with shape edges put on some rows' own hi2 / rss2 (ties and near ties): the golden
    GAIN equals the Fraction reference bit for bit."""
    rng = np.random.default_rng(5)
    v = (rng.standard_normal((40, 9)) * np.exp(rng.uniform(-3, 3, (40, 1)))).astype(f32)
    v[:, 4:] *= rng.uniform(0.1, 2.0, (40, 1)).astype(f32)
    k = 4
    picks = sorted({float(_tie_square(_chain_exact(r[k:]), _chain_exact(r))) for r in v[:3]})
    q2 = np.array(picks, f32)
    s = len(q2) + 1
    e2 = np.sort(rng.uniform(0.5, 50.0, (s, 2)).astype(f32), axis=1)
    gains = rng.uniform(0.5, 1.5, (s, 3, 9)).astype(f32)
    out, table = gain_schedule(v, e2, gains, shape_from=k, shape_edge2=q2)
    ref_out, ref_table = _shape_reference(v, k, q2, e2, gains)
    assert table.tolist() == ref_table.tolist() and len(set((table // 3).tolist())) > 1
    assert np.array_equal(out.view(np.uint32), ref_out.view(np.uint32))


def test_shape_with_flux_bins_indexes_cells_flux_major():
    """table = (fb * S + sb) * B + bin, each flux bin with its own shape edges and each cell its own
    RSS edges."""
    v = np.array([[1.0, 1.0, 2.0, 2.0]] * 4, f32)                   # rss2 = 10, hi2 = 8 (exact)
    s = np.array([0.1, 0.1, 1.0, 1.0], f32)
    fe = np.array([0.5], f32)
    q2 = np.array([[0.5], [0.9]], f32)                              # flux 0: 8 >= 5; flux 1: 8 < 9
    e2 = np.array([[[20.0], [5.0]], [[5.0], [20.0]]], f32)          # [F][S][B-1]
    gains = np.arange(1, 9, dtype=f32).reshape(2, 2, 2, 1) * np.ones((1, 1, 1, 4), f32)
    out, table = gain_schedule(v, e2, gains, s, fe, 2, q2)
    assert table.tolist() == [3, 3, 5, 5]                           # (0 * 2 + 1) * 2 + 1; (1 * 2 + 0) * 2 + 1
    assert np.array_equal(out, (f32(1) + table[:, None].astype(f32)) * v)


def _shape_model(hyb, d, n_flux=1, n_shape=3, n_bins=2, seed=26, residual=False):
    write_model(str(d), seed, channels=2, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                linear_base=n_bins, residual=residual, flux_bins=n_flux, shape_bins=n_shape, shape_from=5,
                edge_frames=24)
    return json.loads((d / "manifest.json").read_text())


def test_shape_models_generate_their_fields_and_old_ones_none(hyb, tmp_path):
    """Without the shape keys the GAIN op is written as before they existed (the flat model's op line
    is checked in test_flat_model_generates_no_flux_fields_and_a_flux_model_names_them); with them
    the header names the shape bins and the op carries them, the edge2 and gains one level deeper."""
    for name, mdir in (("flat", hyb / "m"),):
        r = codegen("generate", "--model", mdir, "--calib", hyb / "cal", "--out", tmp_path / name)
        assert r.returncode == 0, r.stderr
        c = (tmp_path / name / "pwfsnet.c").read_text()
        h = (tmp_path / name / "pwfsnet.h").read_text()
        assert "shape" not in c and "SHAPE" not in h
    m = _shape_model(hyb, tmp_path / "s")
    assert m["linear_base"]["shape_from_mode"] == 5 and len(m["linear_base"]["shape_edges"]) == 2
    r = codegen("generate", "--model", tmp_path / "s", "--calib", hyb / "cal", "--out", tmp_path / "sg")
    assert r.returncode == 0, r.stderr
    c = (tmp_path / "sg" / "pwfsnet.c").read_text()
    h = (tmp_path / "sg" / "pwfsnet.h").read_text()
    assert "#define PWFSNET_GAIN_SHAPE_BINS 3 " in h and "#define PWFSNET_GAIN_SHAPE_FROM 5 " in h
    assert "#define PWFSNET_GAIN_RSS_BINS 2 " in h and "GAIN_FLUX_BINS" not in h
    assert c.count(".n_shape_bins = PWFSNET_GAIN_SHAPE_BINS, .shape_from = PWFSNET_GAIN_SHAPE_FROM, "
                   ".shape_edge2 = pwfsnet_slopes_gc_shape_edge2") == 1
    assert "static const float pwfsnet_slopes_gc_shape_edge2[2]" in c
    assert "static const float pwfsnet_slopes_gc_gains[60]" in c and "pwfsnet_slopes_gc_edge2[3]" in c


def test_random_model_shape_bins_need_a_linear_base_and_a_shape_from(hyb, tmp_path):
    with pytest.raises(ValueError, match="--shape-bins needs --linear-base"):
        write_model(str(tmp_path / "x"), 1, channels=2, blocks=1, kernel=3, n_modes=4, shape_bins=3)
    with pytest.raises(ValueError, match="--shape-from must be in 1 .. n_modes - 1 = 9"):
        write_model(str(tmp_path / "y"), 1, channels=2, blocks=1, kernel=3, n_modes=10, calib=str(hyb / "cal"),
                    linear_base=2, shape_bins=3, shape_from=10)


def test_shape_models_through_the_c_library_match_the_golden_model(hyb, tmp_path):
    """slopes_gc of a shape-binned model without flux bins and slopes_gc and hybrid of one with flux
    bins and a residual network, through the library on the golden frames that placed their edges
    (every shape bin of every flux bin): bit for bit the golden model's (the golden set hshape checks
    the same on every kernel variant)."""
    _shape_model(hyb, tmp_path / "a")
    _shape_model(hyb, tmp_path / "b", n_flux=2, n_shape=2, seed=27, residual=True)
    _c_matches_golden(hyb, tmp_path, 24, {0, 1, 2}, {0, 1, 2, 3})


def _edit_shape(hyb, tmp_path, edit, **kw):
    d = tmp_path / "bads"
    m = _shape_model(hyb, d, **kw)
    edit(m, d)
    (d / "manifest.json").write_text(json.dumps(m))
    return d


@pytest.mark.parametrize("edit, phrase", [
    (lambda m, d: m[LB].pop("shape_edges"), "shape_from_mode and shape_edges go together, but shape_edges is missing"),
    (lambda m, d: m[LB].update(shape_from_mode=10), "linear_base.shape_from_mode must be an integer in 1 .. n_modes - 1 = 9"),
    (lambda m, d: m[LB]["shape_edges"].reverse(), "linear_base.shape_edges must be strictly ascending"),
    (lambda m, d: _gains(d, np.ones((2, 10), f32)), "has shape (2, 10), expected (3, 2, 10)"),
])
def test_bad_shape_keys_give_one_line_and_no_output(hyb, tmp_path, edit, phrase):
    """A few through the generator (one line, status 2, nothing written); the rest of the checks are
    pwfs_formats' (tests/python/test_formats.py)."""
    _assert_refused(_edit_shape(hyb, tmp_path, edit), hyb, tmp_path, phrase)
