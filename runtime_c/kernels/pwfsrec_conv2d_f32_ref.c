/* Reference conv2d: the canonical chain written as plainly as possible (docs/arithmetic.md
 * section 4). in/out are planar padded tensors; the halo (>= pad) is zero, so out-of-image taps
 * read +0.0f and stay in the chain, exactly as the contract requires.
 *
 * The result is stored in the op's out_format (fp32, or bf16 pairs for a bf16 conv after this one).
 * Only the conv's support is computed: the pixels whose bit is set in the generator's tile list
 * (tile_offset, tile_mask), the very set the SIMD kernels store; every other pixel of `out` is left
 * as it is. Unit of work: the tiles, split between parts as in the SIMD kernels. */
#include <math.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_store.h"

pwfsrec_status pwfsrec_conv2d_f32_ref(const pwfsrec_op *op, const float *in, void *out, int part, int n_parts)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_conv_args *a = &op->u.conv;
    if (a->w_oihw == NULL || a->tile_offset == NULL || a->tile_mask == NULL || a->in_format != PWFSREC_T_F32)
        return PWFSREC_E_ARG;
    const int32_t cin = a->cin, cout = a->cout, k = a->kernel, pad = a->pad;
    const int32_t h = a->geom.h, w = a->geom.w, halo = a->geom.halo;
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;
    if (pad > halo || k != 2 * pad + 1) return PWFSREC_E_ARG;
    int32_t t0, t1;
    pwfsrec_share(a->n_tiles, part, n_parts, &t0, &t1);
    for (int32_t t = t0; t < t1; t++) {
        for (int32_t lane = 0; lane < PWFSREC_LANES; lane++) {
            if (!((a->tile_mask[t] >> lane) & 1u)) continue;
            const int32_t q = a->tile_offset[t] + lane;      /* flat plane offset of the pixel */
            const int32_t y = q / rs - halo, x = q % rs - halo;
            if (y < 0 || y >= h || x < 0 || x >= w) return PWFSREC_E_ARG;   /* a bit on the halo */
            for (int32_t co = 0; co < cout; co++) {
                const float *wc = a->w_oihw + (size_t)co * cin * k * k;
                float acc = a->bias ? a->bias[co] : 0.0f;
                for (int32_t ci = 0; ci < cin; ci++) {
                    const float *src = in + (size_t)ci * ps + (size_t)(y + halo - pad) * rs + (x + halo - pad);
                    for (int32_t ky = 0; ky < k; ky++)
                        for (int32_t kx = 0; kx < k; kx++)
                            acc = fmaf(wc[(ci * k + ky) * k + kx], src[ky * rs + kx], acc);
                }
                if (a->relu) acc = (acc > 0.0f) ? acc : 0.0f;
                pwfsrec_conv_store_ref(a, out, co, q, acc);
            }
        }
    }
    return PWFSREC_OK;
}
