/* pwfs-latency --frames FRAMES.npy [--calls N] [--warmup W] [--path P] [--threads 1|2]
 *              [--kernels ref|avx2|avx512|avx512bf16|all] [--idle yield|spin]
 *
 * Latency of the model linked into this binary, raw uint16 frame in to modes out, one
 * pwfsrec_reconstruct call timed at a time: for every path the model has (or --path), 1 and 2
 * threads (or --threads), every SIMD kernel variant this CPU runs, ref only where it runs none
 * (ref is the portable reference, a second per call on a paper-size CNN: --kernels ref or all asks
 * for it), W untimed calls (default 100) then N timed ones (default 10,000), each on the next frame
 * of FRAMES.npy (uint16 [F, H, W]) that the path accepts, so successive calls do not see the same
 * input. One line per combination: min, p50, p99, p99.9 and max in microseconds.
 *
 * A quick look on the machine at hand (the golden frames of `make install` will do); the numbers
 * of record are `make bench`'s (pinned, memory locked, histograms, peers). Frames a path refuses
 * (saturated, no flux) are left out because such a call returns before the work. Exit status 0;
 * bad arguments or frames: one line, 2; a timed call that fails: one line, 1. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "pwfsrec_npy.h"
#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

extern const pwfsrec_model PWFS_MODEL;
#define MODEL (&PWFS_MODEL)

static const char *const PATH_NAMES[PWFSREC_N_PATHS] = {"cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"};
#define N_VARIANTS 4
static const int VARIANTS[N_VARIANTS] = {PWFSREC_KERNELS_REF, PWFSREC_KERNELS_AVX2, PWFSREC_KERNELS_AVX512,
                                         PWFSREC_KERNELS_AVX512_BF16};
static const char *const VARIANT_NAMES[N_VARIANTS] = {"ref", "avx2", "avx512", "avx512bf16"};
static const char USAGE[] = "usage: pwfs-latency --frames F.npy [--calls N] [--warmup W] "
                            "[--path cnn|slopes|frame|slopes_gc|hybrid|hybrid_gated] [--threads 1|2] [--kernels ref|avx2|avx512|avx512bf16|all] "
                            "[--idle yield|spin]";

static int supported(int kernels)
{
    return kernels == PWFSREC_KERNELS_AVX512_BF16 ? pwfsrec_cpu_has_avx512_bf16()
         : kernels == PWFSREC_KERNELS_AVX512 ? pwfsrec_cpu_has_avx512()
         : kernels == PWFSREC_KERNELS_AVX2 ? pwfsrec_cpu_has_avx2() : 1;
}

/* One line, as every refusal of this tool is. */
static int bad_arg(const char *msg, const char *arg)
{
    fprintf(stderr, "pwfs-latency: %s%s (%s)\n", msg, arg ? arg : "", USAGE);
    return 2;
}

/* A whole decimal number in [lo, hi], else -1. */
static long parse_count(const char *s, long lo, long hi)
{
    char *end;
    const long v = strtol(s, &end, 10);
    return (end != s && *end == '\0' && v >= lo && v <= hi) ? v : -1;
}

static int index_of(const char *const *names, int n, const char *s)
{
    for (int i = 0; i < n; i++)
        if (!strcmp(names[i], s)) return i;
    return -1;
}

static pwfsrec_ctx *new_ctx(int threads, int kernels, pwfsrec_idle idle, pwfsrec_status *st)
{
    void *mem = NULL;
    if (posix_memalign(&mem, 64, pwfsrec_ctx_bytes(MODEL)) != 0) { *st = PWFSREC_E_NULL; return NULL; }
    pwfsrec_options o;
    pwfsrec_options_default(&o);
    o.threads = threads;
    o.kernels = kernels;
    o.idle = idle;
    *st = pwfsrec_init(mem, pwfsrec_ctx_bytes(MODEL), MODEL, &o);
    if (*st != PWFSREC_OK) { free(mem); return NULL; }
    return mem;
}

static void free_ctx(pwfsrec_ctx *c)
{
    if (c) { pwfsrec_shutdown(c); free(c); }
}

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double now_us(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e6 + (double)t.tv_nsec * 1e-3;
}

int main(int argc, char **argv)
{
    const char *frames_path = NULL;
    long calls = 10000, warmup = 100;
    int only_path = -1, only_threads = 0, only_kernels = -1, all_kernels = 0;
    pwfsrec_idle idle = PWFSREC_IDLE_YIELD;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) { printf("%s\n", USAGE); return 0; }
        if (strcmp(a, "--frames") && strcmp(a, "--calls") && strcmp(a, "--warmup") && strcmp(a, "--path") &&
            strcmp(a, "--threads") && strcmp(a, "--kernels") && strcmp(a, "--idle"))
            return bad_arg("unknown option ", a);
        if (i + 1 >= argc) return bad_arg("missing value after ", a);
        const char *v = argv[++i];
        if (!strcmp(a, "--frames")) frames_path = v;
        else if (!strcmp(a, "--calls")) {
            if ((calls = parse_count(v, 1, 100000000L)) < 0) return bad_arg("--calls must be 1 to 100000000, not ", v);
        } else if (!strcmp(a, "--warmup")) {
            if ((warmup = parse_count(v, 0, 100000000L)) < 0) return bad_arg("--warmup must be 0 to 100000000, not ", v);
        } else if (!strcmp(a, "--path")) {
            if ((only_path = index_of(PATH_NAMES, PWFSREC_N_PATHS, v)) < 0) return bad_arg("no such path: ", v);
        } else if (!strcmp(a, "--threads")) {
            if ((only_threads = (int)parse_count(v, 1, 2)) < 0) return bad_arg("--threads must be 1 or 2, not ", v);
        } else if (!strcmp(a, "--kernels")) {
            all_kernels = !strcmp(v, "all");
            only_kernels = index_of(VARIANT_NAMES, N_VARIANTS, v);
            if (only_kernels < 0 && !all_kernels) return bad_arg("no such kernel variant: ", v);
        } else if (!strcmp(v, "yield") || !strcmp(v, "spin")) {
            idle = v[0] == 's' ? PWFSREC_IDLE_SPIN : PWFSREC_IDLE_YIELD;
        } else return bad_arg("--idle must be yield or spin, not ", v);
    }
    if (!frames_path) return bad_arg("--frames is required", NULL);
    if (only_path >= 0 && pwfsrec_n_modes(MODEL, (pwfsrec_path)only_path) == 0) {
        fprintf(stderr, "pwfs-latency: --path %s: model '%s' has no such path\n", PATH_NAMES[only_path], MODEL->name);
        return 2;
    }
    if (only_kernels >= 0 && !supported(VARIANTS[only_kernels])) {
        fprintf(stderr, "pwfs-latency: --kernels %s: not supported by this CPU\n", VARIANT_NAMES[only_kernels]);
        return 2;
    }
    char err[512];
    pwfsrec_npy_array fr;
    if (pwfsrec_npy_read(frames_path, &fr, err, sizeof err) != 0) { fprintf(stderr, "pwfs-latency: %s\n", err); return 2; }
    if (strcmp(fr.dtype, "<u2") || fr.ndim != 3 || fr.shape[0] < 1 || fr.shape[1] != MODEL->frame_h ||
        fr.shape[2] != MODEL->frame_w) {
        fprintf(stderr, "pwfs-latency: %s: expected uint16 [F >= 1, %d, %d], got %s with %d dims\n", frames_path,
                (int)MODEL->frame_h, (int)MODEL->frame_w, fr.dtype, fr.ndim);
        free(fr.data);
        return 2;
    }
    const int64_t n_frames = fr.shape[0];
    const size_t npx = (size_t)MODEL->frame_h * MODEL->frame_w;
    const uint16_t *frames = fr.data;
    printf("pwfs-latency: model '%s' build %.16s, %lld frames from %s, %ld calls after %ld warm-up, idle %s\n",
           MODEL->name, MODEL->hash_hex, (long long)n_frames, frames_path, calls, warmup,
           idle == PWFSREC_IDLE_SPIN ? "spin" : "yield");
    double *t = malloc((size_t)calls * sizeof *t);
    int64_t *good = malloc((size_t)n_frames * sizeof *good);
    int max_modes = 1;
    for (int p = 0; p < PWFSREC_N_PATHS; p++)
        if (pwfsrec_n_modes(MODEL, (pwfsrec_path)p) > max_modes) max_modes = pwfsrec_n_modes(MODEL, (pwfsrec_path)p);
    float *out = malloc((size_t)max_modes * sizeof *out);
    if (!t || !good || !out) { fprintf(stderr, "pwfs-latency: out of memory\n"); return 2; }
    int rc = 0;
    for (int p = 0; p < PWFSREC_N_PATHS && rc == 0; p++) {
        const pwfsrec_path path = (pwfsrec_path)p;
        if (pwfsrec_n_modes(MODEL, path) == 0 || (only_path >= 0 && p != only_path)) continue;
        pwfsrec_status st;
        pwfsrec_ctx *ctx = new_ctx(1, PWFSREC_KERNELS_AUTO, idle, &st);
        if (!ctx) { fprintf(stderr, "pwfs-latency: init: %s\n", pwfsrec_status_string(st)); rc = 2; break; }
        int64_t n_good = 0;
        for (int64_t i = 0; i < n_frames; i++)
            if (pwfsrec_reconstruct(ctx, MODEL, path, frames + (size_t)i * npx, out) == PWFSREC_OK) good[n_good++] = i;
        free_ctx(ctx);
        if (n_good == 0) {
            fprintf(stderr, "pwfs-latency: %s: path %s accepts none of its %lld frames\n", frames_path, PATH_NAMES[p],
                    (long long)n_frames);
            rc = 2;
            break;
        }
        for (int vi = 0; vi < N_VARIANTS && rc == 0; vi++) {
            if (!supported(VARIANTS[vi]) || (only_kernels >= 0 && vi != only_kernels)) continue;
            if (only_kernels < 0 && !all_kernels && VARIANTS[vi] == PWFSREC_KERNELS_REF &&
                (pwfsrec_cpu_has_avx2() || pwfsrec_cpu_has_avx512()))
                continue;
            for (int threads = 1; threads <= 2 && rc == 0; threads++) {
                if (only_threads && threads != only_threads) continue;
                if (!(ctx = new_ctx(threads, VARIANTS[vi], idle, &st))) {
                    fprintf(stderr, "pwfs-latency: init (%s, %d threads): %s\n", VARIANT_NAMES[vi], threads,
                            pwfsrec_status_string(st));
                    rc = 2;
                    break;
                }
                for (long i = -warmup; i < calls; i++) {
                    const uint16_t *f = frames + (size_t)good[(i + warmup) % n_good] * npx;
                    const double t0 = now_us();
                    st = pwfsrec_reconstruct(ctx, MODEL, path, f, out);
                    const double t1 = now_us();
                    if (st != PWFSREC_OK) {
                        fprintf(stderr, "pwfs-latency: %s %s threads=%d: %s\n", PATH_NAMES[p], VARIANT_NAMES[vi], threads,
                                pwfsrec_status_string(st));
                        rc = 1;
                        break;
                    }
                    if (i >= 0) t[i] = t1 - t0;
                }
                free_ctx(ctx);
                if (rc) break;
                qsort(t, (size_t)calls, sizeof *t, cmp_double);
                printf("  latency %-9s threads=%d kernels=%-6s: min %.1f us  p50 %.1f us  p99 %.1f us  p99.9 %.1f us  "
                       "max %.1f us (%ld calls)\n", PATH_NAMES[p], threads, VARIANT_NAMES[vi], t[0], t[calls / 2],
                       t[(long)((double)calls * 0.99)], t[(long)((double)calls * 0.999)], t[calls - 1], calls);
            }
        }
    }
    free(t); free(good); free(out); free(fr.data);
    return rc;
}
