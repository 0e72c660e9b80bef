"""The report's figures (matplotlib, Agg), drawn from an Evaluation and its Summary.

Each drawer returns {"file", "title", "caption"} or, when its data are absent, {"file": None,
"title", "note"}: the report then lists it as not drawn and says why. Nothing here computes a number
the report quotes; the curves use metrics.moving_average, as metrics.json does.
"""
import os

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .groups import (ablation_groups, fvalue_groups, headline_test, magnitude_models, model_label,  # noqa: E402
                     model_list, tests_by_magnitude)
from .metrics import error_by_mode, moving_average  # noqa: E402
from .records import LABELS, WINDOW, mag_key  # noqa: E402

STYLE = {"linear": ("tab:blue", "-"), "frame": ("tab:green", "--"), "ridge": ("tab:purple", ":"),
         "gain_mode": ("tab:cyan", "-."), "gain_sched": ("tab:olive", "--"), "cnn": ("tab:red", "-")}
CMP_COLORS = ["tab:orange", "tab:brown", "tab:olive", "tab:cyan", "tab:pink", "tab:gray"]
DPI = 110


def _label(E, key):
    if key == "cnn":
        return f"CNN ({'C library' if E.cinfo is not None else 'PyTorch'})"
    if key.startswith("cnn:"):
        c = next(c for k, c in model_list(E) if k == key)
        return model_label(c)
    return LABELS.get(key, key)


def _style(E, key):
    if key in STYLE:
        return STYLE[key]
    keys = [k for k, _ in model_list(E)[1:]]
    return CMP_COLORS[keys.index(key) % len(CMP_COLORS)] if key in keys else "k", "-"


def band(ax, x, y, label, color, ls="-", window=WINDOW, alpha=0.15):
    """Moving average of y over frames sorted by x, with its +/- 1 sigma band. False if too few frames."""
    if len(x) < window:
        return False
    xm, ym, ys = moving_average(x, y, window)
    ax.plot(xm, ym, ls, color=color, label=label, lw=1.5)
    ax.fill_between(xm, ym - ys, ym + ys, color=color, alpha=alpha, lw=0)
    return True


def _save(fig, out, name):
    fig.savefig(os.path.join(out, name), dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return name


def _skip(title, note):
    return {"file": None, "title": title, "note": note}


def _panels(n, w=5.0, h=4.0):
    fig, axes = plt.subplots(1, n, figsize=(w * n, h), squeeze=False)
    return fig, axes[0]


# ---------------------------------------------------------------------------------------------------

def fig_residual_vs_rms(E, M, out):
    title = "Residual vs RMS per magnitude"
    by = {m: t for m, t in tests_by_magnitude(E).items() if t.n >= WINDOW}
    if not by:
        return _skip(title, f"no test set with {WINDOW} frames or more")
    models = magnitude_models(E)
    fig, axes = _panels(len(by))
    for ax, (mag, t) in zip(axes, by.items()):
        for key in ["linear", "frame", "ridge", "gain_mode", "gain_sched"] + [k for k, _ in models]:
            if key in t.res:
                c, ls = _style(E, key)
                band(ax, t.x, t.res[key], _label(E, key), c, ls)
        ax.plot([0, t.x.max()], [0, t.x.max()], color="0.7", lw=0.8, ls=":", label="residual = input")
        cx = M.crossover_nm.get(mag_key(mag))
        if cx is not None:
            ax.axvline(cx, color="0.4", lw=0.8, ls="--")
            ax.text(cx, ax.get_ylim()[1] * 0.95, f" {cx:.0f} nm", va="top", fontsize=8, color="0.3")
        ax.set_title(f"magnitude {mag_key(mag)}, f-value {t.fvalue} ({t.n} frames)")
        ax.set_xlabel("RMS of the wavefront (RSS of all true modes), nm")
        ax.set_ylabel(f"residual RSS, first {E.n_modes} modes, nm")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    return {"file": _save(fig, out, "residual_vs_rms.png"), "title": title,
            "caption": f"Moving averages over {WINDOW} frames, +/- 1 sigma. The dashed line marks "
                       f"where the CNN starts to beat the slopes reconstructor for good (paper Fig. "
                       f"'model quality': 75 / 85 / 120 nm at magnitudes 8 / 9 / 10)."}


def _error_by_mode_panel(ax, E, t, keys, ref="linear", inset=True):
    n = E.n_modes
    modes = np.arange(n)
    eb = {}
    for key in keys:
        if key in t.est:
            eb[key] = error_by_mode(t.est[key], t.truth, n)
            c, ls = _style(E, key)
            ax.plot(modes, eb[key], ls, color=c, lw=1.0, label=_label(E, key))
    ax.set_yscale("log")
    ax.set_xlabel("KL mode index")
    ax.set_ylabel("RMS error over frames, nm")
    ax.grid(alpha=0.3, which="both")
    if inset and ref in eb:
        ins = ax.inset_axes([0.45, 0.55, 0.52, 0.4])
        for key, v in eb.items():
            if key == ref:
                continue
            c, ls = _style(E, key)
            r = v / np.maximum(eb[ref], 1e-30)
            k = min(9, len(r))
            sm = np.convolve(r, np.ones(k) / k, mode="valid") if k > 1 else r
            ins.plot(np.arange(len(sm)) + (k - 1) / 2, sm, ls, color=c, lw=1.0)
        ins.axhline(1.0, color="tab:blue", lw=0.8)
        ins.set_title("ratio to the slopes reconstructor", fontsize=7)
        ins.tick_params(labelsize=6)
        ins.grid(alpha=0.3)
    return eb


def fig_error_by_mode(E, M, out):
    title = "Error by mode"
    by = tests_by_magnitude(E)
    if not any("linear" in t.est for t in by.values()):
        return _skip(title, "no test set with the simulator's linear_slopes.npy")
    fig, axes = _panels(len(by))
    for ax, (mag, t) in zip(axes, by.items()):
        _error_by_mode_panel(ax, E, t, ["linear", "frame", "ridge", "gain_mode", "gain_sched", "cnn"])
        ax.set_title(f"magnitude {mag_key(mag)}, f-value {t.fvalue} ({t.n} frames)")
    axes[0].legend(fontsize=7, loc="lower left")
    return {"file": _save(fig, out, "error_by_mode.png"), "title": title,
            "caption": "RMS over all test frames of each mode's error; inset: each reconstructor's "
                       "error divided by the slopes reconstructor's (below 1: better), a 9-mode running "
                       "mean (paper Fig. 'error by mode': up to 40 % less at low orders)."}


def fig_single_modes(E, M, out):
    title = "Single modes vs RMS"
    t = headline_test(E)
    modes = [m for m in (0, 10, 100) if m < E.n_modes]
    if t.n < WINDOW or "linear" not in t.est:
        return _skip(title, f"the test set {t.name} has too few frames or no linear_slopes.npy")
    fig, axes = _panels(len(modes), 4.5, 3.6)
    for ax, m in zip(axes, modes):
        for key in ("linear", "frame", "ridge", "cnn"):
            if key in t.est:
                c, ls = _style(E, key)
                band(ax, t.x, np.abs(t.est[key][:, m] - t.truth[:, m]), _label(E, key), c, ls)
        ax.set_title(f"mode {m}{' (tip/tilt)' if m == 0 else ''}")
        ax.set_xlabel("RMS of the wavefront, nm")
        ax.set_ylabel("|error|, nm")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    return {"file": _save(fig, out, "single_modes.png"), "title": title,
            "caption": f"Absolute error of modes {', '.join(map(str, modes))} on `{t.name}`, moving "
                       f"averages over {WINDOW} frames (paper Fig. 'RMS quality singles')."}


def fig_flux_fraction(E, M, out):
    title = "In-pupil flux fraction vs RMS"
    by = {m: t for m, t in tests_by_magnitude(E).items() if t.flux is not None and t.n >= WINDOW}
    if not by:
        return _skip(title, "no test set with pupil_flux_fraction.npy")
    fig, axes = _panels(2, 5.5, 4.0)
    for i, (mag, t) in enumerate(by.items()):
        c = plt.cm.viridis(i / max(len(by) - 1, 1))
        axes[0].scatter(t.x, t.flux, s=2, color=c, alpha=0.3)
        band(axes[0], t.x, t.flux, f"magnitude {mag_key(mag)}", c)
        if t.photons_per_frame:
            band(axes[1], t.x, t.flux * float(t.photons_per_frame), f"magnitude {mag_key(mag)}", c)
    axes[0].set_ylabel("fraction of the entering photons in the pupil images")
    axes[1].set_ylabel("photons in the pupil images (noiseless)")
    if len(by) > 1:
        axes[1].set_yscale("log")
    fig.subplots_adjust(wspace=0.3)
    for ax in axes:
        ax.set_xlabel("RMS of the wavefront, nm")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return {"file": _save(fig, out, "flux_fraction.png"), "title": title,
            "caption": "Sum of the noiseless frame over the geometric pupil images (pupil_flux_fraction.npy): "
                       "left as a fraction of the photons entering, right in photons (x the dataset's "
                       "photons per frame). Diffraction and the field stop move light out of the pupils "
                       "as the RMS grows (paper Fig. 'photon loss': up to ~30 %)."}


def fig_cumulative_energy(E, M, out):
    title = "Cumulative modal energy"
    by_fv = {}
    for t in E.tests:
        if t.fvalue is not None and t.fvalue not in by_fv:
            by_fv[t.fvalue] = t
    if not by_fv:
        return _skip(title, "no test set with a known f-value")
    fig, ax = plt.subplots(figsize=(6, 4))
    n = E.n_modes
    at_n = {}
    for fv, t in sorted(by_fv.items()):
        c = np.asarray(t.ds.coeffs[t.idx], np.float64)
        e = (c * c).sum(0)
        if not e.sum() > 0:
            continue
        cum = np.cumsum(e) / e.sum()
        ax.plot(np.arange(1, len(cum) + 1), cum, label=f"f-value {fv} ({len(c)} frames)")
        at_n[fv] = cum[min(n, len(cum)) - 1]
    if not at_n:
        plt.close(fig)
        return _skip(title, "the test sets' true coefficients are all zero")
    ax.axvline(n, color="0.5", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("number of KL modes")
    ax.set_ylabel("fraction of the modal variance")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    txt = ", ".join(f"{100 * v:.0f} % (RMS {100 * np.sqrt(v):.0f} %) at f-value {fv}" for fv, v in at_n.items())
    return {"file": _save(fig, out, "cumulative_energy.png"), "title": title,
            "caption": f"Sum over the test frames of the squared true coefficients, cumulated over the "
                       f"modes, as a fraction of the total. The first {n} modes hold {txt} (paper: "
                       f"at least 75 %)."}


def fig_wavefronts(E, M, out, calib_dir):
    title = "Sample wavefront maps"
    t = headline_test(E)
    kp, pp = os.path.join(calib_dir, "kl_modes.npy"), os.path.join(calib_dir, "pupil.npy")
    if not (os.path.isfile(kp) and os.path.isfile(pp)):
        return _skip(title, "the calibration has no kl_modes.npy / pupil.npy")
    if "linear" not in t.est:
        return _skip(title, f"{t.name} has no linear_slopes.npy")
    n = E.n_modes
    kl = np.load(kp, mmap_mode="r")
    pupil = np.load(pp).astype(bool)
    basis = np.asarray(kl[:n], np.float64).reshape(n, -1)              # (n, P*P)
    x400 = np.sqrt((t.truth ** 2).sum(1))                              # RSS of the first n modes
    rows = []
    for target in (30.0, 80.0, 134.0):
        i = int(np.argmin(np.abs(x400 - target)))
        rows.append((target, i))

    def pmap(c):
        m = (c @ basis).reshape(pupil.shape)
        return np.where(pupil, m, np.nan), float(np.sqrt(np.mean(m[pupil] ** 2)))

    fig, axes = plt.subplots(3, 3, figsize=(10, 8.6))
    info = []
    for r, (target, i) in enumerate(rows):
        inc, s_in = pmap(t.truth[i])
        lin, s_lin = pmap(t.truth[i] - t.est["linear"][i])
        cnn, s_cnn = pmap(t.truth[i] - t.est["cnn"][i])
        v = np.nanmax(np.abs(inc))
        for c, (img, lab) in enumerate(((inc, f"incoming, {s_in:.0f} nm RMS"),
                                        (lin, f"linear residual, {s_lin:.0f} nm"),
                                        (cnn, f"CNN residual, {s_cnn:.0f} nm"))):
            ax = axes[r, c]
            im = ax.imshow(img, cmap="RdBu_r", vmin=-v, vmax=v, origin="lower")
            ax.set_title(lab, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=axes[r, :].tolist(), shrink=0.8, label="nm")
        info.append(f"{s_in:.0f}/{s_lin:.0f}/{s_cnn:.0f}")
    return {"file": _save(fig, out, "wavefront_maps.png"), "title": title,
            "caption": f"Frames of `{t.name}` whose first {n} modes are nearest 30, 80 and 134 nm RMS; "
                       f"maps from the first {n} KL modes (kl_modes.npy), one colour scale per row. "
                       f"Incoming / linear residual / CNN residual RMS: {', '.join(info)} nm (paper: "
                       f"30/8/10, 80/25/19, 134/85/69 nm)."}


def fig_fvalue(E, M, out):
    title = "f-value robustness"
    groups = fvalue_groups(E)
    if not groups:
        return _skip(title, "needs test sets at two f-values (test_m{mag}_p{fvalue}) and, for the full "
                            "figure, models trained on each (--compare LABEL=RUN); make reproduce-paper supplies them")
    g = groups[0]
    tests = sorted(g["tests"].items())
    fig, axes = plt.subplots(len(tests), 2, figsize=(11, 4 * len(tests)), squeeze=False)
    for row, (fv_test, t) in enumerate(tests):
        ax = axes[row, 0]
        if "linear" in t.res:
            band(ax, t.x, t.res["linear"], _label(E, "linear"), *STYLE["linear"])
        keys = []
        for fv_model, (k, c) in sorted(g["models"].items()):
            col = CMP_COLORS[[*sorted(g["models"])].index(fv_model) % len(CMP_COLORS)]
            band(ax, t.x, t.res[k], f"CNN trained p{fv_model:.1f}", col)
            keys.append((k, col, fv_model))
        ax.set_title(f"test: magnitude {mag_key(g['magnitude'])}, f-value {fv_test}")
        ax.set_xlabel("RMS of the wavefront, nm")
        ax.set_ylabel("residual RSS, nm")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax = axes[row, 1]
        n = E.n_modes
        ref = error_by_mode(t.est["linear"], t.truth, n) if "linear" in t.est else None
        if ref is not None:
            ax.plot(ref, color="tab:blue", lw=1, label="linear")
        ins = ax.inset_axes([0.45, 0.55, 0.52, 0.4]) if ref is not None else None
        for k, col, fv_model in keys:
            e = error_by_mode(t.est[k], t.truth, n)
            ax.plot(e, color=col, lw=1, label=f"CNN trained p{fv_model:.1f}")
            if ins is not None:
                r = e / np.maximum(ref, 1e-30)
                ins.plot(np.convolve(r, np.ones(9) / 9, mode="valid") if len(r) >= 9 else r, color=col, lw=1)
        if ins is not None:
            ins.axhline(1, color="tab:blue", lw=0.8)
            ins.tick_params(labelsize=6)
            ins.set_title("relative to linear", fontsize=7)
        ax.set_yscale("log")
        ax.set_xlabel("KL mode index")
        ax.set_ylabel("RMS error, nm")
        ax.grid(alpha=0.3, which="both")
    return {"file": _save(fig, out, "fvalue_robustness.png"), "title": title,
            "caption": "Models trained on each f-value there is, tested on every f-value (paper Figs. "
                       "'f_summary' and 'f_summary_rms'): residual vs RMS (left) and error by mode with "
                       "the ratio to the linear reconstructor (right)."}


def fig_ablation(E, M, out):
    title = "Sample-weighting ablation"
    groups = ablation_groups(E)
    if not groups:
        return _skip(title, "needs a run trained with --sample_weights=false on the main model's "
                            "training set (--compare LABEL=RUN); make reproduce-paper supplies it")
    g = groups[0]
    t = g["test"]
    fig, axes = plt.subplots(2, 1, figsize=(7, 8))
    for ax, zoom in zip(axes, (False, True)):
        sel = t.x < 125 if zoom else np.ones(t.n, bool)
        if "linear" in t.res:
            band(ax, t.x[sel], t.res["linear"][sel], _label(E, "linear"), *STYLE["linear"])
        band(ax, t.x[sel], t.res[g["on"][0]][sel], "CNN, sample weights 1000 x 0.975^rms", "tab:red")
        band(ax, t.x[sel], t.res[g["off"][0]][sel], "CNN, unweighted", "tab:orange", "--")
        ax.set_xlabel("RMS of the wavefront, nm")
        ax.set_ylabel("residual RSS, nm")
        ax.set_title(("below 125 nm" if zoom else "all frames") + f" ({t.name})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return {"file": _save(fig, out, "weighting_ablation.png"), "title": title,
            "caption": "Otherwise identical models with and without the paper's sample weights "
                       "(paper Fig. 'weight regularization')."}


def fig_training(E, M, out):
    title = "Training curves"
    curves = ((E.main.log or {}).get("state") or {}).get("curves") or []
    if not curves:
        return _skip(title, "no run log (log.json) with curves")
    ep = [c["epoch"] for c in curves]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(ep, [c["val_rss_nm"] for c in curves], "o-", color="tab:red", label="validation mean residual RSS")
    ax.set_xlabel("epoch")
    ax.set_ylabel("nm")
    ax2 = ax.twinx()
    ax2.plot(ep, [c["train_loss"] for c in curves], "s--", color="0.4", ms=3, label="training loss (weighted)")
    ax2.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)
    ax2.legend(loc="center right", fontsize=7)
    return {"file": _save(fig, out, "training_curves.png"), "title": title,
            "caption": f"From {E.main.run_dir}/log.json."}


def draw_all(E, M, out, calib_dir):
    figs = [fig_residual_vs_rms(E, M, out), fig_error_by_mode(E, M, out), fig_single_modes(E, M, out),
            fig_flux_fraction(E, M, out), fig_cumulative_energy(E, M, out),
            fig_wavefronts(E, M, out, calib_dir), fig_fvalue(E, M, out), fig_ablation(E, M, out),
            fig_training(E, M, out)]
    return figs
