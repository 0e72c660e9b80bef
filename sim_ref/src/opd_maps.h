/* OPD maps given to `pwfs-sim dataset --maps`: a float32 or float64 [N, P, P] .npy in nm on the
 * calibration's pupil grid, checked whole before any frame is made, and fingerprinted. */
#ifndef PWFS_OPD_MAPS_H
#define PWFS_OPD_MAPS_H

#include <stddef.h>
#include <stdint.h>
#include "npy.h"

typedef struct {
    const char *path;
    char sha256[65];
    size_t n, P;
    npy_array arr;
} pwfs_opd_maps;

/* Reads and checks path against the pupil (pupil_px^2, nonzero inside): 3 dimensions, float32 or
 * float64, [N >= 1, pupil_px, pupil_px], every value inside the pupil finite and within 1e9 nm
 * (outside the pupil anything, NaN included, is ignored). Returns 0, or -1 with one line in err. */
int pwfs_opd_maps_load(const char *path, int pupil_px, const uint8_t *pupil, pwfs_opd_maps *m,
                       char *err, size_t errlen);

/* Map i as the optics take it: its values inside the pupil, 0 outside. Thread-safe. */
void pwfs_opd_maps_get(const pwfs_opd_maps *m, size_t i, const uint8_t *pupil, double *opd_nm);

const char *pwfs_opd_maps_dtype(const pwfs_opd_maps *m);
void pwfs_opd_maps_free(pwfs_opd_maps *m);

#endif
