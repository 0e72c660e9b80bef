/* The GATE op (docs/arithmetic.md section 6b): below lo the slopes estimate's bits, from hi on the
 * hybrid's, between them fmaf(w, net - lin, lin) with w = (rss2 - lo2) * inv_span2; the same bits
 * with 1 and 2 parts, and each part writes only its share; with flux bins, the thresholds of the bin
 * the flux scale picks (>= at an edge). Then pwfsrec_init on a hand-made model: it accepts a valid
 * gate (a switch and a blend) and refuses bad thresholds, a blend factor that does not match the
 * kind of gate, bad flux edges, flux bins without a PRE_SLOPES op before the gate, and an output
 * overlapping either input. */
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

#define NV 5

/* thresholds of up to 3 flux bins; gate_op fills bin 0 */
static float g_lo2[3], g_hi2[3], g_inv[3];
static const float g_flux_edges[2] = {1.0f, 2.0f};

static pwfsrec_op gate_op(float lo2, float hi2, float inv)
{
    pwfsrec_op op;
    memset(&op, 0, sizeof op);
    op.type = PWFSREC_OP_GATE;
    op.name = "gate";
    op.u.gate.n_values = NV;
    g_lo2[0] = lo2;
    g_hi2[0] = hi2;
    g_inv[0] = inv;
    op.u.gate.lo2 = g_lo2;
    op.u.gate.hi2 = g_hi2;
    op.u.gate.inv_span2 = g_inv;
    return op;
}

/* lin = x * (1, 0, 0, 0, 0): rss2 = x^2 exactly for the x used here */
static float run_kernel_s(const pwfsrec_op *op, float x, float s, const float *net, float *out, int n_parts)
{
    float lin[NV] = {x, 0.0f, 0.0f, 0.0f, 0.0f};
    float w = -1.0f, w1 = -1.0f;
    for (int i = 0; i < NV; i++) out[i] = 12345.0f;
    for (int p = 0; p < n_parts; p++)
        assert_int_equal(pwfsrec_gate_f32(op, net, lin, out, s, p, n_parts, p ? &w1 : &w), PWFSREC_OK);
    if (n_parts > 1) assert_true(w1 == w);
    return w;
}

static float run_kernel(const pwfsrec_op *op, float x, const float *net, float *out, int n_parts)
{
    return run_kernel_s(op, x, 0.5f, net, out, n_parts);
}

static void test_kernel_ends_and_blend(void **st)
{
    (void)st;
    const float net[NV] = {7.0f, -1.5f, 0.1f, 3.0e-3f, -2.0f};
    /* lo = 2 nm, hi = 4 nm: lo2 = 4, hi2 = 16, inv_span2 = 1/12 rounded */
    const float inv = 1.0f / 12.0f;
    const pwfsrec_op op = gate_op(4.0f, 16.0f, inv);
    for (int n_parts = 1; n_parts <= 2; n_parts++) {
        float out[NV];
        /* below lo: the slopes estimate, bit for bit */
        assert_true(run_kernel(&op, 1.5f, net, out, n_parts) == 0.0f);
        assert_true(out[0] == 1.5f && out[1] == 0.0f && out[4] == 0.0f);
        assert_true(run_kernel(&op, nextafterf(2.0f, 0.0f), net, out, n_parts) == 0.0f);
        /* rss2 == lo2 starts the blend at w = 0: fmaf(0, d, lin) = lin */
        assert_true(run_kernel(&op, 2.0f, net, out, n_parts) == 0.0f);
        assert_true(out[0] == 2.0f && out[1] == 0.0f);
        /* rss2 == hi2 and above: the hybrid's bits (no rounding of lin + (net - lin)) */
        assert_true(run_kernel(&op, 4.0f, net, out, n_parts) == 1.0f);
        for (int i = 0; i < NV; i++) assert_true(out[i] == net[i]);
        assert_true(run_kernel(&op, 1e6f, net, out, n_parts) == 1.0f);
        for (int i = 0; i < NV; i++) assert_true(out[i] == net[i]);
        /* between: x = 3, rss2 = 9, w = RN32(5 * inv) */
        const float w = run_kernel(&op, 3.0f, net, out, n_parts);
        assert_true(w == (9.0f - 4.0f) * inv);
        assert_true(out[0] == fmaf(w, net[0] - 3.0f, 3.0f));
        for (int i = 1; i < NV; i++) assert_true(out[i] == fmaf(w, net[i] - 0.0f, 0.0f));
        assert_true(out[1] > net[1] && out[1] < 0.0f);       /* a blend, strictly between */
    }
    /* a switch (lo2 == hi2, inv 0): nothing in between */
    const pwfsrec_op sw = gate_op(9.0f, 9.0f, 0.0f);
    float out[NV];
    assert_true(run_kernel(&sw, nextafterf(3.0f, 0.0f), net, out, 1) == 0.0f);
    assert_true(run_kernel(&sw, 3.0f, net, out, 2) == 1.0f);
    for (int i = 0; i < NV; i++) assert_true(out[i] == net[i]);
    /* NaN in lin: the blend, whose NaN the run's output check refuses */
    float lin[NV] = {NAN, 0, 0, 0, 0};
    float w = 0.0f;
    assert_int_equal(pwfsrec_gate_f32(&op, net, lin, out, 1.0f, 0, 1, &w), PWFSREC_OK);
    assert_true(isnan(w) && isnan(out[0]));
}

static void test_kernel_flux_bins(void **st)
{
    (void)st;
    const float net[NV] = {7.0f, -1.5f, 0.1f, 3.0e-3f, -2.0f};
    /* bin 0: switch at 2 nm; bin 1: blend over 2-4 nm; bin 2: switch at 5 nm */
    pwfsrec_op op = gate_op(4.0f, 4.0f, 0.0f);
    g_lo2[1] = 4.0f; g_hi2[1] = 16.0f; g_inv[1] = 1.0f / 12.0f;
    g_lo2[2] = 25.0f; g_hi2[2] = 25.0f; g_inv[2] = 0.0f;
    op.u.gate.n_flux_bins = 3;
    op.u.gate.flux_edges = g_flux_edges;
    float out[NV];
    for (int n_parts = 1; n_parts <= 2; n_parts++) {
        /* x = 3 (rss2 = 9): hybrid in bin 0, a blend in bin 1, slopes in bin 2 */
        assert_true(run_kernel_s(&op, 3.0f, 0.5f, net, out, n_parts) == 1.0f);
        assert_true(run_kernel_s(&op, 3.0f, nextafterf(1.0f, 0.0f), net, out, n_parts) == 1.0f);
        assert_true(run_kernel_s(&op, 3.0f, 1.0f, net, out, n_parts) == (9.0f - 4.0f) * (1.0f / 12.0f));
        assert_true(run_kernel_s(&op, 3.0f, 2.0f, net, out, n_parts) == 0.0f);
        assert_true(out[0] == 3.0f && out[1] == 0.0f);
        assert_true(run_kernel_s(&op, 3.0f, INFINITY, net, out, n_parts) == 0.0f);
        assert_true(run_kernel_s(&op, 3.0f, NAN, net, out, n_parts) == 1.0f);      /* NaN scale: bin 0 */
        assert_true(run_kernel_s(&op, 5.0f, 2.0f, net, out, n_parts) == 1.0f);     /* rss2 == hi2 of bin 2 */
    }
}

static void test_kernel_parts_write_their_share(void **st)
{
    (void)st;
    const pwfsrec_op op = gate_op(4.0f, 16.0f, 1.0f / 12.0f);
    const float net[NV] = {1, 2, 3, 4, 5};
    const float lin[NV] = {3.0f, 0, 0, 0, 0};
    float out[NV];
    for (int i = 0; i < NV; i++) out[i] = 12345.0f;
    assert_int_equal(pwfsrec_gate_f32(&op, net, lin, out, 1.0f, 1, 2, NULL), PWFSREC_OK);
    int32_t i0, i1;
    pwfsrec_share(NV, 1, 2, &i0, &i1);
    for (int i = 0; i < NV; i++) assert_true((i >= i0 && i < i1) == (out[i] != 12345.0f));
    assert_int_equal(pwfsrec_gate_f32(NULL, net, lin, out, 1.0f, 0, 1, NULL), PWFSREC_E_ARG);
    pwfsrec_op bad = op;
    bad.u.gate.n_values = 0;
    assert_int_equal(pwfsrec_gate_f32(&bad, net, lin, out, 1.0f, 0, 1, NULL), PWFSREC_E_ARG);
    bad = op;
    bad.u.gate.lo2 = NULL;
    assert_int_equal(pwfsrec_gate_f32(&bad, net, lin, out, 1.0f, 0, 1, NULL), PWFSREC_E_ARG);
}

/* a hand-made model: cnn is PRE_FRAME alone (a 1 x 2 frame -> 2 values), hybrid_gated the same op
 * then a GATE over two values at the offsets given: what init is asked to check is the GATE op */
#define FH 1
#define FW 2
static pwfsrec_op ops[2];
static pwfsrec_model model;
static const int32_t valid[1] = {0};
static const float ref[FH * FW] = {0.5f, 0.5f};

static void build_model(float lo2, float hi2, float inv, int32_t in, int32_t in2, int32_t out)
{
    memset(ops, 0, sizeof ops);
    ops[0].type = PWFSREC_OP_PRE_FRAME;
    ops[0].name = "pre";
    ops[0].out = 0;
    ops[0].u.pre.scale = 1.0f;
    ops[0].u.pre.geom.h = FH;
    ops[0].u.pre.geom.w = FW;
    ops[0].u.pre.valid = valid;
    ops[0].u.pre.ref = ref;
    ops[1] = gate_op(lo2, hi2, inv);
    ops[1].u.gate.n_values = 2;
    ops[1].in = in;
    ops[1].u.gate.in2 = in2;
    ops[1].out = out;
    memset(&model, 0, sizeof model);
    model.abi = PWFSREC_MODEL_ABI;
    model.name = "gate_test";
    model.hash_hex = "0";
    model.frame_h = FH;
    model.frame_w = FW;
    model.saturation_adu = 65535;
    model.workspace_bytes = 64 * sizeof(float);
    model.cnn.ops = ops;
    model.cnn.n_ops = 1;
    model.cnn.out = 0;
    model.cnn.n_out = 2;
    model.hybrid_gated.ops = ops;
    model.hybrid_gated.n_ops = 2;
    model.hybrid_gated.out = out;
    model.hybrid_gated.n_out = 2;
}

static pwfsrec_status init_status(void)
{
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = 1;
    o.kernels = PWFSREC_KERNELS_REF;
    const size_t bytes = pwfsrec_ctx_bytes(&model);
    void *mem = calloc(1, bytes);
    const pwfsrec_status st = pwfsrec_init(mem, bytes, &model, &o);
    if (st == PWFSREC_OK) pwfsrec_shutdown(mem);
    free(mem);
    return st;
}

static void test_init_checks_the_gate(void **st)
{
    (void)st;
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 16, 32);
    assert_int_equal(init_status(), PWFSREC_OK);
    build_model(9.0f, 9.0f, 0.0f, 0, 16, 32);                 /* a switch */
    assert_int_equal(init_status(), PWFSREC_OK);
    const float bad[][3] = {{16.0f, 4.0f, 0.1f},  {0.0f, 4.0f, 0.25f}, {-1.0f, 4.0f, 0.2f}, {NAN, 4.0f, 0.1f},
                            {4.0f, INFINITY, 0.1f}, {4.0f, 16.0f, 0.0f}, {4.0f, 16.0f, NAN}, {4.0f, 16.0f, -0.1f},
                            {9.0f, 9.0f, 0.5f}};
    for (size_t b = 0; b < sizeof bad / sizeof bad[0]; b++) {
        build_model(bad[b][0], bad[b][1], bad[b][2], 0, 16, 32);
        assert_int_equal(init_status(), PWFSREC_E_MODEL);
    }
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 16, 1);         /* out overlaps in */
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 16, 17);        /* out overlaps in2 */
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 63, 32);        /* in2 past the workspace */
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    /* flux bins: chosen by a PRE_SLOPES scale, and this program has none */
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 16, 32);
    g_lo2[1] = g_lo2[2] = 4.0f; g_hi2[1] = g_hi2[2] = 16.0f; g_inv[1] = g_inv[2] = 1.0f / 12.0f;
    ops[1].u.gate.n_flux_bins = 3;
    ops[1].u.gate.flux_edges = g_flux_edges;
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    ops[1].u.gate.n_flux_bins = 1;                          /* one flux bin needs none */
    assert_int_equal(init_status(), PWFSREC_OK);
    ops[1].u.gate.n_flux_bins = -1;
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
}

/* with a PRE_SLOPES op first, flux bins pass when their edges and every bin's thresholds do */
static void test_init_checks_the_gate_flux_bins(void **st)
{
    (void)st;
    static const float ref_s[2] = {0.0f, 0.0f};
    static const int32_t valid_s[1] = {0};
    build_model(4.0f, 16.0f, 1.0f / 12.0f, 0, 16, 32);
    ops[0].type = PWFSREC_OP_PRE_SLOPES;
    ops[0].u.pre.ref = ref_s;
    ops[0].u.pre.valid = valid_s;
    ops[0].u.pre.n_valid = 1;
    ops[0].u.pre.geom.h = 0;
    model.cnn.n_ops = 0;                                    /* cnn: a PRE_SLOPES alone is no CNN */
    static pwfsrec_op cnn_ops[1];
    cnn_ops[0].type = PWFSREC_OP_PRE_FRAME;
    cnn_ops[0].name = "pre";
    cnn_ops[0].u.pre.scale = 1.0f;
    cnn_ops[0].u.pre.geom.h = FH;
    cnn_ops[0].u.pre.geom.w = FW;
    cnn_ops[0].u.pre.ref = ref;
    model.cnn.ops = cnn_ops;
    model.cnn.n_ops = 1;
    g_lo2[1] = g_lo2[2] = 4.0f; g_hi2[1] = g_hi2[2] = 16.0f; g_inv[1] = g_inv[2] = 1.0f / 12.0f;
    ops[1].u.gate.n_flux_bins = 3;
    ops[1].u.gate.flux_edges = g_flux_edges;
    assert_int_equal(init_status(), PWFSREC_OK);
    g_hi2[2] = 2.0f;                                        /* the last bin's hi below its lo */
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    g_hi2[2] = 16.0f;
    g_inv[1] = 0.0f;                                        /* a blend without a factor */
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    g_inv[1] = 1.0f / 12.0f;
    static const float bad_edges[2] = {2.0f, 1.0f};
    ops[1].u.gate.flux_edges = bad_edges;
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
    ops[1].u.gate.flux_edges = NULL;
    assert_int_equal(init_status(), PWFSREC_E_MODEL);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_kernel_ends_and_blend),
        cmocka_unit_test(test_kernel_parts_write_their_share),
        cmocka_unit_test(test_kernel_flux_bins),
        cmocka_unit_test(test_init_checks_the_gate),
        cmocka_unit_test(test_init_checks_the_gate_flux_bins),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
