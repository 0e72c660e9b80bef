"""Small synthetic calibrations and datasets in the simulator's on-disk format (sim_ref/README.md),
so the trainer can be tested and tried before, or without, `pwfs-sim`.

Not physics: each mode k has a fixed random response pattern D[:, k] over the valid pixels (stored as
the calibration's interaction_frame.npy, [H*W, n_modes]), a frame is I = max(I0 + D c, 0) scaled to
photons with Poisson noise. The clipping and a quadratic term make the map from frame to
coefficients mildly non-linear. What matters here is the file format and a learnable target.

  python -m pwfs_trainer.synth calibrate --out DIR [--detector-px 36 --pupil-det-px 12 --offset 9 --modes 20]
  python -m pwfs_trainer.synth dataset --calib DIR --out DIR --frames N --seed S [--magnitude 8] [--noiseless]
"""
import argparse
import json
import os

import numpy as np



def fnv1a64(text):
    h = 0xCBF29CE484222325
    for b in text.encode():
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def pupil_images(detector_px, pupil_det_px, offset, obstruction=0.125):
    """Geometric footprint (H, W) uint8 and valid pixels (4, n) int32 of four annular pupil images,
    centred on (detector_px/2 +/- offset) on both axes, rows I1 = (+,+), I2 = (-,+), I3 = (-,-),
    I4 = (+,-) as (sign x, sign y), each in row-major order of its square (docs/optics.md)."""
    r = (np.arange(pupil_det_px) + 0.5 - pupil_det_px / 2) / (pupil_det_px / 2)
    rr = np.hypot(r[:, None], r[None, :])
    annulus = (rr <= 1.0) & (rr >= obstruction)                       # (p, p)
    ly, lx = np.nonzero(annulus)                                       # row-major order
    foot = np.zeros((detector_px, detector_px), np.uint8)
    rows = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        r0 = detector_px // 2 + sy * offset - pupil_det_px // 2
        c0 = detector_px // 2 + sx * offset - pupil_det_px // 2
        foot[r0 + ly, c0 + lx] = 1
        rows.append((r0 + ly) * detector_px + (c0 + lx))
    return foot, np.array(rows, dtype=np.int32)


def write_calibration(out, detector_px=36, pupil_det_px=12, offset=9, n_modes=20, seed=0,
                      **params):
    os.makedirs(out, exist_ok=True)
    foot, valid = pupil_images(detector_px, pupil_det_px, offset)
    rng = np.random.default_rng(seed)
    # I0: 90 % of the light evenly in the pupils, the rest as a faint halo (fractions of the photons).
    halo = np.exp(-np.hypot(*np.meshgrid(np.arange(detector_px) - detector_px / 2 + 0.5,
                                         np.arange(detector_px) - detector_px / 2 + 0.5)) / offset)
    i0 = 0.9 * foot / foot.sum() + 0.05 * halo / halo.sum()
    # Mode responses: smooth random patterns on the valid pixels, relative to I0, ~1 % per nm, with
    # amplitude falling with the mode index like the response of higher KL modes does.
    yy, xx = np.divmod(np.arange(detector_px * detector_px), detector_px)
    d = np.zeros((detector_px * detector_px, n_modes))
    idx = valid.ravel()
    for k in range(n_modes):
        f = rng.normal(size=(3, 2)) * (1 + k) ** 0.5 / pupil_det_px
        ph = rng.uniform(0, 2 * np.pi, 3)
        g = sum(np.cos(2 * np.pi * (f[j, 0] * xx[idx] + f[j, 1] * yy[idx]) + ph[j]) for j in range(3))
        d[idx, k] = 0.01 * i0.ravel()[idx] * g / 3
    p = {"detector_px": detector_px, "pupil_det_px": pupil_det_px, "pupil_offset_det_px": offset,
         "n_modes": n_modes, "synth_seed": seed, **params}
    # As pwfs-sim: calibration_id = 64-bit FNV-1a of the parameters and the code version.
    meta = {"kind": "pwfs-calibration", "format_version": 1,
            "calibration_id": fnv1a64(json.dumps(p) + "pwfs_trainer.synth"), "code_version": "pwfs_trainer.synth",
            "params": p, "n_modes": n_modes, "n_valid": int(valid.shape[1]),
            "detector_shape": [detector_px, detector_px]}
    with open(os.path.join(out, "metadata.json"), "w") as f:
        json.dump(meta, f, indent=2)
    np.save(os.path.join(out, "reference_frame.npy"), i0.astype(np.float32))
    np.save(os.path.join(out, "valid_pixels.npy"), valid)
    np.save(os.path.join(out, "pupil_footprint.npy"), foot)
    np.save(os.path.join(out, "interaction_frame.npy"), d.astype(np.float32))
    # The files that identify a basis (pwfs_codegen/fingerprint.py): a pupil, orthonormal piston-free
    # "modes" on it and a slopes reconstructor; random, as the responses above.
    P = 16
    r = np.hypot(*np.meshgrid(np.arange(P) + 0.5 - P / 2, np.arange(P) + 0.5 - P / 2)) / (P / 2)
    pupil = (r <= 1) & (r >= 0.125)
    q, _ = np.linalg.qr(np.c_[np.ones(pupil.sum()), rng.normal(size=(pupil.sum(), n_modes))])
    modes = np.zeros((n_modes, P, P), np.float32)
    modes[:, pupil] = (q[:, 1:] * np.sqrt(pupil.sum())).T
    np.save(os.path.join(out, "pupil.npy"), pupil.astype(np.uint8))
    np.save(os.path.join(out, "kl_modes.npy"), modes)
    np.save(os.path.join(out, "reconstructor_slopes.npy"),
            rng.normal(size=(n_modes, 2 * valid.shape[1])).astype(np.float32))
    return out


def write_dataset(out, calib, n_frames, seed, magnitude=8.0, noiseless=False,
                  rms_min_nm=0.0, rms_max_nm=200.0, photons_mag8=1.37e5, fvalue=2.0):
    os.makedirs(out, exist_ok=True)
    cmeta = json.load(open(os.path.join(calib, "metadata.json")))
    i0 = np.load(os.path.join(calib, "reference_frame.npy")).astype(np.float64)
    d = np.load(os.path.join(calib, "interaction_frame.npy")).astype(np.float64)  # (H*W, M)
    h, w = i0.shape
    m = d.shape[1]
    rng = np.random.default_rng(seed)
    # Coefficients with a falling spectrum, RSS uniform in [min, max]; map RMS 5 % above (fitting error).
    c = rng.normal(size=(n_frames, m)) * (1.0 + np.arange(m)) ** -0.9
    rss = rng.uniform(rms_min_nm, rms_max_nm, n_frames)
    c *= (rss / np.maximum(np.sqrt((c * c).sum(1)), 1e-12))[:, None]
    lin = c @ d.T                                                      # (N, H*W)
    i = np.maximum(i0.ravel() + lin - 0.3 * lin * lin / np.maximum(i0.ravel(), 1e-9), 0.0)
    i = i.reshape(n_frames, h, w)
    if noiseless:
        np.save(os.path.join(out, "frames_noiseless.npy"), i.astype(np.float32))
    else:
        nph = photons_mag8 * 10 ** (-0.4 * (magnitude - 8.0))
        adu = np.clip(rng.poisson(i * nph), 0, 65535).astype(np.uint16)
        np.save(os.path.join(out, "frames.npy"), adu)
    np.save(os.path.join(out, "coeffs.npy"), c.astype(np.float32))
    np.save(os.path.join(out, "rss_nm.npy"), rss.astype(np.float32))
    np.save(os.path.join(out, "rms_nm.npy"), (1.05 * rss).astype(np.float32))
    # A stand-in for the slopes reconstructor: the truth plus an error growing with the RMS.
    noise = rng.normal(size=c.shape) * (0.02 + 0.002 * rss[:, None]) * np.abs(c).mean(1, keepdims=True)
    np.save(os.path.join(out, "linear_slopes.npy"), (c * (1 - rss[:, None] / 1000) + noise).astype(np.float32))
    np.save(os.path.join(out, "pupil_flux_fraction.npy"), (i.sum((1, 2)) / i0.sum()).astype(np.float32))
    params = dict(cmeta["params"], fvalue=fvalue, rms_min_nm=rms_min_nm, rms_max_nm=rms_max_nm)
    meta = {"kind": "pwfs-dataset", "format_version": 1, "code_version": "pwfs_trainer.synth",
            "calibration": {"id": cmeta["calibration_id"], "path": os.path.abspath(calib)},
            "params": params, "seed": seed, "noiseless": noiseless,
            "magnitude": None if noiseless else magnitude, "n_frames": n_frames, "n_modes": m,
            "has_frames_noiseless": noiseless}
    with open(os.path.join(out, "metadata.json"), "w") as f:
        json.dump(meta, f, indent=2)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.synth", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("calibrate")
    c.add_argument("--out", required=True)
    c.add_argument("--detector-px", type=int, default=36)
    c.add_argument("--pupil-det-px", type=int, default=12)
    c.add_argument("--offset", type=int, default=9)
    c.add_argument("--modes", type=int, default=20)
    c.add_argument("--seed", type=int, default=0)
    d = sub.add_parser("dataset")
    d.add_argument("--calib", required=True)
    d.add_argument("--out", required=True)
    d.add_argument("--frames", type=int, required=True)
    d.add_argument("--seed", type=int, required=True)
    d.add_argument("--magnitude", type=float, default=8.0)
    d.add_argument("--noiseless", action="store_true")
    a = ap.parse_args(argv)
    if a.cmd == "calibrate":
        write_calibration(a.out, a.detector_px, a.pupil_det_px, a.offset, a.modes, a.seed)
    else:
        write_dataset(a.out, a.calib, a.frames, a.seed, a.magnitude, a.noiseless)


if __name__ == "__main__":
    main()
