/* Gain-scheduled modal gains (docs/arithmetic.md section 6): the frame's flux scale picks a flux bin
 * and the RSS of the linear estimate one of that bin's n_bins gain tables, which multiplies the
 * estimate mode by mode.
 *   fb = #{k < nf - 1 : flux_scale >= flux_edges[k]}   (flux_scale = 1 / mean valid-pixel ADU);
 *   rss2 = fma chain from +0 over i of v[i] * v[i], in increasing i (nm^2);
 *   bin = #{k < n_bins - 1 : rss2 >= edge2[fb][k]};   out[i] = gains[fb][bin][i] * v[i].
 * With a shape axis (ns = n_shape_bins > 1) the flux bin's tables are also split by the share of
 * the RSS in the high-order modes, because estimates of one RSS but different spectra see
 * different optical gains:
 *   hi2 = fma chain from +0 over i = K .. n - 1 of v[i] * v[i] (K = shape_from);
 *   sb = #{j < ns - 1 : hi2 >= RN32(shape_edge2[fb][j] * rss2)};   cell = fb * ns + sb;
 *   bin = #{k < n_bins - 1 : rss2 >= edge2[cell][k]};   out[i] = gains[cell][bin][i] * v[i].
 * The product form needs no division and sends rss2 = 0 (hi2 = 0 >= 0) to the last shape bin.
 * rss2 needs the whole vector, so every part computes the same chain (n_values fmas, ~0.5 us for
 * 400 modes) and then writes only its share of the outputs: no communication, the same bits with
 * 1 or 2 parts. Each part is given the same flux_scale (computed from the frame by each part alike).
 * A NaN flux_scale or rss2 compares false with every edge (bin 0) and an infinite rss2 reaches the
 * last bin; a NaN or infinite rss2 makes the outputs non-finite and the run's output check refuses
 * them. */
#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_gain_f32(const pwfsrec_op *op, const float *in, float *out, float flux_scale, int part,
                                int n_parts, int32_t *bin_out)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_gain_args *a = &op->u.gain;
    const int32_t nf = a->n_flux_bins > 1 ? a->n_flux_bins : 1;
    const int32_t ns = a->n_shape_bins > 1 ? a->n_shape_bins : 1;
    if (a->gains == NULL || a->n_values <= 0 || a->n_bins < 1 || a->n_flux_bins < 0 || a->n_shape_bins < 0 ||
        (a->n_bins > 1 && a->edge2 == NULL) || (nf > 1 && a->flux_edges == NULL) ||
        (ns > 1 && (a->shape_edge2 == NULL || a->shape_from < 1 || a->shape_from >= a->n_values)))
        return PWFSREC_E_ARG;
    const int32_t n = a->n_values;
    const int32_t fb = pwfsrec_flux_bin(flux_scale, a->flux_edges, nf);
    const float rss2 = pwfsrec_rss2_f32(in, n);
    int32_t cell = fb;
    if (ns > 1) {
        const float hi2 = pwfsrec_rss2_f32(in + a->shape_from, n - a->shape_from);
        const float *q2 = a->shape_edge2 + (size_t)fb * (size_t)(ns - 1);
        int32_t sb = 0;
        for (int32_t j = 0; j < ns - 1; j++) {
            /* the threshold is one float32 product rounded once (nothing is added to it, so no
             * fma can take it): RN32(q2 * rss2), the golden model's */
            const float t = q2[j] * rss2;
            sb += (hi2 >= t);
        }
        cell = fb * ns + sb;
    }
    const float *e2 = a->edge2 ? a->edge2 + (size_t)cell * (size_t)(a->n_bins - 1) : NULL;
    int32_t bin = 0;
    for (int32_t k = 0; k < a->n_bins - 1; k++) bin += (rss2 >= e2[k]);
    const int32_t table = cell * a->n_bins + bin;
    if (bin_out) *bin_out = table;
    const float *g = a->gains + (size_t)table * (size_t)n;
    int32_t i0, i1;
    pwfsrec_share(n, part, n_parts, &i0, &i1);
    for (int32_t i = i0; i < i1; i++) out[i] = g[i] * in[i];
    return PWFSREC_OK;
}
