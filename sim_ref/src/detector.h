/* EMCCD exposure: expected photons -> Poisson electrons -> Gamma multiplication -> read noise ->
 * uint16 ADU (docs/optics.md, "Photometry and detector"). */
#ifndef PWFS_DETECTOR_H
#define PWFS_DETECTOR_H

#include <stdint.h>
#include "params.h"
#include "rng.h"

/* frame_frac[n]: fractions of the entering photons per pixel; n_photons: photons entering the pupil
 * (pwfs_params_photons). Writes adu[n]. */
void pwfs_detector_expose(const pwfs_params *p, const float *frame_frac, int n, double n_photons,
                          pwfs_rng *rng, uint16_t *adu);

#endif
