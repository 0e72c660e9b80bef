"""The numbers of a report (metrics.json) from an Evaluation: the headline at 150 nm, the crossovers,
the C library's agreement with PyTorch, per-test-set residuals and ratios, robustness and ablation."""
import os

import numpy as np

from .groups import ablation_groups, fvalue_groups, headline_test, tests_by_magnitude
from .metrics import crossover, error_by_mode, moving_average, strehl_gain, window_stats
from .models import run_train_condition
from .records import (FEW_FRAMES, HEADLINE_WINDOW, PAPER, TOLERANCE_NM, TOLERANCE_REDUCED_REL, WINDOW, Summary,
                      mag_key, num)


def _stats(x, y, lo, hi):
    s = window_stats(x, y, lo, hi)
    return {"mean": num(s["mean"]), "std": num(s["std"])}, s["n"]


def _curve_stats(x, y, window=WINDOW):
    if len(x) < window:
        return None
    return moving_average(x, y, window)


def _model_record(E):
    main, mf = E.main, E.manifest
    return {"params": int(main.params), "hash": E.model_hash, "dir": os.path.abspath(E.model_dir),
            "name": mf.get("name"), "layout": (mf.get("input") or {}).get("layout"), "n_modes": E.n_modes,
            "source": E.cnn_source,
            "checkpoint_sha256": main.ident if E.cnn_source == "checkpoint" else None,
            "train_magnitude": main.train_cond.get("magnitude"), "train_fvalue": main.train_cond.get("fvalue"),
            "sample_weights": main.sample_weights,
            "compares": {c.label: {"params": int(c.params), "checkpoint_sha256": c.ident,
                                   "run": os.path.abspath(c.run_dir),
                                   "train_magnitude": c.train_cond.get("magnitude"),
                                   "train_fvalue": c.train_cond.get("fvalue"), "sample_weights": c.sample_weights}
                         for c in E.compares}}


def summarize(E):
    """The Summary of an Evaluation: every number the report and metrics.json give."""
    tests, n_modes, main = E.tests, E.n_modes, E.main
    lo, hi = HEADLINE_WINDOW
    ht = headline_test(E)
    head = {"magnitude": ht.magnitude if ht.magnitude is None or not float(ht.magnitude).is_integer()
            else int(ht.magnitude), "fvalue": ht.fvalue, "test": ht.name, "window_nm": [lo, hi]}
    n = window_stats(ht.x, ht.x, lo, hi)["n"]
    head["n"] = n
    for key, name in (("linear", "linear_nm"), ("cnn", "cnn_nm"), ("ridge", "ridge_nm"), ("frame", "frame_nm"),
                      ("cnn_torch", "cnn_torch_nm"), ("cnn_c", "cnn_c_nm"), ("slopes_c", "slopes_c_nm"),
                      ("gain_mode", "gain_mode_nm"), ("gain_sched", "gain_sched_nm"), ("sched_c", "sched_c_nm")):
        head[name] = _stats(ht.x, ht.res[key], lo, hi)[0] if key in ht.res else {"mean": None, "std": None}
    head["few_frames"] = n < FEW_FRAMES
    if head["linear_nm"]["mean"] and head["cnn_nm"]["mean"] is not None:
        head["reduction"] = 1 - head["cnn_nm"]["mean"] / head["linear_nm"]["mean"]
    for k in ("gain_mode", "gain_sched"):
        if head[k + "_nm"]["mean"] and head["cnn_nm"]["mean"] is not None:
            head[f"ratio_cnn_over_{k}"] = head["cnn_nm"]["mean"] / head[k + "_nm"]["mean"]

    cross = {"8": None, "9": None, "10": None}
    cross_frame, cross_ridge, cross_gain = {}, {}, {}
    for mag, t in tests_by_magnitude(E).items():
        k = mag_key(mag) or t.name
        if t.n < WINDOW or "linear" not in t.res:
            cross[k] = None
            continue
        cross[k] = crossover(t.x, t.res["linear"], t.res["cnn"], WINDOW)
        if "frame" in t.res:
            cross_frame[k] = crossover(t.x, t.res["frame"], t.res["cnn"], WINDOW)
        if "ridge" in t.res:
            cross_ridge[k] = crossover(t.x, t.res["ridge"], t.res["cnn"], WINDOW)
        if "gain_sched" in t.res:
            cross_gain[k] = crossover(t.x, t.res["gain_sched"], t.res["cnn"], WINDOW)

    c_rss = c_coef = c_curve = None
    s_coef = s_rss = None
    g_rss = None
    rel = 0.0
    c_excess = 0.0            # the largest difference beyond the relative part of the tolerance
    if E.cinfo is not None:
        if (E.cinfo.get("storage") or "fp32", E.cinfo.get("conv_precision") or "fp32") != ("fp32", "fp32"):
            rel = TOLERANCE_REDUCED_REL
        c_rss = c_coef = c_curve = 0.0
        s_coef = s_rss = 0.0
        for t in tests:
            d = np.abs(t.res["cnn_c"] - t.res["cnn_torch"])
            c_rss = max(c_rss, float(np.max(d, initial=0)))
            c_excess = max(c_excess, float(np.max(d - rel * np.abs(t.res["cnn_torch"]), initial=0)))
            c_coef = max(c_coef, float(np.max(np.abs(t.est["cnn_c"] - t.est["cnn_torch"]), initial=0)))
            if t.n >= WINDOW:
                a, b = _curve_stats(t.x, t.res["cnn_c"]), _curve_stats(t.x, t.res["cnn_torch"])
                c_curve = max(c_curve, float(np.max(np.abs(a[1] - b[1]))), float(np.max(np.abs(a[2] - b[2]))))
                c_excess = max(c_excess, float(np.max(np.abs(a[1] - b[1]) - rel * np.abs(b[1]))),
                               float(np.max(np.abs(a[2] - b[2]) - rel * np.abs(b[2]))))
            if "sched_c" in t.res and "gain_sched" in t.res:
                g_rss = max(g_rss or 0.0, float(np.max(np.abs(t.res["sched_c"] - t.res["gain_sched"]), initial=0)))
            if "linear" in t.est:
                s_coef = max(s_coef, float(np.max(np.abs(t.est["slopes_c"] - t.est["linear"]), initial=0)))
                s_rss = max(s_rss, float(np.max(np.abs(t.res["slopes_c"] - t.res["linear"]), initial=0)))

    strehl = None
    if head["linear_nm"]["mean"] is not None and head["cnn_nm"]["mean"] is not None:
        try:
            strehl = strehl_gain(150.0, head["linear_nm"]["mean"], head["cnn_nm"]["mean"])
        except (ValueError, FloatingPointError):
            strehl = None
        if strehl is not None and not np.isfinite(strehl["residual_nm"]):
            strehl = None
    if strehl is not None and head.get("ridge_nm", {}).get("mean") is not None:
        strehl["ridge"] = strehl_gain(150.0, head["linear_nm"]["mean"], head["ridge_nm"]["mean"])

    per_test = {}
    for t in tests:
        d = {"n": t.n, "magnitude": t.magnitude, "fvalue": t.fvalue, "notes": t.notes,
             "mean_residual_nm": {k: num(v.mean()) for k, v in t.res.items()},
             "window_150_nm": {k: _stats(t.x, v, lo, hi)[0] for k, v in t.res.items()},
             "window_150_n": window_stats(t.x, t.x, lo, hi)["n"]}
        # Ratios of mean residuals, CNN over each gain baseline: over all frames and per 25 nm bin of x.
        for k in ("gain_mode", "gain_sched"):
            if k in t.res:
                bins = {}
                for b0 in np.arange(0, float(np.ceil(max(t.x.max(), 1) / 25) * 25), 25.0):
                    sel = (t.x >= b0) & (t.x < b0 + 25)
                    if sel.sum():
                        bins[f"{b0:.0f}-{b0 + 25:.0f}"] = num(t.res["cnn"][sel].mean() / t.res[k][sel].mean())
                d[f"ratio_cnn_over_{k}"] = {"all": num(t.res["cnn"].mean() / t.res[k].mean()), "by_rms_bin": bins}
        if "linear" in t.est:
            eb_c, eb_l = error_by_mode(t.est["cnn"], t.truth, n_modes), error_by_mode(t.est["linear"], t.truth, n_modes)
            ratio = eb_c / np.maximum(eb_l, 1e-30)
            d["error_by_mode_ratio_cnn_over_linear"] = {"modes_0_9": num(ratio[:10].mean()),
                                                        "all": num(ratio.mean()), "min": num(ratio.min())}
        per_test[t.name] = d

    rob = []
    for g in fvalue_groups(E):
        rows = {}
        for fv_test, t in g["tests"].items():
            for fv_model, (k, c) in g["models"].items():
                rows[f"model p{fv_model:.1f} on test p{fv_test:.1f}"] = _stats(t.x, t.res[k], lo, hi)[0]
            rows[f"linear on test p{fv_test:.1f}"] = (_stats(t.x, t.res["linear"], lo, hi)[0]
                                                      if "linear" in t.res else None)
        rob.append({"magnitude": g["magnitude"], "sample_weights": g["sample_weights"],
                    "trained_fvalues": sorted(float(f) for f in g["models"]),
                    "tested_fvalues": sorted(g["tests"]), "window_150_nm": rows})
    abl = []
    for g in ablation_groups(E):
        t = g["test"]
        abl.append({"magnitude": g["magnitude"], "fvalue": g["fvalue"], "test": t.name,
                    "weighted_nm": _stats(t.x, t.res[g["on"][0]], lo, hi)[0],
                    "unweighted_nm": _stats(t.x, t.res[g["off"][0]], lo, hi)[0],
                    "weighted_mean_all_nm": num(t.res[g["on"][0]].mean()),
                    "unweighted_mean_all_nm": num(t.res[g["off"][0]].mean())})

    datasets = {t.name: {**t.describe(), "role": "test"} for t in tests}
    pv = main.log.get("provenance") or {}
    for role in ("train", "val"):
        if pv.get(role):
            cond = run_train_condition(None, {"provenance": {"train": pv[role]}})
            datasets[role] = {"dir": pv[role].get("dir"), "metadata_sha256": pv[role].get("metadata_sha256"),
                              "n_frames": pv[role].get("n_frames"), "role": role,
                              "magnitude": cond["magnitude"], "fvalue": cond["fvalue"]}
    for c in E.compares:
        tr = (c.log.get("provenance") or {}).get("train") or {}
        datasets[f"train:{c.label}"] = {"dir": tr.get("dir"), "metadata_sha256": tr.get("metadata_sha256"),
                                        "n_frames": tr.get("n_frames"), "role": f"train of {c.label}",
                                        "magnitude": c.train_cond.get("magnitude"),
                                        "fvalue": c.train_cond.get("fvalue")}
    ok = None if c_rss is None else bool(c_excess < TOLERANCE_NM)
    return Summary(
        headline=head,
        crossover_nm={k: num(v) for k, v in cross.items()},
        crossover_vs_frame_nm={k: num(v) for k, v in cross_frame.items()},
        crossover_vs_ridge_nm={k: num(v) for k, v in cross_ridge.items()},
        crossover_vs_gain_sched_nm={k: num(v) for k, v in cross_gain.items()},
        gain_baselines=E.gain_note,
        c_vs_torch_max_nm=num(c_rss),
        c_vs_torch_max_coeff_nm=num(c_coef),
        c_vs_torch_max_curve_nm=num(c_curve),
        c_vs_torch_ok=ok,
        c_vs_torch_tolerance_nm=TOLERANCE_NM,
        c_vs_torch_tolerance_rel=rel,
        slopes_c_vs_simulator={"max_coeff_nm": num(s_coef), "max_rss_nm": num(s_rss)},
        sched_c_vs_torch_max_rss_nm=num(g_rss),
        frame_c_vs_numpy_max_coeff_nm=num(max((t.checks["frame_c_vs_numpy_max_coeff_nm"] for t in tests
                                                if "frame_c_vs_numpy_max_coeff_nm" in t.checks), default=None)),
        strehl_h_band=strehl,
        model=_model_record(E),
        cnn_output="C library" if E.cinfo is not None else "PyTorch",
        c_library=None if E.cinfo is None else {
            k: E.cinfo.get(k) for k in ("model_name", "model_sha256", "calib_sha256", "build_hash", "storage",
                                        "conv_precision")},
        calibration={"dir": os.path.abspath(E.calib.dir), "id": E.calib.id, "sha256": E.calib.metadata_sha256},
        datasets=datasets,
        ridge=None if E.ridge is None else {**E.ridge.info, "lambda": E.ridge.lam},
        tests=per_test,
        fvalue_robustness=rob,
        weighting_ablation=abl,
        n_modes=n_modes, window=WINDOW,
        paper={"headline": {"magnitude": 8, "linear_nm": {"mean": 71.0, "std": 9.0},
                            "cnn_nm": {"mean": 44.0, "std": 11.0}},
               "crossover_nm": PAPER["crossover_nm"], "strehl_h_band": {"linear": 0.722, "cnn": 0.756},
               "efficiency_gain": 0.10},
        seconds=round(E.seconds, 1), device=E.device,
    )
