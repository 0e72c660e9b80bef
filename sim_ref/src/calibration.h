/* A calibration directory in memory: everything a frame, its slopes and its true coefficients need.
 * Written by `pwfs-sim calibrate`, read by `dataset`, `noise` and `frame`. */
#ifndef PWFS_CALIBRATION_H
#define PWFS_CALIBRATION_H

#include <stddef.h>
#include <stdint.h>
#include "params.h"

typedef struct {
    pwfs_params p;
    char id[17];          /* fingerprint of the calibration's parameters and physics version */
    int n_pup;
    uint8_t *pupil;       /* [P*P] */
    float *modes;         /* [n_modes][n_pup]: KL modes on the pupil samples (NULL if not loaded) */
    float *ref_frame;     /* [H*W] I0, fractions of the entering photons */
    float *ref_norm;      /* [H*W] I0 / sum(I0) */
    int n_valid;
    int32_t *valid;       /* [4][n_valid] */
    float *ref_slopes;    /* [2 n_valid] */
    uint8_t *footprint;   /* [H*W] geometric pupil images */
    float *R_slopes;      /* [n_modes][2 n_valid] (NULL if not loaded) */
} pwfs_calibration;

enum { PWFS_LOAD_MODES = 1, PWFS_LOAD_RECONSTRUCTOR = 2 };

/* Loads DIR; what selects the optional large arrays. Returns 0, or -1 with one line in err. */
int pwfs_calibration_load(const char *dir, int what, pwfs_calibration *c, char *err, size_t errlen);
void pwfs_calibration_free(pwfs_calibration *c);

/* Bumped whenever a change to the simulator changes the numbers it produces, so that stale
 * calibrations and datasets are rebuilt; edits that keep the numbers keep it. */
#define PWFS_PHYSICS_VERSION 2 /* 2: the canonical KL basis inside degenerate eigenspaces */

/* The fingerprint that identifies a calibration: parameters + physics version. */
void pwfs_calibration_id(const pwfs_params *p, char out[17]);

#endif
