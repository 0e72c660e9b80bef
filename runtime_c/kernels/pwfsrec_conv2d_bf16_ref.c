/* Reference bf16 conv2d: the chain of docs/arithmetic.md section 4b written as plainly as possible.
 * `in` holds channel-pair planes (PWFSREC_T_BF16X2); the weights are w_oihw's widened bf16 values
 * over cin' (cin rounded up to even) channels. Each step is S(acc + w x): an fmaf, then the flush of
 * a result below 2^-126 to a zero of its sign, where "below" is judged on the result rounded to 24
 * bits with an unbounded exponent, as the hardware does (VDPBF16PS, or FMA under FTZ): fmaf rounds
 * on the subnormal grid instead, which differs only when fmaf returns exactly 2^-126.
 * Only the support is computed (the generator's tiles), as in the fp32 reference. */
#include <float.h>
#include <math.h>
#include <string.h>

#include "pwfsrec_kernels.h"
#include "pwfsrec_conv_store.h"

/* acc + p rounded to 53 bits by rounding to odd (exact when both are doubles: TwoSum gives the
 * error); a later rounding to 24 bits of the result is then the correct rounding of acc + p. */
static double sum_round_odd(double a, double p)
{
    const double s = a + p;
    const double bb = s - a;
    const double e = (a - (s - bb)) + (p - bb);
    uint64_t u;
    memcpy(&u, &s, sizeof u);
    if (e != 0.0 && (u & 1u) == 0) {
        /* one ulp towards the exact value: +1 on the bits moves away from zero */
        u = ((e > 0.0) == (s > 0.0)) ? u + 1u : u - 1u;
        double r;
        memcpy(&r, &u, sizeof r);
        return r;
    }
    return s;
}

float pwfsrec_bf16_step(float acc, float w, float x)
{
    const float r = fmaf(w, x, acc);
    const float m = fabsf(r);
    if (m < FLT_MIN) return copysignf(0.0f, r);
    if (m == FLT_MIN) {
        /* r is 2^-126 on the subnormal grid: the exact value may still round below it at 24 bits */
        const double s = sum_round_odd((double)acc, (double)w * (double)x);   /* product exact */
        const float scaled = (float)(s * 0x1p64);       /* 24-bit rounding, now in the normal range */
        if (fabsf(scaled) < 0x1p-62f) return copysignf(0.0f, r);
    }
    return r;
}

pwfsrec_status pwfsrec_conv2d_bf16_ref(const pwfsrec_op *op, const void *in, void *out, int part, int n_parts)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_conv_args *a = &op->u.conv;
    if (a->w_oihw == NULL || a->tile_offset == NULL || a->tile_mask == NULL || a->in_format != PWFSREC_T_BF16X2)
        return PWFSREC_E_ARG;
    const int32_t cin2 = (a->cin + 1) / 2 * 2, cout = a->cout, k = a->kernel, pad = a->pad;
    const int32_t h = a->geom.h, w = a->geom.w, halo = a->geom.halo;
    const int32_t rs = a->geom.row_stride, ps = a->geom.plane_stride;
    if (pad > halo || k != 2 * pad + 1) return PWFSREC_E_ARG;
    const uint32_t *x = (const uint32_t *)in;
    int32_t t0, t1;
    pwfsrec_share(a->n_tiles, part, n_parts, &t0, &t1);
    for (int32_t t = t0; t < t1; t++) {
        for (int32_t lane = 0; lane < PWFSREC_LANES; lane++) {
            if (!((a->tile_mask[t] >> lane) & 1u)) continue;
            const int32_t q = a->tile_offset[t] + lane;
            const int32_t y = q / rs - halo, xx = q % rs - halo;
            if (y < 0 || y >= h || xx < 0 || xx >= w) return PWFSREC_E_ARG;
            const int32_t q0 = q - pad * rs - pad;          /* tap (0, 0) */
            for (int32_t co = 0; co < cout; co++) {
                const float *wc = a->w_oihw + (size_t)co * cin2 * k * k;
                float acc = a->bias ? a->bias[co] : 0.0f;
                for (int32_t j = 0; j < cin2 / 2; j++) {
                    const uint32_t *src = x + (size_t)j * ps + q0;
                    const float *w0 = wc + (size_t)(2 * j) * k * k, *w1 = w0 + (size_t)k * k;
                    for (int32_t ky = 0; ky < k; ky++)
                        for (int32_t kx = 0; kx < k; kx++) {
                            const uint32_t v = src[ky * rs + kx];
                            acc = pwfsrec_bf16_step(acc, w1[ky * k + kx], pwfsrec_bf16_to_f32((uint16_t)(v >> 16)));
                            acc = pwfsrec_bf16_step(acc, w0[ky * k + kx], pwfsrec_bf16_to_f32((uint16_t)(v & 0xffffu)));
                        }
                }
                if (a->relu) acc = (acc > 0.0f) ? acc : 0.0f;
                pwfsrec_conv_store_ref(a, out, co, q, acc);
            }
        }
    }
    return PWFSREC_OK;
}
