/* pwfs-golden --dir GOLDEN_DIR | --installed
 *
 * Proves a build: every path (CNN, slopes, frame, slopes_gc, hybrid) of the model linked into this binary, for raw and
 * float frames, with every kernel variant this CPU runs and 1 and 2 threads, must give bit for bit
 * the outputs of the independent NumPy golden model (pwfs_codegen/golden.py) stored in GOLDEN_DIR
 * (written by `python -m pwfs_codegen.golden_vectors`), the same status for every frame, and leave the
 * output untouched on error. Then bad-argument checks, layer-by-layer equality of every variant with
 * ref (AVX2, AVX-512), the support contract of every conv (docs/arithmetic.md section 4: only its
 * support is written, and no support pixel reads an input pixel outside the previous support). A
 * proof of bits only: latency is pwfs-latency's (runtime_c/tools/pwfs_latency.c). The last line is
 * the verdict; exit status 0 only when every check passes, 1 when one fails, 2 when the vectors or
 * the arguments are refused.
 *
 * --installed: the vectors `make install` put in PREFIX/share/pwfsrec/golden/<build hash>/, PREFIX
 * the folder above this binary's own (so a moved or copied prefix works), with their manifest.txt:
 * every vector file and PREFIX/lib/libpwfsrec.a must have the SHA-256 it records, so a damaged file
 * is refused as such rather than taken for a wrong result. A GOLDEN_DIR given with --dir that
 * holds a manifest.txt is checked the same way. */
#define _GNU_SOURCE 1
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#if defined(__x86_64__)
#include <xmmintrin.h>
#endif

#include <cmocka.h>

#include "pwfsrec_npy.h"
#include "pwfsrec_sha256.h"
#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

extern const pwfsrec_model PWFS_MODEL;
#define MODEL (&PWFS_MODEL)

static const char *g_dir = ".";
static const float SENTINEL = 12345.678f;      /* what an untouched output row holds */
static const char *PATH_NAMES[PWFSREC_N_PATHS] = {"cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"};

static const pwfsrec_program *prog_of(const pwfsrec_model *m, int p)
{
    return p == 0 ? &m->cnn : p == 1 ? &m->slopes : p == 2 ? &m->frame : p == 3 ? &m->slopes_gc
         : p == 4 ? &m->hybrid : &m->hybrid_gated;
}

/* Every kernel variant, in the order the checks run them; `supported` says whether this CPU runs it. */
#define N_VARIANTS 4
static const int VARIANTS[N_VARIANTS] = {PWFSREC_KERNELS_REF, PWFSREC_KERNELS_AVX2, PWFSREC_KERNELS_AVX512,
                                         PWFSREC_KERNELS_AVX512_BF16};
static const char *variant_name(int kernels)
{
    return kernels == PWFSREC_KERNELS_AVX512_BF16 ? "avx512bf16" : kernels == PWFSREC_KERNELS_AVX512 ? "avx512"
         : kernels == PWFSREC_KERNELS_AVX2 ? "avx2" : "ref";
}
static int supported(int kernels)
{
    return kernels == PWFSREC_KERNELS_AVX512_BF16 ? pwfsrec_cpu_has_avx512_bf16()
         : kernels == PWFSREC_KERNELS_AVX512 ? pwfsrec_cpu_has_avx512()
         : kernels == PWFSREC_KERNELS_AVX2 ? pwfsrec_cpu_has_avx2() : 1;
}

static int load(const char *name, pwfsrec_npy_array *a)
{
    char path[4096], err[512];
    snprintf(path, sizeof path, "%s/%s", g_dir, name);
    if (pwfsrec_npy_read(path, a, err, sizeof err) != 0) {
        print_error("%s\n", err);
        return -1;
    }
    return 0;
}

static pwfsrec_ctx *new_ctx(int threads, int kernels, pwfsrec_status *st)
{
    void *mem = NULL;
    if (posix_memalign(&mem, 64, pwfsrec_ctx_bytes(MODEL)) != 0) return NULL;
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = threads;
    o.kernels = kernels;
    o.idle = PWFSREC_IDLE_YIELD;      /* a shared test machine: do not burn the second core idle */
    *st = pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o);
    if (*st != PWFSREC_OK) { free(mem); return NULL; }
    return mem;
}

static void free_ctx(pwfsrec_ctx *c)
{
    if (c) { pwfsrec_shutdown(c); free(c); }
}

/* One (path, input kind) against the golden file for each variant and thread count. */
static void check_path(pwfsrec_path path, int is_f32)
{
    if (pwfsrec_n_modes(MODEL, path) == 0) { print_message("  %s: not generated, skipped\n", PATH_NAMES[path]); return; }
    char name[256];
    pwfsrec_npy_array fr, ex, stx;
    snprintf(name, sizeof name, "frames_%s.npy", is_f32 ? "f32" : "u16");
    assert_int_equal(load(name, &fr), 0);
    snprintf(name, sizeof name, "expected_%s_%s.npy", PATH_NAMES[path], is_f32 ? "f32" : "u16");
    assert_int_equal(load(name, &ex), 0);
    snprintf(name, sizeof name, "status_%s_%s.npy", PATH_NAMES[path], is_f32 ? "f32" : "u16");
    assert_int_equal(load(name, &stx), 0);
    const int n_modes = pwfsrec_n_modes(MODEL, path);
    const int64_t n = fr.shape[0];
    const size_t npx = (size_t)MODEL->frame_h * MODEL->frame_w;
    assert_int_equal(ex.shape[0], n);
    assert_int_equal(ex.shape[1], n_modes);
    float *out = malloc((size_t)n_modes * sizeof(float));
    for (int vi = 0; vi < N_VARIANTS; vi++) {
        const char *vname = variant_name(VARIANTS[vi]);
        if (!supported(VARIANTS[vi])) {
            print_message("  %s: not supported by this CPU, skipped\n", vname);
            continue;
        }
        for (int threads = 1; threads <= 2; threads++) {
            pwfsrec_status st;
            pwfsrec_ctx *ctx = new_ctx(threads, VARIANTS[vi], &st);
            assert_non_null(ctx);
            long ok_frames = 0, err_frames = 0, bad = 0;
            for (int64_t i = 0; i < n; i++) {
                for (int k = 0; k < n_modes; k++) out[k] = SENTINEL;
                st = is_f32 ? pwfsrec_reconstruct_f32(ctx, MODEL, path, (const float *)fr.data + i * npx, out)
                            : pwfsrec_reconstruct(ctx, MODEL, path, (const uint16_t *)fr.data + i * npx, out);
                const int32_t want = ((const int32_t *)stx.data)[i];
                if ((int32_t)st != want) {
                    print_error("  %s %s %s threads=%d frame %lld: status %d (%s), golden %d\n", PATH_NAMES[path],
                                is_f32 ? "f32" : "u16", vname, threads, (long long)i, (int)st,
                                pwfsrec_status_string(st), want);
                    bad++;
                    continue;
                }
                if (st != PWFSREC_OK) {
                    for (int k = 0; k < n_modes; k++) bad += out[k] != SENTINEL;   /* untouched on error */
                    err_frames++;
                    continue;
                }
                const float *e = (const float *)ex.data + (size_t)i * n_modes;
                if (memcmp(out, e, (size_t)n_modes * sizeof(float)) != 0) {
                    int first = 0;
                    while (first < n_modes && memcmp(&out[first], &e[first], sizeof(float)) == 0) first++;
                    print_error("  %s %s %s threads=%d frame %lld: mode %d is %a, golden %a\n", PATH_NAMES[path],
                                is_f32 ? "f32" : "u16", vname, threads, (long long)i, first,
                                (double)out[first], (double)e[first]);
                    bad++;
                }
                ok_frames++;
            }
            print_message("  %-6s %s %-6s threads=%d: %ld frames bit-exact, %ld error frames with the golden "
                          "status and untouched outputs, %ld mismatches\n", PATH_NAMES[path], is_f32 ? "f32" : "u16",
                          vname, threads, ok_frames, err_frames, bad);
            assert_int_equal(bad, 0);
            assert_true(ok_frames > 0);
            free_ctx(ctx);
        }
    }
    free(out); free(fr.data); free(ex.data); free(stx.data);
}

/* An editable copy of the model: the op tables of two of its programs are copied (`ops[p]`, NULL
 * for a program without ops; the other programs are shared), so a test can change op arguments and
 * see what init and a call make of them. */
typedef struct {
    pwfsrec_model m;
    pwfsrec_op *ops[2];
    int32_t n_ops[2];
} edited_model;

static void edited_copy(edited_model *e, pwfsrec_path a, pwfsrec_path b)
{
    e->m = PWFS_MODEL;
    const pwfsrec_path paths[2] = {a, b};
    for (int p = 0; p < 2; p++) {
        pwfsrec_program *g = (pwfsrec_program *)prog_of(&e->m, paths[p]);
        e->n_ops[p] = g->n_ops;
        e->ops[p] = NULL;
        if (g->n_ops == 0) continue;
        e->ops[p] = malloc((size_t)g->n_ops * sizeof(pwfsrec_op));
        memcpy(e->ops[p], g->ops, (size_t)g->n_ops * sizeof(pwfsrec_op));
        g->ops = e->ops[p];
    }
}

/* pwfsrec_init of the edited model in a fresh context (*mem: NULL when init fails). */
static pwfsrec_status edited_init(edited_model *e, int threads, void **mem)
{
    assert_int_equal(posix_memalign(mem, 64, pwfsrec_ctx_bytes(&e->m)), 0);
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = threads;
    o.idle = PWFSREC_IDLE_YIELD;
    const pwfsrec_status st = pwfsrec_init(*mem, pwfsrec_ctx_bytes(&e->m), &e->m, &o);
    if (st != PWFSREC_OK) { free(*mem); *mem = NULL; }
    return st;
}

static void edited_free(edited_model *e, void *mem)
{
    if (mem) { pwfsrec_shutdown(mem); free(mem); }
    free(e->ops[0]); free(e->ops[1]);
}

/* init and a call with an edited copy of the model whose slopes_gc GAIN op (and the hybrid's) gets
 * `gains` / `edge2`; returns the init status, or the call's on frame `i` when init passed (out
 * must then still hold SENTINEL on error). */
static int gain_edit_run_shape(const float *gains, const float *edge2, const float *flux_edges,
                               const float *shape_edge2, int32_t shape_from, int32_t out_off, int threads,
                               const uint16_t *frame, float *out, int n_modes)
{
    edited_model e;
    edited_copy(&e, PWFSREC_PATH_SLOPES_GC, PWFSREC_PATH_HYBRID);
    for (int p = 0; p < 2; p++)
        for (int32_t k = 0; k < e.n_ops[p]; k++)
            if (e.ops[p][k].type == PWFSREC_OP_GAIN) {
                if (gains) e.ops[p][k].u.gain.gains = gains;
                if (edge2) e.ops[p][k].u.gain.edge2 = edge2;
                if (flux_edges) e.ops[p][k].u.gain.flux_edges = flux_edges;
                if (shape_edge2) e.ops[p][k].u.gain.shape_edge2 = shape_edge2;
                if (shape_from >= 0) e.ops[p][k].u.gain.shape_from = shape_from;
                if (out_off >= 0) e.ops[p][k].out = out_off;
            }
    void *mem = NULL;
    pwfsrec_status st = edited_init(&e, threads, &mem);
    if (st == PWFSREC_OK) {
        for (int k = 0; k < n_modes; k++) out[k] = SENTINEL;
        st = pwfsrec_reconstruct(mem, &e.m, PWFSREC_PATH_SLOPES_GC, frame, out);
    }
    edited_free(&e, mem);
    return (int)st;
}

static int gain_edit_run_flux(const float *gains, const float *edge2, const float *flux_edges, int32_t out_off,
                              int threads, const uint16_t *frame, float *out, int n_modes)
{
    return gain_edit_run_shape(gains, edge2, flux_edges, NULL, -1, out_off, threads, frame, out, n_modes);
}

static int gain_edit_run(const float *gains, const float *edge2, int32_t out_off, int threads, const uint16_t *frame,
                         float *out, int n_modes)
{
    return gain_edit_run_flux(gains, edge2, NULL, out_off, threads, frame, out, n_modes);
}

/* The GAIN op's contract beyond the golden vectors: an infinite gain table gives
 * E_NONFINITE_OUTPUT with the output untouched (1 and 2 threads); init refuses RSS edges (in any
 * (flux, shape) cell's row) and flux edges that are not strictly ascending or not > 0, shape
 * edges not strictly ascending or above 1, a shape_from outside 1 .. n - 1, and an output
 * overlapping the input; the gains as generated pass. */
static void test_gain_op(void **s)
{
    (void)s;
    const pwfsrec_program *g = &MODEL->slopes_gc;
    if (g->n_ops == 0) skip();
    const pwfsrec_op *op = NULL;
    for (int32_t k = 0; k < g->n_ops; k++) if (g->ops[k].type == PWFSREC_OP_GAIN) op = &g->ops[k];
    assert_non_null(op);
    pwfsrec_npy_array fr, stx;
    assert_int_equal(load("frames_u16.npy", &fr), 0);
    assert_int_equal(load("status_slopes_gc_u16.npy", &stx), 0);
    int64_t i = 0;
    while (i < fr.shape[0] && ((const int32_t *)stx.data)[i] != 0) i++;
    assert_true(i < fr.shape[0]);
    const uint16_t *frame = (const uint16_t *)fr.data + (size_t)i * MODEL->frame_h * MODEL->frame_w;
    const int n = op->u.gain.n_values, nb = op->u.gain.n_bins;
    const int nf = op->u.gain.n_flux_bins > 1 ? op->u.gain.n_flux_bins : 1;
    const int ns = op->u.gain.n_shape_bins > 1 ? op->u.gain.n_shape_bins : 1;
    const size_t n_tables = (size_t)nf * (size_t)ns * (size_t)nb;
    float *out = malloc((size_t)n * sizeof *out);
    float *gains = malloc(n_tables * n * sizeof *gains);
    memcpy(gains, op->u.gain.gains, n_tables * n * sizeof *gains);
    assert_int_equal(gain_edit_run(gains, NULL, -1, 1, frame, out, n), PWFSREC_OK);
    /* a gain table the generator would refuse: Inf times any nonzero mode is not finite */
    for (size_t k = 0; k < n_tables * n; k++) gains[k] = INFINITY;
    for (int threads = 1; threads <= 2; threads++) {
        assert_int_equal(gain_edit_run(gains, NULL, -1, threads, frame, out, n), PWFSREC_E_NONFINITE_OUTPUT);
        for (int k = 0; k < n; k++) assert_true(out[k] == SENTINEL);
    }
    if (nb >= 3) {      /* in the last cell's row, so every row is checked */
        const size_t ne = (size_t)nf * (size_t)ns * (size_t)(nb - 1), last = ne - (size_t)(nb - 1);
        float *e2 = malloc(ne * sizeof *e2);
        memcpy(e2, op->u.gain.edge2, ne * sizeof *e2);
        e2[last + 1] = e2[last];                                      /* not strictly ascending */
        assert_int_equal(gain_edit_run(NULL, e2, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        memcpy(e2, op->u.gain.edge2, ne * sizeof *e2);
        e2[last] = 0.0f;                                              /* not > 0 */
        assert_int_equal(gain_edit_run(NULL, e2, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        free(e2);
    }
    if (nf >= 3) {
        float *fe = malloc((size_t)(nf - 1) * sizeof *fe);
        memcpy(fe, op->u.gain.flux_edges, (size_t)(nf - 1) * sizeof *fe);
        fe[1] = fe[0];                                                /* not strictly ascending */
        assert_int_equal(gain_edit_run_flux(NULL, NULL, fe, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        memcpy(fe, op->u.gain.flux_edges, (size_t)(nf - 1) * sizeof *fe);
        fe[0] = -fe[0];                                               /* not > 0 */
        assert_int_equal(gain_edit_run_flux(NULL, NULL, fe, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        fe[0] = NAN;
        assert_int_equal(gain_edit_run_flux(NULL, NULL, fe, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        free(fe);
    }
    if (ns >= 3) {      /* in the last flux bin's row */
        const size_t nq = (size_t)nf * (size_t)(ns - 1), last = nq - (size_t)(ns - 1);
        float *q2 = malloc(nq * sizeof *q2);
        memcpy(q2, op->u.gain.shape_edge2, nq * sizeof *q2);
        q2[last + 1] = q2[last];                                      /* not strictly ascending */
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, q2, -1, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        memcpy(q2, op->u.gain.shape_edge2, nq * sizeof *q2);
        const size_t top = last + (size_t)(ns - 2);                   /* the row's largest edge */
        q2[top] = 1.5f;                                               /* a share above 1 */
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, q2, -1, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        q2[top] = 1.0f;                                               /* 1 is a share: accepted */
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, q2, -1, -1, 1, frame, out, n), PWFSREC_OK);
        free(q2);
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, NULL, 0, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, NULL, n, -1, 1, frame, out, n), PWFSREC_E_MODEL);
        assert_int_equal(gain_edit_run_shape(NULL, NULL, NULL, NULL, n - 1, -1, 1, frame, out, n), PWFSREC_OK);
    }
    assert_int_equal(gain_edit_run(NULL, NULL, op->in + 1, 1, frame, out, n), PWFSREC_E_MODEL);   /* overlap */
    print_message("  gain: overflowing gains give E_NONFINITE_OUTPUT, outputs untouched; bad edges%s and an "
                  "overlapping output refused at init\n",
                  ns >= 3 ? (nf >= 3 ? " (RSS, flux and shape)" : " (RSS and shape)") : nf >= 3 ? " (RSS and flux)" : "");
    free(out); free(gains); free(fr.data); free(stx.data);
}

/* All paths interleaved on one context, frame after frame: no path may disturb another's state
 * (the CNN keeps zero halos in the workspace between calls). */
static void test_mixed_paths(void **s)
{
    (void)s;
    const pwfsrec_path paths[PWFSREC_N_PATHS] = {PWFSREC_PATH_CNN, PWFSREC_PATH_SLOPES, PWFSREC_PATH_FRAME,
                                                 PWFSREC_PATH_SLOPES_GC, PWFSREC_PATH_HYBRID,
                                                 PWFSREC_PATH_HYBRID_GATED};
    pwfsrec_npy_array fr, ex[PWFSREC_N_PATHS], stx[PWFSREC_N_PATHS];
    char name[256];
    assert_int_equal(load("frames_u16.npy", &fr), 0);
    int present[PWFSREC_N_PATHS] = {0}, max_modes = 1;
    for (int p = 0; p < PWFSREC_N_PATHS; p++) {
        if (pwfsrec_n_modes(MODEL, paths[p]) == 0) continue;
        present[p] = 1;
        snprintf(name, sizeof name, "expected_%s_u16.npy", PATH_NAMES[paths[p]]);
        assert_int_equal(load(name, &ex[p]), 0);
        snprintf(name, sizeof name, "status_%s_u16.npy", PATH_NAMES[paths[p]]);
        assert_int_equal(load(name, &stx[p]), 0);
        if (pwfsrec_n_modes(MODEL, paths[p]) > max_modes) max_modes = pwfsrec_n_modes(MODEL, paths[p]);
    }
    const int64_t n = fr.shape[0];
    const size_t npx = (size_t)MODEL->frame_h * MODEL->frame_w;
    float *out = malloc((size_t)max_modes * sizeof(float));
    long checked = 0, bad = 0;
    for (int vi = 0; vi < N_VARIANTS; vi++) {
        if (!supported(VARIANTS[vi])) continue;
        for (int threads = 1; threads <= 2; threads++) {
            pwfsrec_status st;
            pwfsrec_ctx *ctx = new_ctx(threads, VARIANTS[vi], &st);
            assert_non_null(ctx);
            for (int64_t i = 0; i < n; i++)
                for (int p = 0; p < PWFSREC_N_PATHS; p++) {
                    if (!present[p]) continue;
                    const int nm = pwfsrec_n_modes(MODEL, paths[p]);
                    st = pwfsrec_reconstruct(ctx, MODEL, paths[p], (const uint16_t *)fr.data + i * npx, out);
                    if ((int32_t)st != ((const int32_t *)stx[p].data)[i]) { bad++; continue; }
                    if (st != PWFSREC_OK) continue;
                    checked++;
                    if (memcmp(out, (const float *)ex[p].data + (size_t)i * nm, (size_t)nm * sizeof(float)) != 0) {
                        print_error("  mixed: %s %s threads=%d frame %lld differs from golden\n",
                                    PATH_NAMES[paths[p]], variant_name(VARIANTS[vi]), threads, (long long)i);
                        bad++;
                    }
                }
            free_ctx(ctx);
        }
    }
    print_message("  mixed paths on one context: %ld outputs bit-exact, %ld mismatches\n", checked - bad, bad);
    assert_int_equal(bad, 0);
    assert_true(checked > 0);
    free(out);
    free(fr.data);
    for (int p = 0; p < PWFSREC_N_PATHS; p++)
        if (present[p]) { free(ex[p].data); free(stx[p].data); }
}

static void test_cnn_u16(void **s) { (void)s; check_path(PWFSREC_PATH_CNN, 0); }
static void test_cnn_f32(void **s) { (void)s; check_path(PWFSREC_PATH_CNN, 1); }
static void test_slopes_u16(void **s) { (void)s; check_path(PWFSREC_PATH_SLOPES, 0); }
static void test_slopes_f32(void **s) { (void)s; check_path(PWFSREC_PATH_SLOPES, 1); }
static void test_frame_u16(void **s) { (void)s; check_path(PWFSREC_PATH_FRAME, 0); }
static void test_frame_f32(void **s) { (void)s; check_path(PWFSREC_PATH_FRAME, 1); }
static void test_slopes_gc_u16(void **s) { (void)s; check_path(PWFSREC_PATH_SLOPES_GC, 0); }
static void test_slopes_gc_f32(void **s) { (void)s; check_path(PWFSREC_PATH_SLOPES_GC, 1); }
static void test_hybrid_u16(void **s) { (void)s; check_path(PWFSREC_PATH_HYBRID, 0); }
static void test_hybrid_f32(void **s) { (void)s; check_path(PWFSREC_PATH_HYBRID, 1); }

/* map[q] = 1 where the conv computes plane offset q (its support, from its tile list), else 0. */
static void support_map(const pwfsrec_op *op, unsigned char *map)
{
    const pwfsrec_conv_args *a = &op->u.conv;
    memset(map, 0, (size_t)a->geom.plane_stride);
    for (int32_t t = 0; t < a->n_tiles; t++)
        for (int l = 0; l < PWFSREC_LANES; l++)
            if ((a->tile_mask[t] >> l) & 1u) map[a->tile_offset[t] + l] = 1;
}

/* The full extent an op writes, floats: planes for tensors, blocks for linear, n otherwise. */
static size_t op_extent(const pwfsrec_op *op)
{
    return op->type == PWFSREC_OP_CONV2D ? (size_t)op->u.conv.cout * op->u.conv.geom.plane_stride
         : op->type == PWFSREC_OP_LINEAR ? (size_t)op->u.linear.n_blocks * 16
         : op->type == PWFSREC_OP_GATHER ? (size_t)op->u.gather.n
         : op->type == PWFSREC_OP_GAIN ? (size_t)op->u.gain.n_values
         : op->type == PWFSREC_OP_ADD ? (size_t)op->u.add.n_values
         : op->type == PWFSREC_OP_GATE ? (size_t)op->u.gate.n_values
         : op->type == PWFSREC_OP_PRE_SLOPES ? 2 * (size_t)op->u.pre.n_valid
         : op->type == PWFSREC_OP_RELU ? (size_t)op->u.relu.count
         : op->type == PWFSREC_OP_PRE_FRAME ? (size_t)op->u.pre.geom.h * op->u.pre.geom.w
         : (size_t)((op->u.pre.layout ? 4 : 1) + (op->u.pre.flux_plane != 0)) * op->u.pre.geom.plane_stride;
}

/* Every op's whole output region, ref vs each SIMD variant this CPU runs (AVX2, AVX-512), after
 * the same prefix of ops (layer by layer): all variants give identical bits at every layer. A conv
 * defines only its support pixels, but every variant writes exactly those (and both contexts ran
 * the same ops before), so the pixels outside it must be identical too: they still hold what the
 * same earlier ops left there. A difference there means a variant wrote outside the support. */
static void test_layers_all_variants(void **s)
{
    (void)s;
    pwfsrec_npy_array fr;
    assert_int_equal(load("frames_u16.npy", &fr), 0);
    pwfsrec_status st;
    int n_compared = 0;
    for (int vi = 0; vi < N_VARIANTS; vi++) {
        if (VARIANTS[vi] == PWFSREC_KERNELS_REF) continue;
        const char *vname = variant_name(VARIANTS[vi]);
        if (!supported(VARIANTS[vi])) { print_message("  %s: not supported by this CPU, skipped\n", vname); continue; }
        /* a fresh ref context per variant, so both contexts run the same sequence of paths (the paths
         * share workspace, so what one path left there must be the same on both sides) */
        pwfsrec_ctx *a = new_ctx(1, PWFSREC_KERNELS_REF, &st), *b = new_ctx(1, VARIANTS[vi], &st);
        assert_non_null(a);
        assert_non_null(b);
        n_compared++;
        for (int p = 0; p < PWFSREC_N_PATHS; p++) {
            const pwfsrec_program *prog = prog_of(MODEL, p);
            for (int32_t k = 1; k <= prog->n_ops; k++) {
                pwfsrec_status sa, sb;
                const float *oa = pwfsrec_debug_run(a, MODEL, (pwfsrec_path)p, fr.data, k, &sa);
                const float *ob = pwfsrec_debug_run(b, MODEL, (pwfsrec_path)p, fr.data, k, &sb);
                assert_int_equal(sa, PWFSREC_OK);
                assert_int_equal(sb, PWFSREC_OK);
                const pwfsrec_op *op = &prog->ops[k - 1];
                const size_t n = op_extent(op);
                if (memcmp(oa, ob, n * sizeof(float)) != 0) {
                    size_t first = 0;
                    while (first < n && memcmp(&oa[first], &ob[first], sizeof(float)) == 0) first++;
                    const char *where = "";
                    if (op->type == PWFSREC_OP_CONV2D) {
                        unsigned char *map = malloc((size_t)op->u.conv.geom.plane_stride);
                        support_map(op, map);
                        where = map[first % (size_t)op->u.conv.geom.plane_stride] ? " (a support pixel)"
                                                                            : " (outside the support: written by one of them)";
                        free(map);
                    }
                    print_error("  %s op %d '%s': ref and %s differ at value %zu%s (%a vs %a)\n", PATH_NAMES[p],
                                (int)k, op->name, vname, first, where, (double)oa[first], (double)ob[first]);
                    fail();
                }
            }
            if (prog->n_ops) print_message("  %s: %d ops, each output region identical (ref vs %s)\n",
                                           PATH_NAMES[p], (int)prog->n_ops, vname);
        }
        free_ctx(a); free_ctx(b);
    }
    free(fr.data);
    if (n_compared == 0) skip();
}

/* pwfsrec_debug_run_ops, one op per call in sequence (how `pwfs-bench layers` times a call), leaves
 * each op's output region bit for bit as pwfsrec_debug_run of the same prefix does, and the last
 * op's values are the modes pwfsrec_reconstruct returns; bad ranges are refused. */
static void test_debug_run_ops_in_steps(void **s)
{
    (void)s;
    pwfsrec_npy_array fr;
    assert_int_equal(load("frames_u16.npy", &fr), 0);
    pwfsrec_status st;
    pwfsrec_ctx *a = new_ctx(1, PWFSREC_KERNELS_AUTO, &st), *b = new_ctx(1, PWFSREC_KERNELS_AUTO, &st);
    assert_non_null(a);
    assert_non_null(b);
    for (int p = 0; p < PWFSREC_N_PATHS; p++) {
        const pwfsrec_program *prog = prog_of(MODEL, p);
        if (prog->n_ops == 0) continue;
        const float *oa = NULL;
        for (int32_t k = 0; k < prog->n_ops; k++) {
            pwfsrec_status sa, sb;
            oa = pwfsrec_debug_run_ops(a, MODEL, (pwfsrec_path)p, fr.data, k, k + 1, &sa);
            const float *ob = pwfsrec_debug_run(b, MODEL, (pwfsrec_path)p, fr.data, k + 1, &sb);
            assert_int_equal(sa, PWFSREC_OK);
            assert_int_equal(sb, PWFSREC_OK);
            assert_memory_equal(oa, ob, op_extent(&prog->ops[k]) * sizeof(float));
        }
        float *modes = malloc((size_t)prog->n_out * sizeof *modes);
        assert_non_null(modes);
        assert_int_equal(pwfsrec_reconstruct(b, MODEL, (pwfsrec_path)p, fr.data, modes), PWFSREC_OK);
        assert_memory_equal(oa, modes, (size_t)prog->n_out * sizeof *modes);
        free(modes);
        const int n = prog->n_ops;
        const int bad[][2] = {{0, 0}, {1, 1}, {2, 1}, {-1, 1}, {1, n + 1}, {0, n + 1}};
        for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
            assert_null(pwfsrec_debug_run_ops(a, MODEL, (pwfsrec_path)p, fr.data, bad[i][0], bad[i][1], &st));
            assert_int_equal(st, PWFSREC_E_ARG);
        }
    }
    free_ctx(a); free_ctx(b);
    free(fr.data);
}

static pwfsrec_status conv_variant(int kernels, const pwfsrec_op *op, const void *in, void *out, int part,
                                   int n_parts)
{
    if (op->u.conv.in_format == PWFSREC_T_BF16X2)
        return kernels == PWFSREC_KERNELS_AVX512_BF16 ? pwfsrec_conv2d_bf16_avx512bf16(op, in, out, part, n_parts)
             : kernels == PWFSREC_KERNELS_AVX512 ? pwfsrec_conv2d_bf16_avx512(op, in, out, part, n_parts)
             : kernels == PWFSREC_KERNELS_AVX2 ? pwfsrec_conv2d_bf16_avx2(op, in, out, part, n_parts)
             : pwfsrec_conv2d_bf16_ref(op, in, out, part, n_parts);
    const float *x = (const float *)in;
    return (kernels == PWFSREC_KERNELS_AVX512 || kernels == PWFSREC_KERNELS_AVX512_BF16)
               ? pwfsrec_conv2d_f32_avx512(op, x, out, part, n_parts)
         : kernels == PWFSREC_KERNELS_AVX2 ? pwfsrec_conv2d_f32_avx2(op, x, out, part, n_parts)
         : pwfsrec_conv2d_f32_ref(op, x, out, part, n_parts);
}

/* bits of one input word of a conv: a float (F32), or a bf16 pair (BF16X2) of v, the high half +0
 * where the pair's odd channel is past cin */
static uint32_t input_word(const pwfsrec_conv_args *a, size_t plane, float v, float v_odd)
{
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    if (a->in_format != PWFSREC_T_BF16X2) return u;
    const uint32_t hi = (2 * (int32_t)plane + 1 < a->cin) ? (uint32_t)pwfsrec_f32_to_bf16(v_odd) << 16 : 0u;
    return (uint32_t)pwfsrec_f32_to_bf16(v) | hi;
}

/* The support contract, kernel by kernel, for every conv of the CNN: the input holds seeded values
 * on the support of the layer before (the whole image after the preprocessing), a fill value on its
 * other real pixels and zero halos; the output starts as a sentinel. Every variant, with 1 or 2
 * parts, must (a) leave every float outside the op's support at the sentinel (halo included), and
 * (b) give the same bits on the support whatever the fill (0, NaN, 1e30): no support pixel reads a
 * pixel outside the previous support. */
static void test_conv_support(void **s)
{
    (void)s;
    const pwfsrec_program *prog = &MODEL->cnn;
    const pwfsrec_op *prev = NULL;          /* the conv whose output this conv reads; NULL: the input */
    const uint32_t sentinel_bits = 0x7fc0beefu;
    const float fills[3] = {0.0f, NAN, 1e30f};
    int n_convs = 0;
    for (int32_t k = 0; k < prog->n_ops; k++) {
        const pwfsrec_op *op = &prog->ops[k];
        if (op->type != PWFSREC_OP_CONV2D) continue;
        const pwfsrec_conv_args *a = &op->u.conv;
        const int32_t ps = a->geom.plane_stride, rs = a->geom.row_stride, halo = a->geom.halo;
        /* words: a BF16X2 tensor has a plane per channel pair */
        const size_t n_in = (size_t)(a->in_format == PWFSREC_T_BF16X2 ? (a->cin + 1) / 2 : a->cin) * ps;
        const size_t n_out = (size_t)(a->out_format == PWFSREC_T_BF16X2 ? (a->cout + 1) / 2 : a->cout) * ps;
        uint32_t *in = NULL;
        float *out = NULL, *want = malloc(n_out * sizeof(float));
        assert_int_equal(posix_memalign((void **)&in, 64, n_in * sizeof(float)), 0);
        assert_int_equal(posix_memalign((void **)&out, 64, n_out * sizeof(float)), 0);
        unsigned char *sup = malloc((size_t)ps), *prev_sup = malloc((size_t)ps);
        support_map(op, sup);
        if (prev) support_map(prev, prev_sup);
        long n_sup = 0;
        for (int32_t q = 0; q < ps; q++) n_sup += sup[q];
        int have_want = 0;
        for (int vi = 0; vi < N_VARIANTS; vi++) {
            if (!supported(VARIANTS[vi])) continue;
            for (int f = 0; f < 3; f++) {
                const int n_parts = 1 + f % 2;
                uint32_t seed = 12345u;
                for (size_t i = 0; i < n_in; i++) {
                    const int32_t q = (int32_t)(i % (size_t)ps), y = q / rs - halo, x = q % rs - halo;
                    seed = seed * 1664525u + 1013904223u;
                    const int real = y >= 0 && y < a->geom.h && x >= 0 && x < a->geom.w;
                    const float v = (float)(seed >> 8) * (2.0f / 16777216.0f) - 1.0f;
                    const size_t plane = i / (size_t)ps;
                    in[i] = !real ? 0u : (prev && !prev_sup[q]) ? input_word(a, plane, fills[f], fills[f])
                                       : input_word(a, plane, v, -0.5f * v);
                }
                for (size_t i = 0; i < n_out; i++) memcpy(&out[i], &sentinel_bits, sizeof(float));
                for (int part = 0; part < n_parts; part++)
                    assert_int_equal(conv_variant(VARIANTS[vi], op, in, out, part, n_parts), PWFSREC_OK);
                if (!have_want) {
                    memcpy(want, out, n_out * sizeof(float));
                    have_want = 1;
                }
                long outside = 0, wrong = 0;
                for (size_t i = 0; i < n_out; i++) {
                    uint32_t bits, w;
                    memcpy(&bits, &out[i], sizeof bits);
                    memcpy(&w, &want[i], sizeof w);
                    if (!sup[i % (size_t)ps]) outside += bits != sentinel_bits;
                    else wrong += bits != w || bits == sentinel_bits;
                }
                if (outside || wrong) {
                    print_error("  %s %s fill %g parts %d: %ld floats written outside the support, %ld support "
                                "values differ from ref or unwritten\n", op->name, variant_name(VARIANTS[vi]),
                                (double)fills[f], n_parts, outside, wrong);
                    fail();
                }
            }
        }
        print_message("  %s: support %ld of %d pixels in %d tiles; nothing else written, same bits whatever lies "
                      "outside the input's support, every variant, 1 and 2 parts\n", op->name, n_sup,
                      (int)(a->geom.h * a->geom.w), (int)a->n_tiles);
        n_convs++;
        prev = op;
        free(in); free(out); free(want); free(sup); free(prev_sup);
    }
    if (n_convs == 0) skip();
}

/* pwfsrec_init's tile checks on a copy of the model whose first conv with 2 tiles or more gets
 * edited tables: the tables as generated pass, and each of these is refused (PWFSREC_E_MODEL):
 * a tile repeated (its pixels written twice), a mask bit on a halo lane, a tile starting on the
 * halo before the first real pixel (its taps would read before the plane). */
static int init_with_tiles(const pwfsrec_model *m, const int32_t *offs, const uint16_t *masks, int32_t k)
{
    pwfsrec_op *ops = malloc((size_t)m->cnn.n_ops * sizeof *ops);
    memcpy(ops, m->cnn.ops, (size_t)m->cnn.n_ops * sizeof *ops);
    ops[k].u.conv.tile_offset = offs;
    ops[k].u.conv.tile_mask = masks;
    pwfsrec_model edited = *m;
    edited.cnn.ops = ops;
    void *mem = NULL;
    assert_int_equal(posix_memalign(&mem, 64, pwfsrec_ctx_bytes(&edited)), 0);
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = 1;
    const pwfsrec_status st = pwfsrec_init(mem, pwfsrec_ctx_bytes(&edited), &edited, &o);
    if (st == PWFSREC_OK) pwfsrec_shutdown(mem);
    free(mem);
    free(ops);
    return (int)st;
}

static void test_tile_checks(void **s)
{
    (void)s;
    const pwfsrec_program *prog = &MODEL->cnn;
    int32_t k = 0;
    while (k < prog->n_ops && !(prog->ops[k].type == PWFSREC_OP_CONV2D && prog->ops[k].u.conv.n_tiles >= 2)) k++;
    if (k == prog->n_ops) skip();
    const pwfsrec_op *op = &prog->ops[k];
    const pwfsrec_conv_args *a = &op->u.conv;
    const int32_t n = a->n_tiles, rs = a->geom.row_stride, halo = a->geom.halo;
    int32_t *offs = malloc((size_t)n * sizeof *offs);
    uint16_t *masks = malloc((size_t)n * sizeof *masks);
    memcpy(offs, a->tile_offset, (size_t)n * sizeof *offs);
    memcpy(masks, a->tile_mask, (size_t)n * sizeof *masks);
    assert_int_equal(init_with_tiles(MODEL, offs, masks, k), PWFSREC_OK);

    offs[1] = offs[0];
    masks[1] = masks[0];
    assert_int_equal(init_with_tiles(MODEL, offs, masks, k), PWFSREC_E_MODEL);
    offs[1] = a->tile_offset[1];
    masks[1] = a->tile_mask[1];

    int32_t ht = -1, lane = -1;     /* a tile lane on the halo: none only when the halo is 0 */
    for (int32_t t = 0; t < n && ht < 0; t++)
        for (int l = 0; l < PWFSREC_LANES && ht < 0; l++) {
            const int32_t x = (offs[t] + l) % rs - halo;
            if (x < 0 || x >= a->geom.w) { ht = t; lane = l; }
        }
    if (ht >= 0) {
        masks[ht] = (uint16_t)(masks[ht] | (1u << lane));
        assert_int_equal(init_with_tiles(MODEL, offs, masks, k), PWFSREC_E_MODEL);
        masks[ht] = a->tile_mask[ht];
    }

    offs[0] = halo * rs + halo - 1;  /* one before the first pixel, which is its lane 1 */
    masks[0] = 2u;
    assert_int_equal(init_with_tiles(MODEL, offs, masks, k), PWFSREC_E_MODEL);
    print_message("  %s: the generated tiles pass init; a repeated tile, a halo bit%s and a tile starting before "
                  "the first pixel are refused\n", op->name, ht >= 0 ? "" : " (no halo lane to set)");
    free(offs);
    free(masks);
}

/* init of a copy of the model whose PRE_CNN ops (cnn and hybrid programs) get the flux fields
 * given and, when out_off >= 0, that output offset; returns the init status. */
static int init_with_flux(int32_t plane, float k, float max, int32_t out_off)
{
    edited_model e;
    edited_copy(&e, PWFSREC_PATH_CNN, PWFSREC_PATH_HYBRID);
    for (int p = 0; p < 2; p++)
        for (int32_t j = 0; j < e.n_ops[p]; j++)
            if (e.ops[p][j].type == PWFSREC_OP_PRE_CNN) {
                e.ops[p][j].u.pre.flux_plane = plane;
                e.ops[p][j].u.pre.flux_k = k;
                e.ops[p][j].u.pre.flux_max = max;
                if (out_off >= 0) e.ops[p][j].out = out_off;
            }
    void *mem = NULL;
    const pwfsrec_status st = edited_init(&e, 1, &mem);
    edited_free(&e, mem);
    return (int)st;
}

/* The flux plane (docs/arithmetic.md section 3 step 6). Init refuses a flux plane anywhere but
 * right after the frame's planes, non-finite or non-positive constants, and an output whose flux
 * plane leaves the workspace (the same offset without a flux plane passes). With a flux plane in
 * the model: the plane after PRE_CNN holds the golden value (flux_<u16|f32>.npy) on every real
 * pixel and zero on its halo, every variant; the kernel's 2-part split covers the real pixels and
 * writes nothing else. */
static void test_flux_plane(void **s)
{
    (void)s;
    const pwfsrec_op *pre = &MODEL->cnn.ops[0];
    const pwfsrec_pre_args *a = &pre->u.pre;
    const int32_t frame_planes = a->layout == PWFSREC_LAYOUT_QUADRANTS ? 4 : 1;
    const int has = a->flux_plane != 0;
    const float k = has ? a->flux_k : 1.0f, mx = has ? a->flux_max : 1.0f;
    assert_int_equal(init_with_flux(frame_planes, k, mx, -1), PWFSREC_OK);
    assert_int_equal(init_with_flux(0, NAN, -1.0f, -1), PWFSREC_OK);           /* unused without a plane */
    /* before the frame's last plane (quadrants), one past it, negative, far past the workspace */
    const int32_t bad_planes[] = {frame_planes - 1, frame_planes + 1, -1, 1 << 20};
    char refused[128] = "";
    for (size_t i = 0; i < sizeof bad_planes / sizeof bad_planes[0]; i++) {
        if (bad_planes[i] == 0) continue;        /* 0 is "none" (the full layout's frame_planes - 1) */
        assert_int_equal(init_with_flux(bad_planes[i], k, mx, -1), PWFSREC_E_MODEL);
        snprintf(refused + strlen(refused), sizeof refused - strlen(refused), " %d", (int)bad_planes[i]);
    }
    const float bad_values[] = {0.0f, -1.0f, NAN, INFINITY};
    for (size_t i = 0; i < sizeof bad_values / sizeof bad_values[0]; i++) {
        assert_int_equal(init_with_flux(frame_planes, bad_values[i], mx, -1), PWFSREC_E_MODEL);
        assert_int_equal(init_with_flux(frame_planes, k, bad_values[i], -1), PWFSREC_E_MODEL);
    }
    const int32_t ws_floats = (int32_t)(MODEL->workspace_bytes / sizeof(float));
    const int32_t last = ws_floats - frame_planes * a->geom.plane_stride;   /* the frame's planes just fit */
    assert_int_equal(init_with_flux(0, k, mx, last), PWFSREC_OK);
    assert_int_equal(init_with_flux(frame_planes, k, mx, last), PWFSREC_E_MODEL);
    print_message("  init refuses a flux plane at%s (the frame has %d), zero, negative, NaN and Inf constants, "
                  "and a flux plane past the workspace\n", refused, (int)frame_planes);
    if (!has) { print_message("  the model has no flux plane: its values not checked\n"); return; }
    assert_int_equal(a->flux_plane, frame_planes);

    const int32_t ps = a->geom.plane_stride, rs = a->geom.row_stride, halo = a->geom.halo;
    const size_t npx = (size_t)MODEL->frame_h * MODEL->frame_w;
    long checked = 0, capped = 0, below = 0;
    for (int is_f32 = 0; is_f32 <= 1; is_f32++) {
        pwfsrec_npy_array fr, fl, stx;
        assert_int_equal(load(is_f32 ? "frames_f32.npy" : "frames_u16.npy", &fr), 0);
        assert_int_equal(load(is_f32 ? "flux_f32.npy" : "flux_u16.npy", &fl), 0);
        assert_int_equal(load(is_f32 ? "status_cnn_f32.npy" : "status_cnn_u16.npy", &stx), 0);
        assert_int_equal(fl.shape[0], fr.shape[0]);
        for (int vi = 0; vi < N_VARIANTS; vi++) {
            if (!supported(VARIANTS[vi])) continue;
            pwfsrec_status st;
            pwfsrec_ctx *ctx = new_ctx(1, VARIANTS[vi], &st);
            assert_non_null(ctx);
            for (int64_t i = 0; i < fr.shape[0]; i++) {
                if (((const int32_t *)stx.data)[i] != 0) continue;
                const float want = ((const float *)fl.data)[i];
                /* pwfsrec_debug_run reads uint16 frames: float frames go through the op directly */
                const float *x;
                if (!is_f32) {
                    x = pwfsrec_debug_run(ctx, MODEL, PWFSREC_PATH_CNN, (const uint16_t *)fr.data + i * npx, 1, &st);
                    assert_int_equal(st, PWFSREC_OK);
                } else {
                    const float *f = (const float *)fr.data + i * npx;
                    const double total = pwfsrec_lane_sum_f64(f, NULL, (int32_t)npx);
                    const float scale = a->scale / (float)total;
                    float *ws = ctx->ws;
                    assert_int_equal(pwfsrec_preprocess_f32_ref(pre, f, scale, ws + pre->out, 0, 1), PWFSREC_OK);
                    assert_int_equal(pwfsrec_flux_plane_f32(pre, scale, ws + pre->out, 0, 1), PWFSREC_OK);
                    x = ws + pre->out;
                }
                const float *plane = x + (size_t)frame_planes * ps;
                long bad = 0;
                for (int32_t q = 0; q < ps; q++) {
                    const int32_t y = q / rs - halo, xx = q % rs - halo;
                    const int real = q < (a->geom.h + 2 * halo) * rs && y >= 0 && y < a->geom.h && xx >= 0 &&
                                     xx < a->geom.w;
                    const float w = real ? want : 0.0f;
                    bad += memcmp(&plane[q], &w, sizeof w) != 0;
                }
                if (bad) {
                    print_error("  flux plane %s %s frame %lld: %ld floats differ from the golden %a (halo: 0)\n",
                                is_f32 ? "f32" : "u16", variant_name(VARIANTS[vi]), (long long)i, bad, (double)want);
                    fail();
                }
                checked++;
                capped += want == a->flux_max;
                below += want < a->flux_max && want != 1.0f;
            }
            free_ctx(ctx);
        }
        free(fr.data); free(fl.data); free(stx.data);
    }
    assert_true(capped > 0 && below > 0);      /* the golden frames reach the cap, and values below it */

    /* the split: two parts together write every real pixel, and no halo or slack float */
    float *buf = NULL;
    const size_t n = (size_t)(frame_planes + 1) * ps;
    assert_int_equal(posix_memalign((void **)&buf, 64, n * sizeof *buf), 0);
    const uint32_t sentinel_bits = 0x7fc0beefu;
    for (size_t i = 0; i < n; i++) memcpy(&buf[i], &sentinel_bits, sizeof *buf);
    const float scale = a->scale / 123456.0f;
    assert_int_equal(pwfsrec_flux_plane_f32(pre, scale, buf, 0, 2), PWFSREC_OK);
    assert_int_equal(pwfsrec_flux_plane_f32(pre, scale, buf, 1, 2), PWFSREC_OK);
    const float root = sqrtf(scale * a->flux_k), v = root < a->flux_max ? root : a->flux_max;
    long wrong = 0;
    for (size_t i = 0; i < n; i++) {
        const int32_t q = (int32_t)(i % (size_t)ps), y = q / rs - halo, xx = q % rs - halo;
        const int real = i >= (size_t)frame_planes * ps && q < (a->geom.h + 2 * halo) * rs && y >= 0 &&
                         y < a->geom.h && xx >= 0 && xx < a->geom.w;
        uint32_t bits;
        memcpy(&bits, &buf[i], sizeof bits);
        wrong += real ? memcmp(&buf[i], &v, sizeof v) != 0 : bits != sentinel_bits;
    }
    assert_int_equal(wrong, 0);
    free(buf);
    print_message("  flux plane: %ld frames x variants bit-exact with the golden value (%ld at the cap %a, %ld "
                  "below it and not 1), halo zero; 2 parts cover the plane's pixels and nothing else\n", checked,
                  capped, (double)a->flux_max, below);
}

static void test_bad_arguments(void **s)
{
    (void)s;
    pwfsrec_npy_array fr;
    assert_int_equal(load("frames_u16.npy", &fr), 0);
    const int n_modes = pwfsrec_n_modes(MODEL, PWFSREC_PATH_CNN);
    float *out = malloc((size_t)n_modes * sizeof(float));
    for (int k = 0; k < n_modes; k++) out[k] = SENTINEL;
    pwfsrec_status st;
    pwfsrec_ctx *ctx = new_ctx(2, PWFSREC_KERNELS_AUTO, &st);
    assert_non_null(ctx);
    assert_int_equal(pwfsrec_reconstruct(NULL, MODEL, PWFSREC_PATH_CNN, fr.data, out), PWFSREC_E_NULL);
    assert_int_equal(pwfsrec_reconstruct(ctx, MODEL, PWFSREC_PATH_CNN, NULL, out), PWFSREC_E_NULL);
    assert_int_equal(pwfsrec_reconstruct(ctx, MODEL, PWFSREC_PATH_CNN, fr.data, NULL), PWFSREC_E_NULL);
    assert_int_equal(pwfsrec_reconstruct(ctx, MODEL, (pwfsrec_path)7, fr.data, out), PWFSREC_E_ARG);
    /* a context built for another model: same contents, another descriptor */
    pwfsrec_model other = PWFS_MODEL;
    assert_int_equal(pwfsrec_reconstruct(ctx, &other, PWFSREC_PATH_CNN, fr.data, out), PWFSREC_E_MODEL);
#if defined(__x86_64__)
    const unsigned csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8000u);      /* flush-to-zero on this thread */
    if (_mm_getcsr() & 0x8000u)      /* valgrind does not model MXCSR: there the bit never sets */
        assert_int_equal(pwfsrec_reconstruct(ctx, MODEL, PWFSREC_PATH_CNN, fr.data, out), PWFSREC_E_FPENV);
    _mm_setcsr(csr);
#endif
    for (int k = 0; k < n_modes; k++) assert_true(out[k] == SENTINEL);
    free_ctx(ctx);
    /* init checks */
    void *mem = NULL;
    assert_int_equal(posix_memalign(&mem, 64, pwfsrec_ctx_bytes(MODEL)), 0);
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    assert_int_equal(pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL) - 1, MODEL, &o), PWFSREC_E_CTX_SIZE);
    o.threads = 3;
    assert_int_equal(pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o), PWFSREC_E_ARG);
    o.threads = 1;
    o.kernels = PWFSREC_KERNELS_AVX512_BF16 + 1;     /* no such variant */
    assert_int_equal(pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o), PWFSREC_E_ARG);
    /* a forced variant this CPU lacks is PWFSREC_E_CPU; AUTO takes the widest it has */
    for (int vi = 0; vi < N_VARIANTS; vi++) {
        o.kernels = VARIANTS[vi];
        const pwfsrec_status st = pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o);
        assert_int_equal(st, supported(VARIANTS[vi]) ? PWFSREC_OK : PWFSREC_E_CPU);
        if (st == PWFSREC_OK) pwfsrec_shutdown(mem);
    }
    o.kernels = PWFSREC_KERNELS_AUTO;
    assert_int_equal(pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o), PWFSREC_OK);
    {
        const unsigned info = ((pwfsrec_ctx *)mem)->info;
        const unsigned want = pwfsrec_cpu_has_avx512_bf16() ? PWFSREC_INFO_AVX512 | PWFSREC_INFO_AVX512_BF16
                            : pwfsrec_cpu_has_avx512() ? PWFSREC_INFO_AVX512
                            : pwfsrec_cpu_has_avx2() ? PWFSREC_INFO_AVX2 : 0u;
        assert_int_equal(info & (PWFSREC_INFO_AVX512 | PWFSREC_INFO_AVX512_BF16 | PWFSREC_INFO_AVX2), want);
    }
    pwfsrec_shutdown(mem);
    other.abi = 999;
    assert_int_equal(pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), &other, &o), PWFSREC_E_MODEL);
    memset(mem, 0, sizeof(pwfsrec_ctx));
    assert_int_equal(pwfsrec_reconstruct(mem, MODEL, PWFSREC_PATH_CNN, fr.data, out), PWFSREC_E_NOT_INIT);
    assert_string_equal(pwfsrec_status_string(PWFSREC_E_SATURATED), "frame has a saturated pixel");
    assert_string_equal(pwfsrec_status_string((pwfsrec_status)99), "unknown status");
    free(mem); free(out); free(fr.data);
}

/* PREFIX for --installed: the folder above the one holding this binary (PREFIX/bin/pwfs-golden);
 * -1 when /proc/self/exe cannot say. */
static int own_prefix(char *prefix, size_t n)
{
    char exe[PATH_MAX];
    const ssize_t k = readlink("/proc/self/exe", exe, sizeof exe - 1);
    if (k <= 0) return -1;
    exe[k] = '\0';
    for (int up = 0; up < 2; up++) {
        char *slash = strrchr(exe, '/');
        if (!slash) return -1;
        *slash = '\0';
    }
    snprintf(prefix, n, "%s", exe);
    return 0;
}

/* out = a/b; -1 with one line when it does not fit. */
static int join_path(char *out, size_t n, const char *a, const char *b)
{
    const int k = snprintf(out, n, "%s/%s", a, b);
    if (k < 0 || (size_t)k >= n) { fprintf(stderr, "pwfs-golden: path too long: %s/%s\n", a, b); return -1; }
    return 0;
}

/* A path for messages: resolved when it exists (the library's is relative to the vectors). */
static const char *shown(const char *path, char *buf)
{
    return realpath(path, buf) ? buf : path;
}

/* The installed archive whose digest matched, for the verdict ("" when none was checked). */
static char g_library[PATH_MAX] = "";

/* manifest.txt of installed vectors, written by `make install` (runtime_c/runtime.mk):
 *     pwfsrec-golden-manifest 1
 *     model NAME
 *     build_hash HEX                 (the model build the vectors belong to)
 *     library SHA256 PATH            (the installed libpwfsrec.a, PATH relative to the vectors' folder)
 *     file SHA256 NAME               (one line per vector file)
 * The build hash is compared first, so vectors of another build are refused in one line; then
 * every digest, one line per missing or damaged file. 0 when all match, else 2. */
#define MAX_MANIFEST_FILES 64
static int check_manifest(const char *dir)
{
    char mpath[PATH_MAX], line[4352], err[PATH_MAX + 64], buf[PATH_MAX];
    if (join_path(mpath, sizeof mpath, dir, "manifest.txt") != 0) return 2;
    FILE *f = fopen(mpath, "r");
    if (!f) { fprintf(stderr, "pwfs-golden: %s: cannot read (%s)\n", mpath, strerror(errno)); return 2; }
    static char digest[MAX_MANIFEST_FILES + 1][65], name[MAX_MANIFEST_FILES + 1][4096];
    int version = 0, n = 0, lib = -1;
    char hash[128] = "";
    while (fgets(line, sizeof line, f)) {
        char key[32], a[128], b[4096];
        const int k = sscanf(line, "%31s %127s %4095s", key, a, b);
        if (k <= 0 || key[0] == '#') continue;
        if (n > MAX_MANIFEST_FILES) {
            fprintf(stderr, "pwfs-golden: %s: more than %d files listed\n", mpath, MAX_MANIFEST_FILES);
            fclose(f);
            return 2;
        }
        if (!strcmp(key, "pwfsrec-golden-manifest") && k == 2) version = atoi(a);
        else if (!strcmp(key, "model") && k >= 2) continue;
        else if (!strcmp(key, "build_hash") && k == 2) snprintf(hash, sizeof hash, "%s", a);
        else if ((!strcmp(key, "file") || !strcmp(key, "library")) && k == 3 && strlen(a) == 64) {
            if (key[0] == 'l') lib = n;
            memcpy(digest[n], a, 65);        /* 64 hex digits and the terminator, length checked above */
            snprintf(name[n], sizeof name[n], "%s", b);
            n++;
        } else {
            const int len = (int)strcspn(line, "\r\n");
            fprintf(stderr, "pwfs-golden: %s: not a golden manifest (line '%.*s%s')\n", mpath, len < 100 ? len : 100,
                    line, len < 100 ? "" : "...");
            fclose(f);
            return 2;
        }
    }
    fclose(f);
    if (version != 1 || !hash[0] || lib < 0 || n < 2) {
        fprintf(stderr, "pwfs-golden: %s: not a version-1 manifest with build_hash, library and file lines\n", mpath);
        return 2;
    }
    if (strcmp(hash, MODEL->hash_hex) != 0) {
        fprintf(stderr, "pwfs-golden: %s lists vectors for build %s, but this binary links model '%s' build %s\n",
                mpath, hash, MODEL->name, MODEL->hash_hex);
        return 2;
    }
    int bad = 0;
    for (int i = 0; i < n; i++) {
        char path[PATH_MAX], got[65];
        if (join_path(path, sizeof path, dir, name[i]) != 0) return 2;
        const int r = pwfsrec_sha256_file(path, got, err, sizeof err);
        if (r == -1 && errno == ENOENT)
            fprintf(stderr, "pwfs-golden: %s: missing (%s lists it)\n", path, mpath);
        else if (r != 0)
            fprintf(stderr, "pwfs-golden: %s\n", err);
        else if (strcmp(got, digest[i]) != 0 && i == lib)
            fprintf(stderr, "pwfs-golden: %s is not the archive this pwfs-golden was linked from at install "
                    "(SHA-256 %.16s, manifest %.16s): run `make install` again\n", shown(path, buf), got, digest[i]);
        else if (strcmp(got, digest[i]) != 0)
            fprintf(stderr, "pwfs-golden: %s: corrupted vector file (SHA-256 %.16s, manifest %.16s): run `make "
                    "install` again\n", path, got, digest[i]);
        else {
            if (i == lib) {
                const char *lp = shown(path, buf);
                memcpy(g_library, lp, strlen(lp) + 1);
            }
            continue;
        }
        bad++;
    }
    return bad ? 2 : 0;
}

int main(int argc, char **argv)
{
    static const char usage[] = "usage: pwfs-golden --dir GOLDEN_DIR | --installed";
    int installed = 0, dir_given = 0;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--dir") && i + 1 < argc) { g_dir = argv[++i]; dir_given = 1; }
        else if (!strcmp(argv[i], "--installed")) installed = 1;
        else if (!strcmp(argv[i], "--dir")) { fprintf(stderr, "pwfs-golden: missing value after --dir (%s)\n", usage); return 2; }
        else { fprintf(stderr, "pwfs-golden: unknown option %s (%s)\n", argv[i], usage); return 2; }
    }
    if (installed == dir_given) {
        fprintf(stderr, "pwfs-golden: give one of --dir and --installed (%s)\n", usage);
        return 2;
    }
    char path[PATH_MAX];
    static char dir[PATH_MAX];
    if (installed) {
        char prefix[PATH_MAX], share[PATH_MAX];
        if (own_prefix(prefix, sizeof prefix) != 0) {
            fprintf(stderr, "pwfs-golden: cannot find its own path (/proc/self/exe): give --dir "
                    "PREFIX/share/pwfsrec/golden/%s\n", MODEL->hash_hex);
            return 2;
        }
        if (join_path(share, sizeof share, prefix, "share/pwfsrec/golden") != 0 ||
            join_path(dir, sizeof dir, share, MODEL->hash_hex) != 0)
            return 2;
        if (access(dir, F_OK) != 0) {
            fprintf(stderr, "pwfs-golden: no golden vectors for model '%s' build %.16s in %s (`make install` "
                    "installs them with this binary)\n", MODEL->name, MODEL->hash_hex, share);
            return 2;
        }
        g_dir = dir;
    }
    if (join_path(path, sizeof path, g_dir, "manifest.txt") != 0) return 2;
    if (installed || access(path, F_OK) == 0) {
        const int r = check_manifest(g_dir);
        if (r != 0) return r;
    }
    /* the golden vectors must belong to the linked model */
    if (join_path(path, sizeof path, g_dir, "build_hash.txt") != 0) return 2;
    FILE *f = fopen(path, "r");
    char hash[128] = "";
    if (!f || !fgets(hash, sizeof hash, f)) { fprintf(stderr, "pwfs-golden: %s: cannot read\n", path); return 2; }
    fclose(f);
    hash[strcspn(hash, "\r\n")] = '\0';
    if (strcmp(hash, MODEL->hash_hex) != 0) {
        fprintf(stderr, "pwfs-golden: %s holds vectors for build %s, but this binary links model '%s' build %s\n",
                g_dir, hash, MODEL->name, MODEL->hash_hex);
        return 2;
    }
    printf("pwfs-golden: model '%s' build %.16s, golden vectors %s, avx2 %s, avx512 %s\n", MODEL->name,
           MODEL->hash_hex, g_dir, pwfsrec_cpu_has_avx2() ? "yes" : "no", pwfsrec_cpu_has_avx512() ? "yes" : "no");
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_cnn_u16), cmocka_unit_test(test_cnn_f32), cmocka_unit_test(test_slopes_u16),
        cmocka_unit_test(test_slopes_f32), cmocka_unit_test(test_frame_u16), cmocka_unit_test(test_frame_f32),
        cmocka_unit_test(test_slopes_gc_u16), cmocka_unit_test(test_slopes_gc_f32), cmocka_unit_test(test_hybrid_u16),
        cmocka_unit_test(test_hybrid_f32), cmocka_unit_test(test_gain_op),
        cmocka_unit_test(test_mixed_paths),
        cmocka_unit_test(test_layers_all_variants), cmocka_unit_test(test_debug_run_ops_in_steps),
        cmocka_unit_test(test_conv_support),
        cmocka_unit_test(test_tile_checks), cmocka_unit_test(test_flux_plane), cmocka_unit_test(test_bad_arguments),
    };
    const int failed = cmocka_run_group_tests(tests, NULL, NULL);
    char kernels[64] = "", paths[128] = "";
    for (int vi = 0; vi < N_VARIANTS; vi++)
        if (supported(VARIANTS[vi]))
            snprintf(kernels + strlen(kernels), sizeof kernels - strlen(kernels), " %s", variant_name(VARIANTS[vi]));
    for (int p = 0; p < PWFSREC_N_PATHS; p++)
        if (pwfsrec_n_modes(MODEL, (pwfsrec_path)p) > 0)
            snprintf(paths + strlen(paths), sizeof paths - strlen(paths), " %s", PATH_NAMES[p]);
    if (failed == 0)
        printf("pwfs-golden: PASS: model '%s' build %.16s%s%s%s: paths%s bit-exact with the golden vectors, kernels%s, "
               "1 and 2 threads\n", MODEL->name, MODEL->hash_hex, g_library[0] ? ", linked from " : "", g_library,
               g_library[0] ? " (its SHA-256 as installed)" : "", paths, kernels);
    else
        printf("pwfs-golden: FAIL: %d of %d checks failed (above), model '%s' build %.16s\n", failed,
               (int)(sizeof tests / sizeof tests[0]), MODEL->name, MODEL->hash_hex);
    return failed ? 1 : 0;
}
