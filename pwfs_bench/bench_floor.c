/* bench_floor.c: read-bandwidth and FMA-peak measurements (see bench_floor.h): threads, pinning and
 * timing; the loops themselves are in bench_floor_avx512.c / bench_floor_avx2.c. */
#define _GNU_SOURCE 1
#include "bench_floor.h"

#include <immintrin.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "bench_floor_isa.h"
#include "bench_util.h"
#include "pwfsrec_kernels.h"

/* ---- read bandwidth ------------------------------------------------------------------------ */
typedef struct {
    const unsigned char *buf;
    size_t half;                         /* bytes of each part (multiple of 512) */
    unsigned char pad0[64];
    volatile uint64_t go;                /* pass number released by thread 0 */
    unsigned char pad1[64];
    volatile uint64_t done;              /* pass number thread 1 finished */
    unsigned char pad2[64];
    volatile int quit;
    int mode;
    volatile uint64_t sink;
} bw_shared;

/* The widest loop set the CPU runs: AVX-512 where present (the runtime's widest kernels), else AVX2. */
typedef enum { ISA_NONE, ISA_AVX2, ISA_AVX512 } floor_isa;

static floor_isa pick_isa(void)
{
    if (pwfsrec_cpu_has_avx512()) return ISA_AVX512;
    if (pwfsrec_cpu_has_avx2()) return ISA_AVX2;
    return ISA_NONE;
}

const char *bench_floor_isa(void)
{
    const floor_isa i = pick_isa();
    return i == ISA_AVX512 ? "avx512" : i == ISA_AVX2 ? "avx2" : NULL;
}

static uint64_t read_mode(int mode, const unsigned char *p, size_t n)
{
    return pick_isa() == ISA_AVX512 ? bench_read_avx512(mode, p, n) : bench_read_avx2(mode, p, n);
}

static void *bw_helper(void *arg)
{
    bw_shared *s = (bw_shared *)arg;
    bench_pin_self(1);
    uint64_t seen = 0;
    for (;;) {
        uint64_t g;
        while ((g = __atomic_load_n(&s->go, __ATOMIC_ACQUIRE)) == seen && !s->quit) _mm_pause();
        if (s->quit) break;
        seen = g;
        s->sink ^= read_mode(s->mode, s->buf + s->half, s->half);
        __atomic_store_n(&s->done, g, __ATOMIC_RELEASE);
    }
    return NULL;
}

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int bench_floor_bw(size_t bytes, int threads, int mode, double seconds, bench_bw_result *r)
{
    memset(r, 0, sizeof *r);
    if ((threads != 1 && threads != 2) || pick_isa() == ISA_NONE) return -1;
    const size_t total = (bytes + 1023) / 1024 * 1024;
    unsigned char *buf = NULL;
    if (posix_memalign((void **)&buf, 64, total) != 0) return -1;
    for (size_t i = 0; i < total; i++) buf[i] = (unsigned char)(i * 131u + 7u);   /* prefault, not zero pages */
    const long max_passes = 1000000;
    double *t = malloc((size_t)max_passes * sizeof *t);
    bw_shared *s = NULL;
    if (t == NULL || posix_memalign((void **)&s, 64, sizeof *s) != 0) { free(buf); free(t); return -1; }
    memset(s, 0, sizeof *s);
    s->buf = buf;
    s->half = threads == 2 ? total / 2 : total;
    s->mode = mode;
    bench_pin_self(0);
    pthread_t th;
    if (threads == 2 && pthread_create(&th, NULL, bw_helper, s) != 0) { free(buf); free(t); free(s); return -1; }
    uint64_t pass = 0, sink = 0;
    long n = 0;
    const uint64_t start = bench_now_ns();
    for (long w = -5; n < max_passes; w++) {
        const uint64_t t0 = bench_now_ns();
        pass++;
        if (threads == 2) __atomic_store_n(&s->go, pass, __ATOMIC_RELEASE);
        sink ^= read_mode(mode, buf, s->half);
        if (threads == 2)
            while (__atomic_load_n(&s->done, __ATOMIC_ACQUIRE) != pass) _mm_pause();
        const uint64_t t1 = bench_now_ns();
        if (w >= 0) t[n++] = (double)(t1 - t0);
        if (n >= 10 && (double)(t1 - start) > seconds * 1e9) break;
    }
    if (threads == 2) {
        s->quit = 1;
        pthread_join(th, NULL);
    }
    s->sink ^= sink;
    qsort(t, (size_t)n, sizeof *t, cmp_double);
    r->bytes = total;
    r->threads = threads;
    r->mode = mode;
    r->passes = n;
    r->min_ns = t[0];
    r->median_ns = t[n / 2];
    r->p99_ns = t[(size_t)((double)n * 0.99) < (size_t)n ? (size_t)((double)n * 0.99) : (size_t)n - 1];
    r->max_ns = t[n - 1];
    free(buf); free(t); free(s);
    return 0;
}

/* ---- FMA peak ---------------------------------------------------------------------------------- */
#define FMA_ITERS 100000L

static volatile float g_fma_sink;

/* One timed block; returns its FLOPs. dpbf16: the VDPBF16PS loop instead of the FMA one. */
static double fma_block(floor_isa isa, int dpbf16, long iters)
{
    float sink = 0.0f;
    const double flops = dpbf16 ? bench_dpbf16_avx512bf16(iters, &sink)
                       : isa == ISA_AVX512 ? bench_fma_avx512(iters, &sink) : bench_fma_avx2(iters, &sink);
    g_fma_sink = sink;
    return flops;
}

typedef struct {
    int cpu;
    int dpbf16;
    double seconds;
    long reps;
    double best, median;     /* GFLOP/s */
} fma_job;

static void *fma_thread(void *arg)
{
    fma_job *j = (fma_job *)arg;
    bench_pin_self(j->cpu);
    const long max_reps = 100000;
    double *g = malloc((size_t)max_reps * sizeof *g);
    if (g == NULL) return NULL;
    const floor_isa isa = pick_isa();
    fma_block(isa, j->dpbf16, FMA_ITERS);   /* warm-up (licence / frequency transition) */
    long n = 0;
    const uint64_t start = bench_now_ns();
    while (n < max_reps) {
        const uint64_t t0 = bench_now_ns();
        const double flops = fma_block(isa, j->dpbf16, FMA_ITERS);
        const uint64_t t1 = bench_now_ns();
        g[n++] = flops / (double)(t1 - t0);                              /* flop/ns = GFLOP/s */
        if (n >= 10 && (double)(t1 - start) > j->seconds * 1e9) break;
    }
    qsort(g, (size_t)n, sizeof *g, cmp_double);
    j->reps = n;
    j->best = g[n - 1];
    j->median = g[n / 2];
    free(g);
    return NULL;
}



static int peak_loop(int cpu, int dpbf16, double seconds, bench_fma_result *r)
{
    memset(r, 0, sizeof *r);
    r->cpu = cpu;
    if (pick_isa() == ISA_NONE || (dpbf16 && !pwfsrec_cpu_has_avx512_bf16())) return -1;
    fma_job j[2];
    memset(j, 0, sizeof j);
    const int nt = cpu < 0 ? 2 : 1;
    pthread_t th[2];
    for (int k = 0; k < nt; k++) {
        j[k].cpu = cpu < 0 ? k : cpu;
        j[k].dpbf16 = dpbf16;
        j[k].seconds = seconds;
        if (pthread_create(&th[k], NULL, fma_thread, &j[k]) != 0) return -1;
    }
    for (int k = 0; k < nt; k++) pthread_join(th[k], NULL);
    for (int k = 0; k < nt; k++) {
        r->reps += j[k].reps;
        r->best_gflops += j[k].best;
        r->median_gflops += j[k].median;
    }
    return 0;
}

int bench_floor_fma(int cpu, double seconds, bench_fma_result *r) { return peak_loop(cpu, 0, seconds, r); }

int bench_floor_dpbf16(int cpu, double seconds, bench_fma_result *r) { return peak_loop(cpu, 1, seconds, r); }
