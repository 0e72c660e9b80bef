"""Seeded synthetic inputs so the C chain runs before the simulator and the trainer exist.

The geometry follows docs/optics.md: pupil image (sx, sy) centred on detector coordinate
(W/2 + sx*offset, H/2 + sy*offset), labels I1 = (+,+), I2 = (-,+), I3 = (-,-), I4 = (+,-), pixel
(r, c) centred on (c + 0.5, r + 0.5). The 'valid' pixels are those whose centre lies in the
obstructed annulus of diameter pupil_px (obstruction ratio 1/8, as 1 m / 8 m); at the paper's
60 px this gives about 2,800 per pupil. Values are random but of realistic size (a frame holds
the fraction of the entering photons per pixel; reconstructors map slopes / dI to nm).
"""
import numpy as np

PUPIL_SIGNS = [(+1, +1), (-1, +1), (-1, -1), (+1, -1)]   # I1..I4 as (sx, sy)
OBSTRUCTION_RATIO = 1.0 / 8.0


def pupil_local_mask(pupil_px, margin=0.2):
    """bool [pupil_px, pupil_px]: pixel centres inside the annulus of one pupil image."""
    r = pupil_px / 2.0
    c = np.arange(pupil_px) + 0.5 - r
    rr = np.hypot(c[None, :], c[:, None])
    return (rr <= r + margin) & (rr >= OBSTRUCTION_RATIO * r - margin)


def valid_pixels(det_px, pupil_px, offset_px):
    """int32 [4, n_valid] flat detector indices, rows I1..I4, row-major within each square."""
    local = pupil_local_mask(pupil_px)
    lr, lc = np.nonzero(local)                       # row-major order
    rows = []
    for sx, sy in PUPIL_SIGNS:
        r0 = det_px // 2 + sy * offset_px - pupil_px // 2
        c0 = det_px // 2 + sx * offset_px - pupil_px // 2
        assert 0 <= r0 and r0 + pupil_px <= det_px and 0 <= c0 and c0 + pupil_px <= det_px
        rows.append((r0 + lr) * det_px + (c0 + lc))
    return np.array(rows, dtype=np.int32)


def reference_frame(rng, det_px, valid):
    """float32 [H, W]: ~85 % of the light in the pupils with 10 % ripple, a faint halo elsewhere."""
    i0 = np.full(det_px * det_px, 2e-6) * rng.uniform(0.5, 1.5, det_px * det_px)
    flat = valid.reshape(-1)
    i0[flat] = rng.uniform(0.9, 1.1, flat.size) * (0.85 / flat.size)
    return i0.reshape(det_px, det_px).astype(np.float32)


def slopes_f64(frame, valid):
    """Slopes of docs/optics.md in float64 (used only to make reference_slopes.npy)."""
    f = np.asarray(frame, np.float64).reshape(-1)
    a1, a2, a3, a4 = (f[valid[k]] for k in range(4))
    n = (a1 + a2 + a3 + a4).mean()
    return np.concatenate([(a1 - a2 + a4 - a3) / n, (a1 - a4 + a2 - a3) / n])


def random_calibration(seed, det_px=140, pupil_px=60, offset_px=35, n_modes=1603):
    """dict name -> array of the calibration files the code generator reads."""
    rng = np.random.default_rng(seed)
    valid = valid_pixels(det_px, pupil_px, offset_px)
    n_valid = valid.shape[1]
    i0 = reference_frame(rng, det_px, valid)
    ref_slopes = slopes_f64(i0, valid).astype(np.float32)
    decay = (1.0 + np.arange(n_modes)) ** -0.5            # low orders get the larger gains
    r_slopes = (rng.standard_normal((n_modes, 2 * n_valid), dtype=np.float32)
                * (decay[:, None] * 1.0).astype(np.float32))
    r_frame = (rng.standard_normal((n_modes, det_px * det_px), dtype=np.float32)
               * (decay[:, None] * 1e3).astype(np.float32))
    return {"valid_pixels": valid, "reference_frame": i0, "reference_slopes": ref_slopes,
            "reconstructor_slopes": r_slopes, "reconstructor_frame": r_frame}
