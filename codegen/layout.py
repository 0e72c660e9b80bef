"""Weight layout transforms and the workspace plan: everything the kernels want precomputed.

Conventions shared with runtime_c/include/pwfsrec_model.h:
- conv tensors are planar C x (H + 2 halo) x row_stride, row_stride = W + 2 halo, channels
  plane_stride floats apart (a multiple of 16 with >= 16 floats of slack, so a 16-lane tile may
  read past the last row's halo without leaving the plane); halo = the largest conv padding;
- conv weights: w_oihw as in the model (reference kernel) and w_blocked for the SIMD kernel:
  output channels in greedy groups of 8, 4, 2, 1, each group [cin][k][k][group];
- 16-pixel tiles over the flattened plane starting at the first real pixel; tile_mask[t] has bit l
  set when pixel tile_first + 16 t + l is a real pixel (not halo), so stores skip the halo;
- linear / MVM weights: rows in blocks of 16, [n_blocks][n_in][16], padding rows zero, stored as
  float32, or as float16 / bfloat16 bits (round to nearest even, docs/arithmetic.md section 2).
"""
import numpy as np

from .golden import round_storage

LANES = 16
ALIGN_FLOATS = 16          # 64 bytes


def align(n, a=ALIGN_FLOATS):
    return (n + a - 1) // a * a


def channel_groups(cout):
    """Greedy split of output channels into SIMD register groups: 8s, then 4, 2, 1 (8 channels x 3
    pixel tiles = 24 accumulators: 3 loads + 8 broadcasts per 24 FMAs, so the FMA ports bind)."""
    groups, left = [], cout
    for g in (8, 4, 2, 1):
        while left >= g:
            groups.append(g)
            left -= g
    return groups


def conv_blocked(w):
    """[cout][cin][k][k] -> concatenation over channel groups of [cin][k][k][group]."""
    cout = w.shape[0]
    parts, c0 = [], 0
    for g in channel_groups(cout):
        parts.append(np.ascontiguousarray(w[c0:c0 + g].transpose(1, 2, 3, 0)).reshape(-1))
        c0 += g
    return np.concatenate(parts).astype(np.float32)


def geometry(c, h, w, halo):
    rs = w + 2 * halo
    plane = align((h + 2 * halo) * rs + LANES)
    return {"c": c, "h": h, "w": w, "halo": halo, "row_stride": rs, "plane_stride": plane}


def tile_masks(g):
    """(tile_first, uint16 masks) for the 16-pixel tiles covering every real pixel of one plane."""
    rs, halo, h, w = g["row_stride"], g["halo"], g["h"], g["w"]
    first = halo * rs + halo
    last = (halo + h - 1) * rs + halo + w - 1
    n_tiles = (last - first + LANES) // LANES
    q = first + np.arange(n_tiles * LANES)
    row, col = q // rs, q % rs
    real = (row >= halo) & (row < halo + h) & (col >= halo) & (col < halo + w)
    bits = (real.reshape(n_tiles, LANES) * (1 << np.arange(LANES))).sum(axis=1)
    return first, bits.astype(np.uint16)


def padded_offsets(flat_idx, g):
    """Flat C x H x W row-major indices -> offsets into the padded planar buffer."""
    flat_idx = np.asarray(flat_idx, np.int64)
    hw = g["h"] * g["w"]
    c, rem = flat_idx // hw, flat_idx % hw
    y, x = rem // g["w"], rem % g["w"]
    return (c * g["plane_stride"] + (y + g["halo"]) * g["row_stride"] + x + g["halo"]).astype(np.int32)


def rows16(w, storage):
    """[n_out][n_in] float32 -> ([n_blocks][n_in][16] in the storage dtype, n_blocks)."""
    n_out, n_in = w.shape
    nb = (n_out + LANES - 1) // LANES
    wr = round_storage(w, storage)
    full = np.zeros((nb * LANES, n_in), np.float32)
    full[:n_out] = wr
    blocked = np.ascontiguousarray(full.reshape(nb, LANES, n_in).transpose(0, 2, 1))
    if storage == "fp32":
        return blocked, nb
    if storage == "fp16":
        return blocked.astype(np.float16).view(np.uint16), nb       # exact: values are fp16 already
    return (blocked.view(np.uint32) >> 16).astype(np.uint16), nb    # exact: low halves are zero
