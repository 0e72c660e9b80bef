"""report.md: the Summary in words and tables, with the figures; the number formats the CLI shares."""
import numpy as np

from .groups import model_list
from .records import FEW_FRAMES, LABELS, PAPER, WINDOW, mag_key, tolerance_text


def fmt_f(v, nd=1):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def fmt_ms(d, nd=1):
    if not d or d.get("mean") is None:
        return "n/a"
    return f"{d['mean']:.{nd}f} +/- {fmt_f(d.get('std'), nd)}"


def fmt_g(v):
    return "n/a" if v is None else f"{v:.2g}"


def write_report(path, E, M, figs):
    """report.md of an Evaluation, its Summary and the figures drawn."""
    L = []
    w = L.append
    h, lo_hi = M.headline, M.headline["window_nm"]
    n_modes = E.n_modes
    w("# PWFS CNN reconstructor: evaluation report\n")
    w(f"`python -m pwfs_evaluation` ({M.seconds:.0f} s, torch on {M.device}). Definitions as the "
      f"paper's: x = RSS of the true coefficients (all modes of `rss_nm.npy`), residual = RSS of "
      f"(estimate - truth) over the first {n_modes} modes, curves = moving averages over {WINDOW} frames "
      f"sorted by x with +/- 1 sigma bands. \"CNN\" below is the **{M.cnn_output}** output.\n")
    if M.c_vs_torch_ok is None:
        w("> **C library not evaluated** (`--no-c`): every CNN number is PyTorch's.\n")
    elif M.c_vs_torch_ok:
        w(f"> C library vs PyTorch: **agree**, max |RSS_C - RSS_torch| = {fmt_g(M.c_vs_torch_max_nm)} nm over "
          f"every frame (max |coefficient difference| {fmt_g(M.c_vs_torch_max_coeff_nm)} nm, max curve "
          f"difference {fmt_g(M.c_vs_torch_max_curve_nm)} nm), within {tolerance_text(M.c_vs_torch_tolerance_rel)}.\n")
    else:
        w(f"> # !!! C LIBRARY AND PYTORCH DISAGREE !!!\n> max |RSS_C - RSS_torch| = "
          f"{fmt_g(M.c_vs_torch_max_nm)} nm, max curve difference {fmt_g(M.c_vs_torch_max_curve_nm)} nm, "
          f"max |coefficient difference| {fmt_g(M.c_vs_torch_max_coeff_nm)} nm: the tolerance is "
          f"{tolerance_text(M.c_vs_torch_tolerance_rel)}. The C numbers below are not the model's.\n")

    w(f"## Headline: residual at 150 nm RMS, magnitude {h['magnitude']}\n")
    w(f"Test set `{h['test']}` (f-value {h['fvalue']}), frames with {lo_hi[0]:g} <= x <= {lo_hi[1]:g} nm: "
      f"**n = {h['n']}**." + (f" That is few frames (< {FEW_FRAMES}): the means below are rough, and "
                              f"the standard deviations rougher." if h["few_frames"] else "") + "\n")
    if h["magnitude"] != 8:
        w(f"There is no magnitude-8 test set at f-value {h['fvalue']}; the paper's numbers are for "
          f"magnitude 8.\n")
    w("| reconstructor | ours (nm, mean +/- std) | paper (nm) |\n| --- | --- | --- |")
    w(f"| linear, slopes (simulator) | {fmt_ms(h['linear_nm'])} | 71 +/- 9 |")
    w(f"| CNN ({M.cnn_output}) | {fmt_ms(h['cnn_nm'])} | 44 +/- 11 |")
    if h["cnn_c_nm"]["mean"] is not None:
        w(f"| CNN (PyTorch) | {fmt_ms(h['cnn_torch_nm'])} | |")
    w(f"| ridge on reduced intensities | {fmt_ms(h['ridge_nm'])} | (not in the paper) |")
    w(f"| linear, full frame | {fmt_ms(h['frame_nm'])} | (not in the paper) |")
    if h["slopes_c_nm"]["mean"] is not None:
        w(f"| linear, slopes (C library) | {fmt_ms(h['slopes_c_nm'])} | |")
    w(f"| linear + per-mode gains | {fmt_ms(h['gain_mode_nm'])} | (not in the paper) |")
    w(f"| linear + scheduled gains | {fmt_ms(h['gain_sched_nm'])} | (not in the paper) |")
    if h["sched_c_nm"]["mean"] is not None:
        w(f"| linear + scheduled gains (C library) | {fmt_ms(h['sched_c_nm'])} | |")
    red = h.get("reduction")
    if red is None:
        w("\nCNN vs linear: n/a (paper: 38 % less residual, \"about 40 %\").\n")
    else:
        w(f"\nCNN vs linear: the CNN's residual is {100 * abs(red):.0f} % {'below' if red >= 0 else 'ABOVE'} "
          f"the linear one's (paper: 38 % below, \"about 40 %\").\n")
    rg = [(k, h.get(f"ratio_cnn_over_{k}")) for k in ("gain_mode", "gain_sched")]
    if any(v is not None for _, v in rg):
        w("CNN over the gain baselines at 150 nm: " + ", ".join(
            f"{LABELS[k]} {fmt_f(v, 3)}" for k, v in rg) + f" (below 1: the CNN is better). Gains: {M.gain_baselines}.\n")
        for t in E.tests:
            r = M.tests[t.name].get("ratio_cnn_over_gain_sched")
            if r:
                w(f"- `{t.name}`, CNN / scheduled gains, mean residual ratio: all frames {fmt_f(r['all'], 3)}; by RMS "
                  f"bin " + ", ".join(f"{b} {fmt_f(v, 2)}" for b, v in r["by_rms_bin"].items()))
        w("")
    elif M.gain_baselines:
        w(f"- {M.gain_baselines}.\n")
    s = M.strehl_h_band
    w("### H-band Marechal Strehl\n")
    if s:
        w(f"An AO system at 150 nm RMS with the linear reconstructor goes to sqrt(150^2 - "
          f"{h['linear_nm']['mean']:.1f}^2 + {h['cnn_nm']['mean']:.1f}^2) = **{s['residual_nm']:.1f} nm** with "
          f"the CNN: Strehl (1.65 um) **{100 * s['strehl_linear']:.1f} % -> {100 * s['strehl_cnn']:.1f} %** "
          f"({100 * (s['strehl_cnn'] - s['strehl_linear']):+.1f} points), efficiency (~Strehl^2) "
          f"**{100 * s['efficiency_gain']:+.1f} %**. Paper: 139 nm, 72.2 % -> 75.6 %, ~+10 %.")
        if s.get("ridge") and np.isfinite(s["ridge"]["residual_nm"]):
            L[-1] += (f" The ridge baseline in the CNN's place: {s['ridge']['residual_nm']:.1f} nm, "
                      f"{100 * s['ridge']['efficiency_gain']:+.1f} %.")
        w("")
    else:
        w("Not computable (no frames in the window, or a residual above 150 nm).\n")

    w("## Crossover: the RMS above which the CNN beats the linear reconstructor\n")
    w("The last crossing of the two moving averages, after which the CNN stays better (n/a: the CNN is "
      "not better at the top of the data).\n")
    w("| magnitude | vs slopes (ours) | paper | vs full frame | vs ridge | vs scheduled gains |\n"
      "| --- | --- | --- | --- | --- | --- |")
    for k, v in M.crossover_nm.items():
        have = any(mag_key(t.magnitude) == k for t in E.tests)
        if not have and v is None:
            w(f"| {k} | (no test set) | {PAPER['crossover_nm'].get(k, '')} | | | |")
            continue
        w(f"| {k} | {fmt_f(v, 0) + ' nm' if v is not None else 'n/a'} | {PAPER['crossover_nm'].get(k, '')} nm | "
          f"{fmt_f(M.crossover_vs_frame_nm.get(k), 0)} | {fmt_f(M.crossover_vs_ridge_nm.get(k), 0)} | "
          f"{fmt_f(M.crossover_vs_gain_sched_nm.get(k), 0)} |")
    w("")

    w("## Residual by RMS bin\n")
    keys = [k for k in ("linear", "frame", "ridge", "gain_mode", "gain_sched", "cnn") if any(k in t.res for t in E.tests)]
    cmp_keys = [k for k, _ in model_list(E)[1:]]
    for t in E.tests:
        ks = [k for k in keys + cmp_keys if k in t.res]
        w(f"`{t.name}` (magnitude {t.magnitude}, f-value {t.fvalue}, {t.n} frames), mean residual (nm):\n")
        w("| x (nm) | n | " + " | ".join(LABELS.get(k, k) for k in ks) + " |")
        w("| --- | --- | " + " | ".join("---" for _ in ks) + " |")
        top = float(np.ceil(max(t.x.max(), 1) / 25) * 25)
        for lo in np.arange(0, top, 25.0):
            sel = (t.x >= lo) & (t.x < lo + 25)
            if sel.sum() == 0:
                continue
            vals = [t.res[k][sel].mean() for k in ks]
            best = int(np.argmin(vals))
            w(f"| {lo:.0f}-{lo + 25:.0f} | {int(sel.sum())} | " +
              " | ".join((f"**{v:.1f}**" if i == best else f"{v:.1f}") for i, v in enumerate(vals)) + " |")
        for note in t.notes:
            w(f"\n- {note}")
        w("")

    w("## Checks\n")
    if M.c_vs_torch_ok is not None:
        cl = M.c_library or {}
        prec = (cl.get("storage") or "fp32", cl.get("conv_precision") or "fp32")
        if prec != ("fp32", "fp32"):
            src = (f"at the library's precision, storage {prec[0]} and convs {prec[1]}: a network built from the "
                   f"model's tensors with the library's roundings, docs/arithmetic.md sections 2 and 4b")
        else:
            src = "float32, " + ("the checkpoint" if E.cnn_source == "checkpoint"
                                 else "a network built from the model's tensors")
        w(f"- CNN, C library vs PyTorch ({src}): max over frames |RSS_C - RSS_torch| = "
          f"{fmt_g(M.c_vs_torch_max_nm)} nm, max |coefficient difference| = {fmt_g(M.c_vs_torch_max_coeff_nm)} nm, "
          f"max difference of the moving averages and sigmas = {fmt_g(M.c_vs_torch_max_curve_nm)} nm "
          f"(tolerance {tolerance_text(M.c_vs_torch_tolerance_rel)}): **{'PASS' if M.c_vs_torch_ok else 'FAIL'}**.")
        sc = M.slopes_c_vs_simulator
        w(f"- Slopes reconstructor, C library vs the simulator's linear_slopes.npy: max |coefficient "
          f"difference| = {fmt_g(sc['max_coeff_nm'])} nm, max |RSS difference| = {fmt_g(sc['max_rss_nm'])} nm "
          f"(the runtime's float arithmetic differs from the simulator's in the last bits, docs/arithmetic.md"
          + (f"; its rows are stored in {prec[0]}" if prec[0] != "fp32" else "") + ").")
        if M.sched_c_vs_torch_max_rss_nm is not None:
            w(f"- Scheduled-gain base, C library (`--path slopes_gc`) vs torch: max |RSS difference| = "
              f"{fmt_g(M.sched_c_vs_torch_max_rss_nm)} nm" + (" (the CNN above is `--path hybrid`, base + network)."
                                                             if E.residual else "."))
        if M.frame_c_vs_numpy_max_coeff_nm is not None:
            w(f"- Full-frame reconstructor, C library (float32) vs NumPy float64: max |coefficient difference| = "
              f"{fmt_g(M.frame_c_vs_numpy_max_coeff_nm)} nm.")
        ci = M.c_library
        w(f"- C library: model {ci['model_name']} ({ci['model_sha256'][:16]}), build {ci['build_hash'][:16]}, "
          f"storage {ci['storage']}; checked to be built from this model and calibration.")
    else:
        w("- C library not run (`--no-c`); the full-frame baseline is NumPy float64.")
    if E.cnn_source == "checkpoint":
        w(f"- The checkpoint `{E.main.run_dir}/best.pt` exports to the evaluated model byte for byte.")
    w("")

    w("## Inputs\n")
    mm = M.model
    w(f"- Model `{mm['dir']}`: {mm['name']}, {mm['layout']} layout, {mm['n_modes']} modes, "
      f"{mm['params']:,} parameters, hash `{mm['hash'][:16]}`; "
      + (f"trained on magnitude {mm['train_magnitude']}, f-value {mm['train_fvalue']}, sample weights "
         f"{'on' if mm['sample_weights'] else 'off'}." if E.cnn_source == "checkpoint" else
         "no training run given (--run): its training conditions are unknown."))
    for lab, c in mm["compares"].items():
        w(f"- Compared run `{c['run']}` ({lab}): magnitude {c['train_magnitude']}, f-value {c['train_fvalue']}, "
          f"sample weights {'on' if c['sample_weights'] else 'off'}, {c['params']:,} parameters (PyTorch only).")
    w(f"- Calibration `{M.calibration['dir']}` ({M.calibration['id']}).")
    if M.ridge:
        rgi = M.ridge
        w(f"- Ridge: {rgi['n_train']} training frames of `{rgi.get('train_dir')}`, {rgi['n_pixels']} pixels "
          f"({rgi['pixels']}), reduced intensity x 1000 centred, closed form in float64 ({rgi['form']} normal "
          f"equations), alpha = {rgi['alpha']:g} (lambda = alpha x mean eigenvalue of the Gram matrix) "
          + ("chosen on the validation set." if rgi.get("val_metadata_sha256") else "(no validation set: fixed)."))
    elif E.ridge_note:
        w(f"- {E.ridge_note}.")
    w("\n| dataset | role | magnitude | f-value | frames | metadata sha256 |\n| --- | --- | --- | --- | --- | --- |")
    for name, d in M.datasets.items():
        w(f"| `{name}` | {d.get('role')} | {d.get('magnitude')} | {d.get('fvalue')} | {d.get('n_frames')} | "
          f"`{(d.get('metadata_sha256') or '')[:16]}` |")
    w("")

    w("## Figures\n")
    for f in figs:
        if f.get("file"):
            w(f"### {f['title']}\n\n![{f['title']}]({f['file']})\n\n{f.get('caption', '')}\n")
    skipped = [f for f in figs if not f.get("file")]
    if skipped:
        w("### Not drawn\n")
        for f in skipped:
            w(f"- {f['title']}: {f['note']}")
        w("")
    if M.fvalue_robustness:
        w("## f-value robustness (150 nm window)\n")
        for g in M.fvalue_robustness:
            for k, v in g["window_150_nm"].items():
                w(f"- magnitude {g['magnitude']}, {k}: {fmt_ms(v)} nm")
        w("")
    if M.weighting_ablation:
        w("## Sample-weighting ablation\n")
        for g in M.weighting_ablation:
            w(f"- `{g['test']}`: at 150 nm weighted {fmt_ms(g['weighted_nm'])} vs unweighted "
              f"{fmt_ms(g['unweighted_nm'])} nm; "
              f"over all frames {fmt_f(g['weighted_mean_all_nm'])} vs {fmt_f(g['unweighted_mean_all_nm'])} nm.")
        w("")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")
