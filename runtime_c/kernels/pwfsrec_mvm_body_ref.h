/* Internal: the one body of the reference MVM, shared by pwfsrec_mvm_{f32,f16,bf16}_ref.c, which
 * differ only in how a stored weight becomes a float. Each of those files calls it with a constant
 * wtype, so after inlining the widening switch folds away and each keeps a plain loop.
 *
 * y[o] = fma chain over i of W[o][i] x[i], from bias[o] or +0 (docs/arithmetic.md section 4).
 * W is [n_blocks][n_in][16]; row o is lane o % 16 of block o / 16. Stored weights are widened
 * exactly to float before the fma. Unit of work: 16-row blocks. */
#ifndef PWFSREC_MVM_BODY_REF_H
#define PWFSREC_MVM_BODY_REF_H

#include <math.h>

#include "pwfsrec_kernels.h"

/* weight k of the [n_blocks][n_in][16] table, widened exactly (every f16 and bf16 is a float) */
static inline float pwfsrec_mvm_weight_ref(const void *w_rows16, size_t k, int wtype)
{
    switch (wtype) {
    case PWFSREC_W_F16: return pwfsrec_f16_to_f32(((const uint16_t *)w_rows16)[k]);
    case PWFSREC_W_BF16: return pwfsrec_bf16_to_f32(((const uint16_t *)w_rows16)[k]);
    default: return ((const float *)w_rows16)[k];
    }
}

static inline pwfsrec_status pwfsrec_mvm_body_ref(const pwfsrec_op *op, const float *x, float *y, int part,
                                                  int n_parts, int wtype)
{
    if (op == NULL || x == NULL || y == NULL) return PWFSREC_E_ARG;
    const pwfsrec_linear_args *a = &op->u.linear;
    if (a->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = a->n_in, n_out = a->n_out;
    int32_t b0, b1;
    pwfsrec_share(a->n_blocks, part, n_parts, &b0, &b1);
    for (int32_t b = b0; b < b1; b++) {
        const size_t w0 = (size_t)b * n_in * 16;
        for (int32_t r = 0; r < 16; r++) {
            const int32_t o = b * 16 + r;
            float acc = (a->bias && o < n_out) ? a->bias[o] : 0.0f;
            for (int32_t i = 0; i < n_in; i++)
                acc = fmaf(pwfsrec_mvm_weight_ref(a->w_rows16, w0 + (size_t)i * 16 + r, wtype), x[i], acc);
            y[o] = acc;
        }
    }
    return PWFSREC_OK;
}

#endif
