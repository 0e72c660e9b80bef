/* The GAIN op with flux bins (docs/arithmetic.md section 6): the kernel picks the flux bin from the
 * scale it is given (>= at an edge, NaN in bin 0, infinity in the last), then the RSS bin from that
 * flux bin's own edges, and reports the table fb * n_bins + bin; 0 flux bins count as 1. Then a
 * hand-made model: the run gives the GAIN op its program's PRE_SLOPES scale (a bright and a faint
 * frame pick different tables, also when the GAIN op is run alone by pwfsrec_debug_run_ops), and
 * pwfsrec_init refuses bad flux edges and a flux-binned GAIN without a PRE_SLOPES op before it.
 * The shape axis on constructed values: a shape edge met only through the rounded product, rss2 = 0
 * in the last shape bin, a NaN in bin 0, 0 and 1 shape bins as none. */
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

#define NV 4                 /* values */
#define NF 3                 /* flux bins */
#define NB 2                 /* RSS bins per flux bin */

static const float flux_edges[NF - 1] = {1.0f, 2.0f};
/* flux bin f's one RSS edge (nm^2): 10, 20, 40 */
static const float edge2[NF][NB - 1] = {{10.0f}, {20.0f}, {40.0f}};
static float gains[NF][NB][NV];

static void fill_gains(void)
{
    for (int f = 0; f < NF; f++)
        for (int b = 0; b < NB; b++)
            for (int i = 0; i < NV; i++) gains[f][b][i] = (float)(1 + f * NB + b) + 0.125f * (float)i;
}

static pwfsrec_op gain_op(void)
{
    pwfsrec_op op;
    memset(&op, 0, sizeof op);
    op.type = PWFSREC_OP_GAIN;
    op.name = "gain";
    op.u.gain.n_values = NV;
    op.u.gain.n_bins = NB;
    op.u.gain.edge2 = &edge2[0][0];
    op.u.gain.gains = &gains[0][0][0];
    op.u.gain.n_flux_bins = NF;
    op.u.gain.flux_edges = flux_edges;
    return op;
}

/* one call on v (rss2 = 4 * x^2) at flux scale s: the table reported and every output exact */
static int32_t run_kernel(const pwfsrec_op *op, float x, float s, int n_parts)
{
    float in[NV], out[NV];
    for (int i = 0; i < NV; i++) in[i] = x;
    int32_t table = -1, t1 = -1;
    for (int p = 0; p < n_parts; p++)
        assert_int_equal(pwfsrec_gain_f32(op, in, out, s, p, n_parts, p ? &t1 : &table), PWFSREC_OK);
    if (n_parts > 1) assert_int_equal(t1, table);     /* every part picks the same table */
    const float *g = op->u.gain.gains + (size_t)table * NV;
    for (int i = 0; i < NV; i++) assert_true(out[i] == g[i] * in[i]);
    return table;
}

static void test_kernel_flux_bins(void **st)
{
    (void)st;
    fill_gains();
    const pwfsrec_op op = gain_op();
    /* x = 2: rss2 = 16, above flux bin 0's edge (10), below bins 1 (20) and 2 (40) */
    for (int n_parts = 1; n_parts <= 2; n_parts++) {
        assert_int_equal(run_kernel(&op, 2.0f, 0.5f, n_parts), 0 * NB + 1);
        assert_int_equal(run_kernel(&op, 2.0f, nextafterf(1.0f, 0.0f), n_parts), 0 * NB + 1);
        assert_int_equal(run_kernel(&op, 2.0f, 1.0f, n_parts), 1 * NB + 0);     /* s == edge: the bin above */
        assert_int_equal(run_kernel(&op, 2.0f, 1.5f, n_parts), 1 * NB + 0);
        assert_int_equal(run_kernel(&op, 2.0f, 2.0f, n_parts), 2 * NB + 0);
        assert_int_equal(run_kernel(&op, 2.0f, INFINITY, n_parts), 2 * NB + 0);
        assert_int_equal(run_kernel(&op, 2.0f, NAN, n_parts), 0 * NB + 1);      /* NaN: bin 0 */
        /* x = 4: rss2 = 64, above every flux bin's edge */
        assert_int_equal(run_kernel(&op, 4.0f, 0.5f, n_parts), 0 * NB + 1);
        assert_int_equal(run_kernel(&op, 4.0f, 1.5f, n_parts), 1 * NB + 1);
        assert_int_equal(run_kernel(&op, 4.0f, 3.0f, n_parts), 2 * NB + 1);
        /* x = 1: rss2 = 4, below every edge */
        assert_int_equal(run_kernel(&op, 1.0f, 3.0f, n_parts), 2 * NB + 0);
    }
}

/* The shape axis: NS shape bins per flux bin, hi2 from value 2. v = {a, a, b, b}: rss2 = 2a^2 + 2b^2,
 * hi2 = 2b^2 (exact for the values below). Flux bin f's shape edges are RN32(0.5) and RN32(0.8);
 * 0.8f * 10 = 8.0000001... rounds to 8, so hi2 = 8 meets that edge only through the rounded product
 * (the comparison the golden model makes); one float32 step up in the edge puts it above 8. */
#define NS 3
static float shape_q2[NF][NS - 1];
static float shape_edge2[NF][NS][NB - 1];
static float shape_gains[NF][NS][NB][NV];

static int32_t run_shape(const pwfsrec_op *op, const float in[NV], float s, int n_parts)
{
    float out[NV];
    int32_t table = -1, t1 = -1;
    for (int p = 0; p < n_parts; p++)
        assert_int_equal(pwfsrec_gain_f32(op, in, out, s, p, n_parts, p ? &t1 : &table), PWFSREC_OK);
    if (n_parts > 1) assert_int_equal(t1, table);
    const float *g = op->u.gain.gains + (size_t)table * NV;
    for (int i = 0; i < NV; i++)
        if (!isnan(in[i])) assert_true(out[i] == g[i] * in[i]);
    return table;
}

static void test_kernel_shape_bins(void **st)
{
    (void)st;
    for (int f = 0; f < NF; f++) {
        shape_q2[f][0] = 0.5f;
        shape_q2[f][1] = 0.8f;
        for (int c = 0; c < NS; c++) {
            shape_edge2[f][c][0] = 5.0f;
            for (int b = 0; b < NB; b++)
                for (int i = 0; i < NV; i++) shape_gains[f][c][b][i] = (float)(1 + (f * NS + c) * NB + b);
        }
    }
    pwfsrec_op op = gain_op();
    op.u.gain.edge2 = &shape_edge2[0][0][0];
    op.u.gain.gains = &shape_gains[0][0][0][0];
    op.u.gain.n_shape_bins = NS;
    op.u.gain.shape_from = 2;
    op.u.gain.shape_edge2 = &shape_q2[0][0];
    const float tie[NV] = {1, 1, 2, 2}, low[NV] = {2, 2, 1, 1}, zero[NV] = {0, 0, 0, 0};
    const float nan[NV] = {NAN, 1, 2, 2};
    for (int n_parts = 1; n_parts <= 2; n_parts++) {
        /* rss2 = 10 >= 5: RSS bin 1; hi2 = 8 >= RN32(0.8f * 10) = 8: shape bin 2 */
        assert_int_equal(run_shape(&op, tie, 0.5f, n_parts), (0 * NS + 2) * NB + 1);
        assert_int_equal(run_shape(&op, tie, 1.5f, n_parts), (1 * NS + 2) * NB + 1);
        /* hi2 = 2 < RN32(0.5f * 10) = 5: shape bin 0 */
        assert_int_equal(run_shape(&op, low, 2.5f, n_parts), (2 * NS + 0) * NB + 1);
        /* rss2 = 0: every RN32(q2 * 0) = 0 <= hi2 = 0, the last shape bin; RSS bin 0 */
        assert_int_equal(run_shape(&op, zero, 0.5f, n_parts), (0 * NS + 2) * NB + 0);
        /* a NaN value: rss2 NaN, every comparison false */
        assert_int_equal(run_shape(&op, nan, 0.5f, n_parts), 0);
    }
    shape_q2[1][1] = nextafterf(0.8f, 1.0f);     /* flux bin 1 only: hi2 = 8 now below its edge */
    assert_int_equal(run_shape(&op, tie, 0.5f, 1), (0 * NS + 2) * NB + 1);
    assert_int_equal(run_shape(&op, tie, 1.5f, 1), (1 * NS + 1) * NB + 1);
    shape_q2[1][1] = 0.8f;
    /* 0 and 1 shape bins: no shape axis, the first NF * NB tables as before the fields existed */
    for (int32_t ns = 0; ns <= 1; ns++) {
        op.u.gain.n_shape_bins = ns;
        assert_int_equal(run_shape(&op, tie, 1.5f, 1), 1 * NB + 1);
    }
    /* a shape axis without its edges, or with shape_from outside 1 .. n - 1 */
    float out[NV];
    op.u.gain.n_shape_bins = NS;
    op.u.gain.shape_edge2 = NULL;
    assert_int_equal(pwfsrec_gain_f32(&op, tie, out, 0.5f, 0, 1, NULL), PWFSREC_E_ARG);
    op.u.gain.shape_edge2 = &shape_q2[0][0];
    op.u.gain.shape_from = 0;
    assert_int_equal(pwfsrec_gain_f32(&op, tie, out, 0.5f, 0, 1, NULL), PWFSREC_E_ARG);
    op.u.gain.shape_from = NV;
    assert_int_equal(pwfsrec_gain_f32(&op, tie, out, 0.5f, 0, 1, NULL), PWFSREC_E_ARG);
    op.u.gain.shape_from = 2;
    op.u.gain.n_shape_bins = -1;
    assert_int_equal(pwfsrec_gain_f32(&op, tie, out, 0.5f, 0, 1, NULL), PWFSREC_E_ARG);
}

static void test_kernel_one_flux_bin(void **st)
{
    (void)st;
    fill_gains();
    pwfsrec_op op = gain_op();
    for (int32_t nf = 0; nf <= 1; nf++) {        /* 0, a zero-initialised field, is one flux bin */
        op.u.gain.n_flux_bins = nf;
        op.u.gain.flux_edges = NULL;
        assert_int_equal(run_kernel(&op, 2.0f, 100.0f, 1), 1);      /* the scale is ignored */
        assert_int_equal(run_kernel(&op, 1.0f, 100.0f, 2), 0);
    }
    float in[NV] = {1, 1, 1, 1}, out[NV];
    op.u.gain.n_flux_bins = NF;                  /* flux bins without their edges */
    assert_int_equal(pwfsrec_gain_f32(&op, in, out, 1.0f, 0, 1, NULL), PWFSREC_E_ARG);
    op.u.gain.n_flux_bins = -1;
    op.u.gain.flux_edges = flux_edges;
    assert_int_equal(pwfsrec_gain_f32(&op, in, out, 1.0f, 0, 1, NULL), PWFSREC_E_ARG);
}

/* ---- a hand-made model: 4 x 4 frame, one valid pixel per pupil, [PRE_SLOPES, GAIN] ------------- */
#define FH 4
#define FW 4
static const int32_t valid[4] = {0, 3, 12, 15};
static const float ref_slopes[2] = {0.0f, 0.0f};
static pwfsrec_op ops[2];
static float m_flux_edges[NF - 1];
static float m_edge2[NF][NB - 1];
static pwfsrec_model model;

/* slopes of a frame a1..a4 = (3, 1, 1, 1) k: nx = ny = 2k, v = 2k * RN32(1 / 6k): |v| ~ 1/3, so
 * rss2 ~ 2/9 whatever k; the valid pixels' sum 6k sets the flux scale s = 1 / 6k */
static void make_frame(uint16_t *f, uint16_t k)
{
    memset(f, 0, FH * FW * sizeof *f);
    f[valid[0]] = (uint16_t)(3 * k);
    f[valid[1]] = f[valid[2]] = f[valid[3]] = k;
}

static void build_model(int first_type)
{
    fill_gains();
    memset(ops, 0, sizeof ops);
    ops[0].type = first_type;
    ops[0].name = "pre";
    ops[0].out = 0;
    ops[0].u.pre.ref = ref_slopes;
    ops[0].u.pre.scale = 1.0f;
    ops[0].u.pre.valid = valid;
    ops[0].u.pre.n_valid = 1;
    ops[0].u.pre.geom.h = first_type == PWFSREC_OP_PRE_FRAME ? 1 : 0;      /* PRE_FRAME: a 1 x 2 "frame" */
    ops[0].u.pre.geom.w = 2;
    ops[1] = gain_op();
    ops[1].u.gain.n_values = 2;
    ops[1].in = 0;
    ops[1].out = 16;
    /* flux scales 1/6k: k = 100 (s ~ 1.7e-3) in bin 0, k = 10 (1.7e-2) in bin 1, k = 1 (0.17) in bin 2;
     * RSS edges below rss2 ~ 0.22 in bin 1 only */
    m_flux_edges[0] = 0.005f;
    m_flux_edges[1] = 0.05f;
    m_edge2[0][0] = 1.0f;
    m_edge2[1][0] = 0.1f;
    m_edge2[2][0] = 1.0f;
    ops[1].u.gain.flux_edges = m_flux_edges;
    ops[1].u.gain.edge2 = &m_edge2[0][0];
    memset(&model, 0, sizeof model);
    model.abi = PWFSREC_MODEL_ABI;
    model.name = "gain_flux_test";
    model.hash_hex = "0";
    model.frame_h = FH;
    model.frame_w = FW;
    model.saturation_adu = 65535;
    model.workspace_bytes = 64 * sizeof(float);
    model.cnn.ops = ops;
    model.cnn.n_ops = 2;
    model.cnn.out = 16;
    model.cnn.n_out = 2;
    model.slopes_gc = model.cnn;
}

static pwfsrec_status init(void **mem)
{
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = 1;
    o.kernels = PWFSREC_KERNELS_REF;
    const size_t bytes = pwfsrec_ctx_bytes(&model);
    *mem = calloc(1, bytes);
    const pwfsrec_status st = pwfsrec_init(*mem, bytes, &model, &o);
    if (st != PWFSREC_OK) { free(*mem); *mem = NULL; }
    return st;
}

static void test_run_takes_the_slopes_scale(void **st)
{
    (void)st;
    build_model(PWFSREC_OP_PRE_SLOPES);
    void *ctx = NULL;
    assert_int_equal(init(&ctx), PWFSREC_OK);
    const uint16_t ks[3] = {100, 10, 1};
    for (int f = 0; f < 3; f++) {
        uint16_t frame[FH * FW];
        make_frame(frame, ks[f]);
        pwfsrec_status s = PWFSREC_E_INTERNAL;
        const float *v = pwfsrec_debug_run(ctx, &model, PWFSREC_PATH_SLOPES_GC, frame, 1, &s);
        assert_int_equal(s, PWFSREC_OK);
        const float v0 = v[0], v1 = v[1];
        assert_true(v0 > 0.3f && v0 < 0.34f && v1 == v0);
        const int32_t table = f * NB + (f == 1);         /* rss2 ~ 0.22 >= edge 0.1 in flux bin 1 only */
        float modes[2] = {0, 0};
        assert_int_equal(pwfsrec_reconstruct(ctx, &model, PWFSREC_PATH_SLOPES_GC, frame, modes), PWFSREC_OK);
        const float *G = &gains[0][0][0];            /* the model's tables: [NF][NB][2] */
        for (int i = 0; i < 2; i++) assert_true(modes[i] == G[table * 2 + i] * v0);
        /* the GAIN op alone (a profiler's op-by-op run) still takes the frame's PRE_SLOPES scale */
        const float *g = pwfsrec_debug_run_ops(ctx, &model, PWFSREC_PATH_SLOPES_GC, frame, 1, 2, &s);
        assert_int_equal(s, PWFSREC_OK);
        for (int i = 0; i < 2; i++) assert_true(g[i] == modes[i]);
    }
    pwfsrec_shutdown(ctx);
    free(ctx);
}

static void test_init_refuses(void **st)
{
    (void)st;
    void *ctx = NULL;
    build_model(PWFSREC_OP_PRE_FRAME);       /* flux bins, but no PRE_SLOPES scale to choose them by */
    assert_int_equal(init(&ctx), PWFSREC_E_MODEL);
    ops[1].u.gain.n_flux_bins = 1;           /* one flux bin needs none */
    ops[1].u.gain.flux_edges = NULL;
    assert_int_equal(init(&ctx), PWFSREC_OK);
    pwfsrec_shutdown(ctx);
    free(ctx);
    const float bad[][NF - 1] = {{0.05f, 0.005f}, {0.005f, 0.005f}, {0.0f, 0.05f}, {-1.0f, 0.05f},
                                 {NAN, 0.05f}, {0.005f, INFINITY}};
    for (size_t b = 0; b < sizeof bad / sizeof bad[0]; b++) {
        build_model(PWFSREC_OP_PRE_SLOPES);
        memcpy(m_flux_edges, bad[b], sizeof m_flux_edges);
        assert_int_equal(init(&ctx), PWFSREC_E_MODEL);
    }
    build_model(PWFSREC_OP_PRE_SLOPES);
    ops[1].u.gain.flux_edges = NULL;
    assert_int_equal(init(&ctx), PWFSREC_E_MODEL);
    build_model(PWFSREC_OP_PRE_SLOPES);
    ops[1].u.gain.n_flux_bins = -2;
    assert_int_equal(init(&ctx), PWFSREC_E_MODEL);
    build_model(PWFSREC_OP_PRE_SLOPES);
    m_edge2[2][0] = 0.0f;                    /* the last flux bin's RSS edge: not > 0 */
    assert_int_equal(init(&ctx), PWFSREC_E_MODEL);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_kernel_flux_bins),
        cmocka_unit_test(test_kernel_one_flux_bin),
        cmocka_unit_test(test_kernel_shape_bins),
        cmocka_unit_test(test_run_takes_the_slopes_scale),
        cmocka_unit_test(test_init_refuses),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
