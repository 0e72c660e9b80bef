/* Reference MVM, f16 storage: y[o] = fma chain over i of W[o][i] x[i], from bias[o] or +0
 * (docs/arithmetic.md section 4). W is [n_blocks][n_in][16]; row o is lane o % 16 of block o / 16.
 * Stored weights are widened exactly to float before the fma. Unit of work: 16-row blocks. */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_mvm_f16_ref(const pwfsrec_op *op, const float *x, float *y, int part, int n_parts)
{
    if (op == NULL || x == NULL || y == NULL || op->w_rows16 == NULL) return PWFSREC_E_ARG;
    const int32_t n_in = op->n_in, n_out = op->n_out;
    int32_t b0, b1;
    pwfsrec_share(op->n_blocks, part, n_parts, &b0, &b1);
    for (int32_t b = b0; b < b1; b++) {
        const uint16_t *w = (const uint16_t *)op->w_rows16 + (size_t)b * n_in * 16;
        for (int32_t r = 0; r < 16; r++) {
            const int32_t o = b * 16 + r;
            float acc = (op->lin_bias && o < n_out) ? op->lin_bias[o] : 0.0f;
            for (int32_t i = 0; i < n_in; i++) acc = fmaf(pwfsrec_f16_to_f32(w[i * 16 + r]), x[i], acc);
            y[o] = acc;
        }
    }
    return PWFSREC_OK;
}
