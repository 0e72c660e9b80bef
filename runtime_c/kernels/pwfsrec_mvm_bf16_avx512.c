/* AVX-512 MVM, bf16 storage: vectorised across rows (one zmm = one 16-row block, lane r = row r of
 * the block), never across the reduction: each lane is its row's fma chain over i from bias or +0,
 * in index order, the same bits as pwfsrec_mvm_bf16_ref. Up to 8 blocks are in flight at once so
 * 8 independent chains hide the FMA latency; x[i] is broadcast once for the 8. Weights are widened
 * exactly to float in registers (f16: vcvtph2ps, bf16: a 16-bit shift). Unit of work: blocks. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

#define GROUP 8

pwfsrec_status pwfsrec_mvm_bf16_avx512(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts)
{
    if (op == NULL || x == NULL || y == NULL || op->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = op->n_in, n_out = op->n_out;
    int32_t b0, b1;
    pwfsrec_share(op->n_blocks, part, n_parts, &b0, &b1);
    for (int32_t bg = b0; bg < b1; bg += GROUP) {
        const int32_t ng = (b1 - bg < GROUP) ? b1 - bg : GROUP;
        const uint16_t *w = (const uint16_t *)op->w_rows16 + (size_t)bg * n_in * 16;
        __m512 acc[GROUP];
        for (int32_t g = 0; g < ng; g++) {
            if (op->lin_bias) {
                /* bias rows beyond n_out are padding: start them at +0 */
                const int32_t o0 = (bg + g) * 16;
                const int32_t nv = (n_out - o0 >= 16) ? 16 : n_out - o0;
                acc[g] = _mm512_maskz_loadu_ps((__mmask16)((1u << nv) - 1u), op->lin_bias + o0);
            } else {
                acc[g] = _mm512_setzero_ps();
            }
        }
        if (ng == GROUP) {
            for (int32_t i = 0; i < n_in; i++) {
                const __m512 xv = _mm512_set1_ps(x[i]);
                for (int32_t g = 0; g < GROUP; g++) acc[g] = _mm512_fmadd_ps(_mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)(w + (size_t)(g * n_in + i) * 16))), 16)), xv, acc[g]);
            }
        } else {
            for (int32_t i = 0; i < n_in; i++) {
                const __m512 xv = _mm512_set1_ps(x[i]);
                for (int32_t g = 0; g < ng; g++) acc[g] = _mm512_fmadd_ps(_mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)(w + (size_t)(g * n_in + i) * 16))), 16)), xv, acc[g]);
            }
        }
        for (int32_t g = 0; g < ng; g++) _mm512_storeu_ps(y + (size_t)(bg + g) * 16, acc[g]);
    }
    return PWFSREC_OK;
}
