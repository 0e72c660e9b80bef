"""Weight layout transforms and the workspace plan: everything the kernels want precomputed.

Conventions shared with runtime_c/include/pwfsrec_model.h:
- conv tensors are planar C x (H + 2 halo) x row_stride, row_stride = W + 2 halo, channels
  plane_stride floats apart (a multiple of 16 with >= 16 floats of slack, so a 16-lane tile may
  read past the last row's halo without leaving the plane); halo = the largest conv padding;
- conv weights: w_oihw as in the model (reference kernel) and w_blocked for the SIMD kernel:
  output channels in greedy groups of 8, 4, 2, 1, each group [cin][k][k][group];
- 16-pixel tiles over the flattened plane, on the grid first + 16 t from the first real pixel; each
  conv keeps only the tiles that hold a pixel of its support (conv_supports: the pixels the model's
  output depends on) and stores, per kept tile, its plane offset (tile_offset) and a mask whose bit l
  is set when pixel tile_offset + l is a support pixel, so stores skip the halo and every pixel
  outside the support;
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


def _dense_tiles(g):
    """(flat offsets, real-pixel mask [n][16]) of the tiles covering every real pixel of one plane."""
    rs, halo, h, w = g["row_stride"], g["halo"], g["h"], g["w"]
    first = halo * rs + halo
    last = (halo + h - 1) * rs + halo + w - 1
    n_tiles = (last - first + LANES) // LANES
    q = first + np.arange(n_tiles * LANES)
    row, col = q // rs - halo, q % rs - halo
    real = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return q, row, col, real


def tile_list(g, support):
    """(int32 offsets, uint16 masks) of the tiles holding a pixel of `support` (bool [h, w])."""
    q, row, col, real = _dense_tiles(g)
    lane = real.copy()
    lane[real] = support[row[real], col[real]]
    lane = lane.reshape(-1, LANES)
    bits = (lane * (1 << np.arange(LANES))).sum(axis=1)
    keep = bits != 0
    return q.reshape(-1, LANES)[keep, 0].astype(np.int32), bits[keep].astype(np.uint16)


def n_dense_tiles(g):
    return _dense_tiles(g)[0].size // LANES


def dilate(mask, pad):
    """Chebyshev dilation by `pad`, clipped to the image: the inputs a 'same' conv's outputs read."""
    h, w = mask.shape
    padded = np.zeros((h + 2 * pad, w + 2 * pad), bool)
    padded[pad:pad + h, pad:pad + w] = mask
    out = np.zeros((h, w), bool)
    for dy in range(2 * pad + 1):
        for dx in range(2 * pad + 1):
            out |= padded[dy:dy + h, dx:dx + w]
    return out


def conv_supports(layers, hw):
    """{layer index: bool [h, w]} for each conv2d: its support S, the output pixels the model's
    final output depends on, the same for every output channel. Backwards from the end: a
    pupil_gather needs the pixels it gathers (any channel), a linear reading the tensor flattened
    needs all of it, a relu passes the set through, and the conv before conv l needs
    dilate(S_l, pad_l) (within the image).

    Why a conv may leave every pixel outside S unwritten (holding an older layer's value from the
    ping-pong buffer, a previous frame's, or zero): by induction from the end. The gather (or the
    flatten) reads only S_last. An output pixel p in S_l reads, per input channel, the pixels
    p + (dy, dx) with |dy|, |dx| <= pad_l: those inside the image are in dilate(S_l, pad_l), which
    is S_(l-1) (or the preprocessed input, written in full, for the first conv), and those outside
    lie in the zero halo (pad_l <= halo), which no kernel writes since mask bits name real pixels
    only. A relu in between is pointwise. So every value the output depends on is a support value
    or a halo zero, and no pixel outside a support is ever read by one."""
    h, w = hw
    tensor_in, kind = [], "tensor"
    for lay in layers:              # which layers read the tensor (the rest read the vector)
        tensor_in.append(kind == "tensor")
        if lay["type"] in ("pupil_gather", "linear"):
            kind = "vector"
    need, out = np.ones((h, w), bool), {}
    for i in reversed(range(len(layers))):
        lay = layers[i]
        if not tensor_in[i]:
            continue
        if lay["type"] == "pupil_gather":
            need = np.zeros(h * w, bool)
            need[np.asarray(lay["indices"], np.int64) % (h * w)] = True
            need = need.reshape(h, w)
        elif lay["type"] == "linear":
            need = np.ones((h, w), bool)
        elif lay["type"] == "conv2d":
            out[i] = need
            need = dilate(need, lay["pad"])
    return out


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
