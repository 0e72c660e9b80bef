/* Power-law wavefront maps by the power-spectrum method (docs/optics.md, "Wavefront maps"). */
#ifndef PWFS_PHASE_SCREEN_H
#define PWFS_PHASE_SCREEN_H

#include <stddef.h>
#include <stdint.h>
#include "params.h"
#include "rng.h"

typedef struct pwfs_screen pwfs_screen;

/* Set-up once: the sqrt(PSD) amplitude grid and the FFT plan. mask is the pupil (pupil_px^2). */
pwfs_screen *pwfs_screen_new(const pwfs_params *p, const uint8_t *mask, char *err, size_t errlen);
void pwfs_screen_free(pwfs_screen *s);

/* Per-thread scratch, size in bytes, to be allocated with pwfs_screen_work_new. */
void *pwfs_screen_work_new(const pwfs_screen *s);
void pwfs_screen_work_free(void *work);

/* Draws one map into opd_nm[pupil_px^2]: zero outside the pupil, piston-free over it, RMS over the
 * pupil exactly rms_nm. Thread-safe given distinct work and rng. */
void pwfs_screen_draw(const pwfs_screen *s, void *work, pwfs_rng *rng, double rms_nm, double *opd_nm);

#endif
