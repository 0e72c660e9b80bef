"""python -m pwfs_codegen.golden_vectors --model DIR [--calib DIR] --out DIR [--storage fp32|fp16|bf16]
[--conv-precision fp32|bf16] [--prefix pwfsnet] [--saturation-adu 65535] [--frames N]
[--sim-frames FRAMES.npy ...] [--seed S] [--gate-rss-nm LO[,HI][:LO[,HI]...]]

Writes the golden vectors pwfs-golden checks the C build against: input frames (uint16 and float32)
and, for each path, the expected modes and status of the independent NumPy golden model
(pwfs_codegen/golden.py), for a model with input.flux_channel the flux plane's value per frame
(flux_u16.npy, flux_f32.npy), plus build_hash.txt naming the generated build they belong to.

Frames: synthetic photon-noise frames from the reference frame with random low-order distortions at
guide-star fluxes of magnitude 8, 9 and 10 (docs/optics.md photometry) and EMCCD-like gains, the
`--sim-frames` stacks (e.g. sim_ref datasets across RMS and magnitudes) when given, and edge cases:
no flux, a saturated pixel, light only outside the pupils (no slopes flux), one bright pixel, a
frame just below saturation, a faint star (magnitude 14: a model's flux plane at its cap); float
frames add a dark-subtracted copy with negative pixels, NaN, Inf, a negative total, a subnormal
total and a faint copy (1/1000 of the flux)."""
import argparse
import json
import os
import sys

import numpy as np

from .generate import make_build_hash, options_line
from .linear_base import parse_gate
from .golden import Golden
from .manifest import InputError, calib_hash, model_hash

STATUS_CODE = {"OK": 0, "E_SATURATED": 10, "E_NO_FLUX": 11, "E_NONFINITE_INPUT": 12, "E_NONFINITE_OUTPUT": 13}
PHOTONS_MAG = {8: 1.37e5, 9: 5.46e4, 10: 2.17e4}     # photons per 1 ms frame (docs/optics.md defaults)
N_EDGE_FRAMES = 6                                     # synthetic_frames' edge cases, after the random ones
FAINT_PHOTONS = PHOTONS_MAG[8] * 10 ** (-0.4 * 6)    # magnitude 14: 1/251 of magnitude 8's photons


def synthetic_frames(i0, n, seed, saturation_adu, valid=None):
    rng = np.random.default_rng(seed)
    h, w = i0.shape
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w) - 0.5
    frames = []
    for k in range(n):
        mag = (8, 9, 10)[k % 3]
        # a smooth multiplicative distortion standing in for the wavefront's effect on the pupils
        c = rng.standard_normal(6) * (0.1 + 0.1 * (k % 4))
        dist = 1 + c[0] * xx + c[1] * yy + c[2] * xx * yy + c[3] * (xx ** 2 - yy ** 2) + c[4] * np.sin(9 * xx) \
            + c[5] * np.cos(7 * yy)
        rate = np.clip(i0 * dist, 0, None) * PHOTONS_MAG[mag]
        gain = (1, 4, 20)[k % 3]
        adu = rng.poisson(rate) * gain + rng.integers(0, 3, (h, w))
        frames.append(np.clip(adu, 0, saturation_adu - 1).astype(np.uint16))
    edge = []
    edge.append(np.zeros((h, w), np.uint16))                                          # no flux
    sat = frames[0].copy()
    sat[h // 2, w // 3] = min(saturation_adu, 65535)                                  # saturated
    edge.append(sat)
    outside = np.zeros((h, w), np.uint16)
    mask = np.ones(h * w, bool)
    if valid is not None:
        mask[valid.reshape(-1)] = False
    outside.reshape(-1)[mask] = 3                                                     # no pupil flux
    edge.append(outside)
    one = np.zeros((h, w), np.uint16)
    one[h // 4, w // 4] = 1000                                                        # one bright pixel
    if valid is not None:
        one.reshape(-1)[valid[0, valid.shape[1] // 2]] = 7
    edge.append(one)
    edge.append(np.full((h, w), saturation_adu - 1, np.uint16))                       # just below saturation
    # a faint star, no EM gain or offset: sqrt(F / total) ~ 16 for a flux plane whose F is a
    # magnitude-8 total, above any sensible cap (drawn last, so the frames above keep their bits)
    edge.append(np.clip(rng.poisson(np.clip(i0, 0, None) * FAINT_PHOTONS), 0, saturation_adu - 1).astype(np.uint16))
    assert len(edge) == N_EDGE_FRAMES
    return np.concatenate([np.stack(frames), np.stack(edge)])


def float_frames(u16, seed):
    rng = np.random.default_rng(seed + 1)
    good = u16[: max(1, min(4, len(u16) - N_EDGE_FRAMES))].astype(np.float32)
    dark = good - np.float32(1.5) + rng.standard_normal(good.shape).astype(np.float32) * np.float32(0.5)
    h, w = u16.shape[1:]
    nan = good[0].copy(); nan[3, 5] = np.nan
    inf = good[0].copy(); inf[7, 2] = np.inf
    neg = -np.abs(good[0]) - 1
    sub = np.zeros((h, w), np.float32); sub[1, 1] = np.float32(1e-41)              # scale overflows
    faint = good[0] * np.float32(1e-3)                                             # a flux plane's cap
    return np.concatenate([good, dark, np.stack([nan, inf, neg, sub, faint])]).astype(np.float32)


def write_vectors(model_dir, calib_dir, out, storage="fp32", prefix="pwfsnet", saturation_adu=65535,
                  n_frames=6, sim_frames=(), seed=0, log=print, conv_precision="fp32", gate=None):
    """gate: the generator's --gate-rss-nm (its text, or (lo, hi) nm pairs), for the hybrid_gated path."""
    if gate is not None and not isinstance(gate, tuple):
        gate = parse_gate(gate)
    g = Golden(model_dir, calib_dir, storage, saturation_adu, conv_precision, gate)
    i0 = g.calib and np.load(os.path.join(calib_dir, "reference_frame.npy"))
    if i0 is None:
        i0 = np.load(os.path.join(model_dir, g.model["preprocess"]["reference_frame"]))
    valid = g.calib["valid"] if g.calib else None
    u16 = [synthetic_frames(i0, n_frames, seed, saturation_adu, valid)]
    for p in sim_frames:
        f = np.load(p, mmap_mode="r")
        u16.insert(0, np.asarray(f[: n_frames]).astype(np.uint16))
    u16 = np.concatenate(u16)
    f32 = float_frames(u16, seed)
    os.makedirs(out, exist_ok=True)
    np.save(os.path.join(out, "frames_u16.npy"), u16)
    np.save(os.path.join(out, "frames_f32.npy"), f32)
    paths = [p for p in ("cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated") if g.has_path(p)]
    summary = {}
    for path in paths:
        for kind, frames in (("u16", u16), ("f32", f32)):
            y, st = getattr(g, path)(frames)
            np.save(os.path.join(out, f"expected_{path}_{kind}.npy"), y.astype(np.float32))
            codes = np.array([STATUS_CODE[s] for s in st], np.int32)
            np.save(os.path.join(out, f"status_{path}_{kind}.npy"), codes)
            summary[f"{path}_{kind}"] = {"frames": int(len(frames)), "ok": int((codes == 0).sum()),
                                         "statuses": sorted(set(st.tolist()))}
            log(f"golden_vectors: {path} {kind}: {len(frames)} frames, {(codes == 0).sum()} ok")
    if g.model is not None and g.flux is not None:
        # the flux plane's value per frame (0 where refused), which pwfs-golden compares with the
        # plane the preprocessing writes
        for kind, frames in (("u16", u16), ("f32", f32)):
            v, st = g.flux_values(frames)
            np.save(os.path.join(out, f"flux_{kind}.npy"), v)
            ok = st == "OK"
            summary[f"flux_{kind}"] = {"frames": int(ok.sum()), "at_max": int((v[ok] == g.flux["max"]).sum()),
                                       "min": float(v[ok].min()), "max": float(v[ok].max())}
    if g.has_path("slopes_gc"):
        # the gain tables (flux bin * RSS bins + RSS bin) the accepted frames use, for the record
        for kind, frames in (("u16", u16), ("f32", f32)):
            _, table, st = g.slopes_gc_tables(frames)
            summary[f"gain_tables_{kind}"] = sorted(set(table[st == "OK"].tolist()))
    if g.has_path("hybrid_gated"):
        # how the accepted frames split between the gate's ends and its blend, for the record
        for kind, frames in (("u16", u16), ("f32", f32)):
            _, st, w = g.hybrid_gated_w(frames)
            w = w[st == "OK"]
            summary[f"gate_{kind}"] = {"slopes": int((w == 0).sum()), "hybrid": int((w == 1).sum()),
                                       "blend": int(((w > 0) & (w < 1)).sum())}
    bh = make_build_hash(model_hash(model_dir), calib_hash(calib_dir) if calib_dir else None,
                         options_line(prefix, storage, saturation_adu, conv_precision, gate))
    with open(os.path.join(out, "build_hash.txt"), "w") as f:
        f.write(bh + "\n")
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump({"storage": storage, "conv_precision": conv_precision, "prefix": prefix, "paths": summary}, f, indent=2, sort_keys=True)
        f.write("\n")
    return bh


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_codegen.golden_vectors", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--calib")
    ap.add_argument("--out", required=True)
    ap.add_argument("--storage", default="fp32", choices=["fp32", "fp16", "bf16"])
    ap.add_argument("--conv-precision", default="fp32", choices=["fp32", "bf16"],
                    help="the generated build's (docs/arithmetic.md section 4b)")
    ap.add_argument("--prefix", default="pwfsnet")
    ap.add_argument("--saturation-adu", type=int, default=65535)
    ap.add_argument("--frames", type=int, default=6, help="synthetic frames (edge cases come on top)")
    ap.add_argument("--sim-frames", nargs="*", default=[])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gate-rss-nm", help="the generator's LO[,HI] (adds hybrid_gated)")
    a = ap.parse_args(argv)
    try:
        write_vectors(a.model, a.calib, a.out, a.storage, a.prefix, a.saturation_adu, a.frames, a.sim_frames, a.seed,
                      conv_precision=a.conv_precision, gate=a.gate_rss_nm)
    except (InputError, ValueError, OSError) as e:
        print(f"golden_vectors: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
