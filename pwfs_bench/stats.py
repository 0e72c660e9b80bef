"""Statistics of per-call latencies: nearest-rank percentiles, min/mean/max, the log-scale histogram
and the same over the calls no preemption touched."""
import math
import os

import numpy as np

QUANTILES = (("p50_us", 0.5), ("p90_us", 0.9), ("p99_us", 0.99), ("p999_us", 0.999), ("p9999_us", 0.9999))
# log-scale histogram: 20 bins per decade from 1 us to 1 s; values outside go to the end bins
HIST_EDGES_US = [10.0 ** (k / 20.0) for k in range(0, 121)]


def nearest_rank(sorted_v, q):
    n = len(sorted_v)
    k = min(n, max(1, math.ceil(q * n)))
    return float(sorted_v[k - 1])


def summarize(lat_ns):
    """Percentiles (nearest rank), min/mean/max in us, and the log-scale histogram counts."""
    v = np.sort(np.asarray(lat_ns, np.float64)) * 1e-3
    out = {q: round(nearest_rank(v, p), 3) for q, p in QUANTILES}
    out.update({"max_us": round(float(v[-1]), 3), "min_us": round(float(v[0]), 3),
                "mean_us": round(float(v.mean()), 3), "std_us": round(float(v.std()), 3), "calls": int(v.size)})
    edges = np.asarray(HIST_EDGES_US)
    counts, _ = np.histogram(np.clip(v, edges[0], edges[-1] * 0.999999), bins=edges)
    hist = {"counts": [int(c) for c in counts], "below_range": int(np.sum(v < edges[0])),
            "above_range": int(np.sum(v >= edges[-1]))}
    return out, hist


def unpreempted(lat, flags_path):
    """Statistics of the calls no involuntary context switch touched (pwfs-bench and
    pwfs-bench-openblas read getrusage before and after each call, outside the timed window)."""
    if not os.path.isfile(flags_path):
        return None
    flags = np.fromfile(flags_path, dtype="u1")
    if len(flags) != len(lat):
        return None
    kept = lat[flags == 0]
    out = {"calls_preempted": int(flags.sum())}
    if len(kept):
        st, _ = summarize(kept)
        out.update({k: st[k] for k in ("calls", "p50_us", "p99_us", "p999_us", "p9999_us", "max_us")})
    return out
