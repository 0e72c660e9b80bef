/* AVX2 + FMA MVM, f32 storage: vectorised across rows (one 16-row block = two ymm, lane r of half h
 * = row 8h + r of the block), never across the reduction: each lane is its row's fma chain over i
 * from bias or +0, in index order, the same bits as pwfsrec_mvm_f32_ref and _avx512. Up to 4 blocks
 * (8 ymm accumulators, 8 independent chains) are in flight at once to hide the FMA latency within
 * the 16 ymm registers; x[i] is broadcast once for them. Weights are loaded as stored.
 * Compiled with -mavx2 -mfma -mf16c on this file only. Unit of work: 16-row blocks. */
#include <immintrin.h>

#include "pwfsrec_kernels.h"

#define GROUP 4

/* the 8 stored weights at p (one row half of a block at one input), widened exactly to float */
#define WLOAD(p) _mm256_loadu_ps(p)

pwfsrec_status pwfsrec_mvm_f32_avx2(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts)
{
    if (op == NULL || x == NULL || y == NULL || op->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = op->n_in, n_out = op->n_out;
    int32_t b0, b1;
    pwfsrec_share(op->n_blocks, part, n_parts, &b0, &b1);
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for (int32_t bg = b0; bg < b1; bg += GROUP) {
        const int32_t ng = (b1 - bg < GROUP) ? b1 - bg : GROUP;
        const float *w = (const float *)op->w_rows16 + (size_t)bg * n_in * 16;
        __m256 acc[2 * GROUP];
        for (int32_t j = 0; j < 2 * ng; j++) {
            if (op->lin_bias) {
                /* bias rows beyond n_out are padding: start them at +0 */
                const int32_t o0 = bg * 16 + 8 * j;
                const int32_t nv = (n_out - o0 >= 8) ? 8 : (n_out - o0 > 0 ? n_out - o0 : 0);
                const __m256i m = _mm256_cmpgt_epi32(_mm256_set1_epi32(nv), lane);
                acc[j] = _mm256_maskload_ps(op->lin_bias + (nv > 0 ? o0 : 0), m);
            } else {
                acc[j] = _mm256_setzero_ps();
            }
        }
        if (ng == GROUP) {
            for (int32_t i = 0; i < n_in; i++) {
                const __m256 xv = _mm256_broadcast_ss(x + i);
                for (int32_t j = 0; j < 2 * GROUP; j++)
                    acc[j] = _mm256_fmadd_ps(WLOAD(w + (size_t)((j / 2) * n_in + i) * 16 + 8 * (j % 2)), xv, acc[j]);
            }
        } else {
            for (int32_t i = 0; i < n_in; i++) {
                const __m256 xv = _mm256_broadcast_ss(x + i);
                for (int32_t j = 0; j < 2 * ng; j++)
                    acc[j] = _mm256_fmadd_ps(WLOAD(w + (size_t)((j / 2) * n_in + i) * 16 + 8 * (j % 2)), xv, acc[j]);
            }
        }
        for (int32_t j = 0; j < 2 * ng; j++) _mm256_storeu_ps(y + (size_t)bg * 16 + 8 * j, acc[j]);
    }
    return PWFSREC_OK;
}
