/* bench_floor.c: read-bandwidth and FMA-peak loops (compiled with -mavx512f; see bench_floor.h). */
#define _GNU_SOURCE 1
#include "bench_floor.h"

#include <immintrin.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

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

static uint64_t read_range(const unsigned char *p, size_t n)
{
    __m512i a0 = _mm512_setzero_si512(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
    for (size_t i = 0; i < n; i += 512) {
        a0 = _mm512_xor_si512(a0, _mm512_load_si512((const void *)(p + i)));
        a1 = _mm512_xor_si512(a1, _mm512_load_si512((const void *)(p + i + 64)));
        a2 = _mm512_xor_si512(a2, _mm512_load_si512((const void *)(p + i + 128)));
        a3 = _mm512_xor_si512(a3, _mm512_load_si512((const void *)(p + i + 192)));
        a4 = _mm512_xor_si512(a4, _mm512_load_si512((const void *)(p + i + 256)));
        a5 = _mm512_xor_si512(a5, _mm512_load_si512((const void *)(p + i + 320)));
        a6 = _mm512_xor_si512(a6, _mm512_load_si512((const void *)(p + i + 384)));
        a7 = _mm512_xor_si512(a7, _mm512_load_si512((const void *)(p + i + 448)));
    }
    a0 = _mm512_xor_si512(_mm512_xor_si512(_mm512_xor_si512(a0, a1), _mm512_xor_si512(a2, a3)),
                          _mm512_xor_si512(_mm512_xor_si512(a4, a5), _mm512_xor_si512(a6, a7)));
    uint64_t lanes[8];
    _mm512_storeu_si512((void *)lanes, a0);
    return lanes[0] ^ lanes[3] ^ lanes[7];
}

/* The same bytes as 8 interleaved streams (8 sub-ranges, one line of each per step): more misses in
 * flight for buffers that do not fit the caches, where one sequential stream under-reads. */
static uint64_t read_range8(const unsigned char *p, size_t n)
{
    const size_t sub = n / 8;            /* n is a multiple of 512, so sub of 64 */
    __m512i a0 = _mm512_setzero_si512(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
    for (size_t i = 0; i < sub; i += 64) {
        a0 = _mm512_xor_si512(a0, _mm512_load_si512((const void *)(p + i)));
        a1 = _mm512_xor_si512(a1, _mm512_load_si512((const void *)(p + sub + i)));
        a2 = _mm512_xor_si512(a2, _mm512_load_si512((const void *)(p + 2 * sub + i)));
        a3 = _mm512_xor_si512(a3, _mm512_load_si512((const void *)(p + 3 * sub + i)));
        a4 = _mm512_xor_si512(a4, _mm512_load_si512((const void *)(p + 4 * sub + i)));
        a5 = _mm512_xor_si512(a5, _mm512_load_si512((const void *)(p + 5 * sub + i)));
        a6 = _mm512_xor_si512(a6, _mm512_load_si512((const void *)(p + 6 * sub + i)));
        a7 = _mm512_xor_si512(a7, _mm512_load_si512((const void *)(p + 7 * sub + i)));
    }
    a0 = _mm512_xor_si512(_mm512_xor_si512(_mm512_xor_si512(a0, a1), _mm512_xor_si512(a2, a3)),
                          _mm512_xor_si512(_mm512_xor_si512(a4, a5), _mm512_xor_si512(a6, a7)));
    uint64_t lanes[8];
    _mm512_storeu_si512((void *)lanes, a0);
    return lanes[0] ^ lanes[3] ^ lanes[7];
}

static uint64_t read_mode(int mode, const unsigned char *p, size_t n)
{
    return mode ? read_range8(p, n) : read_range(p, n);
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
    if (threads != 1 && threads != 2) return -1;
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
#define FMA_FLOPS_PER_ITER (16.0 * 16.0 * 2.0)

static volatile float g_fma_sink;

static void fma_block(long iters)
{
    const __m512 m = _mm512_set1_ps(0.99999994f), c = _mm512_set1_ps(1e-7f);
    __m512 a0 = _mm512_set1_ps(0.1f), a1 = _mm512_set1_ps(0.2f), a2 = _mm512_set1_ps(0.3f), a3 = _mm512_set1_ps(0.4f);
    __m512 a4 = _mm512_set1_ps(0.5f), a5 = _mm512_set1_ps(0.6f), a6 = _mm512_set1_ps(0.7f), a7 = _mm512_set1_ps(0.8f);
    __m512 a8 = _mm512_set1_ps(0.9f), a9 = _mm512_set1_ps(1.0f), a10 = _mm512_set1_ps(1.1f), a11 = _mm512_set1_ps(1.2f);
    __m512 a12 = _mm512_set1_ps(1.3f), a13 = _mm512_set1_ps(1.4f), a14 = _mm512_set1_ps(1.5f), a15 = _mm512_set1_ps(1.6f);
    for (long i = 0; i < iters; i++) {
        a0 = _mm512_fmadd_ps(a0, m, c); a1 = _mm512_fmadd_ps(a1, m, c);
        a2 = _mm512_fmadd_ps(a2, m, c); a3 = _mm512_fmadd_ps(a3, m, c);
        a4 = _mm512_fmadd_ps(a4, m, c); a5 = _mm512_fmadd_ps(a5, m, c);
        a6 = _mm512_fmadd_ps(a6, m, c); a7 = _mm512_fmadd_ps(a7, m, c);
        a8 = _mm512_fmadd_ps(a8, m, c); a9 = _mm512_fmadd_ps(a9, m, c);
        a10 = _mm512_fmadd_ps(a10, m, c); a11 = _mm512_fmadd_ps(a11, m, c);
        a12 = _mm512_fmadd_ps(a12, m, c); a13 = _mm512_fmadd_ps(a13, m, c);
        a14 = _mm512_fmadd_ps(a14, m, c); a15 = _mm512_fmadd_ps(a15, m, c);
    }
    __m512 s = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(a0, a1), _mm512_add_ps(a2, a3)),
                             _mm512_add_ps(_mm512_add_ps(a4, a5), _mm512_add_ps(a6, a7)));
    s = _mm512_add_ps(s, _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(a8, a9), _mm512_add_ps(a10, a11)),
                                       _mm512_add_ps(_mm512_add_ps(a12, a13), _mm512_add_ps(a14, a15))));
    g_fma_sink = _mm512_reduce_add_ps(s);
}

typedef struct {
    int cpu;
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
    fma_block(FMA_ITERS);                 /* warm-up (licence / frequency transition) */
    long n = 0;
    const uint64_t start = bench_now_ns();
    while (n < max_reps) {
        const uint64_t t0 = bench_now_ns();
        fma_block(FMA_ITERS);
        const uint64_t t1 = bench_now_ns();
        g[n++] = FMA_ITERS * FMA_FLOPS_PER_ITER / (double)(t1 - t0);     /* flop/ns = GFLOP/s */
        if (n >= 10 && (double)(t1 - start) > j->seconds * 1e9) break;
    }
    qsort(g, (size_t)n, sizeof *g, cmp_double);
    j->reps = n;
    j->best = g[n - 1];
    j->median = g[n / 2];
    free(g);
    return NULL;
}



int bench_floor_fma(int cpu, double seconds, bench_fma_result *r)
{
    memset(r, 0, sizeof *r);
    r->cpu = cpu;
    if (!pwfsrec_cpu_has_avx512()) return -1;
    fma_job j[2];
    memset(j, 0, sizeof j);
    const int nt = cpu < 0 ? 2 : 1;
    pthread_t th[2];
    for (int k = 0; k < nt; k++) {
        j[k].cpu = cpu < 0 ? k : cpu;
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
