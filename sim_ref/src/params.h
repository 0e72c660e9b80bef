/* Every physical and numerical parameter of the simulated PWFS, with the paper's values as
 * defaults. All of them are recorded in metadata.json; calibrate reuses a calibration only
 * when they are all unchanged. */
#ifndef PWFS_PARAMS_H
#define PWFS_PARAMS_H

#include <stdio.h>

typedef struct {
    /* Telescope and wavefront sampling (paper: Gemini-like 8 m, 176 x 176, 22 px/m). */
    double diameter_m;        /* pupil diameter D */
    double obstruction_m;     /* central obstruction diameter */
    int pupil_px;             /* samples across D on the wavefront grid */

    /* Wavefront maps: power-spectrum method, PSD ~ f^-fvalue. */
    double fvalue;            /* p of the 2-D PSD f^-p (paper: 1.8, 2.0, 2.2) */
    double rms_min_nm;        /* map RMS over the pupil drawn uniform in [min, max] */
    double rms_max_nm;
    int screen_oversize;      /* screen grid = oversize * pupil_px so scales > D exist */

    /* KL modes: von Karman turbulence, double diagonalisation in a DM influence-function space. */
    int n_modes;              /* modes kept (paper: 1603), piston excluded */
    int dm_act_across;        /* actuators across D of the square-grid DM spanning the basis */
    double dm_coupling;       /* Gaussian influence function value at one pitch */
    double L0_m;              /* outer scale; large = Kolmogorov-like */
    int kl_oversample;        /* FFT grid for the turbulence covariance = oversample * pupil_px */

    /* Pyramid optics. */
    double lambda0_nm;        /* band centre; the modulation radius is fixed in lambda0/D */
    double bandwidth_nm;      /* full band, split into n_lambda equal sub-bands */
    int n_lambda;             /* sub-band centres simulated (1 = monochromatic at lambda0) */
    double mod_radius_ld;     /* modulation radius in lambda0/D (paper: 3) */
    int fft_px;               /* focal/pupil FFT grid; fft_px / pupil_px = focal px per lambda/D */
    int detector_px;          /* detector frame side (paper: 140) */
    int pupil_det_px;         /* detector pixels across D in each pupil image (paper: 60) */
    int pupil_offset_det_px;  /* pupil-image centre distance from the frame centre, per axis */
    double field_stop_ld;     /* circular field stop diameter in lambda0/D on the sky (0 = none) */
    double valid_mod_ld;      /* modulation used only to define valid pixels (flat, wide) */
    double valid_threshold;   /* valid if summed-pupil flux >= threshold * its max */

    /* Photometry (A0 star, Vega zero point over the band). */
    double zero_point_ph_s_m2_nm; /* magnitude-0 photon flux density */
    double throughput;        /* telescope + WFS optics + detector QE */
    double frame_time_s;

    /* EMCCD detector. */
    double em_gain;           /* mean electron multiplication */
    double read_noise_e;      /* rms at the output amplifier, electrons (after the gain) */
    double e_per_adu;         /* output electrons per ADU */
    double dark_e;            /* dark + CIC electrons per pixel per frame, before the gain */

    /* Calibration. */
    double push_nm;           /* push-pull amplitude per unit-RMS mode (linear range) */
    double svd_rcond;         /* singular values below rcond * s_max are discarded */
} pwfs_params;

/* The paper's configuration. */
void pwfs_params_default(pwfs_params *p);

/* Returns 0 when the parameters are consistent; otherwise writes one line naming the
 * offending parameter into err (size errlen) and returns -1. */
int pwfs_params_validate(const pwfs_params *p, char *err, size_t errlen);

/* Derived quantities. */
double pwfs_params_px_per_m(const pwfs_params *p);          /* pupil_px / diameter_m */
double pwfs_params_sim_per_det(const pwfs_params *p);       /* simulation px per detector px */
double pwfs_params_lambda_nm(const pwfs_params *p, int k);  /* centre of sub-band k */
double pwfs_params_collecting_area_m2(const pwfs_params *p);
/* Photons entering the pupil per frame for a guide star of this magnitude. */
double pwfs_params_photons(const pwfs_params *p, double magnitude);

/* Parses one "--name value" option (name without the dashes, '-' or '_' accepted).
 * Returns 1 if the name is a parameter (and value was valid), 0 if not a parameter,
 * -1 on a bad value (err filled). */
int pwfs_params_set(pwfs_params *p, const char *name, const char *value, char *err, size_t errlen);

/* Writes the parameters as the body of a JSON object (no braces), one "key": value per line,
 * each line prefixed with indent. */
void pwfs_params_write_json(const pwfs_params *p, FILE *f, const char *indent);

/* Iteration over the parameter table (for help text, JSON reading). */
int pwfs_params_count(void);
const char *pwfs_params_name(int i);
const char *pwfs_params_doc(int i);

#endif
