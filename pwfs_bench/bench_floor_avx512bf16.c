/* bench_floor_avx512bf16.c: the bf16 dot-product peak's inner loop, VDPBF16PS (compiled with
 * -mavx512bf16; called only where pwfsrec_cpu_has_avx512_bf16() is true): the floor of the bf16
 * convs, as bench_fma_avx512 is the fp32 ones'. */
#include "bench_floor_isa.h"

#include <immintrin.h>

/* 16 independent zmm accumulators, as the FMA loop; each instruction is 32 multiply-adds (2 per
 * lane), counted as 64 FLOPs. The operands are small bf16 values so the sums stay finite. */
double bench_dpbf16_avx512bf16(long iters, float *sink)
{
    const __m512bh m = (__m512bh)_mm512_set1_epi32(0x3f7f3f7f), c = (__m512bh)_mm512_set1_epi32(0x33d633d6);
    __m512 a[16];
    for (int k = 0; k < 16; k++) a[k] = _mm512_set1_ps(0.1f * (float)(k + 1));
    for (long i = 0; i < iters; i++) {
        a[0] = _mm512_dpbf16_ps(a[0], m, c); a[1] = _mm512_dpbf16_ps(a[1], m, c);
        a[2] = _mm512_dpbf16_ps(a[2], m, c); a[3] = _mm512_dpbf16_ps(a[3], m, c);
        a[4] = _mm512_dpbf16_ps(a[4], m, c); a[5] = _mm512_dpbf16_ps(a[5], m, c);
        a[6] = _mm512_dpbf16_ps(a[6], m, c); a[7] = _mm512_dpbf16_ps(a[7], m, c);
        a[8] = _mm512_dpbf16_ps(a[8], m, c); a[9] = _mm512_dpbf16_ps(a[9], m, c);
        a[10] = _mm512_dpbf16_ps(a[10], m, c); a[11] = _mm512_dpbf16_ps(a[11], m, c);
        a[12] = _mm512_dpbf16_ps(a[12], m, c); a[13] = _mm512_dpbf16_ps(a[13], m, c);
        a[14] = _mm512_dpbf16_ps(a[14], m, c); a[15] = _mm512_dpbf16_ps(a[15], m, c);
    }
    __m512 s = _mm512_setzero_ps();
    for (int k = 0; k < 16; k++) s = _mm512_add_ps(s, a[k]);
    *sink = _mm512_reduce_add_ps(s);
    return (double)iters * 16.0 * 16.0 * 4.0;
}
