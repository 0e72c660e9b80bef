/* Internal: the one body of the AVX-512 MVM, shared by pwfsrec_mvm_{f32,f16,bf16}_avx512.c, which
 * differ only in how 16 stored weights become a zmm. Each of those files calls it with a constant
 * wtype, so after inlining the load switch folds away; include it only from files compiled with
 * -mavx512f -mavx512bw -mavx512vl.
 *
 * Vectorised across rows (one zmm = one 16-row block, lane r = row r of the block), never across
 * the reduction: each lane is its row's fma chain over i from bias or +0, in index order, the same
 * bits as the _ref kernels. Up to 8 blocks are in flight at once so 8 independent chains hide the
 * FMA latency; x[i] is broadcast once for the 8. Weights are widened exactly to float in registers
 * (f16: vcvtph2ps, bf16: a 16-bit shift). Unit of work: 16-row blocks. */
#ifndef PWFSREC_MVM_BODY_AVX512_H
#define PWFSREC_MVM_BODY_AVX512_H

#include <immintrin.h>

#include "pwfsrec_kernels.h"

#define PWFSREC_MVM_AVX512_GROUP 8

/* the 16 stored weights from element k of the table (one block at one input), widened exactly */
static inline __m512 pwfsrec_mvm_load16_avx512(const void *w_rows16, size_t k, int wtype)
{
    switch (wtype) {
    case PWFSREC_W_F16:
        return _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i *)((const uint16_t *)w_rows16 + k)));
    case PWFSREC_W_BF16:
        return _mm512_castsi512_ps(_mm512_slli_epi32(
            _mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)((const uint16_t *)w_rows16 + k))), 16));
    default:
        return _mm512_loadu_ps((const float *)w_rows16 + k);
    }
}

static inline pwfsrec_status pwfsrec_mvm_body_avx512(const pwfsrec_op *op, const float *x, float *y, int part,
                                                     int n_parts, int wtype)
{
    enum { GROUP = PWFSREC_MVM_AVX512_GROUP };
    if (op == NULL || x == NULL || y == NULL) return PWFSREC_E_ARG;
    const pwfsrec_linear_args *a = &op->u.linear;
    if (a->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = a->n_in, n_out = a->n_out;
    const void *wt = a->w_rows16;
    int32_t b0, b1;
    pwfsrec_share(a->n_blocks, part, n_parts, &b0, &b1);
    for (int32_t bg = b0; bg < b1; bg += GROUP) {
        const int32_t ng = (b1 - bg < GROUP) ? b1 - bg : GROUP;
        const size_t w0 = (size_t)bg * n_in * 16;     /* element offset of the group's first block */
        __m512 acc[GROUP];
        for (int32_t g = 0; g < ng; g++) {
            if (a->bias) {
                /* bias rows beyond n_out are padding: start them at +0 */
                const int32_t o0 = (bg + g) * 16;
                const int32_t nv = (n_out - o0 >= 16) ? 16 : n_out - o0;
                acc[g] = _mm512_maskz_loadu_ps((__mmask16)((1u << nv) - 1u), a->bias + o0);
            } else {
                acc[g] = _mm512_setzero_ps();
            }
        }
        /* a full group with a constant trip count (unrolled, all 8 in registers), then the rest */
        if (ng == GROUP) {
            for (int32_t i = 0; i < n_in; i++) {
                const __m512 xv = _mm512_set1_ps(x[i]);
                for (int32_t g = 0; g < GROUP; g++)
                    acc[g] = _mm512_fmadd_ps(pwfsrec_mvm_load16_avx512(wt, w0 + (size_t)(g * n_in + i) * 16, wtype),
                                             xv, acc[g]);
            }
        } else {
            for (int32_t i = 0; i < n_in; i++) {
                const __m512 xv = _mm512_set1_ps(x[i]);
                for (int32_t g = 0; g < ng; g++)
                    acc[g] = _mm512_fmadd_ps(pwfsrec_mvm_load16_avx512(wt, w0 + (size_t)(g * n_in + i) * 16, wtype),
                                             xv, acc[g]);
            }
        }
        for (int32_t g = 0; g < ng; g++) _mm512_storeu_ps(y + (size_t)(bg + g) * 16, acc[g]);
    }
    return PWFSREC_OK;
}

#endif
