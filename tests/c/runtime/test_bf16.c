/* The bf16 convs (pwfsrec_model.h, docs/arithmetic.md section 4b).
 * 1. Constructed cases of one step pair, measured on VDPBF16PS (AMD Zen 5): round to nearest even
 *    near midpoints in both orders (the odd channel's step comes first), cancellation, overflow, a
 *    subnormal product kept and subnormal results flushed, tininess judged at an unbounded exponent
 *    (where fmaf alone is wrong). Every kernel variant the CPU runs must give the measured bits: the
 *    reference (pwfsrec_bf16_step), the FMA kernels under FTZ+DAZ and VDPBF16PS itself.
 * 2. The fp32 -> bf16 rounding of the store (pwfsrec_f32_to_bf16 and the SIMD stores) on ties,
 *    subnormals, overflow and NaN, measured on VCVTNEPS2BF16.
 * 3. Random convs (odd and even channel counts, every channel group, kernels 1/3/5, ReLU, both output
 *    formats, both input formats, 1 and 2 parts): every variant gives the reference's bits, it
 *    writes nothing outside the support, and the caller's MXCSR is the same after the call. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

#if defined(__x86_64__)
#include <xmmintrin.h>
#define HAVE_MXCSR 1
#endif

typedef pwfsrec_status (*conv_fn)(const pwfsrec_op *, const void *, void *, int, int);

static pwfsrec_status f32_ref(const pwfsrec_op *op, const void *in, void *out, int p, int n)
{
    return pwfsrec_conv2d_f32_ref(op, (const float *)in, out, p, n);
}
static pwfsrec_status f32_avx2(const pwfsrec_op *op, const void *in, void *out, int p, int n)
{
    return pwfsrec_conv2d_f32_avx2(op, (const float *)in, out, p, n);
}
static pwfsrec_status f32_avx512(const pwfsrec_op *op, const void *in, void *out, int p, int n)
{
    return pwfsrec_conv2d_f32_avx512(op, (const float *)in, out, p, n);
}

typedef struct {
    const char *name;
    conv_fn bf16, f32;
    int (*has)(void);
} variant;

static int yes(void) { return 1; }

static const variant VARIANTS[] = {
    {"ref", pwfsrec_conv2d_bf16_ref, f32_ref, yes},
    {"avx2", pwfsrec_conv2d_bf16_avx2, f32_avx2, pwfsrec_cpu_has_avx2},
    {"avx512", pwfsrec_conv2d_bf16_avx512, f32_avx512, pwfsrec_cpu_has_avx512},
    {"avx512bf16", pwfsrec_conv2d_bf16_avx512bf16, f32_avx512, pwfsrec_cpu_has_avx512_bf16},
};
#define N_VARIANTS ((int)(sizeof VARIANTS / sizeof VARIANTS[0]))

static uint32_t bits(float f) { uint32_t u; memcpy(&u, &f, sizeof u); return u; }
static float from_bits(uint32_t u) { float f; memcpy(&f, &u, sizeof f); return f; }
static uint16_t bf(float f) { return (uint16_t)(bits(f) >> 16); }   /* exact for bf16 values */

/* ---- a conv op over an h x w image with every pixel in the support ---------------------------- */
typedef struct {
    pwfsrec_op op;
    float *w_oihw, *w_blocked, *bias;
    uint32_t *w_bf16x2;
    int32_t *tile_offset;
    uint16_t *tile_mask;
    size_t in_words, out_words;
} conv_case;

static void conv_build(conv_case *cc, int cin, int cout, int k, int h, int w, int in_fmt, int out_fmt, int relu,
                       const float *w_oihw_vals, const float *bias_vals)
{
    memset(cc, 0, sizeof *cc);
    const int pad = (k - 1) / 2, halo = pad + 1;
    const int rs = w + 2 * halo;
    int ps = (h + 2 * halo) * rs + 16;
    ps = (ps + 15) / 16 * 16;
    const int cin2 = in_fmt == PWFSREC_T_BF16X2 ? (cin + 1) / 2 * 2 : cin, kk = k * k;
    pwfsrec_conv_args *a = &cc->op.u.conv;
    cc->op.type = PWFSREC_OP_CONV2D;
    cc->op.name = "conv";
    a->geom = (pwfsrec_geom){cout, h, w, halo, rs, ps};
    a->cin = cin, a->cout = cout, a->kernel = k, a->pad = pad, a->relu = relu;
    a->in_format = in_fmt, a->out_format = out_fmt;
    cc->w_oihw = calloc((size_t)cout * cin2 * kk, sizeof(float));
    cc->w_blocked = calloc((size_t)cout * cin2 * kk, sizeof(float));
    cc->w_bf16x2 = calloc((size_t)cout * cin2 * kk / 2 + 1, sizeof(uint32_t));
    cc->bias = calloc((size_t)cout, sizeof(float));
    for (int co = 0; co < cout; co++)
        for (int ci = 0; ci < cin; ci++)
            for (int t = 0; t < kk; t++)
                cc->w_oihw[((size_t)co * cin2 + ci) * kk + t] = w_oihw_vals[((size_t)co * cin + ci) * kk + t];
    if (bias_vals) memcpy(cc->bias, bias_vals, (size_t)cout * sizeof(float));
    /* the generator's blocked layouts, written independently: groups 8, 4, 2, 1 greedy */
    size_t fo = 0, wo = 0;
    for (int c0 = 0, g = 8; g >= 1; g /= 2)
        for (; cout - c0 >= g; c0 += g) {
            for (int ci = 0; ci < cin2; ci++)
                for (int t = 0; t < kk; t++)
                    for (int c = 0; c < g; c++)
                        cc->w_blocked[fo++] = cc->w_oihw[((size_t)(c0 + c) * cin2 + ci) * kk + t];
            for (int j = 0; j < cin2 / 2; j++)
                for (int t = 0; t < kk; t++)
                    for (int c = 0; c < g; c++) {
                        const float *wc = cc->w_oihw + (size_t)(c0 + c) * cin2 * kk;
                        cc->w_bf16x2[wo++] = (uint32_t)bf(wc[(2 * j) * kk + t]) |
                                             ((uint32_t)bf(wc[(2 * j + 1) * kk + t]) << 16);
                    }
        }
    int nt = 0;
    cc->tile_offset = calloc((size_t)h * ((w + 15) / 16), sizeof(int32_t));
    cc->tile_mask = calloc((size_t)h * ((w + 15) / 16), sizeof(uint16_t));
    for (int y = 0; y < h; y++)
        for (int x0 = 0; x0 < w; x0 += 16, nt++) {
            cc->tile_offset[nt] = (y + halo) * rs + halo + x0;
            const int n = w - x0 < 16 ? w - x0 : 16;
            cc->tile_mask[nt] = (uint16_t)((1u << n) - 1u);
        }
    a->w_oihw = cc->w_oihw;
    a->w_blocked = cc->w_blocked;
    a->w_bf16x2 = in_fmt == PWFSREC_T_BF16X2 ? cc->w_bf16x2 : NULL;
    a->bias = cc->bias;
    a->tile_offset = cc->tile_offset;
    a->tile_mask = cc->tile_mask;
    a->n_tiles = nt;
    cc->in_words = (size_t)(in_fmt == PWFSREC_T_BF16X2 ? (cin + 1) / 2 : cin) * ps + 64;
    cc->out_words = (size_t)(out_fmt == PWFSREC_T_BF16X2 ? (cout + 1) / 2 : cout) * ps + 64;
}

static void conv_free(conv_case *cc)
{
    free(cc->w_oihw), free(cc->w_blocked), free(cc->w_bf16x2), free(cc->bias);
    free(cc->tile_offset), free(cc->tile_mask);
}

static int real_pixel(const pwfsrec_geom *g, size_t q)
{
    const long y = (long)(q % (size_t)g->plane_stride) / g->row_stride - g->halo;
    const long x = (long)(q % (size_t)g->plane_stride) % g->row_stride - g->halo;
    return y >= 0 && y < g->h && x >= 0 && x < g->w;
}

static void run_variant(const variant *v, const conv_case *cc, const uint32_t *in, uint32_t *out, int n_parts)
{
    const conv_fn fn = cc->op.u.conv.in_format == PWFSREC_T_BF16X2 ? v->bf16 : v->f32;
#ifdef HAVE_MXCSR
    const unsigned csr = _mm_getcsr();
#endif
    for (int p = 0; p < n_parts; p++) assert_int_equal(fn(&cc->op, in, out, p, n_parts), PWFSREC_OK);
#ifdef HAVE_MXCSR
    assert_int_equal(_mm_getcsr(), csr);     /* FTZ/DAZ never leak to the caller */
#endif
}

/* ---- 1. constructed step pairs ------------------------------------------------------------------ */
typedef struct {
    float acc, w_lo, x_lo, w_hi, x_hi;   /* lo: the even channel, hi: the odd one (its step first) */
    uint32_t expect;                     /* measured on VDPBF16PS */
} step_case;

static const step_case STEPS[] = {
    {1.0f, 0x1p-24f, 1.0f, 0x1p-24f, 1.0f, 0x3f800000u},        /* two ties to even: 1 */
    {1.0f, 0x1.8p-24f, 1.0f, 0x1p-24f, 1.0f, 0x3f800001u},      /* hi first: 1, then up */
    {1.0f, 0x1p-24f, 1.0f, 0x1.8p-24f, 1.0f, 0x3f800002u},      /* hi first: up, then a tie up to even */
    {0.0f, 0x1p20f, 1.0f, -0x1p20f, 1.0f, 0x00000000u},
    {1.0f, 0x1p30f, 1.0f, -0x1p30f, 1.0f, 0x00000000u},         /* 1 is lost in the first step */
    {0x1p-30f, 0x1p30f, 1.0f, -0x1p30f, 1.0f, 0x00000000u},
    {0.0f, 0x1p-63f, 0x1p-63f, 0.0f, 0.0f, 0x00800000u},
    {0.0f, 0x1p-63f, 0x1p-63f, -0x1.8p-63f, 0x1p-63f, 0x80000000u},   /* -2^-127 flushed, sign kept */
    {-0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0x00000000u},
    {-0.0f, -0.0f, 1.0f, -0.0f, 1.0f, 0x80000000u},
    {0.0f, -0.0f, 1.0f, -0.0f, 1.0f, 0x00000000u},
    {0.0f, 0x1p-64f, 0x1p-63f, 0x1p-64f, 0x1p-63f, 0x00000000u},     /* each 2^-127 result flushed */
    {0x1p-126f, 0x1p-64f, 0x1p-63f, 0.0f, 0.0f, 0x00c00000u},        /* a subnormal product is exact */
    {0x1p-126f, 0.0f, 0.0f, 0x1p-64f, 0x1p-63f, 0x00c00000u},
    {0x1.000002p-126f, 0.0f, 0.0f, 0x1.8p-75f, -0x1p-74f, 0x00000000u},   /* 2^-126 - 2^-150: tiny */
    {0x1.000002p-126f, 0.0f, 0.0f, 0x1.4p-75f, -0x1p-74f, 0x00800000u},   /* 2^-126 - 2^-151: not */
    {0x1.000002p-126f, 0.0f, 0.0f, 0x1.cp-75f, -0x1p-74f, 0x00000000u},
    {-0x1p-126f, 0.0f, 0.0f, 0x1.8p-126f, 1.0f, 0x00000000u},
    {0x1.fffffep127f, 0.0f, 0.0f, 0x1p103f, 1.0f, 0x7f800000u},   /* a tie at the top rounds to inf */
    {-1.0f, 0.0f, 0.0f, 0x1p-25f, 1.0f, 0xbf800000u},
    {0x1.000002p0f, 0.0f, 0.0f, 0x1p-24f, 1.0f, 0x3f800002u},
    {1.0f, 0x1p-100f, 0x1p-40f, 0.0f, 0.0f, 0x3f800000u},
    {0.0f, 0x1p127f, 2.0f, 0.0f, 0.0f, 0x7f800000u},
    {0.0f, 0x1p127f, 2.0f, -0x1p127f, 2.0f, 0xff800000u},         /* hi first overflows to -inf */
};

static void test_constructed_steps(void **state)
{
    (void)state;
    for (size_t i = 0; i < sizeof STEPS / sizeof STEPS[0]; i++) {
        const step_case *s = &STEPS[i];
        /* the reference step alone */
        const float r = pwfsrec_bf16_step(pwfsrec_bf16_step(s->acc, s->w_hi, s->x_hi), s->w_lo, s->x_lo);
        if (bits(r) != s->expect) fail_msg("case %zu: pwfsrec_bf16_step gives 0x%08x, measured 0x%08x", i, bits(r), s->expect);
        /* every kernel on a 1 x 1 image, cin 2, cout 1, k 1: bias = acc */
        const float wv[2] = {s->w_lo, s->w_hi};
        conv_case cc;
        conv_build(&cc, 2, 1, 1, 1, 1, PWFSREC_T_BF16X2, PWFSREC_T_F32, 0, wv, &s->acc);
        uint32_t *in = calloc(cc.in_words, 4), *out = calloc(cc.out_words, 4);
        in[cc.op.u.conv.tile_offset[0]] = (uint32_t)bf(s->x_lo) | ((uint32_t)bf(s->x_hi) << 16);
        for (int v = 0; v < N_VARIANTS; v++) {
            if (!VARIANTS[v].has()) continue;
            out[cc.op.u.conv.tile_offset[0]] = 0xdeadbeefu;
            run_variant(&VARIANTS[v], &cc, in, out, 1);
            const uint32_t got = out[cc.op.u.conv.tile_offset[0]];
            if (got != s->expect) fail_msg("case %zu: %s gives 0x%08x, measured 0x%08x", i, VARIANTS[v].name, got, s->expect);
        }
        free(in), free(out);
        conv_free(&cc);
    }
    /* invalid operations give a NaN in every variant (its payload is not part of the contract: a
     * hidden layer's ReLU zeroes it and a NaN output is an error status) */
    const float inf = (float)INFINITY;
    assert_true(isnan(pwfsrec_bf16_step(0.0f, inf, 0.0f)));
    assert_true(isnan(pwfsrec_bf16_step(pwfsrec_bf16_step(0.0f, -inf, 1.0f), inf, 1.0f)));
}

/* ---- 2. the bf16 rounding of the stores ---------------------------------------------------------- */
static void test_bf16_rounding(void **state)
{
    (void)state;
    /* measured on VCVTNEPS2BF16 */
    static const struct { uint32_t in; uint16_t out; } T[] = {
        {0x3f808000u, 0x3f80}, {0x3f80c000u, 0x3f81}, {0x3f804008u, 0x3f80}, {0x3f818000u, 0x3f82},
        {0x02800000u, 0x0280}, {0x00080000u, 0x0000}, {0x80080000u, 0x8000}, {0x007fffffu, 0x0000},
        {0x00808000u, 0x0080}, {0x00818000u, 0x0082}, {0x7f7fffffu, 0x7f80}, {0x80000000u, 0x8000}, {0x3f800000u, 0x3f80},
        {0xffc12345u, 0xffc1}, {0x7f800001u, 0x7fc0}, {0x7f800000u, 0x7f80}, {0xff7f8000u, 0xff80},
    };
    const int n = (int)(sizeof T / sizeof T[0]);
    for (int i = 0; i < n; i++)
        if (pwfsrec_f32_to_bf16(from_bits(T[i].in)) != T[i].out)
            fail_msg("pwfsrec_f32_to_bf16(0x%08x) = 0x%04x, measured 0x%04x", T[i].in,
                     pwfsrec_f32_to_bf16(from_bits(T[i].in)), T[i].out);
    /* the stores: an fp32 conv with zero weights outputs its biases (the finite ones exactly: +0
     * added to them), written as bf16 pairs; odd cout leaves the last high half +0 */
    float bias[17], wz[17] = {0};
    int nb = 0;
    for (int i = 0; i < n && nb < 17; i++) {
        const float b = from_bits(T[i].in);
        if (isfinite(b) && b != 0.0f) bias[nb++] = b;
    }
    conv_case cc;
    conv_build(&cc, 1, nb, 1, 1, 3, PWFSREC_T_F32, PWFSREC_T_BF16X2, 0, wz, bias);
    uint32_t *in = calloc(cc.in_words, 4), *out = calloc(cc.out_words, 4);    /* in: +0.0f */
    for (int v = 0; v < N_VARIANTS; v++) {
        if (!VARIANTS[v].has()) continue;
        memset(out, 0xa5, cc.out_words * 4);
        run_variant(&VARIANTS[v], &cc, in, out, 1);
        for (int c = 0; c < nb; c++) {
            const uint32_t word = out[(size_t)(c / 2) * cc.op.u.conv.geom.plane_stride + cc.op.u.conv.tile_offset[0] + 1];
            const uint16_t got = (uint16_t)((c & 1) ? word >> 16 : word & 0xffffu);
            const float b = (bias[c] + 0.0f);
            if (got != pwfsrec_f32_to_bf16(b))
                fail_msg("%s: channel %d bias 0x%08x stored 0x%04x", VARIANTS[v].name, c, bits(bias[c]), got);
            if ((c & 1) == 0 && c == nb - 1 && (word >> 16) != 0)
                fail_msg("%s: the missing odd channel's half is 0x%04x", VARIANTS[v].name, word >> 16);
        }
    }
    free(in), free(out);
    conv_free(&cc);
}

/* ---- 3. random convs: every variant = the reference -------------------------------------------- */
static uint64_t rng = 0x9e3779b97f4a7c15u;
static double urand(void)
{
    rng ^= rng << 13, rng ^= rng >> 7, rng ^= rng << 17;
    return (double)(rng >> 11) * 0x1p-53;
}
/* a bf16 value: mostly O(1) normals of both signs, some zeros of both signs, a few large/small */
static float rand_bf16(void)
{
    const double u = urand();
    if (u < 0.04) return u < 0.02 ? 0.0f : -0.0f;
    float f = (float)((urand() - 0.5) * 4.0);
    if (u > 0.98) f *= 0x1p-60f;
    return from_bits(bits(f) & 0xffff0000u);
}

static void check_random(int cin, int cout, int k, int h, int w, int in_fmt, int out_fmt, int relu)
{
    const int kk = k * k;
    float *wv = malloc(sizeof(float) * (size_t)cout * cin * kk), *bv = malloc(sizeof(float) * (size_t)cout);
    for (int i = 0; i < cout * cin * kk; i++) wv[i] = in_fmt == PWFSREC_T_BF16X2 ? rand_bf16() : (float)(urand() - 0.5);
    for (int i = 0; i < cout; i++) bv[i] = (float)(urand() - 0.5);
    conv_case cc;
    conv_build(&cc, cin, cout, k, h, w, in_fmt, out_fmt, relu, wv, bv);
    const pwfsrec_geom *g = &cc.op.u.conv.geom;
    uint32_t *in = calloc(cc.in_words, 4), *ref = malloc(cc.out_words * 4), *out = malloc(cc.out_words * 4);
    const int planes = in_fmt == PWFSREC_T_BF16X2 ? (cin + 1) / 2 : cin;
    for (int p = 0; p < planes; p++)
        for (size_t q = 0; q < (size_t)g->plane_stride; q++) {
            if (!real_pixel(g, q)) continue;    /* the halo stays zero */
            uint32_t *x = in + (size_t)p * g->plane_stride + q;
            if (in_fmt == PWFSREC_T_F32) {
                *x = bits((float)(urand() - 0.5));
            } else {
                const int odd_missing = (cin & 1) && p == planes - 1;
                *x = (uint32_t)bf(rand_bf16()) | (odd_missing ? 0u : (uint32_t)bf(rand_bf16()) << 16);
            }
        }
    memset(ref, 0xa5, cc.out_words * 4);
    run_variant(&VARIANTS[0], &cc, in, ref, 1);
    for (size_t q = 0; q < cc.out_words; q++)    /* nothing outside the support is written */
        if (!real_pixel(g, q % (size_t)g->plane_stride) || q >= cc.out_words - 64)
            assert_int_equal(ref[q], 0xa5a5a5a5u);
    for (int v = 0; v < N_VARIANTS; v++) {
        if (!VARIANTS[v].has()) continue;
        for (int parts = 1; parts <= 2; parts++) {
            memset(out, 0xa5, cc.out_words * 4);
            run_variant(&VARIANTS[v], &cc, in, out, parts);
            for (size_t q = 0; q < cc.out_words; q++)
                if (out[q] != ref[q])
                    fail_msg("%s (%d parts) cin %d cout %d k %d in %d out %d relu %d: word %zu is 0x%08x, ref 0x%08x",
                             VARIANTS[v].name, parts, cin, cout, k, in_fmt, out_fmt, relu, q, out[q], ref[q]);
        }
    }
    free(in), free(ref), free(out), free(wv), free(bv);
    conv_free(&cc);
}

static void test_random_convs(void **state)
{
    (void)state;
    static const int shapes[][3] = {{2, 8, 3}, {16, 16, 5}, {5, 16, 5}, {13, 13, 3}, {16, 1, 5},
                                    {3, 15, 1}, {7, 6, 3}, {1, 2, 3}, {16, 19, 5}};
    for (size_t s = 0; s < sizeof shapes / sizeof shapes[0]; s++)
        for (int in_fmt = 0; in_fmt <= 1; in_fmt++)
            for (int out_fmt = 0; out_fmt <= 1; out_fmt++)
                check_random(shapes[s][0], shapes[s][1], shapes[s][2], 7 + (int)s, 37 - (int)s, in_fmt, out_fmt,
                             (int)(s + in_fmt + out_fmt) & 1);
}

/* A forced AVX512_BF16 set on a CPU without it is refused at init; AUTO takes it where it exists. */
static void test_cpu_detection(void **state)
{
    (void)state;
    if (pwfsrec_cpu_has_avx512_bf16()) assert_true(pwfsrec_cpu_has_avx512());
    /* wrong formats and a missing word table are argument errors in every variant */
    const float wv[2] = {1.0f, 1.0f}, b = 0.0f;
    conv_case cc;
    conv_build(&cc, 2, 1, 1, 1, 1, PWFSREC_T_BF16X2, PWFSREC_T_F32, 0, wv, &b);
    uint32_t in[64] = {0}, out[64] = {0};
    for (int v = 0; v < N_VARIANTS; v++) {
        if (!VARIANTS[v].has()) continue;
        assert_int_equal(VARIANTS[v].f32(&cc.op, in, out, 0, 1), PWFSREC_E_ARG);   /* a BF16X2 op */
    }
    cc.op.u.conv.in_format = PWFSREC_T_F32;
    for (int v = 0; v < N_VARIANTS; v++) {
        if (!VARIANTS[v].has()) continue;
        assert_int_equal(VARIANTS[v].bf16(&cc.op, in, out, 0, 1), PWFSREC_E_ARG);  /* an F32 op */
    }
    conv_free(&cc);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_constructed_steps),
        cmocka_unit_test(test_bf16_rounding),
        cmocka_unit_test(test_random_convs),
        cmocka_unit_test(test_cpu_detection),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
