/* Gain-scheduled modal gains (docs/arithmetic.md section 6): the frame's flux scale picks a flux bin
 * and the RSS of the linear estimate one of that bin's n_bins gain tables, which multiplies the
 * estimate mode by mode.
 *   fb = #{k < nf - 1 : flux_scale >= flux_edges[k]}   (flux_scale = 1 / mean valid-pixel ADU);
 *   rss2 = fma chain from +0 over i of v[i] * v[i], in increasing i (nm^2);
 *   bin = #{k < n_bins - 1 : rss2 >= edge2[fb][k]};   out[i] = gains[fb][bin][i] * v[i].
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
    if (a->gains == NULL || a->n_values <= 0 || a->n_bins < 1 || a->n_flux_bins < 0 ||
        (a->n_bins > 1 && a->edge2 == NULL) || (nf > 1 && a->flux_edges == NULL))
        return PWFSREC_E_ARG;
    const int32_t n = a->n_values;
    const int32_t fb = pwfsrec_flux_bin(flux_scale, a->flux_edges, nf);
    const float rss2 = pwfsrec_rss2_f32(in, n);
    const float *e2 = a->edge2 ? a->edge2 + (size_t)fb * (size_t)(a->n_bins - 1) : NULL;
    int32_t bin = 0;
    for (int32_t k = 0; k < a->n_bins - 1; k++) bin += (rss2 >= e2[k]);
    const int32_t table = fb * a->n_bins + bin;
    if (bin_out) *bin_out = table;
    const float *g = a->gains + (size_t)table * (size_t)n;
    int32_t i0, i1;
    pwfsrec_share(n, part, n_parts, &i0, &i1);
    for (int32_t i = i0; i < i1; i++) out[i] = g[i] * in[i];
    return PWFSREC_OK;
}
