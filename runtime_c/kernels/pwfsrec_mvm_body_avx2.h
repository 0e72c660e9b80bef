/* Internal: the one body of the AVX2 MVM, shared by pwfsrec_mvm_{f32,f16,bf16}_avx2.c, which differ
 * only in how 8 stored weights become a ymm. Each of those files calls it with a constant wtype, so
 * after inlining the load switch folds away; include it only from files compiled with -mavx2 -mfma
 * -mf16c.
 *
 * Vectorised across rows (one 16-row block = two ymm, lane r of half h = row 8h + r of the block),
 * never across the reduction: each lane is its row's fma chain over i from bias or +0, in index
 * order, the same bits as the _ref and _avx512 kernels. Up to 4 blocks (8 ymm accumulators, 8
 * independent chains) are in flight at once to hide the FMA latency within the 16 ymm registers;
 * x[i] is broadcast once for them. Weights are widened exactly to float in registers (f16: F16C
 * vcvtph2ps, bf16: a 16-bit shift). Unit of work: 16-row blocks. */
#ifndef PWFSREC_MVM_BODY_AVX2_H
#define PWFSREC_MVM_BODY_AVX2_H

#include <immintrin.h>

#include "pwfsrec_kernels.h"

#define PWFSREC_MVM_AVX2_GROUP 4

/* the 8 stored weights from element k of the table (one row half of a block at one input), widened
 * exactly to float */
static inline __m256 pwfsrec_mvm_load8_avx2(const void *w_rows16, size_t k, int wtype)
{
    switch (wtype) {
    case PWFSREC_W_F16:
        return _mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)((const uint16_t *)w_rows16 + k)));
    case PWFSREC_W_BF16:
        return _mm256_castsi256_ps(_mm256_slli_epi32(
            _mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i *)((const uint16_t *)w_rows16 + k))), 16));
    default:
        return _mm256_loadu_ps((const float *)w_rows16 + k);
    }
}

static inline pwfsrec_status pwfsrec_mvm_body_avx2(const pwfsrec_op *op, const float *x, float *y, int part,
                                                   int n_parts, int wtype)
{
    enum { GROUP = PWFSREC_MVM_AVX2_GROUP };
    if (op == NULL || x == NULL || y == NULL) return PWFSREC_E_ARG;
    const pwfsrec_linear_args *a = &op->u.linear;
    if (a->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = a->n_in, n_out = a->n_out;
    const void *wt = a->w_rows16;
    int32_t b0, b1;
    pwfsrec_share(a->n_blocks, part, n_parts, &b0, &b1);
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for (int32_t bg = b0; bg < b1; bg += GROUP) {
        const int32_t ng = (b1 - bg < GROUP) ? b1 - bg : GROUP;
        const size_t w0 = (size_t)bg * n_in * 16;     /* element offset of the group's first block */
        __m256 acc[2 * GROUP];
        for (int32_t j = 0; j < 2 * ng; j++) {
            if (a->bias) {
                /* bias rows beyond n_out are padding: start them at +0 */
                const int32_t o0 = bg * 16 + 8 * j;
                const int32_t nv = (n_out - o0 >= 8) ? 8 : (n_out - o0 > 0 ? n_out - o0 : 0);
                const __m256i m = _mm256_cmpgt_epi32(_mm256_set1_epi32(nv), lane);
                acc[j] = _mm256_maskload_ps(a->bias + (nv > 0 ? o0 : 0), m);
            } else {
                acc[j] = _mm256_setzero_ps();
            }
        }
        /* a full group with a constant trip count (unrolled, all 8 in registers), then the rest */
        if (ng == GROUP) {
            for (int32_t i = 0; i < n_in; i++) {
                const __m256 xv = _mm256_broadcast_ss(x + i);
                for (int32_t j = 0; j < 2 * GROUP; j++)
                    acc[j] = _mm256_fmadd_ps(
                        pwfsrec_mvm_load8_avx2(wt, w0 + (size_t)((j / 2) * n_in + i) * 16 + 8 * (j % 2), wtype), xv,
                        acc[j]);
            }
        } else {
            for (int32_t i = 0; i < n_in; i++) {
                const __m256 xv = _mm256_broadcast_ss(x + i);
                for (int32_t j = 0; j < 2 * ng; j++)
                    acc[j] = _mm256_fmadd_ps(
                        pwfsrec_mvm_load8_avx2(wt, w0 + (size_t)((j / 2) * n_in + i) * 16 + 8 * (j % 2), wtype), xv,
                        acc[j]);
            }
        }
        for (int32_t j = 0; j < 2 * ng; j++) _mm256_storeu_ps(y + (size_t)bg * 16 + 8 * j, acc[j]);
    }
    return PWFSREC_OK;
}

#endif
