/* pwfsrec_kernels.h: the kernels behind the runtime, public so tests (and integrators who drive
 * ops themselves) can call each variant directly and compare them bit for bit.
 *
 * Every kernel takes the op descriptor (its arguments in the union member of its type,
 * pwfsrec_model.h: op->u.conv, op->u.linear, ...), raw input/output pointers into the workspace,
 * and (part, n_parts): it computes only its share of the outputs,
 * outputs [n * part / n_parts, n * (part + 1) / n_parts) of its own unit (rows, tiles, blocks,
 * values). Shares never overlap and no output's fma chain is ever split, so any n_parts gives the
 * same bits (docs/arithmetic.md). Kernels return PWFSREC_E_ARG on a bad argument and never allocate.
 * _ref: portable C99 (plain loops, libm fmaf). _avx512: AVX-512F/BW/VL intrinsics; call only where
 * pwfsrec_cpu_has_avx512() is true. _avx2: AVX2 + FMA + F16C intrinsics (256-bit), the same
 * vectorisation at half the width; call only where pwfsrec_cpu_has_avx2() is true. All three give
 * the same bits. */
#ifndef PWFSREC_KERNELS_H
#define PWFSREC_KERNELS_H

#include <math.h>

#include "pwfsrec.h"

/* [lo, hi) of n units for this part. */
static inline void pwfsrec_share(int32_t n, int part, int n_parts, int32_t *lo, int32_t *hi)
{
    *lo = (int32_t)(((int64_t)n * part) / n_parts);
    *hi = (int32_t)(((int64_t)n * (part + 1)) / n_parts);
}

/* The flux bin of the GAIN and GATE ops: how many of the nf - 1 ascending edges the frame's flux
 * scale s reaches (s >= edge; a NaN s reaches none); 0 when nf <= 1. */
static inline int32_t pwfsrec_flux_bin(float s, const float *edges, int32_t nf)
{
    int32_t fb = 0;
    for (int32_t k = 0; k < nf - 1; k++) fb += (s >= edges[k]);
    return fb;
}

/* rss2 of the GAIN and GATE ops: one fma chain of v[i]^2 from +0 in increasing i (nm^2), so the two
 * ops give the same bits for the same estimate. */
static inline float pwfsrec_rss2_f32(const float *v, int32_t n)
{
    float rss2 = 0.0f;
    for (int32_t i = 0; i < n; i++) rss2 = fmaf(v[i], v[i], rss2);
    return rss2;
}

int pwfsrec_cpu_has_avx512(void);
/* AVX512_BF16 (VDPBF16PS) on top of pwfsrec_cpu_has_avx512() (the _avx512bf16 kernels). */
int pwfsrec_cpu_has_avx512_bf16(void);
/* AVX2, FMA and F16C (the _avx2 kernels), with the OS saving ymm state. */
int pwfsrec_cpu_has_avx2(void);

/* Frame validation and totals (section 3; whole frame, every part computes the same). */
pwfsrec_status pwfsrec_frame_check_u16(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                       uint64_t *total);
pwfsrec_status pwfsrec_frame_check_u16_avx512(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                              uint64_t *total);
pwfsrec_status pwfsrec_frame_check_u16_avx2(const uint16_t *frame, int32_t n_pixels, uint32_t saturation_adu,
                                            uint64_t *total);
pwfsrec_status pwfsrec_frame_check_f32(const float *frame, int32_t n_pixels, double *total);
/* 8-lane float64 sum of section 3 over v[index[i]] (index NULL: v[i]), i < n. */
double pwfsrec_lane_sum_f64(const float *v, const int32_t *index, int32_t n);

/* PRE_CNN / PRE_FRAME: x = fma(I, scale, -ref) into the op's output layout; unit = frame rows. */
pwfsrec_status pwfsrec_preprocess_u16_ref(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                          float *out, int part, int n_parts);
pwfsrec_status pwfsrec_preprocess_u16_avx512(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                             float *out, int part, int n_parts);
pwfsrec_status pwfsrec_preprocess_u16_avx2(const pwfsrec_op *op, const uint16_t *frame, float scale,
                                           float *out, int part, int n_parts);
pwfsrec_status pwfsrec_preprocess_f32_ref(const pwfsrec_op *op, const float *frame, float scale,
                                          float *out, int part, int n_parts);
/* PRE_CNN's flux plane (an op with u.pre.flux_plane != 0; none: nothing written): v = min(sqrtf(
 * RN32(scale * flux_k)), flux_max) on every real pixel of that plane, `scale` the one given to the
 * preprocessing kernel; unit = rows of the plane. */
pwfsrec_status pwfsrec_flux_plane_f32(const pwfsrec_op *op, float scale, float *out, int part, int n_parts);
/* PRE_SLOPES: sum over valid pixels (exact), then s = fma(numerator, inv_n, -ref); unit = j. */
pwfsrec_status pwfsrec_slopes_sum_u16(const pwfsrec_op *op, const uint16_t *frame, uint64_t *sum);
pwfsrec_status pwfsrec_slopes_u16_ref(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                      float *out, int part, int n_parts);
pwfsrec_status pwfsrec_slopes_u16_avx512(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                         float *out, int part, int n_parts);
pwfsrec_status pwfsrec_slopes_u16_avx2(const pwfsrec_op *op, const uint16_t *frame, float inv_n,
                                       float *out, int part, int n_parts);
pwfsrec_status pwfsrec_slopes_f32_ref(const pwfsrec_op *op, const float *frame, float inv_n,
                                      float *out, int part, int n_parts);

/* CONV2D, planar padded tensors (pwfsrec_model.h), computed on the op's support only (the pixels of
 * its tile list; the others are not written). Unit = the support's 16-pixel tiles, in every variant. */
pwfsrec_status pwfsrec_conv2d_f32_ref(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts);
pwfsrec_status pwfsrec_conv2d_f32_avx512(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts);
pwfsrec_status pwfsrec_conv2d_f32_avx2(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts);
/* CONV2D with in_format BF16X2 (the bf16 chain, pwfsrec_model.h and docs/arithmetic.md section 4b);
 * `in` points at the pair planes (uint32 words), `out` at F32 or BF16X2 planes per out_format. _ref:
 * portable C99, each step an fmaf and the flush of S; _avx512 and _avx2: FMAs on the bf16 values
 * widened to fp32 with MXCSR's FTZ and DAZ set for the call (restored before it returns);
 * _avx512bf16: VDPBF16PS, one instruction per pair of steps. All four give the same bits. The F32
 * kernels above also honour out_format. */
pwfsrec_status pwfsrec_conv2d_bf16_ref(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts);
pwfsrec_status pwfsrec_conv2d_bf16_avx512(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts);
pwfsrec_status pwfsrec_conv2d_bf16_avx2(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts);
pwfsrec_status pwfsrec_conv2d_bf16_avx512bf16(const pwfsrec_op *op, const void *in, void *out, int part,
                                              int n_parts);
/* One step of the bf16 chain, S(acc + w x) (w, x bf16 values as floats, acc never subnormal). */
float pwfsrec_bf16_step(float acc, float w, float x);
/* bf16 bits of v: round to nearest even, a subnormal v to a zero of its sign, NaN to a quiet NaN
 * (the top 16 bits with the quiet bit set), as VCVTNEPS2BF16. */
static inline uint16_t pwfsrec_f32_to_bf16(float v)
{
    union { float f; uint32_t u; } b;
    b.f = v;
    if ((b.u & 0x7f800000u) == 0) return (uint16_t)((b.u >> 16) & 0x8000u);
    if ((b.u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((b.u >> 16) | 0x0040u);
    return (uint16_t)((b.u + 0x7fffu + ((b.u >> 16) & 1u)) >> 16);
}

/* RELU in place (unit = floats) and GATHER (unit = gathered values). */
pwfsrec_status pwfsrec_relu_f32(const pwfsrec_op *op, float *buf, int part, int n_parts);
pwfsrec_status pwfsrec_gather_f32(const pwfsrec_op *op, const float *in, float *out, int part, int n_parts);

/* LINEAR / MVM: y[o] = fma chain from bias or +0 over i; unit = 16-row blocks; y holds n_blocks*16. */
pwfsrec_status pwfsrec_mvm_f32_ref(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_f16_ref(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_bf16_ref(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_f32_avx512(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_f16_avx512(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_bf16_avx512(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_f32_avx2(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_f16_avx2(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);
pwfsrec_status pwfsrec_mvm_bf16_avx2(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts);

/* GAIN (gain-scheduled modal gains, pwfsrec_model.h): every part picks the flux bin fb from
 * `flux_scale` (the program's PRE_SLOPES scale of this frame, n_valid / valid pixels' sum, 1/ADU;
 * ignored when the op has one flux bin), computes rss2 over all op->u.gain.n_values inputs and the
 * RSS bin, then writes its share of out = gains[fb][bin] * in (unit = values). `bin_out` (may be
 * NULL) receives the gain table used, fb * n_bins + bin (0 .. nf * n_bins - 1; with one flux bin
 * the RSS bin). Portable C99 only: one 400-step chain and 400 multiplies, nothing to vectorise
 * differently. out must not overlap in. */
pwfsrec_status pwfsrec_gain_f32(const pwfsrec_op *op, const float *in, float *out, float flux_scale, int part,
                                int n_parts, int32_t *bin_out);
/* ADD: out[i] = a[i] + b[i] for this part's share of op->u.add.n_values (unit = values). */
pwfsrec_status pwfsrec_add_f32(const pwfsrec_op *op, const float *a, const float *b, float *out, int part,
                               int n_parts);

/* GATE (pwfsrec_model.h): every part picks the flux bin from `flux_scale` (as GAIN does; ignored
 * with one flux bin), computes rss2 over all of lin, then writes its share of out (unit = values).
 * `w_out` (may be NULL) receives the weight used: 0 (lin), 1 (net) or the blend's w. */
pwfsrec_status pwfsrec_gate_f32(const pwfsrec_op *op, const float *net, const float *lin, float *out,
                                float flux_scale, int part, int n_parts, float *w_out);

/* Exact widening of stored 16-bit weights (portable; used by the _ref kernels). */
float pwfsrec_f16_to_f32(uint16_t h);
static inline float pwfsrec_bf16_to_f32(uint16_t b)
{
    union { uint32_t u; float f; } v;
    v.u = (uint32_t)b << 16;
    return v.f;
}

#endif
