"""The study's results: results.json from the runs' summaries (per condition, the neural
reconstructors against the better linear one), results.md and the two figures."""
import json
import math
import os
from pathlib import Path

import numpy as np

from .config import LINEAR, NEURAL

# The noise of a paired difference: batch means of the per-step difference of instantaneous H-band
# Strehl over this many blocks of the measured steps (each block, 100 steps in a 1 s run, far longer
# than the loop's correlation time). The long-exposure Strehl is the mean PSF's peak; with every PSF
# peaking on axis it is the mean of the instantaneous peaks (to 1e-15 in the study's loops), so the
# same error applies to it.
NOISE_BLOCKS = 10


def fmt(x: float) -> str:
    """A study value as run directories, results.json's keys and the tables spell it."""
    return f"{x:g}"


def _rec_row(r: dict, gain: float, rel: Path) -> dict:
    return {"gain": gain, "strehl_h_long": r["strehl_h_long"], "strehl_h_mean": r["strehl_h_mean"],
            "residual_nm_mean": r["residual_nm_mean"], "residual_nm_std": r["residual_nm_std"],
            "diverged": r["diverged"], "diverged_at_step": r["diverged_at_step"],
            "error_frames": r["error_frames"], "run": str(rel)}


def paired_se(neural_strehl, linear_strehl) -> float | None:
    """Standard error of the mean per-step Strehl difference of two paired loops (the same
    turbulence and noise streams), by batch means over NOISE_BLOCKS blocks. None where a loop stopped
    early (a diverged loop's steps after it are NaN) or the series are too short."""
    a, b = np.asarray(neural_strehl, np.float64), np.asarray(linear_strehl, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2 * NOISE_BLOCKS or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return None
    d = a - b
    n = d.size // NOISE_BLOCKS * NOISE_BLOCKS
    m = d[d.size - n:].reshape(NOISE_BLOCKS, -1).mean(axis=1)
    return float(m.std(ddof=1) / math.sqrt(NOISE_BLOCKS))


def compare(rows: dict, linear, neural, se=None) -> dict:
    """Per neural reconstructor: its Strehl against the better linear one's (the converged linear loop
    with the highest Strehl; the highest of all where every linear loop diverged), the difference with its
    paired standard error (`se(neural, linear)`, None where unknown), and the linear loops that
    diverged where it did not. `neural_ge_linear_within_noise`: not below by 2 standard errors or more
    (the strict comparison where the error is unknown)."""
    out = {}
    lin = [n for n in linear if n in rows]
    if not lin:
        return out
    # A converged loop before any diverged one, whatever the Strehl a diverged loop had before it
    # ran away: a loop that diverges is not the better linear reconstructor an RTC would run.
    best = max(lin, key=lambda n: (not rows[n]["diverged"],
                                   rows[n]["strehl_h_long"] if math.isfinite(rows[n]["strehl_h_long"]) else -1.0))
    for n in neural:
        if n not in rows:
            continue
        sn, sl = rows[n]["strehl_h_long"], rows[best]["strehl_h_long"]
        err = se(n, best) if se is not None else None
        out[n] = {"better_linear": best, "strehl_h_long": sn, "linear_strehl_h_long": sl,
                  "strehl_ratio": sn / sl if sl > 0 else None, "neural_ge_linear": bool(sn >= sl),
                  "strehl_diff": sn - sl, "strehl_diff_se": err,
                  "neural_ge_linear_within_noise": bool(sn >= sl if err is None else sn - sl > -2 * err),
                  "linear_diverged_neural_stable": [l for l in lin if rows[l]["diverged"] and not rows[n]["diverged"]]}
    return out


# The closed-loop targets: the neural loop >= the better linear one everywhere, and this
# much better at the worst seeing where a linear loop still converges.
WORST_SEEING_RATIO = 1.10


def targets(conditions: list, neural) -> dict:
    """Per neural reconstructor: whether it is >= the better linear loop in every condition, and per
    magnitude the worst seeing at which some linear loop did not diverge, with the Strehl ratio
    there against the better linear one and whether it reaches WORST_SEEING_RATIO."""
    out = {}
    for n in neural:
        cs = [c for c in conditions if n in c["neural_vs_linear"]]
        if not cs:
            continue
        worst = {}
        for m in sorted({c["magnitude"] for c in cs}):
            # compare's better linear loop is a converged one wherever any linear loop converged
            conv = [c for c in cs if c["magnitude"] == m
                    and not c["reconstructors"][c["neural_vs_linear"][n]["better_linear"]]["diverged"]]
            if not conv:
                worst[fmt(m)] = None
                continue
            c = max(conv, key=lambda c: c["seeing_arcsec"])
            v = c["neural_vs_linear"][n]
            worst[fmt(m)] = {"seeing_arcsec": c["seeing_arcsec"], "better_linear": v["better_linear"],
                             "strehl_ratio": v["strehl_ratio"],
                             "meets_ratio": bool(v["strehl_ratio"] is not None
                                                 and v["strehl_ratio"] >= WORST_SEEING_RATIO)}
        out[n] = {"ge_linear_everywhere": all(c["neural_vs_linear"][n]["neural_ge_linear"] for c in cs),
                  "ge_linear_within_noise_everywhere": all(c["neural_vs_linear"][n]["neural_ge_linear_within_noise"]
                                                           for c in cs),
                  "worst_converging_seeing": worst, "ratio_target": WORST_SEEING_RATIO}
    return out


def _diff(v: dict) -> str:
    d, e = v["strehl_diff"], v["strehl_diff_se"]
    if not math.isfinite(d):
        return "n/a"
    return f"{d:+.5f}" + (f" ({e:.5f})" if e is not None else " (n/a)")


def _markdown(res: dict) -> str:
    st, recs = res["study"], res["reconstructors"]
    L = ["# Closed-loop study", ""]
    L.append(f"Model `{res['model']}` (build hash `{(res['build_hash'] or '')[:16]}`), calibration "
             f"`{res['calibration']}`. Seeing at 500 nm; H-band (1650 nm) long-exposure Strehl over the "
             f"steps after the transient; every run from a flat DM with seed {st['seed']} (the same "
             f"turbulence and detector-noise streams for every reconstructor and gain: paired).")
    L.append(f"Runs: {res['steps']} steps ({res['transient_steps']} of transient) at "
             f"{res['frame_rate_hz']:g} Hz; gains scanned at magnitude {fmt(st['scan_magnitude'])} over "
             f"{', '.join(map(fmt, st['gains']))} with {res['scan_steps']}-step runs.")
    L += ["", f"## Best integrator gains (scan at magnitude {fmt(st['scan_magnitude'])})", "",
          "| seeing (\") | " + " | ".join(recs) + " |", "|---" * (len(recs) + 1) + "|"]
    for s in st["seeing_arcsec"]:
        k = fmt(s)
        L.append(f"| {k} | " + " | ".join(fmt(res["best_gains"][k][r]) for r in recs) + " |")
    L += ["", "## Results", "",
          "| seeing (\") | magnitude | open loop (nm) | reconstructor | gain | H Strehl (long) | residual (nm) | diverged |",
          "|---|---|---|---|---|---|---|---|"]
    for c in res["conditions"]:
        for r in recs:
            x = c["reconstructors"][r]
            div = f"yes (step {x['diverged_at_step']})" if x["diverged"] else "no"
            L.append(f"| {fmt(c['seeing_arcsec'])} | {fmt(c['magnitude'])} | {c['open_loop_nm']:.0f} | {r} | "
                     f"{fmt(x['gain'])} | {x['strehl_h_long']:.3f} | {x['residual_nm_mean']:.1f} | {div} |")
    neural = [n for n in recs if n in NEURAL]
    L += ["", "## Neural against the better linear reconstructor", ""]
    if not neural or not [n for n in recs if n in LINEAR]:
        L.append("Not applicable: the study has no neural or no linear reconstructor.")
    else:
        L += ["| seeing (\") | magnitude | neural | H Strehl | better linear | H Strehl | ratio | neural >= linear | "
              "difference (paired SE) | not below by 2 SE | linear diverged, neural stable |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in res["conditions"]:
            for n, v in c["neural_vs_linear"].items():
                ratio = f"{v['strehl_ratio']:.3f}" if v["strehl_ratio"] is not None else "n/a"
                L.append(f"| {fmt(c['seeing_arcsec'])} | {fmt(c['magnitude'])} | {n} | {v['strehl_h_long']:.3f} | "
                         f"{v['better_linear']} | {v['linear_strehl_h_long']:.3f} | {ratio} | "
                         f"{'yes' if v['neural_ge_linear'] else 'no'} | {_diff(v)} | "
                         f"{'yes' if v['neural_ge_linear_within_noise'] else 'no'} | "
                         f"{', '.join(v['linear_diverged_neural_stable']) or '-'} |")
        ge = sum(v["neural_ge_linear"] for c in res["conditions"] for v in c["neural_vs_linear"].values())
        tot = sum(len(c["neural_vs_linear"]) for c in res["conditions"])
        L += ["", f"Neural >= better linear in {ge} of {tot} (condition, neural reconstructor) pairs."]
        saves = [(c, n, v) for c in res["conditions"] for n, v in c["neural_vs_linear"].items()
                 if v["linear_diverged_neural_stable"]]
        for c, n, v in saves:
            L.append(f"- seeing {fmt(c['seeing_arcsec'])}\", magnitude {fmt(c['magnitude'])}: "
                     f"{', '.join(v['linear_diverged_neural_stable'])} diverged, {n} did not.")
        if not saves:
            L.append("No condition where a linear loop diverged and a neural one did not.")
        for n, t in res.get("targets", {}).items():
            L.append(f"- {n} >= the better linear loop in every condition: {'yes' if t['ge_linear_everywhere'] else 'no'}; "
                     f"nowhere below it by 2 paired standard errors or more: "
                     f"{'yes' if t['ge_linear_within_noise_everywhere'] else 'no'}.")
            for m, w in t["worst_converging_seeing"].items():
                if w is None:
                    L.append(f"- {n}, magnitude {m}: every linear loop diverged at every seeing.")
                    continue
                ratio = f"{w['strehl_ratio']:.3f}" if w["strehl_ratio"] is not None else "n/a"
                L.append(f"- {n}, magnitude {m}: at {fmt(w['seeing_arcsec'])}\" (the worst seeing of the study "
                         f"where a linear loop converges) {ratio} x {w['better_linear']}'s Strehl "
                         f"(target >= {t['ratio_target']:.2f}: {'met' if w['meets_ratio'] else 'not met'}).")
    L += ["", "Figures: `strehl_vs_seeing.png`, `gain_scan.png`.", ""]
    return "\n".join(L)


def _figures(res: dict, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    st, recs = res["study"], res["reconstructors"]
    mags = st["magnitudes"]
    fig, axes = plt.subplots(1, len(mags), figsize=(4.2 * len(mags) + 0.6, 4), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], mags):
        conds = [c for c in res["conditions"] if c["magnitude"] == m]
        xs = [c["seeing_arcsec"] for c in conds]
        for i, r in enumerate(recs):
            ys = [c["reconstructors"][r]["strehl_h_long"] for c in conds]
            ln, = ax.plot(xs, ys, "o-", color=f"C{i}", label=r)
            dv = [(x, y) for x, y, c in zip(xs, ys, conds) if c["reconstructors"][r]["diverged"]]
            if dv:
                ax.plot(*zip(*dv), "x", color=ln.get_color(), ms=11, mew=2)
        ax.set_title(f"magnitude {fmt(m)}")
        ax.set_xlabel("seeing at 500 nm (arcsec)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("H-band Strehl (long exposure)")
    axes[0][-1].legend(fontsize=8, title="x: diverged", title_fontsize=8)
    fig.suptitle(f"model {res['model']}: best gain per reconstructor and seeing", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "strehl_vs_seeing.png", dpi=110)
    plt.close(fig)
    seeing = st["seeing_arcsec"]
    fig, axes = plt.subplots(1, len(seeing), figsize=(3.4 * len(seeing) + 0.6, 3.6), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], seeing):
        for i, r in enumerate(recs):
            sc = res["scan"][fmt(s)][r]
            gs = sorted(sc, key=float)
            ax.plot([float(g) for g in gs], [sc[g]["strehl_h_long"] for g in gs], "o-", color=f"C{i}", label=r)
            dv = [(float(g), sc[g]["strehl_h_long"]) for g in gs if sc[g]["diverged"]]
            if dv:
                ax.plot(*zip(*dv), "x", color=f"C{i}", ms=11, mew=2)
        ax.set_title(f"seeing {fmt(s)}\"")
        ax.set_xlabel("integrator gain")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"H Strehl (long), magnitude {fmt(st['scan_magnitude'])}")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "gain_scan.png", dpi=110)
    plt.close(fig)


def results(study, recs, scans, mains, best, info, base_cfg, n_steps, n_scan_steps) -> dict:
    conditions = []
    for s in study["seeing_arcsec"]:
        for m in study["magnitudes"]:
            rows, ol = {}, None
            for r in recs:
                run, summ = mains[(s, m, r)]
                rows[r] = _rec_row(summ["reconstructors"][r], run.gain, run.rel)
                ol = summ["open_loop_nm_mean"]
            def se(a, b, s=s, m=m):
                (ra, _), (rb, _) = mains[(s, m, a)], mains[(s, m, b)]
                k = ra.cfg["transient_steps"]
                return paired_se(np.load(ra.dir / f"{a}_strehl_h.npy")[k:], np.load(rb.dir / f"{b}_strehl_h.npy")[k:])
            conditions.append({"seeing_arcsec": s, "magnitude": m, "open_loop_nm": ol, "reconstructors": rows,
                               "neural_vs_linear": compare(rows, [r for r in recs if r in LINEAR],
                                                           [r for r in recs if r in NEURAL], se)})
    scan = {fmt(s): {r: {fmt(g): _rec_row(scans[(s, r, g)][1]["reconstructors"][r], g, scans[(s, r, g)][0].rel)
                          for g in study["gains"]} for r in recs} for s in study["seeing_arcsec"]}
    kept = {k: v for k, v in study.items() if k not in ("jobs", "probe_steps")}   # no effect on the numbers
    return {"study": kept, "reconstructors": list(recs), "linear": [r for r in recs if r in LINEAR],
            "neural": [r for r in recs if r in NEURAL], "model": info.get("model_name"),
            "build_hash": info.get("build_hash"), "calibration": base_cfg["calib"], "runtime_so": base_cfg["runtime_so"],
            "frame_rate_hz": base_cfg["frame_rate_hz"], "steps": n_steps,
            "transient_steps": next(iter(mains.values()))[0].cfg["transient_steps"], "scan_steps": n_scan_steps,
            "best_gains": {fmt(s): {r: best[(s, r)] for r in recs} for s in study["seeing_arcsec"]},
            "conditions": conditions, "targets": targets(conditions, [r for r in recs if r in NEURAL]),
            "scan": scan}


def write_if_changed(path: Path, text: str) -> bool:
    if path.is_file() and path.read_text() == text:
        return False
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return True


def write_results(res: dict, out: Path):
    """results.json; results.md and the figures only when it changed (or a figure is missing), so a
    complete study run again rewrites nothing."""
    text = json.dumps(res, indent=2, allow_nan=True) + "\n"
    if write_if_changed(out / "results.json", text) or not (out / "strehl_vs_seeing.png").is_file():
        write_if_changed(out / "results.md", _markdown(res))
        _figures(res, out)
