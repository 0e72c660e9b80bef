"""The paper's metrics ("Results", "Model Robustness"), pure NumPy on arrays of estimates and truths.

x axis: RSS of the true coefficients (rss_nm.npy, all modes: the modal RMS without the fitting
error). Residual: RSS over the first n_modes of (estimate - truth), nm. Curves: moving averages over
consecutive frames in x, with +/- 1 standard deviation of the window.
"""
import numpy as np

H_BAND_NM = 1650.0   # Marechal Strehl in H band, as the paper's Strehl figures


def rss_residual(estimate, truth, n_modes=400):
    """(N,) nm: sqrt(sum over the first n_modes of (estimate - truth)^2), in float64."""
    e = np.asarray(estimate, np.float64)[:, :n_modes] - np.asarray(truth, np.float64)[:, :n_modes]
    return np.sqrt((e * e).sum(1))


def error_by_mode(estimate, truth, n_modes=400):
    """(n_modes,) nm: RMS over frames of each mode's error."""
    e = np.asarray(estimate, np.float64)[:, :n_modes] - np.asarray(truth, np.float64)[:, :n_modes]
    return np.sqrt((e * e).mean(0))


def moving_average(x, y, window=21):
    """Frames sorted by x; every run of `window` consecutive frames gives one point:
    (mean x, mean y, std y). Returns three arrays of length N - window + 1."""
    order = np.argsort(x, kind="stable")
    xs, ys = np.asarray(x, np.float64)[order], np.asarray(y, np.float64)[order]
    if len(xs) < window:
        raise ValueError(f"{len(xs)} frames, fewer than the window of {window}")
    wx = np.lib.stride_tricks.sliding_window_view(xs, window)
    wy = np.lib.stride_tricks.sliding_window_view(ys, window)
    return wx.mean(1), wy.mean(1), wy.std(1)


def window_stats(x, y, lo=145.0, hi=155.0):
    """The headline number: residuals of the frames with lo <= x <= hi (paper: 150 nm RMS)."""
    sel = (np.asarray(x) >= lo) & (np.asarray(x) <= hi)
    v = np.asarray(y, np.float64)[sel]
    return {"n": int(sel.sum()), "mean": float(v.mean()) if len(v) else float("nan"),
            "std": float(v.std()) if len(v) else float("nan")}


def crossover(x, residual_linear, residual_cnn, window=21):
    """The RMS above which the CNN beats the linear reconstructor: the x of the last crossing of the
    two moving averages (linearly interpolated), after which the CNN stays better to the end of the
    data. x[0] of the curve when the CNN is better everywhere; None when it is not better at the top."""
    xm, lin, _ = moving_average(x, residual_linear, window)
    _, cnn, _ = moving_average(x, residual_cnn, window)
    d = lin - cnn                                     # > 0 where the CNN wins
    if d[-1] <= 0:
        return None
    worse = np.nonzero(d <= 0)[0]
    if len(worse) == 0:
        return float(xm[0])
    j = worse[-1]                                     # d[j] <= 0 < d[j+1]
    t = -d[j] / (d[j + 1] - d[j])
    return float(xm[j] + t * (xm[j + 1] - xm[j]))


def marechal_strehl(rms_nm, wavelength_nm=H_BAND_NM):
    return float(np.exp(-(2 * np.pi * rms_nm / wavelength_nm) ** 2))


def strehl_gain(total_nm, linear_nm, cnn_nm, wavelength_nm=H_BAND_NM):
    """The paper's argument: an AO residual of total_nm with the linear reconstructor becomes
    sqrt(total^2 - linear^2 + cnn^2) with the CNN; sensitivity ~ Strehl^2, so the efficiency gain is
    (S_cnn / S_lin)^2 - 1. Paper, 150 / 71 / 44 nm: 139 nm, 72.2 % -> 75.6 %, ~10 %."""
    new = float(np.sqrt(total_nm ** 2 - linear_nm ** 2 + cnn_nm ** 2))
    s0, s1 = marechal_strehl(total_nm, wavelength_nm), marechal_strehl(new, wavelength_nm)
    return {"residual_nm": new, "strehl_linear": s0, "strehl_cnn": s1,
            "efficiency_gain": (s1 / s0) ** 2 - 1}
