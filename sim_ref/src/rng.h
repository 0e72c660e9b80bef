/* Counter-based random streams. A dataset frame draws from streams keyed by (seed, frame index,
 * stream id) only, so its bytes do not depend on thread count, shard split or draw order elsewhere. */
#ifndef PWFS_RNG_H
#define PWFS_RNG_H

#include <stdint.h>

/* PWFS_STREAM_PIXEL_NOISE: one stream per detector pixel, index = frame index x n_pixels + pixel
 * (the closed-loop harness: a pixel's noise does not depend on the other pixels' photon counts). */
enum { PWFS_STREAM_WAVEFRONT = 0, PWFS_STREAM_NOISE = 1, PWFS_STREAM_PIXEL_NOISE = 2 };

typedef struct {
    uint64_t s[4]; /* xoshiro256** state */
} pwfs_rng;

void pwfs_rng_init(pwfs_rng *r, uint64_t seed, uint64_t index, uint64_t stream);
uint64_t pwfs_rng_next(pwfs_rng *r);
double pwfs_rng_uniform(pwfs_rng *r);               /* in (0, 1) */
double pwfs_rng_normal(pwfs_rng *r);                /* N(0, 1) */
double pwfs_rng_gamma(pwfs_rng *r, double shape);   /* Gamma(shape, scale 1), shape > 0 */
uint32_t pwfs_rng_poisson(pwfs_rng *r, double mean);

#endif
