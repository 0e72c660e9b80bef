"""Ridge regression from reduced intensities to KL coefficients: a linear baseline the paper lacks,
fitted on the CNN's own training set.

    python -m pwfs_trainer.ridge --train DIR --calib DIR --out RIDGE.npz [--val DIR] [--n-modes 400]

Features: the CNN's input, x = I * (1000 / sum(I)) - 1000 * I0 / sum(I0) (data.reduced_intensity,
bit-identical to the C runtime), taken on the union of the four pupil images' valid pixels (the
calibration's valid_pixels.npy, 4 x 2,808 = 11,232 pixels on the paper grid: the pixels the CNN's mask
keeps and the slopes use). Targets: the first n_modes true coefficients, nm. Both centred on their
training means (an intercept), then W = argmin |Xc W - Yc|^2 + lam |W|^2 in closed form, float64:
  n_train >= n_pixels: the normal equations (Xc^T Xc + lam I) W = Xc^T Yc, Xc^T Xc accumulated in
                       chunks of frames (the paper's 17,100 frames never sit in memory at once);
  n_train <  n_pixels: the same solution in its dual form W = Xc^T (Xc Xc^T + lam I)^-1 Yc (the demo's
                       3,000 frames: a 3,000 x 3,000 system instead of 11,232 x 11,232).
lam = alpha * trace(G) / dim(G) (G the Gram matrix used), alpha chosen from ALPHAS by the mean residual
RSS on the validation set (the training run's), or DEFAULT_ALPHA without one. With an eigendecomposition
of G (dim <= EIGH_MAX) every alpha costs one matrix product; above, one linear solve each.
"""
import argparse
import json
import os
import sys

import numpy as np

from . import data

ALPHAS = tuple(10.0 ** k for k in range(-9, 1))   # 1e-9 .. 1
DEFAULT_ALPHA = 1e-3
EIGH_MAX = 6000
SCALE = 1000.0
VERSION = 1


def pixel_subset(calib):
    """Flat detector indices (sorted) of the union of the four pupils' valid pixels."""
    return np.unique(np.asarray(calib.valid_pixels, np.int64).ravel())


def features(frames, calib, pixels, chunk=512):
    """(N, n_pixels) float64 reduced intensities x 1000 on the given pixels."""
    ref = data.reference_term(calib.reference_frame, SCALE)
    out = np.empty((len(frames), len(pixels)), np.float64)
    for i in range(0, len(frames), chunk):
        x = data.reduced_intensity(frames[i:i + chunk], ref, SCALE)
        out[i:i + chunk] = x.reshape(len(x), -1)[:, pixels]
    return out


class Ridge:
    def __init__(self, pixels, x_mean, y_mean, weight, alpha, lam, info):
        self.pixels, self.x_mean, self.y_mean = pixels, x_mean, y_mean
        self.weight, self.alpha, self.lam, self.info = weight, alpha, lam, info   # weight (p, n_modes)

    @property
    def n_modes(self):
        return self.weight.shape[1]

    def predict_features(self, x):
        return (x - self.x_mean) @ self.weight + self.y_mean

    def predict(self, frames, calib, chunk=512):
        """(N, n_modes) float64 nm from raw frames."""
        out = np.empty((len(frames), self.n_modes))
        for i in range(0, len(frames), chunk):
            out[i:i + chunk] = self.predict_features(features(frames[i:i + chunk], calib, self.pixels))
        return out

    def save(self, path):
        tmp = path + ".tmp.npz"
        np.savez(tmp, pixels=self.pixels, x_mean=self.x_mean, y_mean=self.y_mean, weight=self.weight,
                 alpha=self.alpha, lam=self.lam, info=json.dumps(self.info))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path):
        z = np.load(path)
        return cls(z["pixels"], z["x_mean"], z["y_mean"], z["weight"], float(z["alpha"]),
                   float(z["lam"]), json.loads(str(z["info"])))


def _residual(pred, truth):
    e = pred - truth
    return float(np.sqrt((e * e).sum(1)).mean())


def fit(train, calib, n_modes=400, val=None, alphas=ALPHAS, chunk=512, max_train=0, alpha=None):
    """train, val: data.Dataset. alpha: a fixed one; else the best of alphas on val, else
    DEFAULT_ALPHA. Returns a Ridge."""
    n = len(train) if max_train <= 0 else min(max_train, len(train))
    pix = pixel_subset(calib)
    p = len(pix)
    if train.coeffs.shape[1] < n_modes:
        raise ValueError(f"{train.dir}: {train.coeffs.shape[1]} modes, n_modes = {n_modes}")
    y = np.asarray(train.coeffs[:n, :n_modes], np.float64)
    y_mean = y.mean(0)
    yc = y - y_mean
    xv = yv = None
    if val is not None:
        xv = features(val.frames, calib, pix, chunk)
        yv = np.asarray(val.coeffs[:, :n_modes], np.float64)
    if n >= p:
        form = "primal"
        g = np.zeros((p, p))
        s1 = np.zeros(p)
        xty = np.zeros((p, n_modes))
        for i in range(0, n, chunk):
            x = features(train.frames[i:min(i + chunk, n)], calib, pix, chunk)
            g += x.T @ x
            s1 += x.sum(0)
            xty += x.T @ yc[i:i + len(x)]
        x_mean = s1 / n
        g -= n * np.outer(x_mean, x_mean)          # centred Gram; X^T Yc needs no correction
        xc = None
    else:
        form = "dual"
        xc = features(train.frames[:n], calib, pix, chunk)
        x_mean = xc.mean(0)
        xc -= x_mean
        g = xc @ xc.T
    dim = g.shape[0]
    lam_unit = float(np.trace(g)) / dim
    if lam_unit <= 0:
        raise ValueError(f"{train.dir}: the training frames do not vary on the valid pixels")
    cand = [alpha] if alpha is not None else (list(alphas) if xv is not None else [DEFAULT_ALPHA])
    ev = None
    if dim <= EIGH_MAX:
        s, u = np.linalg.eigh(g)
        s = np.maximum(s, 0.0)
        rhs = u.T @ (yc if form == "dual" else xty)              # (dim, n_modes)

    def solve(alpha):
        lam = alpha * lam_unit
        if dim <= EIGH_MAX:
            z = u @ (rhs / (s + lam)[:, None])
        else:
            gg = g.copy()
            gg[np.diag_indices(dim)] += lam
            z = np.linalg.solve(gg, yc if form == "dual" else xty)
        return (xc.T @ z) if form == "dual" else z                # (p, n_modes)

    scores = {}
    best = None
    for a in cand:
        w = solve(a)
        if xv is not None:
            scores[a] = _residual((xv - x_mean) @ w + y_mean, yv)
            if best is None or scores[a] < scores[best[0]]:
                best = (a, w)
        else:
            best = (a, w)
    alpha, w = best
    info = {"version": VERSION, "form": form, "n_train": n, "n_pixels": p, "n_modes": n_modes,
            "pixels": "union of the four pupils' valid pixels (valid_pixels.npy)",
            "train_metadata_sha256": train.metadata_sha256,
            "val_metadata_sha256": val.metadata_sha256 if val is not None else None,
            "calibration_sha256": calib.metadata_sha256, "alpha": alpha,
            "val_residual_nm": {f"{a:g}": v for a, v in scores.items()}}
    return Ridge(pix, x_mean, y_mean, w, alpha, alpha * lam_unit, info)


def fit_cached(path, train, calib, n_modes=400, val=None, log=None):
    """fit(), or the one saved at path when it was fitted on the same data (sha256s, n_modes)."""
    want = {"version": VERSION, "n_modes": n_modes, "train_metadata_sha256": train.metadata_sha256,
            "val_metadata_sha256": val.metadata_sha256 if val is not None else None,
            "calibration_sha256": calib.metadata_sha256, "n_train": len(train)}
    if path and os.path.isfile(path):
        try:
            r = Ridge.load(path)
            if all(r.info.get(k) == v for k, v in want.items()):
                return r
        except (OSError, ValueError, KeyError):
            pass
    if log:
        log(f"ridge: fitting on {len(train)} frames of {train.dir}")
    r = fit(train, calib, n_modes, val)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        r.save(path)
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.ridge", description=__doc__.split("\n")[0])
    ap.add_argument("--train", required=True)
    ap.add_argument("--calib", required=True)
    ap.add_argument("--val", default=None)
    ap.add_argument("--n-modes", type=int, default=400)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        calib = data.open_calibration(a.calib)
        tr = data.open_dataset(a.train, calib)
        va = data.open_dataset(a.val, calib) if a.val else None
        r = fit(tr, calib, a.n_modes, va)
    except (data.CalibrationMismatch, FileNotFoundError, ValueError) as e:
        print(f"ridge: {e}", file=sys.stderr)
        return 2
    r.save(a.out)
    print(f"ridge: {r.info['form']} form, {r.info['n_train']} frames x {r.info['n_pixels']} px -> "
          f"{r.n_modes} modes, alpha {r.alpha:g} -> {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
