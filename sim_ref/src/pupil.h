/* The telescope pupil on the wavefront grid (docs/optics.md, "Grids and axes"). */
#ifndef PWFS_PUPIL_H
#define PWFS_PUPIL_H

#include <stdint.h>
#include "params.h"

/* Fills mask[pupil_px * pupil_px] with 1 inside the obstructed circular pupil, 0 outside.
 * Returns the number of pupil samples. */
int pwfs_pupil_mask(const pwfs_params *p, uint8_t *mask);

/* Row-major flat indices of the pupil samples, in increasing order; idx has room for the count
 * returned by pwfs_pupil_mask. Returns that count. */
int pwfs_pupil_indices(const pwfs_params *p, const uint8_t *mask, int32_t *idx);

#endif
