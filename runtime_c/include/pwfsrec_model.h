/* pwfsrec_model.h: the constant model descriptor that generated code (build/generated/) fills in
 * and the runtime (libpwfsrec) executes. Everything here is const data: a model is a list of
 * programs (CNN, slopes, frame, gain-scheduled slopes, hybrid), each a fixed sequence of ops over
 * one workspace.
 *
 * Workspace addressing: every op names its input and output by an offset in floats from the
 * 64-byte-aligned workspace base. Conv tensors are planar C x (H + 2 halo) x row_stride with zero
 * halos that nothing ever writes (init zeroes the workspace), so kernels need no boundary tests.
 * A conv computes only its support (docs/arithmetic.md section 4): the pixels the model's output
 * depends on, listed as 16-pixel tiles with masks; its other pixels keep whatever the buffer held,
 * which no computed output ever reads (the argument: codegen/layout.py, conv_supports).
 * The generator plans the offsets; pwfsrec_init checks every one against workspace_bytes. */
#ifndef PWFSREC_MODEL_H
#define PWFSREC_MODEL_H

#include <stddef.h>
#include <stdint.h>

#define PWFSREC_MODEL_ABI 3u      /* bumped when this header's structs change */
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
    PWFSREC_OP_ADD = 9          /* out = in + in2, elementwise */
} pwfsrec_op_type;

typedef enum { PWFSREC_LAYOUT_FULL = 0, PWFSREC_LAYOUT_QUADRANTS = 1 } pwfsrec_layout;
typedef enum { PWFSREC_W_F32 = 0, PWFSREC_W_F16 = 1, PWFSREC_W_BF16 = 2 } pwfsrec_wtype;

/* Geometry of a planar padded tensor; all conv tensors of one model share it. */
typedef struct {
    int32_t c, h, w;          /* logical channels, rows, columns */
    int32_t halo;             /* zero border on each side, = max conv padding of the model */
    int32_t row_stride;       /* w + 2 halo, floats */
    int32_t plane_stride;     /* floats between channels: >= (h + 2 halo) row_stride + 16, multiple of 16 */
} pwfsrec_geom;

typedef struct {
    int32_t type;             /* pwfsrec_op_type */
    const char *name;         /* layer name in manifest.json (for layer-by-layer debugging) */
    int32_t in, out;          /* workspace offsets, floats */

    /* PRE_*: the reference subtracted after scaling (section 2), n_pixels = frame H*W */
    const float *ref;         /* CNN/FRAME: [H*W] row-major; SLOPES: [2 n_valid] */
    float scale;              /* 1000 (CNN) or 1 (FRAME) */
    int32_t layout;           /* PRE_CNN: pwfsrec_layout */
    const int32_t *valid;     /* PRE_SLOPES: [4][n_valid] flat frame indices, pupils I1..I4 */
    int32_t n_valid;

    /* CONV2D (in/out share geom) */
    pwfsrec_geom geom;
    int32_t cin, cout, kernel, pad, relu;
    const float *w_oihw;      /* [cout][cin][k][k]: the reference kernel's plain layout */
    const float *w_blocked;   /* per channel group (8,4,2,1 greedy): [cin][k][k][group], optimised */
    const float *bias;        /* [cout] or NULL */
    /* The support as n_tiles 16-pixel tiles of the flattened plane, in increasing offset order:
     * tile t covers plane offsets tile_offset[t] + [0, 16), and bit l of tile_mask[t] is set when
     * pixel tile_offset[t] + l is computed (a real pixel of the support; halo bits are 0). Kernels
     * split the tiles between parts. Every tile starts between the plane's first and last real
     * pixel, so all its taps stay inside the plane (pwfsrec_init checks this and every mask bit). */
    const int32_t *tile_offset;
    const uint16_t *tile_mask;
    int32_t n_tiles;

    /* RELU */
    int32_t count;

    /* GATHER: n entries, offsets into `in` */
    const int32_t *index;
    int32_t n;

    /* LINEAR: y[o] = fma chain over i < n_in of W[o][i] x[i], from bias[o] or +0 */
    int32_t n_in, n_out, n_blocks;   /* n_blocks = ceil(n_out / 16); rows n_out .. 16 n_blocks - 1
                                      * are padding: zero, or (slopes_gc, which reads the first rows
                                      * of the slopes path's table) that table's next rows. Either
                                      * way they are computed into y's padding and never read. */
    int32_t wtype;            /* pwfsrec_wtype */
    const void *w_rows16;     /* [n_blocks][n_in][16] of float or uint16 (fp16 / bf16 bits) */
    const float *lin_bias;    /* [n_out] or NULL */

    /* GAIN (docs/arithmetic.md section 6): the modal optical-gain compensation of a linear
     * estimate, scheduled on its size. Why: a PWFS's optical gain falls as the wavefront grows, so
     * a linear reconstructor under-estimates large aberrations by a mode-dependent factor; one gain
     * table per band of the estimate's RSS undoes most of it. v = in[0 .. n_values-1], modes in nm.
     *   rss2 = fma chain from +0 over i = 0 .. n_values-1 of v[i] * v[i]    (nm^2; one chain, never
     *          split: with two parts each computes the whole chain, same bits)
     *   bin  = number of k in 0 .. n_bins-2 with rss2 >= edge2[k]           (0 .. n_bins-1)
     *   out[i] = gains[bin * n_values + i] * v[i]                           (one f32 multiply)
     * edge2[k] = RN32(rss_edges_nm[k]^2) of the manifest, nm^2, strictly ascending, finite, > 0;
     * NULL when n_bins == 1 (a plain per-mode gain). gains: [n_bins][n_values], finite. `out` must
     * not overlap `in` (the other part still reads all of `in` for rss2). Unit = values. */
    int32_t n_values;         /* GAIN, ADD: values in and out, >= 1 */
    int32_t n_bins;           /* GAIN: gain tables, >= 1 */
    const float *edge2;       /* GAIN: [n_bins - 1] squared RSS bin edges, nm^2, or NULL */
    const float *gains;       /* GAIN: [n_bins][n_values], dimensionless */

    /* ADD: out[i] = in[i] + in2[i] (one f32 add), i < n_values; the hybrid's linear estimate plus
     * the network's correction, nm. Unit = values. */
    int32_t in2;              /* workspace offset of the second operand, floats */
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
    const char *hash_hex;     /* SHA-256 of the model (docs/model-format.md) and calibration */
    int32_t frame_h, frame_w; /* detector frame, pixels */
    uint32_t saturation_adu;  /* any uint16 pixel >= this: PWFSREC_E_SATURATED */
    size_t workspace_bytes;
    pwfsrec_program cnn, slopes, frame;   /* n_ops == 0: path not generated */
    pwfsrec_program slopes_gc;   /* PRE_SLOPES, LINEAR (first rows of reconstructor_slopes), GAIN */
    pwfsrec_program hybrid;      /* the slopes_gc ops, the cnn ops, ADD of the two outputs */
} pwfsrec_model;

#endif
