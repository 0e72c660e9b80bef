/* bench_floor_avx2.c: the floors' inner loops in AVX2 + FMA (compiled with -mavx2 -mfma; called only
 * where pwfsrec_cpu_has_avx2() is true), for CPUs without AVX-512: the same loops at 256 bits. */
#include "bench_floor_isa.h"

#include <immintrin.h>

#define XL(a, q) a = _mm256_xor_si256(a, _mm256_load_si256((const __m256i *)(const void *)(q)))

static uint64_t fold(__m256i a0, __m256i a1, __m256i a2, __m256i a3, __m256i a4, __m256i a5, __m256i a6, __m256i a7)
{
    a0 = _mm256_xor_si256(_mm256_xor_si256(_mm256_xor_si256(a0, a1), _mm256_xor_si256(a2, a3)),
                          _mm256_xor_si256(_mm256_xor_si256(a4, a5), _mm256_xor_si256(a6, a7)));
    uint64_t lanes[4];
    _mm256_storeu_si256((__m256i *)(void *)lanes, a0);
    return lanes[0] ^ lanes[3];
}

static uint64_t read_range(const unsigned char *p, size_t n)
{
    __m256i a0 = _mm256_setzero_si256(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
    for (size_t i = 0; i < n; i += 256) {
        XL(a0, p + i); XL(a1, p + i + 32); XL(a2, p + i + 64); XL(a3, p + i + 96);
        XL(a4, p + i + 128); XL(a5, p + i + 160); XL(a6, p + i + 192); XL(a7, p + i + 224);
    }
    return fold(a0, a1, a2, a3, a4, a5, a6, a7);
}

/* 8 interleaved streams, one 64-byte line of each per step (two loads per line). */
static uint64_t read_range8(const unsigned char *p, size_t n)
{
    const size_t sub = n / 8;            /* n is a multiple of 512, so sub of 64 */
    __m256i a0 = _mm256_setzero_si256(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
    for (size_t i = 0; i < sub; i += 64) {
        XL(a0, p + i); XL(a0, p + i + 32);
        XL(a1, p + sub + i); XL(a1, p + sub + i + 32);
        XL(a2, p + 2 * sub + i); XL(a2, p + 2 * sub + i + 32);
        XL(a3, p + 3 * sub + i); XL(a3, p + 3 * sub + i + 32);
        XL(a4, p + 4 * sub + i); XL(a4, p + 4 * sub + i + 32);
        XL(a5, p + 5 * sub + i); XL(a5, p + 5 * sub + i + 32);
        XL(a6, p + 6 * sub + i); XL(a6, p + 6 * sub + i + 32);
        XL(a7, p + 7 * sub + i); XL(a7, p + 7 * sub + i + 32);
    }
    return fold(a0, a1, a2, a3, a4, a5, a6, a7);
}

uint64_t bench_read_avx2(int mode, const unsigned char *p, size_t n)
{
    return mode ? read_range8(p, n) : read_range(p, n);
}

/* 12 independent ymm accumulators (the 16 ymm registers also hold the two constants): two FMA ports
 * with a 4-5 cycle latency need at least 10 in flight. */
double bench_fma_avx2(long iters, float *sink)
{
    const __m256 m = _mm256_set1_ps(0.99999994f), c = _mm256_set1_ps(1e-7f);
    __m256 a0 = _mm256_set1_ps(0.1f), a1 = _mm256_set1_ps(0.2f), a2 = _mm256_set1_ps(0.3f), a3 = _mm256_set1_ps(0.4f);
    __m256 a4 = _mm256_set1_ps(0.5f), a5 = _mm256_set1_ps(0.6f), a6 = _mm256_set1_ps(0.7f), a7 = _mm256_set1_ps(0.8f);
    __m256 a8 = _mm256_set1_ps(0.9f), a9 = _mm256_set1_ps(1.0f), a10 = _mm256_set1_ps(1.1f), a11 = _mm256_set1_ps(1.2f);
    for (long i = 0; i < iters; i++) {
        a0 = _mm256_fmadd_ps(a0, m, c); a1 = _mm256_fmadd_ps(a1, m, c);
        a2 = _mm256_fmadd_ps(a2, m, c); a3 = _mm256_fmadd_ps(a3, m, c);
        a4 = _mm256_fmadd_ps(a4, m, c); a5 = _mm256_fmadd_ps(a5, m, c);
        a6 = _mm256_fmadd_ps(a6, m, c); a7 = _mm256_fmadd_ps(a7, m, c);
        a8 = _mm256_fmadd_ps(a8, m, c); a9 = _mm256_fmadd_ps(a9, m, c);
        a10 = _mm256_fmadd_ps(a10, m, c); a11 = _mm256_fmadd_ps(a11, m, c);
    }
    __m256 s = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)),
                             _mm256_add_ps(_mm256_add_ps(a4, a5), _mm256_add_ps(a6, a7)));
    s = _mm256_add_ps(s, _mm256_add_ps(_mm256_add_ps(a8, a9), _mm256_add_ps(a10, a11)));
    float lanes[8];
    _mm256_storeu_ps(lanes, s);
    *sink = lanes[0] + lanes[1] + lanes[2] + lanes[3] + lanes[4] + lanes[5] + lanes[6] + lanes[7];
    return (double)iters * 12.0 * 8.0 * 2.0;
}
