/* The modulated, polychromatic pyramid: OPD on the pupil grid -> detector frame, as fractions of the
 * entering photons per pixel (docs/optics.md, "Pyramid optics"). Everything that does not depend on
 * the wavefront (masks for every modulation point, weights, rebinning tables, FFT plans) is set up
 * once; a frame then costs one forward FFT per wavelength and one inverse FFT per modulation point
 * (less the rows the field stop blanks). */
#ifndef PWFS_PYRAMID_H
#define PWFS_PYRAMID_H

#include <stddef.h>
#include <stdint.h>
#include "params.h"

typedef struct pwfs_pyramid pwfs_pyramid;
typedef struct pwfs_pyramid_work pwfs_pyramid_work;

/* mod_radius_ld overrides p->mod_radius_ld (valid-pixel frames use a wide modulation);
 * monochromatic simulates lambda0 only. Not thread-safe (FFTW planning). */
pwfs_pyramid *pwfs_pyramid_new(const pwfs_params *p, const uint8_t *pupil_mask, double mod_radius_ld,
                               int monochromatic, char *err, size_t errlen);
void pwfs_pyramid_free(pwfs_pyramid *py);

pwfs_pyramid_work *pwfs_pyramid_work_new(const pwfs_pyramid *py);
void pwfs_pyramid_work_free(pwfs_pyramid_work *w);

/* frame[detector_px^2] from opd_nm[pupil_px^2]; thread-safe given distinct work. */
void pwfs_pyramid_frame(const pwfs_pyramid *py, pwfs_pyramid_work *w, const double *opd_nm,
                        float *frame);

/* full != 0: every later frame takes the plain inverse FFT of the whole masked focal plane instead
 * of skipping the rows the field stop blanks; the same bits, slower (the reference for tests). */
void pwfs_pyramid_set_full_inverse(pwfs_pyramid *py, int full);

/* Description for metadata: number of sub-bands, their wavelengths and modulation points. */
int pwfs_pyramid_n_lambda(const pwfs_pyramid *py);
double pwfs_pyramid_lambda_nm(const pwfs_pyramid *py, int k);
int pwfs_pyramid_n_points(const pwfs_pyramid *py, int k);

#endif
