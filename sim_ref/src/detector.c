#include "detector.h"

#include <math.h>

void pwfs_detector_expose(const pwfs_params *p, const float *frame_frac, int n, double n_photons,
                          pwfs_rng *rng, uint16_t *adu)
{
    for (int i = 0; i < n; i++) {
        const double mean_e = n_photons * (double)frame_frac[i] + p->dark_e;
        const uint32_t e_in = pwfs_rng_poisson(rng, mean_e);
        /* The multiplication register's output for n input electrons is Gamma(n, gain):
         * excess noise factor sqrt(2) in amplitude at high gain. */
        double e_out = e_in > 0 ? p->em_gain * pwfs_rng_gamma(rng, (double)e_in) : 0.0;
        if (p->read_noise_e > 0) e_out += p->read_noise_e * pwfs_rng_normal(rng);
        double v = floor(e_out / p->e_per_adu + 0.5);
        adu[i] = (uint16_t)(v < 0 ? 0 : v > 65535 ? 65535 : v);
    }
}
