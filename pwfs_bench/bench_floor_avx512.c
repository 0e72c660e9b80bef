/* bench_floor_avx512.c: the floors' inner loops in AVX-512 (compiled with -mavx512f; called only where
 * pwfsrec_cpu_has_avx512() is true). */
#include "bench_floor_isa.h"

#include <immintrin.h>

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

uint64_t bench_read_avx512(int mode, const unsigned char *p, size_t n)
{
    return mode ? read_range8(p, n) : read_range(p, n);
}

/* 16 independent zmm accumulators: enough to cover the FMA latency on both ports. */
double bench_fma_avx512(long iters, float *sink)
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
    *sink = _mm512_reduce_add_ps(s);
    return (double)iters * 16.0 * 16.0 * 2.0;
}
