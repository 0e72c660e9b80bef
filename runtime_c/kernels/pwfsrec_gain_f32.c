/* Gain-scheduled modal gains (docs/arithmetic.md section 6): the RSS of the linear estimate picks
 * one of n_bins gain tables, which multiplies the estimate mode by mode.
 *   rss2 = fma chain from +0 over i of v[i] * v[i], in increasing i (nm^2);
 *   bin = #{k < n_bins - 1 : rss2 >= edge2[k]};   out[i] = gains[bin][i] * v[i].
 * rss2 needs the whole vector, so every part computes the same chain (n_values fmas, ~0.5 us for
 * 400 modes) and then writes only its share of the outputs: no communication, the same bits with
 * 1 or 2 parts. A NaN rss2 compares false with every edge (bin 0) and an infinite one reaches the
 * last bin; either way the outputs are not finite and the run's output check refuses them. */
#include <math.h>

#include "pwfsrec_kernels.h"

pwfsrec_status pwfsrec_gain_f32(const pwfsrec_op *op, const float *in, float *out, int part, int n_parts,
                                int32_t *bin_out)
{
    if (op == NULL || in == NULL || out == NULL) return PWFSREC_E_ARG;
    const pwfsrec_gain_args *a = &op->u.gain;
    if (a->gains == NULL || a->n_values <= 0 || a->n_bins < 1 || (a->n_bins > 1 && a->edge2 == NULL))
        return PWFSREC_E_ARG;
    const int32_t n = a->n_values;
    float rss2 = 0.0f;
    for (int32_t i = 0; i < n; i++) rss2 = fmaf(in[i], in[i], rss2);
    int32_t bin = 0;
    for (int32_t k = 0; k < a->n_bins - 1; k++) bin += (rss2 >= a->edge2[k]);
    if (bin_out) *bin_out = bin;
    const float *g = a->gains + (size_t)bin * (size_t)n;
    int32_t i0, i1;
    pwfsrec_share(n, part, n_parts, &i0, &i1);
    for (int32_t i = i0; i < i1; i++) out[i] = g[i] * in[i];
    return PWFSREC_OK;
}
