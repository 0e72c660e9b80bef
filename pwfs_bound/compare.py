"""The bound against the reconstructors: residual vs RMS of the ML/MAP estimate next to the C
library's paths on the same frames, and the share of the linear-to-bound gap a network closes.

    python -m pwfs_bound.compare --data DIR --bound FILE.npy[,FILE2.npy] --cli build/bin/pwfs-reconstruct
                            --out DIR [--paths slopes,slopes_gc,hybrid] [--label NAME] [--bin-nm 25]
                            [--modes K]

Reads the dataset (coeffs.npy, rms_nm.npy, frames.npy), the estimates `python -m pwfs_bound` wrote for its
first N frames (FILE.npy and FILE.json: the iterations and stopping reasons) and runs each path of the
built library on the same N frames. Every residual is the RSS over the same first K modes: all the
modes that the bound and every path estimate (or --modes K). Writes DIR/compare.json (per RMS bin: n, the mean residual RSS
over the bound's modes of each path and of the bound, the gap share; the iterations per bin; the
stopping reasons), DIR/compare.md and DIR/compare.png. The gap share of a path p in a bin is
(slopes - p) / (slopes - bound): 0 = no better than the slopes reconstructor, 1 = at the bound; it is
not computed where the bound is not below the slopes reconstructor by more than its standard error.
"""
import argparse
import json
import os
import sys
import tempfile
from collections import Counter

import numpy as np

from pwfs_evaluation.clib import run_c
from pwfs_evaluation.records import InputError


def run_path(cli, frames, path, tmp):
    """The C library's estimates of the frames on one path (evaluation's runner), float64."""
    src = os.path.join(tmp, "frames.npy")
    if not os.path.exists(src):
        np.save(src, frames)
    try:
        return run_c(cli, src, path, 2, tmp)[0]
    except InputError as e:
        raise SystemExit(f"pwfs_bound.compare: {e}") from None


def rss(est, truth, m):
    return np.sqrt(((est[:, :m] - truth[:, :m]) ** 2).sum(1))


def load_bound(bound_npys):
    """One or more FILE.npy of python -m pwfs_bound (with their FILE.json) on the same dataset,
    rows concatenated: (estimates [N, m], sidecar with the frames' records, kind)."""
    ests, frames, kinds, secs, traces, every = [], [], [], [], [], set()
    for b in bound_npys:
        est = np.load(b).astype(np.float64)
        mp = os.path.splitext(b)[0] + ".json"
        meta = json.load(open(mp)) if os.path.exists(mp) else {}
        tp = os.path.splitext(b)[0] + ".trace.npy"
        if os.path.exists(tp):
            traces.append(np.load(tp).astype(np.float64))
            every.add(meta.get("config", {}).get("trace_every"))
        fr = meta.get("frames") or [{"index": i} for i in range(len(est))]
        if len(fr) != len(est):
            raise SystemExit(f"pwfs_bound.compare: {b}: {len(est)} rows, {len(fr)} frame records")
        ests.append(est)
        frames += fr
        kinds.append(meta.get("kind"))
        if meta.get("mean_seconds_per_frame") is not None:
            secs.append((meta["mean_seconds_per_frame"], len(est)))
    if len({e.shape[1] for e in ests}) != 1:
        raise SystemExit("pwfs_bound.compare: the bound files estimate different numbers of modes")
    idx = [f["index"] for f in frames]
    if len(set(idx)) != len(idx):
        raise SystemExit("pwfs_bound.compare: a frame appears in more than one bound file")
    mean_s = sum(s * k for s, k in secs) / sum(k for _, k in secs) if secs else None
    trace = None
    if traces and len(traces) == len(ests) and len(every) == 1 and None not in every and len(
            {t.shape[1:] for t in traces}) == 1:
        trace = (np.concatenate(traces), every.pop())   # every file traced alike, or none used
    return np.concatenate(ests), {"frames": frames, "mean_seconds_per_frame": mean_s,
                                  "trace": trace}, kinds[0]


def compare(data, bound_npys, cli, paths, bin_nm, n_modes=None):
    est, meta, kind = load_bound(bound_npys)
    per = {f["index"]: f for f in meta["frames"]}
    idx = np.array([f["index"] for f in meta["frames"]])
    n = len(idx)
    has_iters = all("iterations" in f for f in meta["frames"])
    truth = np.load(os.path.join(data, "coeffs.npy"), mmap_mode="r")[idx].astype(np.float64)
    rms = np.load(os.path.join(data, "rms_nm.npy"))[idx].astype(np.float64)
    frames = np.ascontiguousarray(np.load(os.path.join(data, "frames.npy"), mmap_mode="r")[idx])
    with tempfile.TemporaryDirectory() as tmp:
        out = {p: run_path(cli, frames, p, tmp) for p in paths}
    # residuals over the modes every estimate has (or fewer, --modes)
    m = min([est.shape[1], truth.shape[1]] + [o.shape[1] for o in out.values()])
    if n_modes:
        if n_modes > m:
            raise SystemExit(f"pwfs_bound.compare: --modes {n_modes}: only {m} modes are common")
        m = n_modes
    res = {p: rss(o, truth, m) for p, o in out.items()}
    res["bound"] = rss(est, truth, m)
    iters = np.array([per[i]["iterations"] for i in idx]) if has_iters else None
    trace_rss = None
    if meta["trace"] is not None:    # the residual along the optimisation, over <= m modes
        tr, every = meta["trace"]
        mt = min(m, tr.shape[2])
        trace_rss = np.sqrt(((tr[:, :, :mt] - truth[:, None, :mt]) ** 2).sum(axis=2))  # [n, K]
    iters = np.array([per[i]["iterations"] for i in idx]) if per else None
    bins = []
    for lo in np.arange(0.0, max(rms.max(), bin_nm), bin_nm):
        sel = (rms >= lo) & (rms < lo + bin_nm)
        if not sel.any():
            continue
        b = {"lo_nm": float(lo), "hi_nm": float(lo + bin_nm), "n": int(sel.sum())}
        for k, v in res.items():
            b[f"{k}_nm"] = float(v[sel].mean())
        d = res["slopes"][sel] - res["bound"][sel]
        se = d.std(ddof=1) / np.sqrt(sel.sum()) if sel.sum() > 1 else np.inf
        for p in paths:
            if p != "slopes":
                b[f"gap_share_{p}"] = (float((res["slopes"][sel] - res[p][sel]).mean() / d.mean())
                                       if d.mean() > se else None)
        if iters is not None:
            b["iterations_median"] = float(np.median(iters[sel]))
        if trace_rss is not None:
            b["trace_nm"] = [float(x) for x in trace_rss[sel].mean(axis=0)]
        bins.append(b)
    allb = {f"{k}_nm": float(v.mean()) for k, v in res.items()}
    reasons = Counter(per[i]["reason"] for i in idx) if has_iters else {}
    trace_info = None
    if trace_rss is not None:
        trace_info = {"every": int(every), "n_modes": int(mt),
                      "iterations": [int(every * k) for k in range(trace_rss.shape[1])]}
    return {"data": os.path.abspath(data), "bound": [os.path.abspath(b) for b in bound_npys],
            "n_frames": int(n), "n_modes": int(m), "kind": kind, "all": allb, "bins": bins,
            "trace": trace_info,
            "stop_reasons": dict(reasons), "mean_seconds_per_frame": meta.get("mean_seconds_per_frame"),
            "bound_worse_than_slopes_frames": int((res["bound"] > res["slopes"]).sum())}, res, rms


def write_md(path, c, paths, label):
    hdr = " | ".join(["RMS bin", "n"] + [f"{p} nm" for p in paths] + ["bound nm"]
                     + [f"gap closed by {p}" for p in paths if p != "slopes"] + ["bound iterations (median)"])
    L = [f"# {label}: the bound ({c['kind']}) against the C library, {c['n_frames']} frames, {c['n_modes']} modes", "",
         f"Data {c['data']}; residual RSS over the first {c['n_modes']} modes, nm. Gap closed = "
         f"(slopes - path) / (slopes - bound).", "", "| " + hdr + " |", "|" + " --- |" * (hdr.count("|") + 1)]
    for b in c["bins"] + [dict(c["all"], lo_nm=None, n=c["n_frames"])]:
        name = "all" if b["lo_nm"] is None else f"{b['lo_nm']:.0f}-{b['hi_nm']:.0f}"
        cells = [name, str(b["n"])] + [f"{b[p + '_nm']:.2f}" for p in paths] + [f"{b['bound_nm']:.2f}"]
        for p in paths:
            if p != "slopes":
                g = b.get(f"gap_share_{p}")
                cells.append("-" if g is None else f"{g:.2f}")
        cells.append(f"{b['iterations_median']:.0f}" if "iterations_median" in b else "-")
        L.append("| " + " | ".join(cells) + " |")
    if c.get("trace"):
        t = c["trace"]
        L += ["", f"The bound's mean residual (first {t['n_modes']} modes, nm) along the optimisation, "
              f"at iterations {', '.join(map(str, t['iterations']))}:", ""]
        for b in c["bins"]:
            L.append(f"- {b['lo_nm']:.0f}-{b['hi_nm']:.0f}: "
                     + ", ".join(f"{x:.1f}" for x in b["trace_nm"]))
    L += ["", f"Stopping reasons: {c['stop_reasons']}; frames where the bound is worse than the slopes "
          f"reconstructor: {c['bound_worse_than_slopes_frames']} of {c['n_frames']}; "
          f"{c['mean_seconds_per_frame']} s per frame."]
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def plot(path, res, rms, paths, label):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    order = np.argsort(rms)
    for k in list(paths) + ["bound"]:
        y = res[k][order]
        w = min(21, len(y))
        sm = np.convolve(y, np.ones(w) / w, mode="valid")
        ax.plot(rms[order][w // 2:w // 2 + len(sm)], sm, label=k, lw=2 if k == "bound" else 1.3,
                ls="--" if k == "bound" else "-")
        ax.scatter(rms, res[k], s=4, alpha=0.25)
    ax.set_xlabel("wavefront RMS (nm)")
    ax.set_ylabel("residual RSS (nm)")
    ax.set_title(label)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_bound.compare", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--bound", required=True, help="FILE.npy written by python -m pwfs_bound "
                    "(several, comma-separated, on the same dataset: their frames together)")
    ap.add_argument("--modes", type=int, help="residual over the first K modes (default: all the "
                    "modes every path and the bound estimate)")
    ap.add_argument("--cli", required=True, help="pwfs-reconstruct built from the model to compare")
    ap.add_argument("--out", required=True)
    ap.add_argument("--paths", default="slopes,slopes_gc,hybrid")
    ap.add_argument("--label", default="bound")
    ap.add_argument("--bin-nm", type=float, default=25.0)
    a = ap.parse_args(argv)
    paths = [p for p in a.paths.split(",") if p]
    if "slopes" not in paths:
        raise SystemExit("pwfs_bound.compare: --paths must include slopes (the gap is measured from it)")
    bounds = [b for b in a.bound.split(",") if b]
    for f in bounds + [os.path.join(a.data, "coeffs.npy"), a.cli]:
        if not os.path.exists(f):
            raise SystemExit(f"pwfs_bound.compare: {f}: no such file")
    c, res, rms = compare(a.data, bounds, a.cli, paths, a.bin_nm, a.modes)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "compare.json.tmp"), "w") as f:
        json.dump(dict(c, label=a.label, paths=paths), f, indent=1)
    os.replace(os.path.join(a.out, "compare.json.tmp"), os.path.join(a.out, "compare.json"))
    write_md(os.path.join(a.out, "compare.md"), c, paths, a.label)
    plot(os.path.join(a.out, "compare.png"), res, rms, paths, a.label)
    print(open(os.path.join(a.out, "compare.md")).read(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
