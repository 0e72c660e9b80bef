/* pwfsrec_model.h: the constant model descriptor that generated code (build/generated/) fills in
 * and the runtime (libpwfsrec) executes. Everything here is const data: a model is a list of
 * programs (CNN, slopes, frame, gain-scheduled slopes, hybrid, gated hybrid), each a fixed sequence of ops over
 * one workspace.
 *
 * Workspace addressing: every op names its input and output by an offset in floats from the
 * 64-byte-aligned workspace base. Conv tensors are planar C x (H + 2 halo) x row_stride with zero
 * halos that nothing ever writes (init zeroes the workspace), so kernels need no boundary tests.
 * A conv computes only its support (docs/arithmetic.md section 4): the pixels the model's output
 * depends on, listed as 16-pixel tiles with masks; its other pixels keep whatever the buffer held,
 * which no computed output ever reads (the argument: pwfs_codegen/layout.py, conv_supports).
 * Each op is a common header (type, name, in, out) and a union of per-op argument structs.
 * The generator plans the offsets; pwfsrec_init checks every one against workspace_bytes. */
#ifndef PWFSREC_MODEL_H
#define PWFSREC_MODEL_H

#include <stddef.h>
#include <stdint.h>

#define PWFSREC_MODEL_ABI 10u     /* bumped when this header's structs change */
#define PWFSREC_ALIGN_BYTES 64    /* workspace and weight alignment (one cache line, one zmm) */
#define PWFSREC_LANES 16          /* floats per SIMD block: MVM row blocks, conv pixel tiles */
#define PWFSREC_MAX_PRE_OPS 2     /* preprocessing ops per program: the hybrid has PRE_SLOPES and PRE_CNN */

typedef enum {
    PWFSREC_OP_PRE_CNN = 1,     /* frame -> padded input tensor (docs/arithmetic.md section 3) */
    PWFSREC_OP_PRE_FRAME = 2,   /* frame -> dI vector, H*W, scale 1 */
    PWFSREC_OP_PRE_SLOPES = 3,  /* frame -> slopes vector, 2 n_valid */
    PWFSREC_OP_CONV2D = 4,      /* stride 1, 'same' padding, optional fused ReLU */
    PWFSREC_OP_RELU = 5,        /* standalone, in place over `count` floats */
    PWFSREC_OP_GATHER = 6,      /* out[j] = in[index[j]] */
    PWFSREC_OP_LINEAR = 7,      /* out = W in (+ bias), W in 16-row blocks */
    PWFSREC_OP_GAIN = 8,        /* gain-scheduled modal gains: out = gains[bin(rss2(in))] * in */
    PWFSREC_OP_ADD = 9,         /* out = in + in2, elementwise */
    PWFSREC_OP_GATE = 10        /* out = in2, in, or a blend of the two, by the RSS of in2 */
} pwfsrec_op_type;

typedef enum { PWFSREC_LAYOUT_FULL = 0, PWFSREC_LAYOUT_QUADRANTS = 1 } pwfsrec_layout;
typedef enum { PWFSREC_W_F32 = 0, PWFSREC_W_F16 = 1, PWFSREC_W_BF16 = 2 } pwfsrec_wtype;
/* How a conv tensor's values are stored (docs/arithmetic.md section 4b).
 *   F32:    planar, one plane of plane_stride floats per channel.
 *   BF16X2: channel pairs, one plane of plane_stride 32-bit words per pair j = 0 .. ceil(C/2) - 1;
 *           word q of plane j holds bf16(x[2j][q]) in its low 16 bits and bf16(x[2j+1][q]) in its
 *           high 16 bits (bf16 = round to nearest even, subnormals to signed zero); for odd C the
 *           last plane's high halves are +0. Why: one 32-bit lane holds the two products a
 *           bf16 dot-product instruction (VDPBF16PS) sums, and the tensor takes half the bytes. */
typedef enum { PWFSREC_T_F32 = 0, PWFSREC_T_BF16X2 = 1 } pwfsrec_tensor_format;

/* Geometry of a planar padded tensor; all conv tensors of one model share it. */
typedef struct {
    int32_t c, h, w;          /* logical channels, rows, columns */
    int32_t halo;             /* zero border on each side, = max conv padding of the model */
    int32_t row_stride;       /* w + 2 halo, floats */
    int32_t plane_stride;     /* floats between channels: >= (h + 2 halo) row_stride + 16, multiple of 16 */
} pwfsrec_geom;

/* Per-op arguments (one struct per op kind, the union member of pwfsrec_op named below). Offsets
 * are in floats from the workspace base; counts are elements; pointers are const model data that
 * outlive every context, 64-byte aligned where a kernel loads them as vectors. pwfsrec_init checks
 * once what the kernels rely on (offsets and extents against the workspace, weight pointers,
 * shapes, conv tiles, gain edges), so the hot path does not. */

/* PRE_CNN, PRE_FRAME, PRE_SLOPES (u.pre; docs/arithmetic.md sections 3 and 5): the raw frame
 * (uint16 or float, H x W row-major) scaled by the frame's flux, minus a reference.
 *   PRE_CNN:    out = padded input tensor (geom: 1 plane [FULL] or 4 quadrant planes, planar padded
 *               layout of the conv tensors; geom.h x geom.w is the frame, or one quadrant of it),
 *               x = fma(I, scale / total, -ref[p]), ref [H*W] row-major, scale = 1000;
 *               with a flux plane (a model with input.flux_channel, docs/model-format.md) one more
 *               plane after the frame's, plane flux_plane, whose geom.h x geom.w pixels all hold
 *               v = min(sqrtf(RN32(s * flux_k)), flux_max), s = RN32(scale / total) the frame's
 *               scale of x (section 3 step 6; its halo stays zero). Why: a flux-normalised
 *               frame does not say how noisy it is, so a network serving bright and faint stars
 *               gets sqrt(F / total) beside it, 1 at the reference flux F, capped when faint.
 *   PRE_FRAME:  out = dI vector [geom.h * geom.w] (= H*W, row-major, no halo), scale = 1.
 *   PRE_SLOPES: out = slopes [2 n_valid] (x slopes then y slopes), from the four pupils' valid
 *               pixels; ref [2 n_valid]; scale unused (the flux is the valid pixels' sum). */
typedef struct {
    const float *ref;         /* CNN/FRAME: [H*W] row-major; SLOPES: [2 n_valid]; never NULL */
    float scale;              /* CNN: 1000, FRAME: 1 (dimensionless) */
    int32_t layout;           /* PRE_CNN: pwfsrec_layout */
    pwfsrec_geom geom;        /* PRE_CNN: the input tensor's geometry; PRE_FRAME: h, w of the frame */
    const int32_t *valid;     /* PRE_SLOPES: [4][n_valid] flat frame indices, pupils I1..I4 */
    int32_t n_valid;          /* PRE_SLOPES: valid pixels per pupil, >= 1 */
    int32_t flux_plane;       /* PRE_CNN: 0 = no flux plane (plane 0 is always the frame's, so 0 is
                               * free to mean none and a zero-initialised descriptor has none), else
                               * the flux plane's channel index, the last input channel: 1 (FULL)
                               * or 4 (QUADRANTS) */
    float flux_k;             /* PRE_CNN with a flux plane: RN32(F / scale), ADU: F the reference
                               * total (ADU) over the CNN's scale (1000), so that
                               * RN32(scale / total) * flux_k ~ F / total; finite, > 0 */
    float flux_max;           /* PRE_CNN with a flux plane: RN32(M), the cap of v (dimensionless,
                               * = sqrt of a flux ratio); finite, > 0 */
} pwfsrec_pre_args;

/* CONV2D (u.conv): stride 1, 'same' zero padding (kernel = 2 pad + 1, pad <= geom.halo), optional
 * fused ReLU; in and out share geom (planar C x (H + 2 halo) x row_stride, zero halos).
 *   out[co][p] = relu?(fma chain from bias[co] or +0 over ci, ky, kx of w[co][ci][ky][kx] in[ci][p + tap])
 * computed only on the support: n_tiles 16-pixel tiles of the flattened plane, in increasing offset
 * order. Tile t covers plane offsets tile_offset[t] + [0, 16), and bit l of tile_mask[t] is set when
 * pixel tile_offset[t] + l is computed (a real pixel of the support; halo bits are 0). Kernels split
 * the tiles between parts. Every tile starts between the plane's first and last real pixel and past
 * the previous tile's 16 lanes, so all its taps stay inside the plane and no pixel is written twice
 * (pwfsrec_init checks this and every mask bit). */
/* in_format F32: the fp32 chain above. in_format BF16X2 (docs/arithmetic.md section 4b): the
 * weights are bf16 values, the chain runs over channel pairs j in order, then ky, kx, and each
 * (j, ky, kx) is two steps, the odd channel 2j+1 first:
 *   acc = S(acc + w[co][2j+1][ky][kx] x[2j+1][p + tap]);  acc = S(acc + w[co][2j][ky][kx] x[2j][p + tap])
 * S = round to nearest even at 24 bits with an unbounded exponent, then a result below 2^-126 in
 * magnitude becomes a zero of its sign (the arithmetic of VDPBF16PS and of an FMA under FTZ+DAZ;
 * the products of bf16 values are exact). With odd cin the pair of the last channel has a +0 weight
 * and a +0 value in its high half, and its steps are taken like the others. No input of the chain
 * is ever subnormal: the generator stores subnormal weights and biases as +0, and every bf16 value
 * comes from the rounding above. out_format BF16X2 rounds each (ReLU'd) result to bf16 at the store. */
typedef struct {
    pwfsrec_geom geom;        /* of in and out; c is informative (cin planes in, cout out) */
    int32_t cin, cout;        /* channels in and out, >= 1 */
    int32_t kernel, pad;      /* kernel = 2 pad + 1, pad <= geom.halo */
    int32_t relu;             /* 1: ReLU fused after the chain, (v > 0 ? v : +0) */
    int32_t in_format;        /* pwfsrec_tensor_format of in: F32 = the fp32 chain, BF16X2 = the bf16 one */
    int32_t out_format;       /* pwfsrec_tensor_format of out */
    const float *w_oihw;      /* [cout][cin'][k][k]: the reference kernel's plain layout; cin' = cin (F32
                               * in) or cin rounded up to even (BF16X2 in: bf16 values, widened exactly,
                               * the padding channel's +0) */
    const float *w_blocked;   /* per channel group (8,4,2,1 greedy): [cin'][k][k][group], optimised */
    const uint32_t *w_bf16x2; /* BF16X2 in: per channel group [cin'/2][k][k][group] words, bf16 of
                               * w[co][2j] low, w[co][2j+1] high (the dot-product kernel); else NULL */
    const float *bias;        /* [cout] or NULL */
    const int32_t *tile_offset;   /* [n_tiles] plane offsets, strictly increasing by >= 16 */
    const uint16_t *tile_mask;    /* [n_tiles] nonzero lane masks */
    int32_t n_tiles;          /* >= 0 */
} pwfsrec_conv_args;

/* RELU (u.relu): standalone, in place over count floats at `in` (= out): v > 0 ? v : +0. */
typedef struct {
    int32_t count;            /* floats, >= 0 */
} pwfsrec_relu_args;

/* GATHER (u.gather): out[j] = in[index[j]], j < n (the pupil pixels of a padded tensor). */
typedef struct {
    const int32_t *index;     /* [n] offsets into `in`, floats */
    int32_t n;                /* gathered values, >= 1 */
} pwfsrec_gather_args;

/* LINEAR (u.linear; docs/arithmetic.md section 4): y[o] = fma chain over i < n_in of W[o][i] x[i],
 * from bias[o] or +0, in index order. W is stored in 16-row blocks: row o is lane o % 16 of block
 * o / 16. n_blocks = ceil(n_out / 16); rows n_out .. 16 n_blocks - 1 are padding: zero, or
 * (slopes_gc, which reads the first rows of the slopes path's table) that table's next rows. Either
 * way they are computed into y's padding (out holds 16 n_blocks floats) and never read. */
typedef struct {
    int32_t n_in, n_out;      /* >= 1 */
    int32_t n_blocks;         /* ceil(n_out / 16) */
    int32_t wtype;            /* pwfsrec_wtype: storage of w_rows16 */
    const void *w_rows16;     /* [n_blocks][n_in][16] of float or uint16 (fp16 / bf16 bits) */
    const float *bias;        /* [n_out] or NULL */
} pwfsrec_linear_args;

/* GAIN (u.gain; docs/arithmetic.md section 6): the modal optical-gain compensation of a linear
 * estimate, scheduled on its size and on the star's flux. Why: a PWFS's optical gain falls as the
 * wavefront grows, so a linear reconstructor under-estimates large aberrations by a mode-dependent
 * factor; one gain table per band of the estimate's RSS undoes most of it. At faint stars the best
 * modal gains are smaller (the noise in the estimate is shrunk away), so the tables can also be
 * chosen by the frame's flux. v = in[0 .. n_values-1], modes in nm; s = the flux scale of the
 * program's PRE_SLOPES op for this frame, n_valid / (valid pixels' sum) = 1 / (mean valid-pixel
 * flux, ADU), so faint frames have a large s.
 *   fb   = number of k in 0 .. nf-2 with s >= flux_edges[k]               (0 .. nf-1, 0 = brightest)
 *   rss2 = fma chain from +0 over i = 0 .. n_values-1 of v[i] * v[i]    (nm^2; one chain, never
 *          split: with two parts each computes the whole chain, same bits)
 *   with ns = n_shape_bins > 1 and K = shape_from (a shape axis: the high-order share of the RSS,
 *   because two estimates of one RSS but different spectra see different optical gains):
 *   hi2  = fma chain from +0 over i = K .. n_values-1 of v[i] * v[i]    (a second chain, same rules)
 *   sb   = number of j in 0 .. ns-2 with hi2 >= RN32(shape_edge2[fb * (ns-1) + j] * rss2)
 *                                                                       (0 .. ns-1; one f32 multiply)
 *   cell = fb * ns + sb;   with ns <= 1: cell = fb
 *   bin  = number of k in 0 .. n_bins-2 with rss2 >= edge2[cell * (n_bins-1) + k]  (0 .. n_bins-1)
 *   out[i] = gains[(cell * n_bins + bin) * n_values + i] * v[i]        (one f32 multiply)
 * with nf = n_flux_bins (0 counts as 1: a zero-initialised descriptor, or one generated for a
 * model without flux bins, which leaves the two flux fields out, schedules on the RSS alone) and
 * ns = n_shape_bins likewise (0 and 1: no shape axis, the three shape fields unused). rss2 = 0
 * gives hi2 = 0 >= 0 for every j: the last shape bin.
 * A GAIN op with nf > 1 must follow a PRE_SLOPES op in its program (pwfsrec_init checks it).
 * `out` must not overlap `in` (the other part still reads all of `in` for rss2). Unit = values. */
typedef struct {
    int32_t n_values;         /* values in and out, >= 1 */
    int32_t n_bins;           /* RSS bins (gain tables per flux bin), >= 1 */
    const float *edge2;       /* [nf][n_bins - 1] RN32(rss_edges_nm[fb][k]^2), nm^2, each row strictly
                               * ascending, finite, > 0; NULL when n_bins == 1 */
    const float *gains;       /* [nf][n_bins][n_values], finite, dimensionless */
    int32_t n_flux_bins;      /* nf, flux bins, >= 0 (0 and 1: one flux bin) */
    const float *flux_edges;  /* [nf - 1] RN32(flux_scale_edges[k]), 1/ADU, strictly ascending,
                               * finite, > 0; NULL when nf <= 1 */
    int32_t n_shape_bins;     /* ns, shape bins, >= 0 (0 and 1: no shape axis) */
    int32_t shape_from;       /* K, the first high-order value: 1 .. n_values-1 when ns > 1 */
    const float *shape_edge2; /* [nf][ns - 1] RN32(shape_edges[fb][j]^2), each row strictly ascending,
                               * finite, in (0, 1]; NULL when ns <= 1. With ns > 1, edge2 is
                               * [nf][ns][n_bins - 1] and gains [nf][ns][n_bins][n_values] */
} pwfsrec_gain_args;

/* ADD (u.add): out[i] = in[i] + in2[i] (one f32 add), i < n_values; the hybrid's linear estimate
 * plus the network's correction, nm. Unit = values. */
typedef struct {
    int32_t in2;              /* workspace offset of the second operand, floats */
    int32_t n_values;         /* >= 1 */
} pwfsrec_add_args;

/* GATE (u.gate; docs/arithmetic.md section 6b): the network's correction only where the estimate says
 * the pyramid is non-linear. Why: in a closed loop the residual is small in good seeing, the pyramid
 * nearly linear there, and the integrator already averages the noise over frames, so the plain slopes
 * estimate is the best the loop can get; a per-frame correction fitted on single open-loop frames
 * (the gain schedule's shrinkage, the network's) costs Strehl there and pays only where the residual
 * is large. The thresholds depend on the star's flux (a faint star's estimate carries more noise),
 * chosen as GAIN chooses its tables. lin = in2 (the slopes reconstructor's first n_values modes, nm),
 * net = in (the hybrid's output, nm), s = the flux scale of the program's PRE_SLOPES op:
 *   fb   = number of k in 0 .. nf-2 with s >= flux_edges[k]            (GAIN's flux bin)
 *   rss2 = fma chain from +0 over i = 0 .. n_values-1 of lin[i] * lin[i]   (GAIN's chain)
 *   rss2 <  lo2[fb]: out[i] = lin[i];   rss2 >= hi2[fb]: out[i] = net[i]   (lo2 == hi2: a switch)
 *   else: w = (rss2 - lo2[fb]) * inv_span2[fb] (two f32 operations), out[i] = fmaf(w, net[i] - lin[i], lin[i])
 * A NaN rss2 takes the blend, whose NaN the run's output check refuses. out must overlap neither
 * input (the other part still reads all of in2 for rss2). A GATE op with nf > 1 must follow a
 * PRE_SLOPES op in its program (pwfsrec_init checks it). Unit = values. */
typedef struct {
    int32_t in2;              /* workspace offset of lin, floats */
    int32_t n_values;         /* >= 1 */
    int32_t n_flux_bins;      /* nf >= 0 (0 and 1: one flux bin) */
    const float *flux_edges;  /* [nf - 1] as GAIN's, 1/ADU, strictly ascending, finite, > 0; NULL when nf <= 1 */
    const float *lo2, *hi2;   /* [nf] RN32(lo_nm^2) <= RN32(hi_nm^2), nm^2, finite, > 0 */
    const float *inv_span2;   /* [nf] RN32(1 / (hi2 - lo2)) in exact arithmetic, 1/nm^2; 0 where lo2 == hi2 */
} pwfsrec_gate_args;

/* One op: a common header, then the arguments of its type in the union member named by the type
 * (PRE_* -> pre, CONV2D -> conv, RELU -> relu, GATHER -> gather, LINEAR -> linear, GAIN -> gain,
 * ADD -> add, GATE -> gate). Only that member is meaningful; generated code initialises only it. */
typedef struct {
    int32_t type;             /* pwfsrec_op_type */
    const char *name;         /* layer name in manifest.json (for layer-by-layer debugging) */
    int32_t in, out;          /* workspace offsets, floats (PRE_*: in unused, the frame is an argument) */
    union {
        pwfsrec_pre_args pre;
        pwfsrec_conv_args conv;
        pwfsrec_relu_args relu;
        pwfsrec_gather_args gather;
        pwfsrec_linear_args linear;
        pwfsrec_gain_args gain;
        pwfsrec_add_args add;
        pwfsrec_gate_args gate;
    } u;
} pwfsrec_op;

typedef struct {
    const pwfsrec_op *ops;
    int32_t n_ops;
    int32_t out;              /* workspace offset of the final n_out values */
    int32_t n_out;            /* modes written to the caller */
} pwfsrec_program;

typedef struct pwfsrec_model {
    uint32_t abi;             /* PWFSREC_MODEL_ABI */
    const char *name;         /* manifest "name" */
    const char *hash_hex;     /* build hash (docs/model-format.md): generator, model, calibration, options */
    int32_t frame_h, frame_w; /* detector frame, pixels */
    uint32_t saturation_adu;  /* any uint16 pixel >= this: PWFSREC_E_SATURATED */
    size_t workspace_bytes;
    pwfsrec_program cnn, slopes, frame;   /* n_ops == 0: path not generated */
    pwfsrec_program slopes_gc;   /* PRE_SLOPES, LINEAR (first rows of reconstructor_slopes), GAIN */
    pwfsrec_program hybrid;      /* the slopes_gc ops, the cnn ops, ADD of the two outputs */
    /* The rest of the identity, last so that readers of the fields above by offset (pwfs_loop/runtime.py)
     * keep working: what a binary computes, without the generated header it was built with. */
    const char *model_hash_hex;  /* model hash, 64 hex digits: the manifest and tensors generated from */
    const char *calib_hash_hex;  /* calibration files hash, or NULL when generated without a calibration */
    const char *options;         /* the generator's options line: prefix, weight storage, saturation level */
    pwfsrec_program hybrid_gated;  /* the hybrid's ops, then GATE on the slopes estimate and the hybrid's
                                    * output (generated with --gate-rss-nm) */
} pwfsrec_model;

#endif
