/* pwfs-bench-openblas: the OpenBLAS peer, cblas_sgemv on the same matrix as the slopes or full-frame MVM.
 *
 *   pwfs-bench-openblas --matrix R.npy --calls N [--warmup W] [--threads T] [--max-seconds S --min-calls M]
 *                       [--lock 0|1] [--fifo PRIO] [--raw-out F.u64] [--preempt-out F.u8] [--json-out F.json]
 *
 * R.npy: float32 [n_modes, n_in] row-major (the calibration's reconstructor); y = R x with
 * cblas_sgemv(RowMajor, NoTrans), x cycling through a ring of 64 distinct vectors prepared before the
 * timing (so the peer's time excludes computing slopes / dI, which the kernels' time includes). The
 * JSON names the kernel OpenBLAS ran (openblas_get_corename) and the OPENBLAS_* variables in force.
 * --fifo PRIO puts every thread of the process (ours and OpenBLAS's pool) in SCHED_FIFO, so that a
 * tail comparison with pwfs-bench --fifo is like for like. */
#define _GNU_SOURCE 1
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <dirent.h>
#include <sched.h>
#include <sys/mman.h>

#include <cblas.h>

#include "bench_util.h"
#include "pwfsrec_npy.h"

char *openblas_get_corename(void);
char *openblas_get_config(void);
int openblas_get_num_threads(void);
void openblas_set_num_threads(int);

static const char *opt_str(int argc, char **argv, const char *name, const char *def)
{
    for (int i = 1; i + 1 < argc; i++)
        if (!strcmp(argv[i], name)) return argv[i + 1];
    return def;
}
static double opt_num(int argc, char **argv, const char *name, double def)
{
    const char *s = opt_str(argc, argv, name, NULL);
    return s ? strtod(s, NULL) : def;
}
static void json_env(FILE *f, const char *name)
{
    const char *v = getenv(name);
    fprintf(f, "\"%s\": ", name);
    if (v) fprintf(f, "\"%s\"", v);
    else fprintf(f, "null");
}

/* SCHED_FIFO for every thread in /proc/self/task (OpenBLAS starts its pool before main, so the
 * threads would not inherit it from us); the number of threads switched, or -1 if any refused. */
static int fifo_all_threads(int prio)
{
    DIR *d = opendir("/proc/self/task");
    if (!d) return -1;
    struct sched_param sp;
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = prio;
    int n = 0, bad = 0;
    for (struct dirent *e; (e = readdir(d)) != NULL;) {
        if (e->d_name[0] == '.') continue;
        if (sched_setscheduler((pid_t)atoi(e->d_name), SCHED_FIFO, &sp) == 0) n++;
        else bad = 1;
    }
    closedir(d);
    return bad ? -1 : n;
}

int main(int argc, char **argv)
{
    const char *mat = opt_str(argc, argv, "--matrix", NULL);
    long calls = (long)opt_num(argc, argv, "--calls", 10000);
    const long warmup = (long)opt_num(argc, argv, "--warmup", 200);
    const int threads = (int)opt_num(argc, argv, "--threads", 2);
    const double max_s = opt_num(argc, argv, "--max-seconds", 0);
    const long min_calls = (long)opt_num(argc, argv, "--min-calls", 1000);
    const int lock = (int)opt_num(argc, argv, "--lock", 1);
    const int fifo = (int)opt_num(argc, argv, "--fifo", 0);
    const char *raw_out = opt_str(argc, argv, "--raw-out", NULL);
    const char *preempt_out = opt_str(argc, argv, "--preempt-out", NULL);
    const char *json_out = opt_str(argc, argv, "--json-out", NULL);
    if (!mat || calls < 1 || warmup < 1) {
        fprintf(stderr, "usage: pwfs-bench-openblas --matrix R.npy --calls N [--warmup W] [--threads T] ...\n");
        return 2;
    }
    char err[512];
    pwfsrec_npy_array a;
    if (pwfsrec_npy_read(mat, &a, err, sizeof err) != 0) { fprintf(stderr, "pwfs-bench-openblas: %s\n", err); return 2; }
    if (strcmp(a.dtype, "<f4") || a.ndim != 2) { fprintf(stderr, "pwfs-bench-openblas: want float32 [m, n]\n"); return 2; }
    const int m = (int)a.shape[0], n = (int)a.shape[1];
    float *A = NULL, *x = NULL, *y = NULL;
    const int n_ring = 64;
    if (posix_memalign((void **)&A, 64, (size_t)m * n * sizeof(float)) || posix_memalign((void **)&x, 64, (size_t)n_ring * n * sizeof(float)) ||
        posix_memalign((void **)&y, 64, (size_t)(m + 16) * sizeof(float))) {
        fprintf(stderr, "pwfs-bench-openblas: out of memory\n");
        return 2;
    }
    memcpy(A, a.data, (size_t)m * n * sizeof(float));
    free(a.data);
    uint32_t seed = 12345u;
    for (size_t i = 0; i < (size_t)n_ring * n; i++) {      /* small values in [-0.5, 0.5) */
        seed = seed * 1664525u + 1013904223u;
        x[i] = (float)((seed >> 8) & 0xFFFF) / 65536.0f - 0.5f;
    }
    memset(y, 0, (size_t)(m + 16) * sizeof(float));
    uint64_t *lat = calloc((size_t)(calls > warmup ? calls : warmup), sizeof *lat);
    if (!lat) return 2;
    openblas_set_num_threads(threads);
    /* one call first, so OpenBLAS's own threads exist (they keep their default affinity), then pin us */
    cblas_sgemv(CblasRowMajor, CblasNoTrans, m, n, 1.0f, A, n, x, 1, 0.0f, y, 1);
    bench_pin_self(0);
    const int locked = lock ? mlockall(MCL_CURRENT | MCL_FUTURE) == 0 : 0;
    const int fifo_threads = fifo > 0 ? fifo_all_threads(fifo) : 0;
    long r = 0;
    for (long i = 0; i < warmup; i++) {
        const uint64_t t0 = bench_now_ns();
        cblas_sgemv(CblasRowMajor, CblasNoTrans, m, n, 1.0f, A, n, x + (size_t)r * n, 1, 0.0f, y, 1);
        lat[i] = bench_now_ns() - t0;
        if (++r == n_ring) r = 0;
    }
    bench_sort_u64(lat, (size_t)warmup);
    const double est = (double)bench_pct(lat, (size_t)warmup, 0.5);
    const long requested = calls;
    if (max_s > 0 && est > 0 && max_s * 1e9 / est < (double)calls) {
        const double fit = max_s * 1e9 / est;
        calls = fit < (double)min_calls ? min_calls : (long)fit;
        if (calls > requested) calls = requested;
    }
    bench_stat s0, s1;
    bench_rusage u0, u1;
    bench_read_stat(&s0);
    bench_get_rusage(&u0);
    unsigned char *preempted = malloc((size_t)calls);
    if (!preempted) { fprintf(stderr, "out of memory\n"); return 2; }
    const uint64_t w0 = bench_now_ns();
    long cs0 = bench_nivcsw();
    for (long i = 0; i < calls; i++) {
        const uint64_t t0 = bench_now_ns();
        cblas_sgemv(CblasRowMajor, CblasNoTrans, m, n, 1.0f, A, n, x + (size_t)r * n, 1, 0.0f, y, 1);
        lat[i] = bench_now_ns() - t0;
        preempted[i] = (unsigned char)bench_preempted_since(&cs0);   /* outside the timed window */
        if (++r == n_ring) r = 0;
    }
    const uint64_t w1 = bench_now_ns();
    bench_get_rusage(&u1);
    bench_read_stat(&s1);
    if (raw_out && bench_write_u64(raw_out, lat, (size_t)calls) != 0) { fprintf(stderr, "cannot write %s\n", raw_out); return 2; }
    if (preempt_out && bench_write_u8(preempt_out, preempted, (size_t)calls) != 0) { fprintf(stderr, "cannot write %s\n", preempt_out); return 2; }
    free(preempted);
    bench_sort_u64(lat, (size_t)calls);
    FILE *f = json_out ? fopen(json_out, "w") : stdout;
    if (!f) return 2;
    fprintf(f, "{\"corename\": \"%s\", \"config\": \"%s\", \"threads\": %d, \"m\": %d, \"n\": %d, \"calls\": %ld, "
               "\"calls_requested\": %ld, \"warmup\": %ld, \"wall_s\": %.3f, \"memory_locked\": %s, "
               "\"fifo_requested\": %d, \"sched_fifo_threads\": %d, \"env\": {",
            openblas_get_corename(), openblas_get_config(), openblas_get_num_threads(), m, n, calls, requested, warmup,
            (double)(w1 - w0) * 1e-9, locked ? "true" : "false", fifo, fifo_threads);
    json_env(f, "OPENBLAS_CORETYPE");
    fprintf(f, ", ");
    json_env(f, "OPENBLAS_L2_SIZE");
    fprintf(f, ", ");
    json_env(f, "OPENBLAS_NUM_THREADS");
    fprintf(f, "}, \"p50_ns\": %llu, \"max_ns\": %llu, \"steal\": ", (unsigned long long)bench_pct(lat, (size_t)calls, 0.5),
            (unsigned long long)lat[calls - 1]);
    bench_print_steal(f, &s0, &s1);
    fprintf(f, ", \"rusage\": ");
    bench_print_rusage(f, &u0, &u1);
    fprintf(f, "}\n");
    if (f != stdout) fclose(f);
    fprintf(stderr, "pwfs-bench-openblas: %s, %dx%d, %d threads: %ld calls, p50 %.1f us, max %.1f us\n",
            openblas_get_corename(), m, n, threads, calls, 1e-3 * (double)bench_pct(lat, (size_t)calls, 0.5),
            1e-3 * (double)lat[calls - 1]);
    free(A); free(x); free(y); free(lat);
    return 0;
}
