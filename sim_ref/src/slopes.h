/* The estimator side of the sensor: valid pixels, slopes, reduced intensity and the in-pupil flux
 * fraction, computed from detector frames (docs/optics.md, "Signals"). */
#ifndef PWFS_SLOPES_H
#define PWFS_SLOPES_H

#include <stdint.h>
#include "params.h"

/* Origins (row, col) of the four pupil-image squares I1..I4 on the detector. */
void pwfs_pupil_image_origin(const pwfs_params *p, int image, int *row, int *col);

/* From a noiseless flat-wavefront frame: valid[4 * pupil_det_px^2] receives the flat detector
 * indices of the valid pixels of I1..I4 (rows of n_valid each). Returns n_valid. */
int pwfs_valid_pixels(const pwfs_params *p, const float *flat_frame, int32_t *valid);

/* Slopes [Sx..., Sy...] (2 n_valid) of frame, minus ref_slopes when not NULL. */
void pwfs_slopes(const int32_t *valid, int n_valid, const float *frame, const float *ref_slopes,
                 float *slopes);

/* dI = frame / sum(frame) - ref_norm, where ref_norm = I0 / sum(I0); n pixels. */
void pwfs_reduced_intensity(const float *frame, const float *ref_norm, int n, float *di);

/* Geometric pupil images: footprint[det^2] = 1 for pixel centres inside any of the four annuli.
 * Returns the pixel count. */
int pwfs_pupil_footprint(const pwfs_params *p, uint8_t *footprint);

/* Sum of frame (fractions of entering photons) over the footprint. */
double pwfs_flux_fraction(const uint8_t *footprint, const float *frame, int n);

#endif
