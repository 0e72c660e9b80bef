"""The gain-scheduled linear base of a model (docs/model-format.md, `linear_base`, `cnn_output`) and
the two paths built on it (docs/arithmetic.md section 6):

- slopes_gc: PRE_SLOPES -> LINEAR (rows 0 .. n-1 of the calibration's reconstructor_slopes) -> GAIN;
- hybrid: the slopes_gc ops, then the CNN's ops, then ADD of the two n-mode vectors (a network
  trained on the residual of the gain-scheduled estimate, `cnn_output: "residual"`);
- hybrid_gated (with --gate-rss-nm): the hybrid's ops, then GATE between the slopes estimate (the
  LINEAR's output, which no later op overwrites) and the hybrid's output, by the slopes estimate's
  RSS (section 6b).

The manifest's linear_base is read and checked with the rest of the model (pwfs_formats), before
anything is written.
"""
import os
from fractions import Fraction

import numpy as np

from pwfs_formats.linear_base import CNN_OUTPUTS, edge2_f32, flux_edges_f32  # noqa: F401

from . import layout as L
from .emit import float_literal
from .manifest import InputError


def plan_slopes_gc(base, calib, slopes_tables, arr, storage, ws_base, model_dir, calib_dir):
    """The slopes_gc program above ws_base (the end of the CNN's region). The LINEAR reads the
    first n rows of the slopes path's own table (`slopes_tables["R"]`, [n_blocks][n_in][16]): its
    first ceil(n / 16) blocks are exactly rows 0 .. 16 ceil(n / 16) - 1, so no second copy."""
    n = base.n_modes
    if n > calib.n_modes:
        raise InputError(f"{os.path.join(model_dir, 'manifest.json')}: linear_base.n_modes is {n} but the "
                         f"calibration {calib_dir} has {calib.n_modes} modes")
    n_in = calib.reconstructor_slopes.shape[1]
    nb = (n + L.LANES - 1) // L.LANES
    x_off = L.align(ws_base)
    lin_out = x_off + L.align(n_in)
    gain_out = L.align(lin_out + nb * L.LANES)
    end = gain_out + L.align(n)
    edges = base.rss_edges_nm
    nf, nbins, ns = base.n_flux_bins, base.n_bins, base.n_shape_bins
    fmt = lambda es: ", ".join(f"{e:g}" for e in es)  # noqa: E731

    def add_flux_edges():
        # called where each layout adds its arrays, so the weights keep their order
        return (arr.add("slopes_gc_flux_edges", base.flux_edges,
                        f"linear_base: RN32(flux_scale_edges), 1/ADU (the slopes' flux scale, 1 / mean valid-pixel "
                        f"ADU), edges {fmt(base.flux_scale_edges)}") if nf > 1 else None)

    shape = None
    if ns > 1:
        fdim = f"[{nf}]" if nf > 1 else ""
        cells = edges if nf == 1 else [c for row in edges for c in row]
        e2 = (arr.add("slopes_gc_edge2", base.edge2,
                      f"linear_base: RN32(rss_edges_nm[fb][sb][k]^2), nm^2, {fdim}[{ns}][{nbins - 1}]; edges (nm) per "
                      f"(flux, shape) cell: " + "; ".join(fmt(e) or "none" for e in cells)) if nbins > 1 else None)
        g = arr.add("slopes_gc_gains", base.gains, f"linear_base gains: {fdim}[{ns}][{nbins}][{n}]")
        q = base.shape_edges if nf == 1 else [x for row in base.shape_edges for x in row]
        q2 = arr.add("slopes_gc_shape_edge2", base.shape_edge2,
                     f"linear_base: RN32(shape_edges^2), {fdim}[{ns - 1}] (shares of the RSS in modes "
                     f"{base.shape_from}..{n - 1}); edges {fmt(q)}")
        fe = add_flux_edges()
        edge_note = "; ".join(fmt(e) or "none" for e in cells)
        shape = {"n_shape_bins": ns, "shape_from": base.shape_from, "shape_edge2": q2,
                 "shape_edges_note": "; ".join(fmt(r) for r in base.shape_edges) if nf > 1 else fmt(q),
                 "n_shape_name": f"{arr.prefix.upper()}_GAIN_SHAPE_BINS",
                 "shape_from_name": f"{arr.prefix.upper()}_GAIN_SHAPE_FROM"}
    elif nf == 1:
        e2 = (arr.add("slopes_gc_edge2", base.edge2, f"linear_base: RN32(rss_edges_nm^2), nm^2, edges {fmt(edges)} nm")
              if nbins > 1 else None)
        g = arr.add("slopes_gc_gains", base.gains, f"linear_base gains: [{nbins}][{n}]")
        edge_note, fe = fmt(edges) or "none", None
    else:
        e2 = (arr.add("slopes_gc_edge2", base.edge2,
                      f"linear_base: RN32(rss_edges_nm[fb][k]^2), nm^2, [{nf}][{nbins - 1}]; edges (nm) per flux bin: "
                      + "; ".join(fmt(e) for e in edges)) if nbins > 1 else None)
        g = arr.add("slopes_gc_gains", base.gains, f"linear_base gains: [{nf}][{nbins}][{n}]")
        fe = add_flux_edges()
        edge_note = "; ".join(fmt(e) or "none" for e in edges)
    pre = {"tpl": "op_preprocess", "type": "PWFSREC_OP_PRE_SLOPES", "name": "preprocess_slopes", "torch": None,
           "in": 0, "out": x_off, "ref": slopes_tables["ref"], "valid": slopes_tables["valid"],
           "n_valid": calib.n_valid, "scale": "0x1p+0f"}
    lin = {"tpl": "op_linear", "type": "PWFSREC_OP_LINEAR", "name": "reconstructor_slopes_gc", "torch": None,
           "in": x_off, "out": lin_out, "n_in": n_in, "n_out": n, "n_blocks": nb, "wtype": slopes_tables["wtype"],
           "w_rows16": slopes_tables["R"], "lin_bias": None,
           "note": f"rows 0..{n - 1} of reconstructor_slopes.npy (the first {nb} blocks of the slopes path's table)"}
    gain = {"tpl": "op_gain", "type": "PWFSREC_OP_GAIN", "name": "gain_schedule", "torch": None,
            "in": lin_out, "out": gain_out, "n_values": n, "n_bins": nbins, "edge2": e2, "gains": g,
            "edges": edge_note, "n_flux_bins": nf, "flux_edges": fe,
            "flux_edges_note": fmt(base.flux_scale_edges),
            "n_flux_name": f"{arr.prefix.upper()}_GAIN_FLUX_BINS", "n_bins_name": f"{arr.prefix.upper()}_GAIN_RSS_BINS",
            "shape": shape}
    return {"ops": [pre, lin, gain], "out": gain_out, "n_out": n, "end": end}


def plan_hybrid(gc, cnn):
    """slopes_gc's ops (above the CNN's region), the CNN's ops, then ADD into a fresh vector."""
    n = gc["n_out"]
    assert cnn["n_out"] == n
    add_out = L.align(gc["end"])
    add = {"tpl": "op_add", "type": "PWFSREC_OP_ADD", "name": "hybrid_add", "torch": None,
           "in": gc["out"], "in2": cnn["out"], "out": add_out, "n_values": n}
    return {"ops": gc["ops"] + cnn["ops"] + [add], "out": add_out, "n_out": n, "end": add_out + L.align(n)}


def parse_gate(text):
    """--gate-rss-nm: "LO[,HI]" (nm) for every flux, or one "LO[,HI]" per flux bin of the linear
    base joined by ':' (brightest first); 0 < LO <= HI, finite; HI defaults to LO (a switch).
    -> tuple of (lo, hi) pairs."""
    pairs = []
    for part in str(text).split(":"):
        try:
            vals = [float(v) for v in part.split(",")]
        except ValueError:
            vals = []
        if len(vals) == 1:
            vals = vals * 2
        if len(vals) != 2 or not (0 < vals[0] <= vals[1] < float("inf")):
            raise InputError(f"--gate-rss-nm must be LO[,HI] in nm with 0 < LO <= HI, one pair or one per flux "
                             f"bin joined by ':', not {text!r}")
        pairs.append((vals[0], vals[1]))
    return tuple(pairs)


def rn32_fraction(q):
    """The float32 nearest to the exact positive rational q (ties to even)."""
    f = np.float32(float(q))                 # at most one float32 step from the answer
    cands = [np.nextafter(f, np.float32(0)), f, np.nextafter(f, np.float32(np.inf))]
    return min(cands, key=lambda c: (abs(Fraction(float(c)) - q), int(np.float32(c).view(np.uint32)) & 1))


def gate_constants(lo_nm, hi_nm):
    """(lo2, hi2, inv_span2) float32: RN32(lo^2), RN32(hi^2) (as the GAIN edges), and
    RN32(1 / (hi2 - lo2)) of the exact difference of those two float32 values (0 for a switch)."""
    lo2, hi2 = edge2_f32([lo_nm, hi_nm])
    if not (0 < lo2 <= hi2 < np.inf):
        raise InputError(f"--gate-rss-nm {lo_nm:g},{hi_nm:g}: the squared thresholds do not fit float32")
    if hi2 == lo2:
        return lo2, hi2, np.float32(0.0)
    return lo2, hi2, rn32_fraction(1 / (Fraction(float(hi2)) - Fraction(float(lo2))))


def gate_note(gate):
    return ":".join(f"{lo:g},{hi:g}" for lo, hi in gate)


def plan_gated(hybrid, gc, gate, base, arr):
    """The hybrid's ops, then GATE(in = the hybrid's output, in2 = the slopes_gc LINEAR's output),
    with one (lo, hi) pair, or one per flux bin of the linear base (its flux edges)."""
    n = hybrid["n_out"]
    lin = next(o for o in gc["ops"] if o["tpl"] == "op_linear")
    gain = next(o for o in gc["ops"] if o["tpl"] == "op_gain")
    nf = len(gate)
    if nf > 1 and nf != base.n_flux_bins:
        raise InputError(f"--gate-rss-nm {gate_note(gate)}: {nf} pairs, but the linear base has "
                         f"{base.n_flux_bins} flux bin(s): give one pair, or one per flux bin")
    consts = np.array([gate_constants(lo, hi) for lo, hi in gate], np.float32)     # [nf, 3]
    what = "per flux bin of the linear base, brightest first" if nf > 1 else "every flux"
    lo2 = arr.add("gate_lo2", consts[:, 0], f"hybrid_gated: RN32(lo_nm^2), nm^2, {what}: lo (nm) "
                  + ", ".join(f"{lo:g}" for lo, _ in gate))
    hi2 = arr.add("gate_hi2", consts[:, 1], f"hybrid_gated: RN32(hi_nm^2), nm^2: hi (nm) "
                  + ", ".join(f"{hi:g}" for _, hi in gate))
    inv = arr.add("gate_inv_span2", consts[:, 2], "hybrid_gated: RN32(1 / (hi2 - lo2)), 1/nm^2; 0 for a switch")
    out = L.align(hybrid["end"])
    op = {"tpl": "op_gate", "type": "PWFSREC_OP_GATE", "name": "hybrid_gate", "torch": None,
          "in": hybrid["out"], "in2": lin["out"], "out": out, "n_values": n, "note": gate_note(gate),
          "n_flux_bins": nf, "flux_edges": gain["flux_edges"] if nf > 1 else None,
          "lo2": lo2, "hi2": hi2, "inv_span2": inv}
    return {"ops": hybrid["ops"] + [op], "out": out, "n_out": n, "end": out + L.align(n)}
