"""The manifest's gain-scheduled linear base (docs/model-format.md, `linear_base`, `cnn_output`):
checked, with the float32 constants the runtime compares against. Every problem is one
FormatError line naming manifest.json and the key."""
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from .errors import FormatError
from .fields import int_at_least, load_npy, npy_path

CNN_OUTPUTS = ("modes", "residual")
KEYS = ("reconstructor", "n_modes", "rss_edges_nm", "flux_scale_edges", "gains", "shape_from_mode", "shape_edges")
SHAPE_KEYS = ("shape_from_mode", "shape_edges")


def edge2_f32(edges_nm):
    """[RN32(e^2)] for the double values e: the exact square rounded once to float32. Not
    float32(e * e): the double product rounds first, and rounding twice can differ. Here the
    double square is rounded to odd with the sign of its exact error (as pwfs_codegen/fma.py does for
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


def flux_edges_f32(edges):
    """[RN32(f)] for the double values f: each rounded once to float32 (NumPy's conversion rounds
    to nearest, ties to even)."""
    with np.errstate(over="ignore"):
        return np.array([float(f) for f in edges], np.float64).astype(np.float32)


@dataclass(frozen=True)
class LinearBase:
    """Without flux_scale_edges (n_flux_bins 1): rss_edges_nm a list, edge2 float32 [B-1], gains
    float32 [B, n], flux_edges None. With it (F >= 2 flux bins): rss_edges_nm F lists, edge2
    float32 [F, B-1], gains float32 [F, B, n], flux_edges float32 [F-1] (RN32 of the edges).
    With the shape keys (S = n_shape_bins >= 2 shape bins) one more level after the flux one:
    rss_edges_nm [F][S][B-1] or [S][B-1], edge2 float32 [F, S, B-1] or [S, B-1], gains [F, S, B, n]
    or [S, B, n], shape_edges [F][S-1] or [S-1] (the manifest's doubles) and shape_edge2 float32
    [F, S-1] or [S-1] (RN32 of their squares). Without them n_shape_bins is 1, shape_from 0 and
    the two shape fields None, so a model from before the keys reads exactly as it did."""
    n_modes: int
    rss_edges_nm: list
    edge2: np.ndarray
    gains: np.ndarray
    n_bins: int
    n_flux_bins: int
    flux_scale_edges: list
    flux_edges: np.ndarray
    cnn_output: str
    n_shape_bins: int = 1
    shape_from: int = 0
    shape_edges: list = None
    shape_edge2: np.ndarray = None


def _check_edges(edges, where):
    """One list of RSS edges (nm, doubles) -> its edge2 (float32 [B-1]): finite, > 0, strictly
    ascending, also once squared in float32. `where` names the list in the messages."""
    if not isinstance(edges, list) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in edges):
        raise FormatError(f"{where} must be a list of numbers ([] for one gain table), not {edges!r}")
    for k, e in enumerate(edges):
        if not math.isfinite(e) or e <= 0:
            raise FormatError(f"{where}[{k}] is {e!r}: edges must be finite and > 0 nm")
        if k and not e > edges[k - 1]:
            raise FormatError(f"{where} must be strictly ascending: [{k - 1}] = {edges[k - 1]!r}, [{k}] = {e!r}")
    edge2 = edge2_f32(edges)
    for k, e2 in enumerate(edge2):
        if not np.isfinite(e2) or not e2 > 0 or (k and not e2 > edge2[k - 1]):
            raise FormatError(f"{where}[{k}] = {edges[k]!r}: its square in float32 ({float(e2)!r}) is "
                              f"not finite, > 0 and above the previous edge's")
    return edge2


def _check_flux_edges(fe, where):
    """flux_scale_edges (1/ADU, doubles) -> float32 [F-1]: at least one, each finite and > 0, and
    their float32 values finite, > 0 and strictly ascending (the runtime compares in float32)."""
    if (not isinstance(fe, list) or not fe
            or any(isinstance(f, bool) or not isinstance(f, (int, float)) for f in fe)):
        raise FormatError(f"{where} must be a non-empty list of numbers (F - 1 edges for F >= 2 flux bins), "
                          f"not {fe!r}")
    f32 = flux_edges_f32(fe)
    for k, f in enumerate(fe):
        if not math.isfinite(f) or f <= 0:
            raise FormatError(f"{where}[{k}] is {f!r}: flux edges must be finite and > 0 (1/ADU)")
        if not np.isfinite(f32[k]) or not f32[k] > 0 or (k and not f32[k] > f32[k - 1]):
            raise FormatError(f"{where}[{k}] = {f!r}: its float32 value ({float(f32[k])!r}) is not finite, > 0 "
                              f"and above the previous edge's")
    return f32


def _check_shape_edges(q, where):
    """One list of shape edges (q = sqrt of the high-order share of the RSS, doubles) -> its
    RN32(q^2) (float32 [S-1]): at least one, each in (0, 1), strictly ascending, also once squared
    in float32 (the runtime compares hi2 with RN32(q^2) * rss2, so equal squares would be an empty
    bin and a zero square would put every frame above it)."""
    if (not isinstance(q, list) or not q
            or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in q)):
        raise FormatError(f"{where} must be a non-empty list of numbers (S - 1 edges for S >= 2 shape bins), "
                          f"not {q!r}")
    for k, e in enumerate(q):
        if not math.isfinite(e) or not 0 < e < 1:
            raise FormatError(f"{where}[{k}] is {e!r}: shape edges must lie in (0, 1)")
        if k and not e > q[k - 1]:
            raise FormatError(f"{where} must be strictly ascending: [{k - 1}] = {q[k - 1]!r}, [{k}] = {e!r}")
    e2 = edge2_f32(q)
    for k, v in enumerate(e2):
        if not v > 0 or not v <= 1 or (k and not v > e2[k - 1]):
            raise FormatError(f"{where}[{k}] = {q[k]!r}: its square in float32 ({float(v)!r}) is not in (0, 1] "
                              f"and above the previous edge's")
    return e2


def _per_flux_bin(x, n_flux, where, noun, check):
    """One list of edges per flux bin, all of one length -> float32 [F, E] of `check` (each list's
    float32 squares or values); `where` names the key and `noun` the edges in the messages."""
    if not isinstance(x, list) or not all(isinstance(e, list) for e in x) or len(x) != n_flux:
        raise FormatError(f"{where} must be a list of {n_flux} lists of {noun} (one per flux bin: "
                          f"linear_base.flux_scale_edges has {n_flux - 1} edges), not {_describe(x)}")
    if len({len(e) for e in x}) != 1:
        raise FormatError(f"{where}: every flux bin needs the same number of {noun}, not {[len(e) for e in x]}")
    return np.stack([check(e, f"{where}[{fb}]") for fb, e in enumerate(x)]).astype(np.float32)


def _read_shape(lb, n, n_flux, lw):
    """(K, shape_edges as doubles, shape_edge2, S) of a linear_base with the shape keys; n_flux 1
    without a flux axis (then shape_edges is one flat list)."""
    missing = [k for k in SHAPE_KEYS if k not in lb]
    if missing:
        raise FormatError(f"{lw}: {' and '.join(SHAPE_KEYS)} go together, but {missing[0]} is missing")
    k_from = lb["shape_from_mode"]
    if not isinstance(k_from, int) or isinstance(k_from, bool) or not 1 <= k_from <= n - 1:
        raise FormatError(f"{lw}.shape_from_mode must be an integer in 1 .. n_modes - 1 = {n - 1}, not {k_from!r}")
    q = lb["shape_edges"]
    if n_flux == 1:
        if isinstance(q, list) and any(isinstance(e, list) for e in q):
            raise FormatError(f"{lw}.shape_edges is a list of lists (one per flux bin) but there is no "
                              f"linear_base.flux_scale_edges: give one flat list of shape edges")
        e2 = _check_shape_edges(q, f"{lw}.shape_edges")
        return k_from, [float(e) for e in q], e2, len(q) + 1
    e2 = _per_flux_bin(q, n_flux, f"{lw}.shape_edges", "shape edges", _check_shape_edges)
    return k_from, [[float(x) for x in e] for e in q], e2, len(q[0]) + 1


def _rss_cells(edges, n_flux, n_shape, lw):
    """rss_edges_nm of a base with a shape axis: [F][S][B-1] (with flux) or [S][B-1] -> (edge2
    float32 [F, S, B-1] or [S, B-1], the edges as doubles, B)."""
    where = f"{lw}.rss_edges_nm"
    rows = [edges] if n_flux == 1 else edges
    if n_flux > 1 and (not isinstance(edges, list) or not all(isinstance(e, list) for e in edges)
                       or len(edges) != n_flux):
        raise FormatError(f"{where} must be a list of {n_flux} lists (one per flux bin) of {n_shape} lists of RSS "
                          f"edges (one per shape bin), not {_describe(edges)}")
    cells = []
    for fb, row in enumerate(rows):
        rw = where if n_flux == 1 else f"{where}[{fb}]"
        if not isinstance(row, list) or not all(isinstance(e, list) for e in row) or len(row) != n_shape:
            raise FormatError(f"{rw} must be a list of {n_shape} lists of RSS edges (one per shape bin: "
                              f"linear_base.shape_edges gives {n_shape - 1} edges), not {_describe(row)}")
        cells += [(f"{rw}[{sb}]", e) for sb, e in enumerate(row)]
    if len({len(e) for _, e in cells}) != 1:
        raise FormatError(f"{where}: every shape bin needs the same number of RSS edges, not "
                          f"{[len(e) for _, e in cells]}")
    e2 = np.stack([_check_edges(e, w) for w, e in cells]).astype(np.float32)
    n_bins = len(cells[0][1]) + 1
    shape = (n_shape, n_bins - 1) if n_flux == 1 else (n_flux, n_shape, n_bins - 1)
    doubles = [[float(x) for x in e] for _, e in cells]
    if n_flux > 1:
        doubles = [doubles[fb * n_shape:(fb + 1) * n_shape] for fb in range(n_flux)]
    return e2.reshape(shape), doubles, n_bins


def _describe(edges):
    """A short account of a wrong rss_edges_nm for a one-line message."""
    if not isinstance(edges, list):
        return repr(edges)[:60]
    if not edges:
        return "an empty list"
    lists = sum(isinstance(e, list) for e in edges)
    kind = "lists" if lists == len(edges) else "numbers (a flat list)" if lists == 0 else "entries, not all lists"
    return f"{len(edges)} {kind}"


def read_linear_base(m, d, n_modes, w):
    """-> None when manifest m has no linear_base (and cnn_output is "modes" or absent), else the
    checked LinearBase: the keys, the edges (finite, > 0, strictly ascending, also once squared or
    rounded in float32), the gains (shape, finite) and, for a residual network, n == n_modes.
    d is the model directory, w the manifest's path for the messages."""
    out_kind = m.get("cnn_output", "modes")
    if out_kind not in CNN_OUTPUTS:
        raise FormatError(f"{w}: cnn_output must be \"modes\" or \"residual\", not {out_kind!r}")
    lb = m.get("linear_base")
    if lb is None:
        if out_kind == "residual":
            raise FormatError(f"{w}: cnn_output \"residual\" needs a linear_base (the estimate the network's "
                              f"output is added to)")
        return None
    lw = f"{w}: linear_base"
    if not isinstance(lb, dict):
        raise FormatError(f"{lw} must be an object")
    unknown = sorted(set(lb) - set(KEYS))
    if unknown:
        raise FormatError(f"{lw}: unknown key {unknown[0]!r} (keys: {', '.join(KEYS)})")
    if lb.get("reconstructor") != "slopes":
        raise FormatError(f"{lw}.reconstructor must be \"slopes\", not {lb.get('reconstructor')!r}")
    n = int_at_least(lb.get("n_modes"), f"{lw}.n_modes")
    edges = lb.get("rss_edges_nm")
    nested = isinstance(edges, list) and any(isinstance(e, list) for e in edges)
    if any(k in lb for k in SHAPE_KEYS):
        if "flux_scale_edges" in lb:
            flux_edges = _check_flux_edges(lb["flux_scale_edges"], f"{lw}.flux_scale_edges")
            flux_scale_edges = [float(f) for f in lb["flux_scale_edges"]]
        else:
            flux_edges, flux_scale_edges = None, []
        n_flux = len(flux_scale_edges) + 1
        k_from, shape_edges, shape_edge2, n_shape = _read_shape(lb, n, n_flux, lw)
        edge2, rss_edges, n_bins = _rss_cells(edges, n_flux, n_shape, lw)
        shape = (n_shape, n_bins, n) if n_flux == 1 else (n_flux, n_shape, n_bins, n)
        gains = load_npy(npy_path(d, lb.get("gains"), f"{lw}.gains"), f"{lw}.gains", np.float32, shape=shape)
        _check_residual(out_kind, n, n_modes, lw)
        return LinearBase(n, rss_edges, edge2, gains, n_bins, n_flux, flux_scale_edges, flux_edges, out_kind,
                          n_shape, k_from, shape_edges, shape_edge2)
    if "flux_scale_edges" not in lb:
        if nested:
            raise FormatError(f"{lw}.rss_edges_nm is a list of lists (one per flux bin) but there is no "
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
        edge2 = _per_flux_bin(edges, n_flux, f"{lw}.rss_edges_nm", "RSS edges", _check_edges)
        n_bins = len(edges[0]) + 1
        shape = (n_flux, n_bins, n)
        rss_edges = [[float(x) for x in e] for e in edges]
    gains = load_npy(npy_path(d, lb.get("gains"), f"{lw}.gains"), f"{lw}.gains", np.float32, shape=shape)
    _check_residual(out_kind, n, n_modes, lw)
    return LinearBase(n, rss_edges, edge2, gains, n_bins, n_flux, flux_scale_edges, flux_edges, out_kind)


def _check_residual(out_kind, n, n_modes, lw):
    if out_kind == "residual" and n != n_modes:
        raise FormatError(f"{lw}.n_modes is {n} but the network predicts {n_modes} modes: a residual network's "
                          f"output is added mode by mode, so they must be equal")
