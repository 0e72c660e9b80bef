/* pwfs-bench: latency of the generated kernels through the library API, and the hardware floors.
 *
 *   pwfs-bench list
 *   pwfs-bench run --model ID --path cnn|slopes|frame|slopes_gc|hybrid|hybrid_gated --threads 1|2 --frames RING.npy --calls N
 *                  [--warmup W] [--max-seconds S --min-calls M] [--lock 0|1] [--fifo PRIO]
 *                  [--raw-out F.u64] [--preempt-out F.u8] [--check-out F.npy --check-frames K] [--json-out F.json]
 *   pwfs-bench layers --model ID --path cnn|slopes|frame|slopes_gc|hybrid|hybrid_gated --frames RING.npy [--calls N] [--json-out F.json]
 *   pwfs-bench floor-bw --bytes B --threads 1|2 [--seconds S] [--json-out F.json]
 *   pwfs-bench floor-fma [--seconds S] [--json-out F.json]
 *   pwfs-bench floor-dpbf16 [--seconds S] [--json-out F.json]   (AVX512_BF16 only)
 *
 * `run` times pwfsrec_reconstruct (raw uint16 frame in, modes out) call by call with CLOCK_MONOTONIC,
 * cycling through a ring of distinct frames (RING.npy, uint16 [n, H, W]) so that no two consecutive
 * calls see the same frame. Caller pinned to CPU 0, the runtime's worker to CPU 1; the frames, the
 * context and the latency array are allocated, touched and (with --lock 1) mlockall'ed before the
 * warm-up; /proc/stat steal ticks and the process's page faults and context switches are read
 * before and after the measured calls (never inside). Each latency (ns) goes to --raw-out as a
 * little-endian uint64; a JSON summary to --json-out (or stdout). The models linked in are listed by
 * the X-macro BENCH_MODELS (pwfs_bench/bench.mk), e.g. -DBENCH_MODELS='X(bp_fp32) X(bp_fp16)'. */
#define _GNU_SOURCE 1
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bench_floor.h"
#include "bench_util.h"
#include "pwfsrec_npy.h"
#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

#ifndef BENCH_MODELS
#error "define BENCH_MODELS, e.g. -DBENCH_MODELS='X(pwfsnet)'"
#endif
#define X(p) extern const pwfsrec_model p##_model;
BENCH_MODELS
#undef X
typedef struct { const char *id; const pwfsrec_model *model; } bench_model;
#define X(p) {#p, &p##_model},
static const bench_model MODELS[] = {BENCH_MODELS};
#undef X
#define N_MODELS (sizeof MODELS / sizeof MODELS[0])

static const char *PATH_NAMES[PWFSREC_N_PATHS] = {"cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"};

static void die(const char *msg)
{
    fprintf(stderr, "pwfs-bench: %s\n", msg);
    exit(2);
}

static const char *opt_str(int argc, char **argv, const char *name, const char *def)
{
    for (int i = 2; i + 1 < argc; i++)
        if (!strcmp(argv[i], name)) return argv[i + 1];
    return def;
}
static double opt_num(int argc, char **argv, const char *name, double def)
{
    const char *s = opt_str(argc, argv, name, NULL);
    if (!s) return def;
    char *end = NULL;
    const double v = strtod(s, &end);
    if (end == s || *end) { fprintf(stderr, "pwfs-bench: %s: not a number: %s\n", name, s); exit(2); }
    return v;
}

static FILE *open_out(int argc, char **argv)
{
    const char *p = opt_str(argc, argv, "--json-out", NULL);
    if (!p) return stdout;
    FILE *f = fopen(p, "w");
    if (!f) die("cannot write --json-out");
    return f;
}

/* ---- list: the linked models, with the weight bytes and FLOPs of each path ------------------- */
/* flops: what the contract computes, each conv on its support pixels (docs/arithmetic.md section 4);
 * flops_dense: every conv on every pixel, as a model without the support would run; flops_conv: the
 * fp32 convs' share of flops (in_format F32), flops_conv_bf16: the bf16 convs' (in_format BF16X2,
 * section 4b), kept apart because their floor is a different instruction's peak (VDPBF16PS). */
typedef struct { double flops, flops_dense, flops_conv, flops_conv_bf16, bytes, bytes_stored; int wtype; int n_ops; } prog_cost;

static double support_pixels(const pwfsrec_op *op)
{
    double n = 0.0;
    for (int32_t t = 0; t < op->u.conv.n_tiles; t++)
        for (unsigned m = op->u.conv.tile_mask[t]; m; m &= m - 1u) n += 1.0;
    return n;
}

/* One op's FLOPs (convs at their support pixels; flops_dense as if every pixel were computed) and
 * weight bytes (as used, and as stored with the padding rows of the 16-row blocks); bf16: 1 for a
 * conv with in_format BF16X2. */
typedef struct { double flops, flops_dense, bytes, bytes_stored; int bf16; } op_cost;

static op_cost cost_of_op(const pwfsrec_op *op)
{
    op_cost c;
    memset(&c, 0, sizeof c);
    switch (op->type) {
    case PWFSREC_OP_PRE_CNN:
    case PWFSREC_OP_PRE_FRAME:
        c.flops = 2.0 * op->u.pre.geom.h * op->u.pre.geom.w;    /* one fma per pixel */
        break;
    case PWFSREC_OP_PRE_SLOPES:
        c.flops = 4.0 * op->u.pre.n_valid;                      /* one fma per slope */
        break;
    case PWFSREC_OP_CONV2D: {
        const pwfsrec_conv_args *a = &op->u.conv;
        /* A bf16 conv runs cin' = cin rounded up to even channels (an odd cin's last pair has a +0
         * padding channel whose steps are taken, section 4b) and reads its weights as bf16 pairs. */
        c.bf16 = a->in_format == PWFSREC_T_BF16X2;
        const int32_t cin_eff = c.bf16 ? (a->cin + 1) / 2 * 2 : a->cin;
        const double w = (double)a->cout * cin_eff * a->kernel * a->kernel;
        c.flops = 2.0 * w * support_pixels(op);
        c.flops_dense = 2.0 * w * a->geom.h * a->geom.w;
        c.bytes = c.bytes_stored = w * (c.bf16 ? 2.0 : 4.0) + (a->bias ? a->cout * 4.0 : 0.0);
        break;
    }
    case PWFSREC_OP_LINEAR: {
        const pwfsrec_linear_args *a = &op->u.linear;
        const double el = a->wtype == PWFSREC_W_F32 ? 4.0 : 2.0;
        c.flops = 2.0 * (double)a->n_out * a->n_in;
        c.bytes = (double)a->n_out * a->n_in * el + (a->bias ? 4.0 * a->n_out : 0.0);
        c.bytes_stored = (double)a->n_blocks * 16.0 * a->n_in * el + (a->bias ? 4.0 * a->n_out : 0.0);
        break;
    }
    case PWFSREC_OP_GAIN:
        /* the rss2 fma chain and one multiply per value; reads the edges and one gain table */
        c.flops = 3.0 * op->u.gain.n_values;
        c.bytes = c.bytes_stored = 4.0 * ((double)op->u.gain.n_values + (op->u.gain.n_bins - 1));
        break;
    case PWFSREC_OP_ADD:
        c.flops = (double)op->u.add.n_values;
        break;
    case PWFSREC_OP_GATE:
        /* the rss2 fma chain, then at most a subtract and an fma per value */
        c.flops = 4.0 * op->u.gate.n_values;
        break;
    default:
        break;
    }
    if (op->type != PWFSREC_OP_CONV2D) c.flops_dense = c.flops;
    return c;
}

static prog_cost cost_of(const pwfsrec_program *g)
{
    prog_cost c;
    memset(&c, 0, sizeof c);
    c.wtype = -1;
    c.n_ops = g->n_ops;
    for (int32_t k = 0; k < g->n_ops; k++) {
        const op_cost o = cost_of_op(&g->ops[k]);
        c.flops += o.flops;
        c.flops_dense += o.flops_dense;
        if (g->ops[k].type == PWFSREC_OP_CONV2D) {
            if (o.bf16) c.flops_conv_bf16 += o.flops;
            else c.flops_conv += o.flops;
        }
        c.bytes += o.bytes;
        c.bytes_stored += o.bytes_stored;
        if (g->ops[k].type == PWFSREC_OP_LINEAR) c.wtype = g->ops[k].u.linear.wtype;
    }
    return c;
}

static int cmd_list(int argc, char **argv)
{
    FILE *f = open_out(argc, argv);
    static const char *WT[3] = {"fp32", "fp16", "bf16"};
    /* the cost of one timestamp pair around a call: back-to-back clock reads */
    static uint64_t d[100000];
    for (int i = 0; i < 100000; i++) {
        const uint64_t t0 = bench_now_ns();
        d[i] = bench_now_ns() - t0;
    }
    bench_sort_u64(d, 100000);
    fprintf(f, "{\"avx512\": %s, \"timer_overhead_ns\": {\"p50\": %llu, \"p99\": %llu, \"max\": %llu}, \"models\": [",
            pwfsrec_cpu_has_avx512() ? "true" : "false", (unsigned long long)bench_pct(d, 100000, 0.5),
            (unsigned long long)bench_pct(d, 100000, 0.99), (unsigned long long)d[99999]);
    for (size_t i = 0; i < N_MODELS; i++) {
        const pwfsrec_model *m = MODELS[i].model;
        fprintf(f, "%s\n  {\"id\": \"%s\", \"name\": \"%s\", \"build_hash\": \"%s\", \"frame_h\": %d, \"frame_w\": %d, "
                   "\"workspace_bytes\": %zu, \"paths\": {", i ? "," : "", MODELS[i].id, m->name, m->hash_hex,
                (int)m->frame_h, (int)m->frame_w, m->workspace_bytes);
        const pwfsrec_program *progs[PWFSREC_N_PATHS] = {&m->cnn, &m->slopes, &m->frame, &m->slopes_gc, &m->hybrid,
                                                           &m->hybrid_gated};
        int first = 1;
        for (int p = 0; p < PWFSREC_N_PATHS; p++) {
            if (progs[p]->n_ops == 0) continue;
            const prog_cost c = cost_of(progs[p]);
            const pwfsrec_op *op0 = &progs[p]->ops[0];
            fprintf(f, "%s\"%s\": {\"n_modes\": %d, \"n_ops\": %d, \"flops\": %.0f, \"flops_dense\": %.0f, "
                       "\"flops_conv\": %.0f, \"flops_conv_bf16\": %.0f, \"bytes\": %.0f, \"bytes_stored\": %.0f, "
                       "\"storage\": \"%s\", \"input\": \"%s\"}",
                    first ? "" : ", ", PATH_NAMES[p], (int)progs[p]->n_out, c.n_ops, c.flops, c.flops_dense,
                    c.flops_conv, c.flops_conv_bf16, c.bytes, c.bytes_stored, c.wtype >= 0 ? WT[c.wtype] : "none",
                    op0->type == PWFSREC_OP_PRE_CNN ? (op0->u.pre.layout == PWFSREC_LAYOUT_QUADRANTS ? "quadrants" : "full")
                    : op0->type == PWFSREC_OP_PRE_SLOPES ? "slopes" : "frame");
            first = 0;
        }
        fprintf(f, "}}");
    }
    fprintf(f, "\n]}\n");
    if (f != stdout) fclose(f);
    return 0;
}

/* --model ID --path P --frames RING.npy: the linked model, the path index, the ring (uint16
 * [n, frame_h, frame_w]); dies with one line on anything else. */
static const pwfsrec_model *model_path_ring(int argc, char **argv, int *path, pwfsrec_npy_array *ring)
{
    const char *id = opt_str(argc, argv, "--model", NULL);
    const char *path_s = opt_str(argc, argv, "--path", "cnn");
    const char *frames_p = opt_str(argc, argv, "--frames", NULL);
    if (!id || !frames_p) die("needs --model and --frames");
    const pwfsrec_model *m = NULL;
    for (size_t i = 0; i < N_MODELS; i++)
        if (!strcmp(MODELS[i].id, id)) m = MODELS[i].model;
    if (!m) die("--model: not linked into this binary (pwfs-bench list)");
    *path = -1;
    for (int p = 0; p < PWFSREC_N_PATHS; p++)
        if (!strcmp(path_s, PATH_NAMES[p])) *path = p;
    if (*path < 0) die("--path: cnn, slopes, frame, slopes_gc or hybrid");
    if (pwfsrec_n_modes(m, (pwfsrec_path)*path) <= 0) die("this model was generated without that path");
    char err[512];
    if (pwfsrec_npy_read(frames_p, ring, err, sizeof err) != 0) die(err);
    if (strcmp(ring->dtype, "<u2") || ring->ndim != 3 || ring->shape[1] != m->frame_h || ring->shape[2] != m->frame_w)
        die("--frames: want uint16 [n, frame_h, frame_w] for this model");
    return m;
}

/* ---- run: one kernel, one thread count ----------------------------------------------------------- */
static int cmd_run(int argc, char **argv)
{
    const int threads = (int)opt_num(argc, argv, "--threads", 2);
    long calls = (long)opt_num(argc, argv, "--calls", 100000);
    const long warmup = (long)opt_num(argc, argv, "--warmup", 1000);
    const double max_s = opt_num(argc, argv, "--max-seconds", 0);
    const long min_calls = (long)opt_num(argc, argv, "--min-calls", 1000);
    const int lock = (int)opt_num(argc, argv, "--lock", 1);
    const int fifo = (int)opt_num(argc, argv, "--fifo", 0);
    const char *raw_out = opt_str(argc, argv, "--raw-out", NULL);
    const char *preempt_out = opt_str(argc, argv, "--preempt-out", NULL);
    const char *check_out = opt_str(argc, argv, "--check-out", NULL);
    const long check_frames = (long)opt_num(argc, argv, "--check-frames", 4);
    if (calls < 1 || warmup < 1) die("--calls and --warmup must be >= 1");
    int path;
    pwfsrec_npy_array ring;
    const pwfsrec_model *m = model_path_ring(argc, argv, &path, &ring);
    const char *id = opt_str(argc, argv, "--model", NULL);
    const int n_modes = pwfsrec_n_modes(m, (pwfsrec_path)path);
    char err[512];
    const size_t npx = (size_t)m->frame_h * m->frame_w;
    const long n_ring = (long)ring.shape[0];
    /* every buffer of the hot loop: allocated, written (so resident), then locked with the rest */
    uint16_t *frames = NULL;
    const size_t frame_stride = (npx + 31) / 32 * 32;        /* 64-byte aligned frames */
    if (posix_memalign((void **)&frames, 64, (size_t)n_ring * frame_stride * sizeof(uint16_t)) != 0) die("out of memory");
    for (long i = 0; i < n_ring; i++) memcpy(frames + (size_t)i * frame_stride, (const uint16_t *)ring.data + (size_t)i * npx, npx * 2);
    free(ring.data);
    float *out = NULL;
    if (posix_memalign((void **)&out, 64, (size_t)(n_modes + 16) * sizeof(float)) != 0) die("out of memory");
    memset(out, 0, (size_t)(n_modes + 16) * sizeof(float));
    uint64_t *lat = malloc((size_t)(calls > warmup ? calls : warmup) * sizeof *lat);
    if (!lat) die("out of memory");
    memset(lat, 0, (size_t)(calls > warmup ? calls : warmup) * sizeof *lat);
    const size_t ctx_bytes = pwfsrec_ctx_bytes(m);
    pwfsrec_ctx *ctx = NULL;
    if (posix_memalign((void **)&ctx, 64, ctx_bytes) != 0) die("out of memory");

    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = threads;
    o.caller_cpu = 0;
    o.worker_cpu = 1;
    o.idle = PWFSREC_IDLE_SPIN;
    o.lock_memory = lock;
    o.sched_fifo = fifo;
    pwfsrec_status st = pwfsrec_init(ctx, ctx_bytes, m, &o);
    if (st != PWFSREC_OK) { fprintf(stderr, "pwfs-bench: init: %s\n", pwfsrec_status_string(st)); return 1; }
    const int caller_fifo = fifo > 0 ? bench_fifo_self(fifo) == 0 : 0;

    /* warm-up: caches, branch predictors, the worker's first wake-ups; also the per-call estimate */
    long r = 0;
    for (long i = 0; i < warmup; i++) {
        const uint64_t t0 = bench_now_ns();
        st = pwfsrec_reconstruct(ctx, m, (pwfsrec_path)path, frames + (size_t)r * frame_stride, out);
        const uint64_t t1 = bench_now_ns();
        if (st != PWFSREC_OK) { fprintf(stderr, "pwfs-bench: warm-up frame %ld: %s\n", r, pwfsrec_status_string(st)); return 1; }
        lat[i] = t1 - t0;
        if (++r == n_ring) r = 0;
    }
    bench_sort_u64(lat, (size_t)warmup);
    const double est_ns = (double)bench_pct(lat, (size_t)warmup, 0.5);
    const long requested = calls;
    if (max_s > 0 && est_ns > 0) {
        const double fit = max_s * 1e9 / est_ns;
        if (fit < (double)calls) calls = fit < (double)min_calls ? min_calls : (long)fit;
        if (calls > requested) calls = requested;
    }

    bench_stat s0, s1;
    bench_rusage u0, u1;
    bench_read_stat(&s0);
    bench_get_rusage(&u0);
    unsigned char *preempted = malloc((size_t)calls);
    if (!preempted) die("out of memory");
    const uint64_t w0 = bench_now_ns();
    long failed = 0, cs0 = bench_nivcsw();
    pwfsrec_status first_bad = PWFSREC_OK;
    for (long i = 0; i < calls; i++) {
        const uint64_t t0 = bench_now_ns();
        st = pwfsrec_reconstruct(ctx, m, (pwfsrec_path)path, frames + (size_t)r * frame_stride, out);
        const uint64_t t1 = bench_now_ns();
        lat[i] = t1 - t0;
        preempted[i] = (unsigned char)bench_preempted_since(&cs0);   /* outside the timed window */
        if (st != PWFSREC_OK && failed++ == 0) first_bad = st;
        if (++r == n_ring) r = 0;
    }
    const uint64_t w1 = bench_now_ns();
    bench_get_rusage(&u1);
    bench_read_stat(&s1);
    if (raw_out && bench_write_u64(raw_out, lat, (size_t)calls) != 0) die("cannot write --raw-out");
    if (preempt_out && bench_write_u8(preempt_out, preempted, (size_t)calls) != 0) die("cannot write --preempt-out");
    free(preempted);

    /* outputs of the first ring frames, for the bit-exactness check against the golden model */
    if (check_out) {
        const long k = check_frames < n_ring ? check_frames : n_ring;
        float *modes = malloc((size_t)k * n_modes * sizeof(float));
        if (!modes) die("out of memory");
        for (long i = 0; i < k; i++) {
            st = pwfsrec_reconstruct(ctx, m, (pwfsrec_path)path, frames + (size_t)i * frame_stride, out);
            if (st != PWFSREC_OK) die("check frame failed");
            memcpy(modes + (size_t)i * n_modes, out, (size_t)n_modes * sizeof(float));
        }
        const int64_t shape[2] = {k, n_modes};
        if (pwfsrec_npy_write(check_out, "<f4", 2, shape, modes, sizeof(float), err, sizeof err) != 0) die(err);
        free(modes);
    }
    const unsigned info = ctx->info;
    /* the variant init chose (ctx->kernels, pwfsrec_kernels) */
    const char *variant = ctx->kernels == PWFSREC_KERNELS_REF ? "ref" : ctx->kernels == PWFSREC_KERNELS_AVX512 ? "avx512"
                        : ctx->kernels == PWFSREC_KERNELS_AVX2 ? "avx2"
                        : ctx->kernels == PWFSREC_KERNELS_AVX512_BF16 ? "avx512bf16" : "other";
    pwfsrec_shutdown(ctx);

    bench_sort_u64(lat, (size_t)calls);
    FILE *f = open_out(argc, argv);
    fprintf(f, "{\"model\": \"%s\", \"model_name\": \"%s\", \"build_hash\": \"%s\", \"path\": \"%s\", \"threads\": %d, "
               "\"n_modes\": %d, \"calls\": %ld, \"calls_requested\": %ld, \"warmup\": %ld, \"ring_frames\": %ld, "
               "\"warmup_median_ns\": %.0f, \"failed_calls\": %ld, \"first_error\": \"%s\", \"wall_s\": %.3f, "
               "\"kernels\": \"%s\", \"caller_pinned_cpu\": 0, \"worker_pinned\": %s, \"memory_locked\": %s, "
               "\"worker_sched_fifo\": %s, \"caller_sched_fifo\": %s, \"fifo_requested\": %d, \"idle\": \"spin\", "
               "\"p50_ns\": %llu, \"p999_ns\": %llu, \"max_ns\": %llu, \"steal\": ",
            id, m->name, m->hash_hex, PATH_NAMES[path], threads, n_modes, calls, requested, warmup, n_ring, est_ns, failed,
            failed ? pwfsrec_status_string(first_bad) : "", (double)(w1 - w0) * 1e-9,
            variant, (info & PWFSREC_INFO_WORKER_PINNED) ? "true" : "false",
            (info & PWFSREC_INFO_MEMORY_LOCKED) ? "true" : "false", (info & PWFSREC_INFO_SCHED_FIFO) ? "true" : "false",
            caller_fifo ? "true" : "false", fifo, (unsigned long long)bench_pct(lat, (size_t)calls, 0.5),
            (unsigned long long)bench_pct(lat, (size_t)calls, 0.999), (unsigned long long)lat[calls - 1]);
    bench_print_steal(f, &s0, &s1);
    fprintf(f, ", \"rusage\": ");
    bench_print_rusage(f, &u0, &u1);
    fprintf(f, "}\n");
    if (f != stdout) fclose(f);
    fprintf(stderr, "pwfs-bench: %-8s %-6s threads=%d: %ld calls, p50 %.1f us, p99.9 %.1f us, max %.1f us\n", id,
            PATH_NAMES[path], threads, calls, 1e-3 * (double)bench_pct(lat, (size_t)calls, 0.5),
            1e-3 * (double)bench_pct(lat, (size_t)calls, 0.999), 1e-3 * (double)lat[calls - 1]);
    free(lat); free(out); free(frames); free(ctx);
    return failed ? 1 : 0;
}

/* ---- layers: where the time goes (one thread) ---------------------------------------------------
 * One call's ops run in sequence on one thread, one pwfsrec_debug_run_ops call each, timed one by
 * one (the first includes the frame validation), so each op meets the caches the ops before it
 * left, as in a real call. (Differences of prefix medians misattributed: the paper CNN's fc came out
 * at 965 us against 620 us timed in sequence.) Each op's figure is its median over the rounds. */
static int cmd_layers(int argc, char **argv)
{
    const long rounds = (long)opt_num(argc, argv, "--calls", 300);
    if (rounds < 1) die("layers: --calls must be >= 1");
    int path;
    pwfsrec_npy_array ring;
    const pwfsrec_model *m = model_path_ring(argc, argv, &path, &ring);
    const char *id = opt_str(argc, argv, "--model", NULL);
    const pwfsrec_program *progs[PWFSREC_N_PATHS] = {&m->cnn, &m->slopes, &m->frame, &m->slopes_gc, &m->hybrid,
                                                           &m->hybrid_gated};
    const pwfsrec_program *g = progs[path];
    const size_t npx = (size_t)m->frame_h * m->frame_w;
    const long n_ring = (long)ring.shape[0];
    const int n = g->n_ops;
    uint64_t *lat = malloc((size_t)n * rounds * sizeof *lat);
    const size_t ctx_bytes = pwfsrec_ctx_bytes(m);
    pwfsrec_ctx *ctx = NULL;
    if (!lat || posix_memalign((void **)&ctx, 64, ctx_bytes) != 0) die("out of memory");
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = 1;
    o.caller_cpu = 0;
    pwfsrec_status st = pwfsrec_init(ctx, ctx_bytes, m, &o);
    if (st != PWFSREC_OK) { fprintf(stderr, "pwfs-bench: init: %s\n", pwfsrec_status_string(st)); return 1; }
    bench_pin_self(0);
    uint64_t *tot = malloc((size_t)rounds * sizeof *tot);
    if (!tot) die("out of memory");
    long r = 0;
    for (long i = -20; i < rounds; i++) {                 /* 20 warm-up rounds */
        const uint16_t *fr = (const uint16_t *)ring.data + (size_t)r * npx;
        uint64_t t0 = bench_now_ns(), sum = 0;
        for (int k = 0; k < n; k++) {
            const float *res = pwfsrec_debug_run_ops(ctx, m, (pwfsrec_path)path, fr, k, k + 1, &st);
            const uint64_t t1 = bench_now_ns();
            if (!res) { fprintf(stderr, "pwfs-bench: layers: %s\n", pwfsrec_status_string(st)); return 1; }
            if (i >= 0) lat[(size_t)k * rounds + i] = t1 - t0;
            sum += t1 - t0;
            t0 = t1;
        }
        if (i >= 0) tot[i] = sum;
        if (++r == n_ring) r = 0;
    }
    pwfsrec_shutdown(ctx);
    FILE *f = open_out(argc, argv);
    bench_sort_u64(tot, (size_t)rounds);
    fprintf(f, "{\"model\": \"%s\", \"path\": \"%s\", \"threads\": 1, \"rounds\": %ld, "
               "\"method\": \"in sequence\", \"total_p50_ns\": %.0f, \"ops\": [",
            id, PATH_NAMES[path], rounds, (double)bench_pct(tot, (size_t)rounds, 0.5));
    for (int k = 0; k < n; k++) {
        uint64_t *l = lat + (size_t)k * rounds;
        bench_sort_u64(l, (size_t)rounds);
        const double d = (double)bench_pct(l, (size_t)rounds, 0.5);
        const op_cost c = cost_of_op(&g->ops[k]);
        fprintf(f, "%s\n  {\"name\": \"%s\", \"p50_ns\": %.0f, \"flops\": %.0f, "
                   "\"flops_dense\": %.0f, \"bf16_conv\": %s, \"bytes\": %.0f, \"gflops\": %.2f, \"gbps\": %.2f}",
                k ? "," : "", g->ops[k].name, d, c.flops, c.flops_dense, c.bf16 ? "true" : "false", c.bytes_stored,
                d > 0 ? c.flops / d : 0.0, d > 0 ? c.bytes_stored / d : 0.0);
    }
    fprintf(f, "\n]}\n");
    if (f != stdout) fclose(f);
    free(lat); free(tot); free(ctx); free(ring.data);
    return 0;
}

/* ---- floors -------------------------------------------------------------------------------------- */
static void print_bw(FILE *f, const bench_bw_result *r)
{
    fprintf(f, "{\"passes\": %ld, \"min_ns\": %.0f, \"median_ns\": %.0f, \"p99_ns\": %.0f, \"max_ns\": %.0f, "
               "\"median_gbps\": %.3f, \"best_gbps\": %.3f}",
            r->passes, r->min_ns, r->median_ns, r->p99_ns, r->max_ns, (double)r->bytes / r->median_ns,
            (double)r->bytes / r->min_ns);
}

/* Both access patterns, half the time each; the reported floor is the pattern with the better best
 * pass (its median beside it). */
static int cmd_floor_bw(int argc, char **argv)
{
    const double bytes = opt_num(argc, argv, "--bytes", 0);
    const int threads = (int)opt_num(argc, argv, "--threads", 2);
    const double seconds = opt_num(argc, argv, "--seconds", 1.0);
    if (bytes < 1024) die("--bytes: at least 1024");
    bench_bw_result r[2];
    for (int mode = 0; mode < 2; mode++)
        if (bench_floor_bw((size_t)bytes, threads, mode, seconds / 2, &r[mode]) != 0) die("bandwidth loop failed");
    const bench_bw_result *b = r[1].min_ns < r[0].min_ns ? &r[1] : &r[0];
    FILE *f = open_out(argc, argv);
    fprintf(f, "{\"isa\": \"%s\", \"bytes_requested\": %.0f, \"bytes\": %zu, \"threads\": %d, \"pattern\": \"%s\", \"passes\": %ld, "
               "\"min_ns\": %.0f, \"median_ns\": %.0f, \"p99_ns\": %.0f, \"max_ns\": %.0f, \"median_gbps\": %.3f, "
               "\"best_gbps\": %.3f, \"sequential\": ",
            bench_floor_isa(), bytes, b->bytes, b->threads, b->mode ? "8 streams" : "sequential", b->passes, b->min_ns, b->median_ns,
            b->p99_ns, b->max_ns, (double)b->bytes / b->median_ns, (double)b->bytes / b->min_ns);
    print_bw(f, &r[0]);
    fprintf(f, ", \"streams8\": ");
    print_bw(f, &r[1]);
    fprintf(f, "}\n");
    if (f != stdout) fclose(f);
    return 0;
}

/* floor-fma and floor-dpbf16: the peak loop on CPU 0, on CPU 1, then on both at once */
static int cmd_floor_peak(int argc, char **argv, int dpbf16)
{
    const double seconds = opt_num(argc, argv, "--seconds", 0.5);
    int (*loop)(int, double, bench_fma_result *) = dpbf16 ? bench_floor_dpbf16 : bench_floor_fma;
    bench_fma_result c0, c1, both;
    if (loop(0, seconds, &c0) != 0 || loop(1, seconds, &c1) != 0 || loop(-1, seconds, &both) != 0)
        die(dpbf16 ? "VDPBF16PS loop failed (a CPU without AVX512_BF16)"
                   : "FMA loop failed (a CPU with neither AVX-512 nor AVX2)");
    FILE *f = open_out(argc, argv);
    fprintf(f, "{\"isa\": \"%s\", \"cpu0\": {\"best_gflops\": %.2f, \"median_gflops\": %.2f, \"reps\": %ld}, "
               "\"cpu1\": {\"best_gflops\": %.2f, \"median_gflops\": %.2f, \"reps\": %ld}, "
               "\"both_concurrent\": {\"best_gflops\": %.2f, \"median_gflops\": %.2f, \"reps\": %ld}}\n",
            dpbf16 ? "avx512bf16" : bench_floor_isa(), c0.best_gflops, c0.median_gflops, c0.reps, c1.best_gflops, c1.median_gflops, c1.reps, both.best_gflops,
            both.median_gflops, both.reps);
    if (f != stdout) fclose(f);
    return 0;
}

int main(int argc, char **argv)
{
    if (argc >= 2 && !strcmp(argv[1], "list")) return cmd_list(argc, argv);
    if (argc >= 2 && !strcmp(argv[1], "run")) return cmd_run(argc, argv);
    if (argc >= 2 && !strcmp(argv[1], "layers")) return cmd_layers(argc, argv);
    if (argc >= 2 && !strcmp(argv[1], "floor-bw")) return cmd_floor_bw(argc, argv);
    if (argc >= 2 && !strcmp(argv[1], "floor-fma")) return cmd_floor_peak(argc, argv, 0);
    if (argc >= 2 && !strcmp(argv[1], "floor-dpbf16")) return cmd_floor_peak(argc, argv, 1);
    fprintf(stderr, "usage: pwfs-bench list | run --model ID --path P --threads T --frames RING.npy --calls N ... | "
                    "layers --model ID --path P --frames RING.npy | floor-bw --bytes B --threads T | floor-fma | floor-dpbf16\n");
    return 2;
}
