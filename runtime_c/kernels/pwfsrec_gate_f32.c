/* The gate of the hybrid_gated path (docs/arithmetic.md section 6b): the slopes estimate while its
 * RSS is below lo, the hybrid's output above hi, between them a blend linear in rss2.
 *   rss2 = fma chain from +0 over i of lin[i] * lin[i], in increasing i (nm^2; the GAIN op's chain);
 *   rss2 < lo2: out = lin;  rss2 >= hi2: out = net;
 *   else w = (rss2 - lo2) * inv_span2, out[i] = fmaf(w, net[i] - lin[i], lin[i]).
 * As in GAIN, every part computes the whole chain (400 fmas, ~0.5 us) and writes only its share:
 * the same bits with 1 or 2 parts. The two ends copy their input, so the path gives exactly the
 * slopes reconstructor's or the hybrid's bits there, not a rounding of them. */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_gate_f32(const pwfsrec_op *op, const float *net, const float *lin, float *out,
                                float flux_scale, int part, int n_parts, float *w_out)
{
    if (op == NULL || net == NULL || lin == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_gate_args *a = &op->u.gate;
    const int32_t nf = a->n_flux_bins > 1 ? a->n_flux_bins : 1;
    if (a->n_values <= 0 || a->n_flux_bins < 0 || a->lo2 == NULL || a->hi2 == NULL || a->inv_span2 == NULL ||
        (nf > 1 && a->flux_edges == NULL))
        return PWFSREC_E_ARG;
    const int32_t fb = pwfsrec_flux_bin(flux_scale, a->flux_edges, nf);
    const float lo2 = a->lo2[fb], hi2 = a->hi2[fb];
    const int32_t n = a->n_values;
    const float rss2 = pwfsrec_rss2_f32(lin, n);
    int32_t i0, i1;
    pwfsrec_share(n, part, n_parts, &i0, &i1);
    if (rss2 < lo2) {
        for (int32_t i = i0; i < i1; i++) out[i] = lin[i];
        if (w_out) *w_out = 0.0f;
    } else if (rss2 >= hi2) {
        for (int32_t i = i0; i < i1; i++) out[i] = net[i];
        if (w_out) *w_out = 1.0f;
    } else {
        const float w = (rss2 - lo2) * a->inv_span2[fb];
        for (int32_t i = i0; i < i1; i++) out[i] = fmaf(w, net[i] - lin[i], lin[i]);
        if (w_out) *w_out = w;
    }
    return PWFSREC_OK;
}
