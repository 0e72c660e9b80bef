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


def load_linear_base(d, n_modes):
    """-> None when the manifest has no linear_base (and cnn_output is "modes" or absent), else a dict
    with n_modes, rss_edges_nm (list), edge2 (float32 [B-1]), gains (float32 [B, n]), n_bins,
    cnn_output. Checks the keys, the edges (finite, > 0, strictly ascending, also once squared in
    float32), the gains (float32 [B, n], finite) and, for a residual network, n == n_modes."""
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
    unknown = sorted(set(lb) - {"reconstructor", "n_modes", "rss_edges_nm", "gains"})
    if unknown:
        raise InputError(f"{lw}: unknown key {unknown[0]!r} (keys: reconstructor, n_modes, rss_edges_nm, gains)")
    if lb.get("reconstructor") != "slopes":
        raise InputError(f"{lw}.reconstructor must be \"slopes\", not {lb.get('reconstructor')!r}")
    n = _int(lb.get("n_modes"), f"{lw}.n_modes")
    edges = lb.get("rss_edges_nm")
    if not isinstance(edges, list) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in edges):
        raise InputError(f"{lw}.rss_edges_nm must be a list of numbers ([] for one gain table), not {edges!r}")
    for k, e in enumerate(edges):
        if not math.isfinite(e) or e <= 0:
            raise InputError(f"{lw}.rss_edges_nm[{k}] is {e!r}: edges must be finite and > 0 nm")
        if k and not e > edges[k - 1]:
            raise InputError(f"{lw}.rss_edges_nm must be strictly ascending: [{k - 1}] = {edges[k - 1]!r}, "
                             f"[{k}] = {e!r}")
    edge2 = edge2_f32(edges)
    for k, e2 in enumerate(edge2):
        if not np.isfinite(e2) or not e2 > 0 or (k and not e2 > edge2[k - 1]):
            raise InputError(f"{lw}.rss_edges_nm[{k}] = {edges[k]!r}: its square in float32 ({float(e2)!r}) is "
                             f"not finite, > 0 and above the previous edge's")
    n_bins = len(edges) + 1
    gains = _load(_npy_name(d, lb.get("gains"), f"{lw}.gains"), f"{lw}.gains", np.float32, shape=(n_bins, n))
    if out_kind == "residual" and n != n_modes:
        raise InputError(f"{lw}.n_modes is {n} but the network predicts {n_modes} modes: a residual network's "
                         f"output is added mode by mode, so they must be equal")
    return {"n_modes": n, "rss_edges_nm": [float(e) for e in edges], "edge2": edge2, "gains": gains,
            "n_bins": n_bins, "cnn_output": out_kind}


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
    e2 = (arr.add("slopes_gc_edge2", base["edge2"],
                  f"linear_base: RN32(rss_edges_nm^2), nm^2, edges {', '.join(f'{e:g}' for e in edges)} nm")
          if base["n_bins"] > 1 else None)
    g = arr.add("slopes_gc_gains", base["gains"], f"linear_base gains: [{base['n_bins']}][{n}]")
    pre = {"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_SLOPES", "name": "preprocess_slopes", "torch": None,
           "in": 0, "out": x_off, "ref": slopes_tables["ref"], "valid": slopes_tables["valid"],
           "n_valid": calib["n_valid"], "scale": "0x1p+0f"}
    lin = {"tpl": "op_linear", "type": "PWFSREC_OP_LINEAR", "name": "reconstructor_slopes_gc", "torch": None,
           "in": x_off, "out": lin_out, "n_in": n_in, "n_out": n, "n_blocks": nb, "wtype": slopes_tables["wtype"],
           "w_rows16": slopes_tables["R"], "lin_bias": None,
           "note": f"rows 0..{n - 1} of reconstructor_slopes.npy (the first {nb} blocks of the slopes path's table)"}
    gain = {"tpl": "op_gain", "type": "PWFSREC_OP_GAIN", "name": "gain_schedule", "torch": None,
            "in": lin_out, "out": gain_out, "n_values": n, "n_bins": base["n_bins"], "edge2": e2, "gains": g,
            "edges": ", ".join(f"{e:g}" for e in edges) or "none"}
    return {"ops": [pre, lin, gain], "out": gain_out, "n_out": n, "end": end}


def plan_hybrid(gc, cnn):
    """slopes_gc's ops (above the CNN's region), the CNN's ops, then ADD into a fresh vector."""
    n = gc["n_out"]
    assert cnn["n_out"] == n
    add_out = L.align(gc["end"])
    add = {"tpl": "op_add", "type": "PWFSREC_OP_ADD", "name": "hybrid_add", "torch": None,
           "in": gc["out"], "in2": cnn["out"], "out": add_out, "n_values": n}
    return {"ops": gc["ops"] + cnn["ops"] + [add], "out": add_out, "n_out": n, "end": add_out + L.align(n)}
