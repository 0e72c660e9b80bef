"""python -m pwfs_codegen.random_model --out DIR [--layout full|quadrants] [--seed S] [--channels 16]
[--blocks 3] [--kernel 5] [--n-modes 400] [--calib DIR | --detector-px 140 --pupil-px 60 --offset-px 35]
[--bias-linear] [--proj-relu] [--linear-base B [--residual] [--flux-bins F] [--edge-frames N]
[--shape-bins S --shape-from K]]
[--flux-channel [--flux-max M]]

A seeded random model in the exported model format (docs/model-format.md), shaped like the paper's
CNN: `blocks` x (conv k x k -> `channels`, bias, ReLU), a projection conv to 1 channel, the pupil-mask
gather, a bias-free linear to `n_modes`. The reference frame and the pupil mask come from the
calibration in --calib, or from a synthetic one of the given geometry (pwfs_codegen/synthetic.py).
Weights are He-scaled so activations stay O(1) through the layers (all values are exercised).

--linear-base B (needs --calib) adds a gain-scheduled linear base (docs/model-format.md): n_modes
rows of the slopes reconstructor, B gain tables uniform in [0.5, 1.5], and B - 1 RSS edges at the
quantiles of the base estimate's RSS over the golden frames (`pwfs_codegen.golden_vectors`' synthetic
frames, seed 0), one of them exactly at a frame's rss2, so the golden sets fill every bin and test
the `>=` of an edge. --residual marks the network's output as a correction to that base.
--flux-bins F (F >= 2) gives the base F flux bins (linear_base.flux_scale_edges): F - 1 edges at
quantiles of the golden frames' flux scales (the slopes' inv_n, 1 / mean valid-pixel ADU), one of
them exactly at a frame's, with golden frames in every flux bin (asserted), and B RSS bins in each,
their edges placed on that flux bin's frames; gains [F, B, n]. --edge-frames N is the number of
synthetic golden frames the edges are placed on (golden_vectors --frames; default 6).
--shape-bins S (S >= 2) --shape-from K adds the shape axis (linear_base.shape_from_mode K,
shape_edges): within each flux bin S - 1 edges at quantiles of its golden frames' high-order share
q = sqrt(hi2 / rss2) (hi2 the chain of the estimate's squares from mode K), the middle one placed
so that one frame's hi2 equals RN32(RN32(q^2) * rss2) exactly (the `>=` of a shape edge), asserted
to leave golden frames in every (flux, shape) cell; then each cell's B - 1 RSS edges from its own
frames; gains [F, S, B, n] (or [S, B, n] without --flux-bins).

--flux-channel adds input.flux_channel (docs/model-format.md): one more input plane after the frame's,
reference_total_adu F = the total of a noiseless flat frame at magnitude 8 (the golden frames'
photometry, pwfs_codegen.golden_vectors: 1.37e5 photons times the reference frame's sum, gain 1), so the
golden frames give values around 1 (magnitude 8), below it (brighter totals) and the cap
--flux-max M (default 4.0) for the faint ones.
"""
import argparse
import json
import os
import sys

import numpy as np

from pwfs_formats.quadrant import pupil_indices

from . import GENERATOR_VERSION
from .synthetic import pupil_local_mask, random_calibration


def _mask_indices(layout, det_px, pupil_px, valid):
    if layout == "full":
        return np.sort(valid.reshape(-1)).astype(np.int32)
    # quadrants: the final tensor is 1 x H/2 x W/2, each pupil centred in its quadrant
    return pupil_indices(valid, (det_px, det_px), layout).astype(np.int32)


def write_model(out, seed, layout="full", channels=16, blocks=3, kernel=5, n_modes=400, calib=None,
                det_px=140, pupil_px=60, offset_px=35, bias_linear=False, proj_relu=False, name=None,
                linear_base=0, residual=False, edge_frames=6, flux_channel=False, flux_max=4.0, flux_bins=1,
                shape_bins=1, shape_from=0):
    rng = np.random.default_rng(seed)
    if calib is not None:
        i0 = np.load(os.path.join(calib, "reference_frame.npy"))
        valid = np.load(os.path.join(calib, "valid_pixels.npy"))
        det_px = i0.shape[0]
    else:
        cal = random_calibration(seed, det_px, pupil_px, offset_px, n_modes=1)
        i0, valid = cal["reference_frame"], cal["valid_pixels"]
    if layout not in ("full", "quadrants"):
        raise ValueError(f"layout must be full or quadrants, not {layout!r}")
    if kernel % 2 != 1:
        raise ValueError(f"kernel must be odd for 'same' padding, not {kernel}")
    os.makedirs(out, exist_ok=True)
    frame_c = 1 if layout == "full" else 4
    cin = frame_c + bool(flux_channel)          # the flux plane is the last input channel
    h = det_px if layout == "full" else det_px // 2
    layers, files = [], {}
    pad = (kernel - 1) // 2
    convs = [(channels, True)] * blocks + [(1, proj_relu)]
    for li, (cout, relu) in enumerate(convs):
        n = f"conv{li + 1}"
        fan_in = cin * kernel * kernel
        w = (rng.standard_normal((cout, cin, kernel, kernel)) * np.sqrt(2.0 / fan_in)).astype(np.float32)
        b = (rng.standard_normal(cout) * 0.05).astype(np.float32)
        files[f"{n}.weight.npy"], files[f"{n}.bias.npy"] = w, b
        torch_name = f"blocks.{li}.conv" if li < blocks else "proj"
        layers.append({"name": n, "type": "conv2d", "in_channels": cin, "out_channels": cout,
                       "kernel": kernel, "padding": pad, "weight": f"{n}.weight.npy",
                       "bias": f"{n}.bias.npy", "torch": torch_name})
        if relu:
            layers.append({"name": f"relu{li + 1}", "type": "relu"})
        cin = cout
    idx = _mask_indices(layout, det_px, pupil_px, valid)
    files["mask_indices.npy"] = idx
    layers.append({"name": "mask", "type": "pupil_gather", "indices": "mask_indices.npy"})
    fc_w = (rng.standard_normal((n_modes, idx.size)) * np.sqrt(1.0 / idx.size) * 50.0).astype(np.float32)
    files["fc.weight.npy"] = fc_w
    fc = {"name": "fc", "type": "linear", "in_features": int(idx.size), "out_features": n_modes,
          "weight": "fc.weight.npy", "bias": None, "torch": "fc"}
    if bias_linear:
        files["fc.bias.npy"] = (rng.standard_normal(n_modes) * 0.5).astype(np.float32)
        fc["bias"] = "fc.bias.npy"
    layers.append(fc)
    files["reference_frame.npy"] = i0.astype(np.float32)
    base = None
    if linear_base:
        if calib is None:
            raise ValueError("--linear-base needs --calib (the slopes reconstructor it scales)")
        if shape_bins > 1:
            fe, q, edges = _shape_edges(calib, n_modes, flux_bins, shape_bins, shape_from, linear_base, edge_frames)
            dims = ((flux_bins,) if flux_bins > 1 else ()) + (shape_bins, linear_base, n_modes)
            files["linear_gains.npy"] = rng.uniform(0.5, 1.5, dims).astype(np.float32)
            base = {"reconstructor": "slopes", "n_modes": n_modes, "rss_edges_nm": edges,
                    **({"flux_scale_edges": fe} if flux_bins > 1 else {}),
                    "shape_from_mode": shape_from, "shape_edges": q, "gains": "linear_gains.npy"}
        elif flux_bins > 1:
            flux_edges, edges = _flux_rss_edges(calib, n_modes, flux_bins, linear_base, edge_frames)
            files["linear_gains.npy"] = rng.uniform(0.5, 1.5, (flux_bins, linear_base, n_modes)).astype(np.float32)
            base = {"reconstructor": "slopes", "n_modes": n_modes, "rss_edges_nm": edges,
                    "flux_scale_edges": flux_edges, "gains": "linear_gains.npy"}
        else:
            edges = _rss_edges(calib, n_modes, linear_base, edge_frames)
            files["linear_gains.npy"] = rng.uniform(0.5, 1.5, (linear_base, n_modes)).astype(np.float32)
            base = {"reconstructor": "slopes", "n_modes": n_modes, "rss_edges_nm": edges, "gains": "linear_gains.npy"}
    elif residual:
        raise ValueError("--residual needs --linear-base")
    elif flux_bins > 1:
        raise ValueError("--flux-bins needs --linear-base")
    elif shape_bins > 1:
        raise ValueError("--shape-bins needs --linear-base")
    manifest = {
        "format": "pwfs-model", "version": 1,
        "name": name or f"random_{layout}_s{seed}",
        "input": {"layout": layout, "channels": frame_c + bool(flux_channel), "height": h, "width": h,
                  **({"flux_channel": _flux_channel(i0, flux_max)} if flux_channel else {})},
        "preprocess": {"scale": 1000.0, "reference_frame": "reference_frame.npy"},
        "layers": layers,
        "n_modes": n_modes,
        **({"linear_base": base} if base else {}),
        **({"cnn_output": "residual"} if residual else {}),
        "provenance": {"random_model": {"seed": seed, "channels": channels, "blocks": blocks,
                                        "kernel": kernel, "calib": calib},
                       "code_version": "pwfs_codegen.random_model " + GENERATOR_VERSION},
    }
    for fname, arr in files.items():
        np.save(os.path.join(out, fname), arr)
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
        f.write("\n")
    return manifest


def _flux_channel(i0, flux_max):
    """{"reference_total_adu": F, "max": M}: F the noiseless magnitude-8 total of the golden frames."""
    import math

    from .golden_vectors import PHOTONS_MAG
    if not (math.isfinite(flux_max) and flux_max > 0):
        raise ValueError(f"--flux-max must be finite and > 0, not {flux_max!r}")
    total = PHOTONS_MAG[8] * math.fsum(np.asarray(i0, np.float64).reshape(-1))
    return {"reference_total_adu": float(f"{total:.6g}"), "max": float(flux_max)}


def _golden_frame_rss2(calib, n_modes, n_frames, shape_from=None):
    """(flux scale, rss2) of the golden frames' base estimate (pwfs_codegen.golden_vectors' synthetic
    frames, seed 0), the frames the slopes accept only: the slopes' f32 inv_n (1 / mean
    valid-pixel ADU) and the fma chain of the estimate's squares (nm^2), both float32 [N]; with
    shape_from K also hi2, the same chain over modes K and up."""
    from .fma import fmaf
    from .golden import Golden, linear_chain
    from .golden_vectors import synthetic_frames
    g = Golden(calib_dir=calib)
    i0 = np.load(os.path.join(calib, "reference_frame.npy"))
    s, inv_n, st = g.slopes_vector_scaled(synthetic_frames(i0, n_frames, 0, 65535, g.calib["valid"]))
    if g.calib["R_slopes"].shape[0] < n_modes:
        raise ValueError(f"--n-modes {n_modes} exceeds the calibration's {g.calib['R_slopes'].shape[0]} modes")
    ok = st == "OK"
    lin = linear_chain(g.calib["R_slopes"][:n_modes], s[ok])
    rss2 = np.zeros(lin.shape[0], np.float32)
    for i in range(n_modes):
        rss2 = fmaf(lin[:, i], lin[:, i], rss2)
    if shape_from is None:
        return inv_n[ok], rss2
    hi2 = np.zeros(lin.shape[0], np.float32)
    for i in range(shape_from, n_modes):
        hi2 = fmaf(lin[:, i], lin[:, i], hi2)
    return inv_n[ok], rss2, hi2


def _flux_edges_on(scale, n_flux):
    """flux_scale_edges [n_flux - 1] at quantiles of the frames' float32 scales and each frame's
    flux bin (see _flux_rss_edges)."""
    u = np.unique(scale.astype(np.float64))
    if u.size < n_flux:
        raise ValueError(f"{u.size} distinct frame flux scales cannot place {n_flux - 1} flux edges")
    picks = [int(round(k * u.size / n_flux)) for k in range(1, n_flux)]
    fe = [float(np.sqrt(u[p - 1] * u[p])) for p in picks]
    mid = (n_flux - 1) // 2
    fe[mid] = float(u[picks[mid]])
    f32 = np.array(fe, np.float64).astype(np.float32)
    fb = (scale[:, None] >= f32[None, :]).sum(axis=1)
    hit = np.bincount(fb, minlength=n_flux)
    assert (np.diff(f32) > 0).all() and (hit > 0).all(), f"flux bins without a golden frame: {hit.tolist()}"
    return fe, fb


def _tie_edge(hi2, rss2):
    """A double q with hi2 == RN32(RN32(q^2) * rss2) exactly (float32 hi2 < rss2), or None: the
    float32 squares near hi2 / rss2 are tried, then the doubles near the square root of the one
    that works (RN32(q^2) must give it back)."""
    from pwfs_formats.linear_base import edge2_f32
    e = np.float32(float(hi2) / float(rss2))
    for _ in range(4):
        e = np.nextafter(e, np.float32(0))
    for _ in range(9):
        if np.multiply(e, rss2, dtype=np.float32) == hi2 and 0 < e < 1:
            q = float(np.sqrt(float(e)))
            for cand in (q, np.nextafter(q, 0.0), np.nextafter(q, 1.0)):
                if edge2_f32([float(cand)])[0] == e:
                    return float(cand)
        e = np.nextafter(e, np.float32(1))
    return None


def _shape_edges(calib, n_modes, n_flux, n_shape, shape_from, n_bins, n_frames):
    """(flux_scale_edges or None, shape_edges, rss_edges_nm) for the golden frames: the flux edges
    as _flux_rss_edges places them, then in each flux bin the shape edges between its frames' sorted
    shares q = sqrt(hi2 / rss2) (the middle one a tie, _tie_edge), then each (flux, shape) cell's
    RSS edges from its own frames. Every cell gets frames (asserted); the cells are found with the
    runtime's own comparison, hi2 >= RN32(RN32(q^2) * rss2)."""
    from pwfs_formats.linear_base import edge2_f32
    if not (isinstance(shape_from, int) and 1 <= shape_from <= n_modes - 1):
        raise ValueError(f"--shape-from must be in 1 .. n_modes - 1 = {n_modes - 1}, not {shape_from!r}")
    scale, rss2, hi2 = _golden_frame_rss2(calib, n_modes, n_frames, shape_from)
    keep = rss2 > 0
    scale, rss2, hi2 = scale[keep], rss2[keep], hi2[keep]
    fe, fb = _flux_edges_on(scale, n_flux) if n_flux > 1 else (None, np.zeros(rss2.size, np.int64))
    shape_edges, rss_edges = [], []
    for f in range(n_flux):
        idx = np.flatnonzero(fb == f)
        share = hi2[idx].astype(np.float64) / rss2[idx].astype(np.float64)
        order = idx[np.argsort(share, kind="stable")]
        r = np.sort(share)
        if r.size < n_shape:
            raise ValueError(f"flux bin {f}: {r.size} golden frames cannot place {n_shape - 1} shape edges")
        picks = [int(round(k * r.size / n_shape)) for k in range(1, n_shape)]
        q = [float(np.sqrt(0.5 * (r[p - 1] + r[p]))) for p in picks]
        mid = (n_shape - 1) // 2
        tie = _tie_edge(hi2[order[picks[mid]]], rss2[order[picks[mid]]])
        if tie is not None and (mid == 0 or tie > q[mid - 1]) and (mid == len(q) - 1 or tie < q[mid + 1]):
            q[mid] = tie
        q2 = edge2_f32(q)
        assert all(0 < x < 1 for x in q) and (np.diff(q2) > 0).all(), f"flux bin {f}: shape edges {q}"
        t = np.multiply(q2[None, :], rss2[idx, None], dtype=np.float32)
        sb = (hi2[idx, None] >= t).sum(axis=1)
        hit = np.bincount(sb, minlength=n_shape)
        assert (hit > 0).all(), f"flux bin {f}: shape bins without a golden frame: {hit.tolist()}"
        shape_edges.append(q)
        row = []
        for b in range(n_shape):
            rr = np.unique(rss2[idx[sb == b]].astype(np.float64))
            if rr.size >= n_bins:
                row.append(_place_edges(rr, n_bins))
            else:      # fewer frames than bins: an edge between each two, the rest above them (bins left empty)
                e = [float(np.sqrt(0.5 * (rr[k - 1] + rr[k]))) for k in range(1, rr.size)]
                row.append(e + [float(np.sqrt(rr[-1])) * (1.5 + 0.5 * k) for k in range(n_bins - 1 - len(e))])
        rss_edges.append(row)
    if n_flux == 1:
        return None, shape_edges[0], rss_edges[0]
    return fe, shape_edges, rss_edges


def _flux_rss_edges(calib, n_modes, n_flux, n_bins, n_frames):
    """(flux_scale_edges [n_flux - 1], rss_edges_nm [n_flux][n_bins - 1]) for the golden frames: the
    flux edges at quantiles of their flux scales (geometric means of neighbours; the middle one
    exactly at a frame's float32 scale, so that frame tests the `>=` and lands in the bin above),
    then each flux bin's RSS edges from its own frames as _rss_edges places them (spread over the
    range where a bin has fewer frames than RSS bins). Every flux bin gets frames (asserted)."""
    scale, rss2 = _golden_frame_rss2(calib, n_modes, n_frames)
    fe, fb = _flux_edges_on(scale, n_flux)
    edges = []
    for b in range(n_flux):
        r = np.unique(rss2[fb == b].astype(np.float64))
        if r.size >= n_bins:
            edges.append(_place_edges(r, n_bins))
        else:      # fewer frames than bins: an edge between each two, the rest above them (bins left empty)
            e = [float(np.sqrt(0.5 * (r[k - 1] + r[k]))) for k in range(1, r.size)]
            edges.append(e + [float(np.sqrt(r[-1])) * (1.5 + 0.5 * k) for k in range(n_bins - 1 - len(e))])
    return fe, edges


def _rss_edges(calib, n_modes, n_bins, n_frames):
    """n_bins - 1 ascending edges (nm) splitting the golden frames' base-estimate RSS into bins."""
    if n_bins == 1:
        return []
    _, rss2 = _golden_frame_rss2(calib, n_modes, n_frames)
    return _place_edges(np.unique(rss2.astype(np.float64)), n_bins)


def _place_edges(r, n_bins):
    """n_bins - 1 edges (nm) between the sorted distinct rss2 values r (nm^2)."""
    if n_bins == 1:
        return []
    if r.size < n_bins:
        raise ValueError(f"{r.size} distinct frame RSS values cannot place {n_bins - 1} edges")
    # edges between sorted frame values; the middle one exactly at a frame's rss2: RN32(e^2) is that
    # float32 (e^2 is within an f64 ulp of it)
    picks = [int(round(k * r.size / n_bins)) for k in range(1, n_bins)]
    edges = [float(np.sqrt(0.5 * (r[p - 1] + r[p]))) for p in picks]
    mid = (n_bins - 1) // 2
    edges[mid] = float(np.sqrt(r[picks[mid]]))
    for k in range(1, len(edges)):
        if not edges[k] > edges[k - 1]:
            raise ValueError("frame RSS values too close to place ascending edges")
    return edges


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_codegen.random_model", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--layout", default="full", choices=["full", "quadrants"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--kernel", type=int, default=5)
    ap.add_argument("--n-modes", type=int, default=400)
    ap.add_argument("--calib")
    ap.add_argument("--detector-px", type=int, default=140)
    ap.add_argument("--pupil-px", type=int, default=60)
    ap.add_argument("--offset-px", type=int, default=35)
    ap.add_argument("--bias-linear", action="store_true")
    ap.add_argument("--proj-relu", action="store_true")
    ap.add_argument("--name")
    ap.add_argument("--linear-base", type=int, default=0, metavar="B",
                    help="add a gain-scheduled linear base with B gain tables (needs --calib)")
    ap.add_argument("--residual", action="store_true", help="cnn_output \"residual\" (needs --linear-base)")
    ap.add_argument("--flux-bins", type=int, default=1, metavar="F",
                    help="with --linear-base: F >= 2 flux bins (linear_base.flux_scale_edges), B RSS bins each")
    ap.add_argument("--edge-frames", type=int, default=6, metavar="N",
                    help="the golden set's synthetic frames (golden_vectors --frames) the edges are placed on")
    ap.add_argument("--shape-bins", type=int, default=1, metavar="S",
                    help="with --linear-base: S >= 2 shape bins (linear_base.shape_edges) per flux bin")
    ap.add_argument("--shape-from", type=int, default=0, metavar="K",
                    help="with --shape-bins: the shape axis' first high-order mode (linear_base.shape_from_mode)")
    ap.add_argument("--flux-channel", action="store_true", help="input.flux_channel: a flux plane after the frame's")
    ap.add_argument("--flux-max", type=float, default=4.0, metavar="M", help="its cap (default 4.0)")
    a = ap.parse_args(argv)
    try:
        m = write_model(a.out, a.seed, a.layout, a.channels, a.blocks, a.kernel, a.n_modes, a.calib,
                        a.detector_px, a.pupil_px, a.offset_px, a.bias_linear, a.proj_relu, a.name,
                        a.linear_base, a.residual, edge_frames=a.edge_frames, flux_channel=a.flux_channel,
                        flux_max=a.flux_max, flux_bins=a.flux_bins, shape_bins=a.shape_bins, shape_from=a.shape_from)
    except (ValueError, OSError, AssertionError) as e:
        print(f"random_model: {e}", file=sys.stderr)
        return 2
    n_par = sum(np.load(os.path.join(a.out, l["weight"])).size for l in m["layers"] if "weight" in l)
    print(f"random_model: {a.out}: {m['name']}, {len(m['layers'])} layers, {n_par} weights")
    return 0


if __name__ == "__main__":
    sys.exit(main())
