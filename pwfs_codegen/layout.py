"""Weight layout transforms and the workspace plan: everything the kernels want precomputed.

Conventions shared with runtime_c/include/pwfsrec_model.h:
- conv tensors are planar C x (H + 2 halo) x row_stride, row_stride = W + 2 halo, channels
  plane_stride floats apart (a multiple of 16 with >= 16 floats of slack, so a 16-lane tile may
  read past the last row's halo without leaving the plane); halo = the largest conv padding;
- conv weights: w_oihw as in the model (reference kernel) and w_blocked for the SIMD kernel:
  output channels in greedy groups of 8, 4, 2, 1, each group [cin][k][k][group];
- each conv's support (conv_supports: the pixels the model's output depends on) as 16-pixel tiles
  of the flattened plane (tile_list: each tile starts at the first support pixel the tiles before it
  leave uncovered), stored per tile as its plane offset (tile_offset) and a mask whose bit l is set
  when pixel tile_offset + l is a support pixel, so stores skip the halo and every pixel outside
  the support;
- linear / MVM weights: rows in blocks of 16, [n_blocks][n_in][16], padding rows zero, stored as
  float32, or as float16 / bfloat16 bits (round to nearest even, docs/arithmetic.md section 2).
"""
import numpy as np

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


def tile_list(g, support):
    """(int32 offsets, uint16 masks) of the 16-pixel tiles that compute `support` (bool [h, w]).

    The rule: in flat plane order, each tile starts at the first support pixel not covered by the
    tiles before it, and its mask holds the support pixels among its 16 lanes. So a row's run of
    support pixels is covered by consecutive tiles from its first pixel on, its last tile partial,
    except that a partial tile also takes the pixels of the next run (the other pupil of the row,
    or the next row's run across the halo) that fall within its 16 lanes. This greedy cover has the
    fewest tiles of any, hence the fewest lanes computed: on the paper CNN's convs 1.06 to 1.16 x
    their support pixels (1.09 x weighted by FLOPs), against 1.12 to 1.33 x (1.21 x) for tiles on a
    fixed grid from the first pixel; a strict per-run cover gives 1.12 x there, and more than the
    grid on small images, where the runs are short.

    Each tile starts past the previous one's 16 lanes, so tiles never overlap and no pixel is
    written twice (pwfsrec_init checks it). Every tile starts on a real pixel, so its lanes and
    their taps (pad <= halo rows and columns away) stay in the plane: a tile near a row's end reads
    into the halo and the next row, and one starting at the last pixel reads at most 15 floats
    past the bottom halo, within plane_stride's 16 floats of slack.
    """
    rs, halo = g["row_stride"], g["halo"]
    ys, xs = np.nonzero(support)                    # row-major, so q is increasing
    q = (ys + halo) * rs + xs + halo
    starts, first = [], []
    i = 0
    while i < q.size:
        starts.append(q[i])
        first.append(i)
        i = int(np.searchsorted(q, q[i] + LANES))   # the first pixel past this tile's lanes
    offs = np.array(starts, np.int64)
    tile = np.repeat(np.arange(offs.size), np.diff(np.append(np.array(first, np.int64), q.size)))
    bits = np.zeros(offs.size, np.int64)
    np.add.at(bits, tile, np.left_shift(1, q - offs[tile]))     # distinct lanes: the sum is the OR
    return offs.astype(np.int32), bits.astype(np.uint16)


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
        if lay.type in ("pupil_gather", "linear"):
            kind = "vector"
    need, out = np.ones((h, w), bool), {}
    for i in reversed(range(len(layers))):
        lay = layers[i]
        if not tensor_in[i]:
            continue
        if lay.type == "pupil_gather":
            need = np.zeros(h * w, bool)
            need[np.asarray(lay.indices, np.int64) % (h * w)] = True
            need = need.reshape(h, w)
        elif lay.type == "linear":
            need = np.ones((h, w), bool)
        elif lay.type == "conv2d":
            out[i] = need
            need = dilate(need, lay.pad)
    return out


def padded_offsets(flat_idx, g):
    """Flat C x H x W row-major indices -> offsets into the padded planar buffer."""
    flat_idx = np.asarray(flat_idx, np.int64)
    hw = g["h"] * g["w"]
    c, rem = flat_idx // hw, flat_idx % hw
    y, x = rem // g["w"], rem % g["w"]
    return (c * g["plane_stride"] + (y + g["halo"]) * g["row_stride"] + x + g["halo"]).astype(np.int32)


# The smallest magnitudes that round to infinity: the midpoint above the largest finite value, which
# has an odd significand and so ties upwards. binary16: 65504 + 16; bfloat16: the float32 pattern
# 0x7F7F8000, 2^128 - 2^119.
F16_OVERFLOW = 65520.0
BF16_OVERFLOW = float(2.0 ** 128 - 2.0 ** 119)
BF16_INF = 0x7F80


def _first(mask):
    """'[i, j]' of the first True of mask, for one-line messages."""
    return "[" + ", ".join(str(int(i)) for i in np.unravel_index(int(np.argmax(mask)), mask.shape)) + "]"


def storage_bits(w, storage):
    """float32 weights -> what the tables hold: the float32 values for fp32, else the uint16 bits of
    float16 / bfloat16 rounded to nearest even (docs/arithmetic.md section 2).

    Written apart from the golden model's rounding (pwfs_codegen/golden.py) on purpose: a shared routine
    would make a rounding bug invisible to the golden vectors. Refuses, one line each, a weight that
    is not finite or that rounds to infinity: the kernels would widen it to Inf and every frame
    would end in PWFSREC_E_NONFINITE_OUTPUT instead of the build failing here."""
    w = np.asarray(w, np.float32)
    bad = ~np.isfinite(w)
    if bad.any():
        raise ValueError(f"weight {_first(bad)} is {float(w[bad][0])!r}: weights must be finite")
    if storage == "fp32":
        return w
    if storage == "fp16":
        with np.errstate(over="ignore"):
            h = w.astype(np.float16)          # NumPy's conversion rounds to nearest even
        over = np.isinf(h)
        if over.any():
            raise ValueError(f"weight {_first(over)} = {float(w[over][0]):.9g} is outside the binary16 range "
                             f"(|w| >= {F16_OVERFLOW:g} rounds to infinity); use --storage bf16 or fp32")
        return h.view(np.uint16)
    if storage == "bf16":
        u = w.view(np.uint32)
        # add just under half of the dropped 16 bits, plus one when the kept half is odd, then
        # truncate: ties go to the even neighbour. Finite patterns are <= 0x7F7FFFFF in magnitude,
        # so the sum stays below 2^32 and a carry into the exponent is the correct round-up.
        kept = ((u + np.uint32(0x7FFF) + ((u >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)).astype(np.uint16)
        over = (kept & np.uint16(0x7FFF)) == BF16_INF
        if over.any():
            raise ValueError(f"weight {_first(over)} = {float(w[over][0]):.9g} rounds to infinity in bfloat16 "
                             f"(|w| >= {BF16_OVERFLOW:.8g}); use --storage fp32")
        return kept
    raise ValueError(f"unknown storage {storage!r}")


def rows16(w, storage):
    """[n_out][n_in] float32 -> ([n_blocks][n_in][16] in the storage dtype, n_blocks); padding rows
    are zero bits, +0.0 in every storage."""
    n_out, n_in = w.shape
    nb = (n_out + LANES - 1) // LANES
    bits = storage_bits(w, storage)
    full = np.zeros((nb * LANES, n_in), bits.dtype)
    full[:n_out] = bits
    return np.ascontiguousarray(full.reshape(nb, LANES, n_in).transpose(0, 2, 1)), nb


# ---- bf16 convolutions (--conv-precision bf16; docs/arithmetic.md section 4b) -------------------------
F32_EXP_MASK = 0x7F800000


def f32_to_bf16_bits(v):
    """float32 array -> uint16 bf16 bits by runtime_c's pwfsrec_f32_to_bf16 (VCVTNEPS2BF16): an
    exponent field of 0 (zero or subnormal) to a zero of its sign, a NaN to the quiet NaN of its
    top 16 bits, else round to nearest, ties to even, on the bit pattern (an overflow carries into
    the exponent and gives the infinity of its sign). Integer operations on the bits, as the C does,
    and apart from the golden model's rounding (pwfs_codegen/golden.py round_bf16) on purpose."""
    u = np.asarray(v, np.float32).view(np.uint32).astype(np.uint64)      # no wrap-around in the sum
    top = (u >> 16) & 0xFFFF
    rounded = ((u + 0x7FFF + (top & 1)) >> 16) & 0xFFFF
    out = np.where((u & F32_EXP_MASK) == 0, top & 0x8000, rounded)
    out = np.where((u & 0x7FFFFFFF) > F32_EXP_MASK, top | 0x0040, out)
    return out.astype(np.uint16)


def bf16_bits_to_f32(b):
    """uint16 bf16 bits -> their float32 values (exact: the bits are a float32's top half)."""
    return (np.asarray(b, np.uint16).astype(np.uint32) << np.uint32(16)).view(np.float32)


def conv_bf16_weights(w, bias):
    """The tables of a conv with in_format BF16X2 (pwfsrec_model.h pwfsrec_conv_args) from float32
    w [cout][cin][k][k] and bias [cout] or None: a dict of
      w_oihw   float32 [cout][cin'][k][k], the bf16 values widened (exact), cin' = cin rounded up to
               even, the padding channel's weights +0;
      w_blocked conv_blocked of that array: per channel group (8,4,2,1) [cin'][k][k][group];
      w_bf16x2 uint32 per channel group [cin'/2][k][k][group]: bf16 of channel 2j in the low 16 bits,
               of 2j+1 in the high 16 bits (one word = the pair one VDPBF16PS lane multiplies);
      bias     float32 [cout] with subnormals stored as +0 (the chain's accumulator is never
               subnormal: S and VDPBF16PS read it so, and FTZ/DAZ FMAs differ on a negative one), or None;
      cin_even cin'.
    Refuses (ValueError) a weight that is not finite or rounds to infinity: every frame would end in
    PWFSREC_E_NONFINITE_OUTPUT instead of the build failing here."""
    w = np.asarray(w, np.float32)
    bad = ~np.isfinite(w)
    if bad.any():
        raise ValueError(f"weight {_first(bad)} is {float(w[bad][0])!r}: weights must be finite")
    bits = f32_to_bf16_bits(w)
    over = (bits & np.uint16(0x7FFF)) == BF16_INF
    if over.any():
        raise ValueError(f"weight {_first(over)} = {float(w[over][0]):.9g} rounds to infinity in bfloat16 "
                         f"(|w| >= {BF16_OVERFLOW:.8g}); use --conv-precision fp32")
    cout, cin, k, _ = w.shape
    cin_even = cin + cin % 2
    padded = np.zeros((cout, cin_even, k, k), np.uint16)          # bits 0: +0
    padded[:, :cin] = bits
    w_oihw = bf16_bits_to_f32(padded)
    words, c0 = [], 0
    for g in channel_groups(cout):
        grp = padded[c0:c0 + g].transpose(1, 2, 3, 0).astype(np.uint32)      # [cin'][k][k][g]
        pairs = grp.reshape(cin_even // 2, 2, k, k, g)
        words.append((pairs[:, 0] | (pairs[:, 1] << np.uint32(16))).reshape(-1))
        c0 += g
    b = None
    if bias is not None:
        src = np.ascontiguousarray(bias, np.float32)
        sub = ((src.view(np.uint32) & np.uint32(F32_EXP_MASK)) == 0) & (src != 0)   # zeros keep their sign
        b = np.where(sub, np.float32(0.0), src).astype(np.float32)
    return {"w_oihw": w_oihw, "w_blocked": conv_blocked(w_oihw), "w_bf16x2": np.concatenate(words).astype(np.uint32),
            "bias": b, "cin_even": cin_even}
