"""The gain-scheduled linear base of a model (docs/model-format.md, `linear_base`, `cnn_output`) and
the two paths built on it (docs/arithmetic.md section 6):

- slopes_gc: PRE_SLOPES -> LINEAR (rows 0 .. n-1 of the calibration's reconstructor_slopes) -> GAIN;
- hybrid: the slopes_gc ops, then the CNN's ops, then ADD of the two n-mode vectors (a network
  trained on the residual of the gain-scheduled estimate, `cnn_output: "residual"`).

Validation reads manifest.json itself (the rest of the manifest is checked by manifest.py first):
every problem is one InputError line naming the file and the key, raised before anything is written.
"""
import json
import math
import os
from fractions import Fraction

import numpy as np

from . import layout as L
from .manifest import InputError, _int, _load, _npy_name

CNN_OUTPUTS = ("modes", "residual")


def edge2_f32(edges_nm):
    """[RN32(e^2)] for the double values e: the exact square rounded once to float32. Not
    float32(e * e): the double product rounds first, and rounding twice can differ. Here the
    double square is rounded to odd with the sign of its exact error (as codegen/fma.py does for
    fmaf), which then rounds to float32 exactly as the real square would (53 >= 2 * 24 + 2)."""
    out = []
    for e in edges_nm:
        e = float(e)
        hi = e * e
        err = Fraction(e) ** 2 - Fraction(hi) if math.isfinite(hi) else Fraction(0)
        bits = np.array([hi], np.float64).view(np.int64)
        if err != 0 and (bits[0] & 1) == 0:
            bits = bits + (1 if err > 0 else -1)        # hi > 0: +1 is away from zero
        with np.errstate(over="ignore"):
            out.append(bits.view(np.float64).astype(np.float32)[0])
    return np.array(out, np.float32)


def _check_edges(edges, where):
    """One list of RSS edges (nm, doubles) -> its edge2 (float32 [B-1]): finite, > 0, strictly
    ascending, also once squared in float32. `where` names the list in the messages."""
    if not isinstance(edges, list) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in edges):
        raise InputError(f"{where} must be a list of numbers ([] for one gain table), not {edges!r}")
    for k, e in enumerate(edges):
        if not math.isfinite(e) or e <= 0:
            raise InputError(f"{where}[{k}] is {e!r}: edges must be finite and > 0 nm")
        if k and not e > edges[k - 1]:
            raise InputError(f"{where} must be strictly ascending: [{k - 1}] = {edges[k - 1]!r}, [{k}] = {e!r}")
    edge2 = edge2_f32(edges)
    for k, e2 in enumerate(edge2):
        if not np.isfinite(e2) or not e2 > 0 or (k and not e2 > edge2[k - 1]):
            raise InputError(f"{where}[{k}] = {edges[k]!r}: its square in float32 ({float(e2)!r}) is "
                             f"not finite, > 0 and above the previous edge's")
    return edge2


def flux_edges_f32(edges):
    """[RN32(f)] for the double values f: each rounded once to float32 (NumPy's conversion rounds
    to nearest, ties to even)."""
    with np.errstate(over="ignore"):
        return np.array([float(f) for f in edges], np.float64).astype(np.float32)


def _check_flux_edges(fe, where):
    """flux_scale_edges (1/ADU, doubles) -> float32 [F-1]: at least one, each finite and > 0, and
    their float32 values finite, > 0 and strictly ascending (the runtime compares in float32)."""
    if (not isinstance(fe, list) or not fe
            or any(isinstance(f, bool) or not isinstance(f, (int, float)) for f in fe)):
        raise InputError(f"{where} must be a non-empty list of numbers (F - 1 edges for F >= 2 flux bins), "
                         f"not {fe!r}")
    f32 = flux_edges_f32(fe)
    for k, f in enumerate(fe):
        if not math.isfinite(f) or f <= 0:
            raise InputError(f"{where}[{k}] is {f!r}: flux edges must be finite and > 0 (1/ADU)")
        if not np.isfinite(f32[k]) or not f32[k] > 0 or (k and not f32[k] > f32[k - 1]):
            raise InputError(f"{where}[{k}] = {f!r}: its float32 value ({float(f32[k])!r}) is not finite, > 0 "
                             f"and above the previous edge's")
    return f32


def _describe(edges):
    """A short account of a wrong rss_edges_nm for a one-line message."""
    if not isinstance(edges, list):
        return repr(edges)[:60]
    if not edges:
        return "an empty list"
    lists = sum(isinstance(e, list) for e in edges)
    kind = "lists" if lists == len(edges) else "numbers (a flat list)" if lists == 0 else "entries, not all lists"
    return f"{len(edges)} {kind}"


def load_linear_base(d, n_modes):
    """-> None when the manifest has no linear_base (and cnn_output is "modes" or absent), else a dict
    with n_modes, rss_edges_nm, edge2, gains, n_bins, n_flux_bins, flux_scale_edges, flux_edges,
    cnn_output. Without flux_scale_edges (n_flux_bins 1): rss_edges_nm a list, edge2 float32 [B-1],
    gains float32 [B, n], flux_edges None. With it (F >= 2 flux bins): rss_edges_nm F lists,
    edge2 float32 [F, B-1], gains float32 [F, B, n], flux_edges float32 [F-1] (RN32 of the edges).
    Checks the keys, the edges (finite, > 0, strictly ascending, also once squared or rounded in
    float32), the gains (shape, finite) and, for a residual network, n == n_modes."""
    mpath = os.path.join(d, "manifest.json")
    with open(mpath) as f:
        m = json.load(f)
    w = mpath
    out_kind = m.get("cnn_output", "modes")
    if out_kind not in CNN_OUTPUTS:
        raise InputError(f"{w}: cnn_output must be \"modes\" or \"residual\", not {out_kind!r}")
    lb = m.get("linear_base")
    if lb is None:
        if out_kind == "residual":
            raise InputError(f"{w}: cnn_output \"residual\" needs a linear_base (the estimate the network's "
                             f"output is added to)")
        return None
    lw = f"{w}: linear_base"
    if not isinstance(lb, dict):
        raise InputError(f"{lw} must be an object")
    keys = ("reconstructor", "n_modes", "rss_edges_nm", "flux_scale_edges", "gains")
    unknown = sorted(set(lb) - set(keys))
    if unknown:
        raise InputError(f"{lw}: unknown key {unknown[0]!r} (keys: {', '.join(keys)})")
    if lb.get("reconstructor") != "slopes":
        raise InputError(f"{lw}.reconstructor must be \"slopes\", not {lb.get('reconstructor')!r}")
    n = _int(lb.get("n_modes"), f"{lw}.n_modes")
    edges = lb.get("rss_edges_nm")
    nested = isinstance(edges, list) and any(isinstance(e, list) for e in edges)
    if "flux_scale_edges" not in lb:
        if nested:
            raise InputError(f"{lw}.rss_edges_nm is a list of lists (one per flux bin) but there is no "
                             f"linear_base.flux_scale_edges: give the flux edges, or one flat list of RSS edges")
        edge2 = _check_edges(edges, f"{lw}.rss_edges_nm")
        n_flux, flux_scale_edges, flux_edges = 1, [], None
        n_bins = len(edges) + 1
        shape = (n_bins, n)
        rss_edges = [float(e) for e in edges]
    else:
        flux_edges = _check_flux_edges(lb["flux_scale_edges"], f"{lw}.flux_scale_edges")
        flux_scale_edges = [float(f) for f in lb["flux_scale_edges"]]
        n_flux = len(flux_scale_edges) + 1
        if not isinstance(edges, list) or not all(isinstance(e, list) for e in edges) or len(edges) != n_flux:
            raise InputError(f"{lw}.rss_edges_nm must be a list of {n_flux} lists of RSS edges (one per flux bin: "
                             f"linear_base.flux_scale_edges has {n_flux - 1} edges), not {_describe(edges)}")
        if len({len(e) for e in edges}) != 1:
            raise InputError(f"{lw}.rss_edges_nm: every flux bin needs the same number of RSS edges, not "
                             f"{[len(e) for e in edges]}")
        edge2 = np.stack([_check_edges(e, f"{lw}.rss_edges_nm[{fb}]") for fb, e in enumerate(edges)]).astype(np.float32)
        n_bins = len(edges[0]) + 1
        shape = (n_flux, n_bins, n)
        rss_edges = [[float(x) for x in e] for e in edges]
    gains = _load(_npy_name(d, lb.get("gains"), f"{lw}.gains"), f"{lw}.gains", np.float32, shape=shape)
    if out_kind == "residual" and n != n_modes:
        raise InputError(f"{lw}.n_modes is {n} but the network predicts {n_modes} modes: a residual network's "
                         f"output is added mode by mode, so they must be equal")
    return {"n_modes": n, "rss_edges_nm": rss_edges, "edge2": edge2, "gains": gains, "n_bins": n_bins,
            "n_flux_bins": n_flux, "flux_scale_edges": flux_scale_edges, "flux_edges": flux_edges,
            "cnn_output": out_kind}


def plan_slopes_gc(base, calib, slopes_tables, arr, storage, ws_base, model_dir, calib_dir):
    """The slopes_gc program above ws_base (the end of the CNN's region). The LINEAR reads the
    first n rows of the slopes path's own table (`slopes_tables["R"]`, [n_blocks][n_in][16]): its
    first ceil(n / 16) blocks are exactly rows 0 .. 16 ceil(n / 16) - 1, so no second copy."""
    n = base["n_modes"]
    if n > calib["n_modes"]:
        raise InputError(f"{os.path.join(model_dir, 'manifest.json')}: linear_base.n_modes is {n} but the "
                         f"calibration {calib_dir} has {calib['n_modes']} modes")
    n_in = calib["reconstructor_slopes"].shape[1]
    nb = (n + L.LANES - 1) // L.LANES
    x_off = L.align(ws_base)
    lin_out = x_off + L.align(n_in)
    gain_out = L.align(lin_out + nb * L.LANES)
    end = gain_out + L.align(n)
    edges = base["rss_edges_nm"]
    nf, nbins = base["n_flux_bins"], base["n_bins"]
    fmt = lambda es: ", ".join(f"{e:g}" for e in es)  # noqa: E731
    if nf == 1:
        e2 = (arr.add("slopes_gc_edge2", base["edge2"], f"linear_base: RN32(rss_edges_nm^2), nm^2, edges {fmt(edges)} nm")
              if nbins > 1 else None)
        g = arr.add("slopes_gc_gains", base["gains"], f"linear_base gains: [{nbins}][{n}]")
        edge_note, fe = fmt(edges) or "none", None
    else:
        e2 = (arr.add("slopes_gc_edge2", base["edge2"],
                      f"linear_base: RN32(rss_edges_nm[fb][k]^2), nm^2, [{nf}][{nbins - 1}]; edges (nm) per flux bin: "
                      + "; ".join(fmt(e) for e in edges)) if nbins > 1 else None)
        g = arr.add("slopes_gc_gains", base["gains"], f"linear_base gains: [{nf}][{nbins}][{n}]")
        fe = arr.add("slopes_gc_flux_edges", base["flux_edges"],
                     f"linear_base: RN32(flux_scale_edges), 1/ADU (the slopes' flux scale, 1 / mean valid-pixel "
                     f"ADU), edges {fmt(base['flux_scale_edges'])}")
        edge_note = "; ".join(fmt(e) or "none" for e in edges)
    pre = {"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_SLOPES", "name": "preprocess_slopes", "torch": None,
           "in": 0, "out": x_off, "ref": slopes_tables["ref"], "valid": slopes_tables["valid"],
           "n_valid": calib["n_valid"], "scale": "0x1p+0f"}
    lin = {"tpl": "op_linear", "type": "PWFSREC_OP_LINEAR", "name": "reconstructor_slopes_gc", "torch": None,
           "in": x_off, "out": lin_out, "n_in": n_in, "n_out": n, "n_blocks": nb, "wtype": slopes_tables["wtype"],
           "w_rows16": slopes_tables["R"], "lin_bias": None,
           "note": f"rows 0..{n - 1} of reconstructor_slopes.npy (the first {nb} blocks of the slopes path's table)"}
    gain = {"tpl": "op_gain", "type": "PWFSREC_OP_GAIN", "name": "gain_schedule", "torch": None,
            "in": lin_out, "out": gain_out, "n_values": n, "n_bins": nbins, "edge2": e2, "gains": g,
            "edges": edge_note, "n_flux_bins": nf, "flux_edges": fe,
            "flux_edges_note": fmt(base["flux_scale_edges"]),
            "n_flux_name": f"{arr.prefix.upper()}_GAIN_FLUX_BINS", "n_bins_name": f"{arr.prefix.upper()}_GAIN_RSS_BINS"}
    return {"ops": [pre, lin, gain], "out": gain_out, "n_out": n, "end": end}


def plan_hybrid(gc, cnn):
    """slopes_gc's ops (above the CNN's region), the CNN's ops, then ADD into a fresh vector."""
    n = gc["n_out"]
    assert cnn["n_out"] == n
    add_out = L.align(gc["end"])
    add = {"tpl": "op_add", "type": "PWFSREC_OP_ADD", "name": "hybrid_add", "torch": None,
           "in": gc["out"], "in2": cnn["out"], "out": add_out, "n_values": n}
    return {"ops": gc["ops"] + cnn["ops"] + [add], "out": add_out, "n_out": n, "end": add_out + L.align(n)}
