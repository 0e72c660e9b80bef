"""Independent NumPy implementation of docs/arithmetic.md: the expected outputs of the C runtime.

It reads the model directory and the calibration directory itself (json + .npy) and shares no code
with the generator's layout transforms or the C kernels; only the exact fmaf emulation (fma.py).
Everything is vectorised over frames and outputs: each chain step is one fmaf over all outputs of
all frames at once, so a paper-size CNN frame takes seconds.
"""
import json
import math
import os
from fractions import Fraction

import numpy as np

from .fma import fma_odd, fmaf

# Status names, shared with runtime_c/include/pwfsrec.h (PWFSREC_<name>).
OK = "OK"
E_SATURATED = "E_SATURATED"
E_NO_FLUX = "E_NO_FLUX"
E_NONFINITE_INPUT = "E_NONFINITE_INPUT"
E_NONFINITE_OUTPUT = "E_NONFINITE_OUTPUT"


# (significand bits with the hidden one, smallest normal exponent, largest finite value) of the
# reduced storage formats: IEEE binary16 and bfloat16 (float32's exponent range, 8 bits).
STORAGE_FORMATS = {"fp16": (11, -14, 65504.0), "bf16": (8, -126, float(2.0 ** 128 - 2.0 ** 120))}


def round_to_format(x, p, emin, max_finite):
    """x (float32) rounded to nearest, ties to even, in the binary format (p, emin, max_finite), as
    float64; NaN where it would round to infinity.

    The golden model's own construction, unlike the generator's (NumPy's float16 cast, the bfloat16
    bit trick in pwfs_codegen/layout.py), so that the two agree only if both are right: the quantum q of
    x's binade (of the subnormal one below 2^emin) is a power of two, so x / q and n * q are exact
    in float64 and np.rint, which ties to even on the integer significand n, is the only rounding."""
    x = np.asarray(x, np.float64)
    _, e = np.frexp(x)                        # 2^(e-1) <= |x| < 2^e; e = 0 for zeros
    q = np.ldexp(1.0, np.maximum(e - 1, emin) - (p - 1))
    r = np.rint(x / q) * q                    # keeps the sign of a zero
    return np.where(np.abs(r) > max_finite, np.nan, r)


def round_storage(w, storage):
    """The contract's value of a weight stored as fp32, fp16 or bf16 (docs/arithmetic.md, section 2).
    Refuses (ValueError) a weight that is not finite or whose stored value would be infinite."""
    w = np.asarray(w, np.float32)
    if storage not in ("fp32",) + tuple(STORAGE_FORMATS):
        raise ValueError(f"unknown storage {storage!r}")
    if not np.all(np.isfinite(w)):
        raise ValueError("a weight is NaN or infinite")
    if storage == "fp32":
        return w
    r = round_to_format(w, *STORAGE_FORMATS[storage])
    if np.isnan(r).any():
        raise ValueError(f"a weight rounds to infinity in {storage}: outside its finite range")
    return r.astype(np.float32)               # exact: every fp16 / bf16 value is a float32


def lane_sum_f64(v):
    """The 8-lane float64 sum of section 3 over the last axis (sequential within each lane)."""
    v = np.asarray(v, np.float64)
    n = v.shape[-1]
    lanes = np.zeros(v.shape[:-1] + (8,), np.float64)
    pad = (-n) % 8
    vv = np.concatenate([v, np.zeros(v.shape[:-1] + (pad,))], axis=-1).reshape(v.shape[:-1] + (-1, 8))
    for k in range(vv.shape[-2]):               # sequential in p within each lane; +0.0 pads change nothing
        lanes = lanes + vv[..., k, :]
    l0, l1, l2, l3, l4, l5, l6, l7 = (lanes[..., i] for i in range(8))
    return ((l0 + l1) + (l2 + l3)) + ((l4 + l5) + (l6 + l7))


def linear_chain(w, v, bias=None):
    """out[n, o] = fma chain over i of w[o, i] * v[n, i], from bias[o] or +0 (section 4)."""
    w = np.asarray(w, np.float32)
    v = np.asarray(v, np.float32)
    n_out, n_in = w.shape
    wt = np.ascontiguousarray(w.T)               # column i contiguous
    acc = np.zeros((v.shape[0], n_out), np.float32)
    if bias is not None:
        acc[:] = np.asarray(bias, np.float32)[None, :]
    for i in range(n_in):
        acc = fmaf(wt[i][None, :], v[:, i][:, None], acc)
    return acc


def conv2d_chain(x, w, bias, padding):
    """x [N, Cin, H, W] -> [N, Cout, H, W]; one fma chain per output in (ci, ky, kx) order."""
    n, cin, h, wd = x.shape
    cout, cin2, k, k2 = w.shape
    assert cin == cin2 and k == k2 and padding == (k - 1) // 2
    xp = np.zeros((n, cin, h + 2 * padding, wd + 2 * padding), np.float32)
    xp[:, :, padding:padding + h, padding:padding + wd] = x
    acc = np.zeros((n, cout, h, wd), np.float32)
    if bias is not None:
        acc[:] = np.asarray(bias, np.float32)[None, :, None, None]
    for ci in range(cin):
        for ky in range(k):
            for kx in range(k):
                acc = fmaf(w[:, ci, ky, kx][None, :, None, None],
                           xp[:, ci, ky:ky + h, kx:kx + wd][:, None, :, :], acc)
    return acc


# -- the bf16 convolutions (docs/arithmetic.md section 4b) -------------------------------------------
TWO_M126 = 2.0 ** -126            # the smallest normal float32: the flush threshold of S and of bf16()
_SCALE_UP = 2.0 ** 64             # moves every s_odd >= 2^-190 into float32's normal range (exact)


def round_bf16(x):
    """bf16 value (as float32) of float32 x, by pwfsrec_f32_to_bf16's rule: a subnormal (or zero) x
    to a zero of its sign, else round to nearest, ties to even, at 8 significant bits, to infinity
    past the largest bf16 (2^128 - 2^120); NaN stays NaN (its payload is not modelled: a NaN in a
    hidden layer is zeroed by the next ReLU, and a NaN output is E_NONFINITE_OUTPUT).

    The golden model's own construction, apart from the generator's integer rounding of the bit
    pattern (pwfs_codegen/layout.py): the quantum 2^(e-8) of x's binade is a power of two, so x / q
    and n * q are exact in float64 and np.rint (ties to even) is the only rounding."""
    with np.errstate(over="ignore", invalid="ignore"):
        x = np.asarray(x, np.float32).astype(np.float64)          # (a signalling NaN warns here)
        _, e = np.frexp(x)                    # 2^(e-1) <= |x| < 2^e
        q = np.ldexp(1.0, e - 8)
        r = np.rint(x / q) * q
        r = np.where(np.abs(r) >= 2.0 ** 128, np.copysign(np.inf, x), r)
        r = np.where(np.abs(x) < TWO_M126, np.copysign(0.0, x), r)
        r = np.where(np.isinf(x), x, r)
        return r.astype(np.float32)           # exact: every bf16 value is a float32


def round_bf16_weights(w, what="weight"):
    """round_bf16 of finite weights; ValueError where one rounds to infinity (the generator refuses it)."""
    r = round_bf16(w)
    if not np.all(np.isfinite(np.asarray(w, np.float32))):
        raise ValueError(f"a {what} is NaN or infinite")
    if np.isinf(r).any():
        raise ValueError(f"a {what} rounds to infinity in bf16")
    return r


def flush_subnormal(v):
    """float32 v with subnormals replaced by +0 (the bf16 conv's bias: the accumulator of S is never
    subnormal, docs/arithmetic.md section 4b); zeros keep their sign."""
    v = np.asarray(v, np.float32)
    return np.where((v != 0) & (np.abs(v.astype(np.float64)) < TWO_M126), np.float32(0), v).astype(np.float32)


def bf16_step(acc, w, x):
    """S(acc + w x) for float32 arrays (broadcast): the exact sum rounded to nearest even at 24 bits
    with an unbounded exponent, then a zero of its sign when that is below 2^-126 in magnitude.

    From fma_odd's s_odd (the exact sum rounded to odd at 53 bits): its unbounded 24-bit rounding is
    float32(s_odd * 2^64) / 2^64 (a power-of-two scaling is exact; below 2^-190 the scaled value is
    subnormal and its rounding coarser, but anything there is tiny either way). Where that is not
    tiny it lies in float32's normal range or overflows, where float32(s_odd) is the same rounding."""
    s = fma_odd(w, x, acc)
    with np.errstate(over="ignore", invalid="ignore"):
        unbounded = (s * _SCALE_UP).astype(np.float32).astype(np.float64) / _SCALE_UP
        tiny = np.abs(unbounded) < TWO_M126
        return np.where(tiny, np.copysign(0.0, s), s).astype(np.float32)


def conv2d_chain_bf16(x, w, bias, padding):
    """The bf16 chain (section 4b): x [N, Cin, H, W] and w [Cout, Cin, k, k] bf16 values (float32),
    bias [Cout] float32 or None -> [N, Cout, H, W] float32. acc = bias (subnormal -> +0) or +0; for
    channel pair j in order, ky, kx: acc = S(acc + w[2j+1] x[2j+1]), then S(acc + w[2j] x[2j]); an odd
    Cin gets a +0 weight and +0 value channel whose steps are taken like the others."""
    n, cin, h, wd = x.shape
    cout, cin2, k, k2 = w.shape
    assert cin == cin2 and k == k2 and padding == (k - 1) // 2
    cin_even = cin + cin % 2
    xp = np.zeros((n, cin_even, h + 2 * padding, wd + 2 * padding), np.float32)
    xp[:, :cin, padding:padding + h, padding:padding + wd] = x
    wp = np.zeros((cout, cin_even, k, k), np.float32)
    wp[:, :cin] = w
    acc = np.zeros((n, cout, h, wd), np.float32)
    if bias is not None:
        acc[:] = flush_subnormal(bias)[None, :, None, None]
    for j in range(cin_even // 2):
        for ky in range(k):
            for kx in range(k):
                for ci in (2 * j + 1, 2 * j):          # the odd channel first
                    acc = bf16_step(acc, wp[:, ci, ky, kx][None, :, None, None],
                                    xp[:, ci, ky:ky + h, kx:kx + wd][:, None, :, :])
    return acc


def dilate_chebyshev(mask, r):
    """Pixels within Chebyshev distance r of a True pixel of `mask` (bool [H, W]), inside the image:
    a box sum of width 2r + 1 along each axis in turn (prefix sums), positive where any is True."""
    out = np.asarray(mask, bool)
    for axis in (0, 1):
        n = out.shape[axis]
        c = np.cumsum(out.astype(np.int64), axis=axis)
        c = np.concatenate([np.zeros_like(c.take([0], axis=axis)), c], axis=axis)   # c[i] = sum of [0, i)
        i = np.arange(n)
        hi, lo = np.minimum(i + r + 1, n), np.maximum(i - r, 0)
        out = (c.take(hi, axis=axis) - c.take(lo, axis=axis)) > 0
    return out


def rn32_exact(q):
    """float32 nearest to the exact rational q >= 0 (ties to even), by integer arithmetic: a
    significand of 24 bits (fewer below 2^-126, subnormals), rounded once. Inf past the range."""
    q = Fraction(q)
    if q == 0:
        return np.float32(0.0)
    e = q.numerator.bit_length() - q.denominator.bit_length()     # 2^(e-1) < q < 2^(e+1)
    if q >= Fraction(2) ** e:
        e += 1
    e = max(e, -125)                     # q < 2^e; the unit of the 24-bit significand is 2^(e-24)
    scaled = q / Fraction(2) ** (e - 24)
    m = scaled.numerator // scaled.denominator
    rem = scaled - m
    if rem > Fraction(1, 2) or (rem == Fraction(1, 2) and m % 2 == 1):
        m += 1
    with np.errstate(over="ignore"):
        return np.float32(math.ldexp(m, e - 24)) if e - 24 <= 104 else np.float32(np.inf)


def edge_squares(edges_nm):
    """edge2[k] = RN32(e_k^2), the exact square of the double e_k rounded once (section 6)."""
    return np.array([rn32_exact(Fraction(float(e)) ** 2) for e in edges_nm], np.float32)


def _squares_nested(edges):
    """edge_squares over the innermost lists of nested lists of edges, as a float32 array of their
    shape (every list at one level the same length)."""
    if edges and isinstance(edges[0], list):
        rows = [_squares_nested(e) for e in edges]
        return np.stack(rows).astype(np.float32) if rows else np.zeros(0, np.float32)
    return edge_squares(edges)


def rss2_chain(v):
    """rss2 of GAIN and GATE (sections 6, 6b) per row of v [N, n]: the fma chain of v[i]^2 from +0."""
    rss2 = np.zeros(v.shape[0], np.float32)
    for i in range(v.shape[1]):
        rss2 = fmaf(v[:, i], v[:, i], rss2)
    return rss2


def flux_bin(flux_scale, flux_edges):
    """The flux bin of GAIN and GATE per frame: #{k : flux_scale >= flux_edges[k]} in float32 (a NaN
    scale compares false: bin 0)."""
    fe = np.asarray(flux_edges, np.float32).reshape(-1)
    sc = np.asarray(flux_scale, np.float32).reshape(-1)
    with np.errstate(invalid="ignore"):
        return (sc[:, None] >= fe[None, :]).sum(axis=1).astype(np.int64)


def gain_schedule(v, edge2, gains, flux_scale=None, flux_edges=None, shape_from=None, shape_edge2=None):
    """GAIN (section 6) over the rows of v [N, n]. Without flux edges: edge2 [B-1], gains [B, n].
    With them: flux_scale [N] (the slopes' f32 inv_n of each frame, 1 / mean valid-pixel ADU),
    flux_edges [F-1], edge2 [F, B-1], gains [F, B, n], and fb = #{k : flux_scale >= flux_edges[k]}
    (a NaN scale compares false: bin 0). rss2 = fma chain of v[i]^2 from +0 in increasing i,
    bin = #{k : rss2 >= edge2[fb][k]}, out = RN32(gains[fb][bin] * v).
    With a shape axis (shape_from K, shape_edge2 [F, S-1] or [S-1]; edge2 then [F, S, B-1] or
    [S, B-1], gains [F, S, B, n] or [S, B, n]): hi2 = fma chain of v[i]^2 from +0 over i >= K,
    sb = #{j : hi2 >= RN32(shape_edge2[fb][j] * rss2)}, the cell fb * S + sb takes fb's place.
    -> (out [N, n], table [N]: cell * B + bin, cell = fb without a shape axis)."""
    v = np.asarray(v, np.float32)
    rss2 = rss2_chain(v)
    g = np.asarray(gains, np.float32)
    if flux_edges is None:
        g = g[None]
        fb = np.zeros(v.shape[0], np.int64)
    else:
        fb = flux_bin(flux_scale, flux_edges)
    n_flux = g.shape[0]
    cell = fb
    if shape_edge2 is not None:
        n_shape = g.shape[1]
        q2 = np.asarray(shape_edge2, np.float32).reshape(n_flux, n_shape - 1)
        hi2 = rss2_chain(v[:, int(shape_from):])
        with np.errstate(over="ignore", invalid="ignore"):
            t = np.multiply(q2[fb], rss2[:, None], dtype=np.float32)      # RN32(q2 * rss2), one rounding
            sb = (hi2[:, None] >= t).sum(axis=1)
        cell = fb * n_shape + sb
        g = g.reshape(n_flux * n_shape, g.shape[2], g.shape[3])
    n_bins = g.shape[1]
    e2 = np.asarray(edge2, np.float32).reshape(g.shape[0], n_bins - 1)
    with np.errstate(invalid="ignore"):
        b = (rss2[:, None] >= e2[cell]).sum(axis=1) if n_bins > 1 else np.zeros(v.shape[0], np.int64)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.multiply(g[cell, b], v, dtype=np.float32)
    return out, cell * n_bins + b


def gate_constants(lo_nm, hi_nm):
    """Section 6b: lo2 = RN32(lo^2), hi2 = RN32(hi^2) of the doubles, inv_span2 = RN32(1 / (hi2 - lo2))
    of the exact difference of the two float32 values, 0 when they are equal (a switch)."""
    lo2, hi2 = edge_squares([lo_nm, hi_nm])
    inv = np.float32(0.0) if hi2 == lo2 else rn32_exact(1 / (Fraction(float(hi2)) - Fraction(float(lo2))))
    return lo2, hi2, inv


def gate(net, lin, lo2, hi2, inv_span2):
    """GATE (section 6b) over the rows of net, lin [N, n], with each row's thresholds lo2, hi2,
    inv_span2 [N] (its flux bin's): rss2 = fma chain of lin[i]^2 from +0; out = lin where
    rss2 < lo2, net where rss2 >= hi2, else fmaf(w, RN32(net - lin), lin) with
    w = RN32(RN32(rss2 - lo2) * inv_span2). -> (out [N, n], w [N])."""
    net = np.asarray(net, np.float32)
    lin = np.asarray(lin, np.float32)
    lo2, hi2, inv_span2 = (np.asarray(a, np.float32) for a in (lo2, hi2, inv_span2))
    rss2 = rss2_chain(lin)
    with np.errstate(over="ignore", invalid="ignore"):
        w = np.multiply(np.subtract(rss2, lo2, dtype=np.float32), inv_span2, dtype=np.float32)
        d = np.subtract(net, lin, dtype=np.float32)
        blend = fmaf(np.broadcast_to(w[:, None], d.shape).astype(np.float32), d, lin)
    below = rss2 < lo2
    above = rss2 >= hi2
    out = np.where(below[:, None], lin, np.where(above[:, None], net, blend)).astype(np.float32)
    w = np.where(below, np.float32(0), np.where(above, np.float32(1), w)).astype(np.float32)
    return out, w


def flux_plane_value(scale, flux_k, flux_max):
    """The flux plane's value per frame (section 3 step 6) from the frames' f32 CNN scale (step 3):
    v = sqrtf(RN32(scale * flux_k)), then (v < flux_max) ? v : flux_max. NumPy's float32 multiply and
    sqrt are the correctly rounded IEEE operations, as the C ones are."""
    scale = np.asarray(scale, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.sqrt(np.multiply(scale, np.float32(flux_k), dtype=np.float32), dtype=np.float32)
    return np.where(v < np.float32(flux_max), v, np.float32(flux_max)).astype(np.float32)


def relu(v):
    v = np.asarray(v, np.float32)
    return np.where(v > 0, v, np.float32(0.0)).astype(np.float32)


class Golden:
    """Expected outputs for one model directory and/or one calibration directory."""

    def __init__(self, model_dir=None, calib_dir=None, storage="fp32", saturation_adu=65535, conv_precision="fp32",
                 gate_rss_nm=None):
        """gate_rss_nm: the generator's --gate-rss-nm as (lo, hi) nm pairs, one or one per flux bin of
        the linear base, for hybrid_gated."""
        self.gate_rss_nm = None if gate_rss_nm is None else tuple((float(lo), float(hi)) for lo, hi in gate_rss_nm)
        if conv_precision not in ("fp32", "bf16"):
            raise ValueError(f"conv_precision must be fp32 or bf16, not {conv_precision!r}")
        self.storage = storage
        self.conv_precision = conv_precision
        self.saturation_adu = int(saturation_adu)
        self.model = None
        self.linear_base, self.cnn_output, self.flux = None, "modes", None
        if model_dir is not None:
            with open(os.path.join(model_dir, "manifest.json")) as f:
                self.model = json.load(f)
            self.model_dir = model_dir
            i0 = np.load(os.path.join(model_dir, self.model["preprocess"]["reference_frame"]))
            s0 = math.fsum(i0.astype(np.float64).reshape(-1))
            scale = float(self.model["preprocess"]["scale"])
            self.cnn_scale = np.float32(scale)
            self.ref_cnn = ((scale * i0.astype(np.float64)) / s0).astype(np.float32)
            self.cnn_output = self.model.get("cnn_output", "modes")
            fc = self.model["input"].get("flux_channel")
            # section 2: flux_k = RN32(RN64(F / scale_cnn)), flux_max = RN32(M), from the JSON doubles
            self.flux = None if fc is None else {
                "k": np.float32(float(fc["reference_total_adu"]) / scale), "max": np.float32(float(fc["max"]))}
            lb = self.model.get("linear_base")
            self.linear_base = None if lb is None else {
                "n": int(lb["n_modes"]), "gains": np.load(os.path.join(model_dir, lb["gains"])).astype(np.float32)}
            if lb is not None and "flux_scale_edges" in lb:
                # section 6: flux_edge[k] = RN32(f_k) of the JSON doubles; one edge2 row per flux bin
                self.linear_base["flux_edges"] = np.array([np.float32(float(f)) for f in lb["flux_scale_edges"]],
                                                          np.float32)
            elif lb is not None:
                self.linear_base["flux_edges"] = None
            if lb is not None:
                # edge2 = RN32(e^2) with the shape of rss_edges_nm ([F][S][B-1], [F][B-1], [S][B-1] or
                # [B-1]); shape_edge2 = RN32(q^2) of shape_edges likewise, or None without the keys.
                # Read here from the JSON itself, not through pwfs_formats, so the two readers agree only
                # if both are right.
                self.linear_base["edge2"] = _squares_nested(lb["rss_edges_nm"])
                self.linear_base["shape_from"] = int(lb["shape_from_mode"]) if "shape_edges" in lb else None
                self.linear_base["shape_edge2"] = (_squares_nested(lb["shape_edges"]) if "shape_edges" in lb
                                                   else None)
        self.calib = None
        if calib_dir is not None:
            ld = lambda n: np.load(os.path.join(calib_dir, n + ".npy"))  # noqa: E731
            i0 = ld("reference_frame")
            s0 = math.fsum(i0.astype(np.float64).reshape(-1))
            self.calib = {
                "ref_frame": (i0.astype(np.float64) / s0).astype(np.float32),
                "valid": ld("valid_pixels").astype(np.int64),
                "ref_slopes": ld("reference_slopes").astype(np.float32),
                "R_slopes": round_storage(ld("reconstructor_slopes"), storage),
                "R_frame": round_storage(ld("reconstructor_frame"), storage),
            }

    def _tensor(self, name):
        return np.load(os.path.join(self.model_dir, name))

    def supports(self):
        """{layer index: bool [H, W]} for every conv2d: the pixels of its output that the model's
        output depends on (docs/arithmetic.md section 4), the same for all its channels. The tensor
        layers run up to the first pupil_gather or linear; a gather needs the pixels it reads (of
        any channel), a linear reading the tensor flattened needs every pixel, and going back
        through a conv with padding P dilates the set by P (Chebyshev), clipped to the image."""
        m = self.model
        h, w = m["input"]["height"], m["input"]["width"]
        layers = m["layers"]
        end = next(i for i, L in enumerate(layers) if L["type"] in ("pupil_gather", "linear"))
        need = np.ones((h, w), bool)
        if layers[end]["type"] == "pupil_gather":
            flat = self._tensor(layers[end]["indices"]).astype(np.int64) % (h * w)
            need = np.zeros((h, w), bool)
            need[flat // w, flat % w] = True
        out = {}
        for i in range(end - 1, -1, -1):
            if layers[i]["type"] == "conv2d":
                out[i] = need
                need = dilate_chebyshev(need, int(layers[i]["padding"]))
        return out

    # -- section 3 -------------------------------------------------------------------------------
    def _check_u16(self, frames):
        frames = np.asarray(frames)
        assert frames.dtype == np.uint16
        flat = frames.reshape(frames.shape[0], -1)
        status = np.full(frames.shape[0], OK, dtype=object)
        total = flat.astype(np.uint64).sum(axis=1)
        status[total == 0] = E_NO_FLUX
        status[(flat >= self.saturation_adu).any(axis=1)] = E_SATURATED     # checked first
        return flat, total, status

    def preprocess(self, frames, scale, ref):
        """x [N, H*W] float32 and status [N] for uint16 or float32 frames (section 3 steps 1-4)."""
        x, _, status = self.preprocess_scaled(frames, scale, ref)
        return x, status

    def preprocess_scaled(self, frames, scale, ref):
        """preprocess, with the frames' f32 scale of step 3 too: (x, scale [N] (0 where refused), status)."""
        frames = np.asarray(frames)
        if frames.dtype == np.uint16:
            flat, total, status = self._check_u16(frames)
            ftotal = total.astype(np.float32)           # RN32 of the exact integer (< 2^53 here)
            pix = flat.astype(np.float32)
        else:
            assert frames.dtype == np.float32
            pix = frames.reshape(frames.shape[0], -1)
            status = np.full(frames.shape[0], OK, dtype=object)
            finite = np.isfinite(pix).all(axis=1)
            with np.errstate(invalid="ignore", over="ignore"):
                ftotal = lane_sum_f64(np.where(finite[:, None], pix, 0)).astype(np.float32)
            bad_total = ~np.isfinite(ftotal) | (ftotal <= 0)
            status[bad_total] = E_NO_FLUX
            status[~finite] = E_NONFINITE_INPUT
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            sc = (np.float32(scale) / ftotal).astype(np.float32)
        if frames.dtype == np.float32:
            status[(status == OK) & ~np.isfinite(sc)] = E_NO_FLUX
        ok = status == OK
        sc = np.where(ok, sc, np.float32(0))
        x = fmaf(np.where(ok[:, None], pix, 0).astype(np.float32), sc[:, None], -ref.reshape(1, -1))
        return x, sc, status

    def flux_values(self, frames):
        """The flux plane's value [N] (float32, section 3 step 6; 0 for a refused frame) and status [N]."""
        assert self.flux is not None, "the model has no input.flux_channel"
        _, sc, status = self.preprocess_scaled(frames, self.cnn_scale, self.ref_cnn)
        v = flux_plane_value(sc, self.flux["k"], self.flux["max"])
        return np.where(status == OK, v, np.float32(0)).astype(np.float32), status

    # -- paths --------------------------------------------------------------------------------------
    def _finish(self, y, status):
        bad = (status == OK) & ~np.isfinite(y).all(axis=1)
        status[bad] = E_NONFINITE_OUTPUT
        return y, status

    def has_path(self, path):
        """Whether the generator makes this path for the model and calibration given."""
        lb = self.model is not None and self.linear_base is not None and self.calib is not None
        return {"cnn": self.model is not None, "slopes": self.calib is not None, "frame": self.calib is not None,
                "slopes_gc": lb, "hybrid": lb and self.cnn_output == "residual",
                "hybrid_gated": lb and self.cnn_output == "residual" and self.gate_rss_nm is not None}[path]

    def cnn_raw(self, frames, upto=None):
        """The network's output [N, n_modes] and status [N] before the output check (section 7)."""
        m = self.model
        x_all, sc_all, status = self.preprocess_scaled(frames, self.cnn_scale, self.ref_cnn)
        keep = np.flatnonzero(status == OK)          # failed frames cost nothing
        x = x_all[keep]
        n = x.shape[0]
        h, w = m["input"]["height"], m["input"]["width"]
        if m["input"]["layout"] == "full":
            t = x.reshape(n, 1, h, w)
        else:
            hh, ww = 2 * h, 2 * w
            t = x.reshape(n, 2, h, 2, w).transpose(0, 1, 3, 2, 4).reshape(n, 4, h, w)
            assert hh * ww == x.shape[1]
        if self.flux is not None:                    # step 6: one more plane, the last channel
            v = flux_plane_value(sc_all[keep], self.flux["k"], self.flux["max"])
            t = np.concatenate([t, np.broadcast_to(v[:, None, None, None], (n, 1, h, w))], axis=1)
        assert t.shape[1] == m["input"]["channels"]
        layers = m["layers"] if upto is None else m["layers"][:upto]
        support = self.supports()
        after_conv = False                  # with bf16: every conv after the first is a bf16 conv
        for li, L in enumerate(layers):
            kind = L["type"]
            if kind == "conv2d":
                b = self._tensor(L["bias"]) if L.get("bias") else None
                if self.conv_precision == "bf16" and after_conv:
                    # section 4b: the conv before stored this tensor as bf16 (after its ReLU, with
                    # which the rounding commutes); the first conv keeps the fp32 chain on the frame
                    wgt = round_bf16_weights(self._tensor(L["weight"]), f"{L['name']} weight")
                    t = conv2d_chain_bf16(round_bf16(t), wgt, b, L["padding"])
                else:
                    t = conv2d_chain(t, self._tensor(L["weight"]), b, L["padding"])
                after_conv = True
                # computed densely, but only the support is defined: zero elsewhere, which changes no
                # output since nothing the output depends on reads there (section 4)
                t = np.where(support[li][None, None], t, np.float32(0)).astype(np.float32)
            elif kind == "relu":
                t = relu(t)
            elif kind == "pupil_gather":
                t = t.reshape(n, -1)[:, self._tensor(L["indices"]).astype(np.int64)]
            elif kind == "linear":
                b = self._tensor(L["bias"]) if L.get("bias") else None
                wgt = round_storage(self._tensor(L["weight"]), self.storage)
                t = linear_chain(wgt, t.reshape(n, -1), b)
            else:
                raise ValueError(f"unknown layer type {kind}")
        if upto is not None:
            return t, status[keep]
        y = np.zeros((x_all.shape[0], m["n_modes"]), np.float32)
        y[keep] = t
        return y, status

    def cnn(self, frames, upto=None):
        """modes [N, n_modes] float32, status [N]; `upto` stops after that many layers (debugging:
        a conv's output is then zero outside its support, see supports(); with bf16 convs it is the
        value before the bf16 rounding of the store, which the next conv applies)."""
        if upto is not None:
            return self.cnn_raw(frames, upto)
        return self._finish(*self.cnn_raw(frames))

    def frame(self, frames):
        c = self.calib
        x, status = self.preprocess(frames, np.float32(1.0), c["ref_frame"])
        return self._finish(linear_chain(c["R_frame"], x), status)

    def slopes_vector(self, frames):
        """s [N, 2 n_valid] and status (section 5)."""
        s, _, status = self.slopes_vector_scaled(frames)
        return s, status

    def slopes_vector_scaled(self, frames):
        """slopes_vector, with each frame's f32 inv_n of step 3 too (0 where refused): (s, inv_n, status)."""
        c = self.calib
        v = c["valid"]
        n_valid = v.shape[1]
        frames = np.asarray(frames)
        if frames.dtype == np.uint16:
            flat, _, status = self._check_u16(frames)
            a = [flat[:, v[k]].astype(np.int64) for k in range(4)]
            ssum = sum(ak.sum(axis=1) for ak in a)
            status[(status == OK) & (ssum == 0)] = E_NO_FLUX
            with np.errstate(divide="ignore"):
                inv_n = (np.float32(n_valid) / ssum.astype(np.float32)).astype(np.float32)
            nx = (a[0] - a[1] + a[3] - a[2]).astype(np.float32)
            ny = (a[0] - a[3] + a[1] - a[2]).astype(np.float32)
        else:
            flat = frames.reshape(frames.shape[0], -1).astype(np.float32)
            status = np.full(frames.shape[0], OK, dtype=object)
            finite = np.isfinite(flat).all(axis=1)
            flat = np.where(finite[:, None], flat, 0).astype(np.float32)
            a = [flat[:, v[k]] for k in range(4)]
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                fs = lane_sum_f64(np.concatenate(a, axis=1)).astype(np.float32)
                inv_n = (np.float32(n_valid) / fs).astype(np.float32)
                nx = ((a[0] - a[1]) + a[3]) - a[2]
                ny = ((a[0] - a[3]) + a[1]) - a[2]
            bad = ~np.isfinite(fs) | (fs <= 0) | ~np.isfinite(inv_n)
            status[bad] = E_NO_FLUX
            status[~finite] = E_NONFINITE_INPUT
        ok = status == OK
        inv_n = np.where(ok, inv_n, np.float32(0)).astype(np.float32)
        num = np.where(ok[:, None], np.concatenate([nx, ny], axis=1), 0).astype(np.float32)
        s = fmaf(num, inv_n[:, None], -c["ref_slopes"][None, :])
        return s, inv_n, status

    def slopes(self, frames):
        s, status = self.slopes_vector(frames)
        return self._finish(linear_chain(self.calib["R_slopes"], s), status)

    def slopes_gc_raw(self, frames):
        """Section 6 before the output check: the first n rows of R_slopes, then GAIN. -> (y, status)."""
        y, _, status = self.slopes_gc_tables(frames)
        return y, status

    def slopes_gc_tables(self, frames):
        """slopes_gc_raw, with the gain table each frame used (fb * B + bin): (y, table, status). The
        flux bin comes from the slopes' own inv_n, the frame's 1 / mean valid-pixel flux."""
        lb = self.linear_base
        s, inv_n, status = self.slopes_vector_scaled(frames)
        lin = linear_chain(self.calib["R_slopes"][: lb["n"]], s)
        y, table = gain_schedule(lin, lb["edge2"], lb["gains"], inv_n, lb["flux_edges"], lb["shape_from"],
                                 lb["shape_edge2"])
        return y, table, status

    def slopes_gc(self, frames):
        y, status = self.slopes_gc_raw(frames)
        return self._finish(y, status)

    def hybrid(self, frames):
        """slopes_gc + cnn (one f32 add per mode); the status is the first failure in program order
        (the slopes' checks, then the CNN's), and only the sum is checked for non-finite values."""
        base, st_lin = self.slopes_gc_raw(frames)
        cnn, st_cnn = self.cnn_raw(frames)
        status = np.where(st_lin != OK, st_lin, st_cnn).astype(object)
        with np.errstate(over="ignore", invalid="ignore"):
            y = np.add(base, cnn, dtype=np.float32)
        y = np.where((status == OK)[:, None], y, np.float32(0)).astype(np.float32)
        return self._finish(y, status)

    def hybrid_gated_w(self, frames):
        """hybrid_gated (section 6b) with the gate's weight per frame: (y, status, w). lin is the
        slopes_gc LINEAR's output (the first n rows of R_slopes on the slopes vector), net the hybrid's
        sum; the status is the hybrid's, and only the gate's output is checked."""
        lb = self.linear_base
        s, inv_n, st_lin = self.slopes_vector_scaled(frames)
        lin = linear_chain(self.calib["R_slopes"][: lb["n"]], s)
        base, _ = gain_schedule(lin, lb["edge2"], lb["gains"], inv_n, lb["flux_edges"], lb["shape_from"],
                                lb["shape_edge2"])
        cnn, st_cnn = self.cnn_raw(frames)
        status = np.where(st_lin != OK, st_lin, st_cnn).astype(object)
        with np.errstate(over="ignore", invalid="ignore"):
            net = np.add(base, cnn, dtype=np.float32)
        consts = np.array([gate_constants(lo, hi) for lo, hi in self.gate_rss_nm], np.float32)   # [nf, 3]
        fb = flux_bin(inv_n, lb["flux_edges"]) if len(consts) > 1 else np.zeros(len(lin), np.int64)
        y, w = gate(net, lin, consts[fb, 0], consts[fb, 1], consts[fb, 2])
        y = np.where((status == OK)[:, None], y, np.float32(0)).astype(np.float32)
        y, status = self._finish(y, status)
        return y, status, w

    def hybrid_gated(self, frames):
        y, status, _ = self.hybrid_gated_w(frames)
        return y, status
