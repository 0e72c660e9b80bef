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

/* How a frame's inverse FFTs run (the reference forms are for tests). PRUNED (the default): rows
 * then columns, skipping the rows the field stop blanks; ALL_ROWS: the same without the skipping
 * (the same bits on every CPU); PLAIN_2D: FFTW's 2-D plan on the whole masked plane (the same bits
 * where FFTW factors both alike, as on the CPUs measured; else equal to rounding). */
typedef enum { PWFS_INVERSE_PRUNED = 0, PWFS_INVERSE_ALL_ROWS, PWFS_INVERSE_PLAIN_2D } pwfs_inverse_form;
void pwfs_pyramid_set_inverse_form(pwfs_pyramid *py, pwfs_inverse_form form);

/* Description for metadata: number of sub-bands, their wavelengths and modulation points. */
int pwfs_pyramid_n_lambda(const pwfs_pyramid *py);
double pwfs_pyramid_lambda_nm(const pwfs_pyramid *py, int k);
int pwfs_pyramid_n_points(const pwfs_pyramid *py, int k);

#endif
