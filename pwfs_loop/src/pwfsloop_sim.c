/* pwfsloop_sim.c: a flat C interface to sim_ref's frame chain for the closed-loop harness (pwfs_loop/).
 * It strings together exactly what `pwfs-sim frame` does (sim_ref/src/frame_cmd.c): load the
 * calibration, build the modulated polychromatic pyramid, one noiseless frame from an OPD map, and
 * the EMCCD exposure at a magnitude with the noise stream keyed by (seed, index). Only opaque handles
 * and plain arrays cross it, so the Python side (pwfs_loop/wfs.py, ctypes) never mirrors sim_ref's
 * structs. Linked with sim_ref's objects into build/lib/libpwfsloop_sim.so (pwfs_loop/loop.mk). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "calibration.h"
#include "detector.h"
#include "pyramid.h"
#include "rng.h"

typedef struct {
    pwfs_calibration cal;
    pwfs_pyramid *py;
    pwfs_pyramid_work *w;
} pwfsloop_sim;

/* Loads the calibration DIR and sets up the optics; NULL with one line in err on failure.
 * Not thread-safe (FFTW planning): create handles from one thread. */
void *pwfsloop_sim_new(const char *dir, int monochromatic, char *err, size_t errlen)
{
    pwfsloop_sim *s = calloc(1, sizeof *s);
    if (!s) {
        snprintf(err, errlen, "out of memory");
        return NULL;
    }
    if (pwfs_calibration_load(dir, 0, &s->cal, err, errlen)) {
        free(s);
        return NULL;
    }
    s->py = pwfs_pyramid_new(&s->cal.p, s->cal.pupil, s->cal.p.mod_radius_ld, monochromatic, err, errlen);
    s->w = s->py ? pwfs_pyramid_work_new(s->py) : NULL;
    if (!s->w) {
        if (s->py) snprintf(err, errlen, "out of memory");
        pwfs_pyramid_free(s->py);
        pwfs_calibration_free(&s->cal);
        free(s);
        return NULL;
    }
    return s;
}

void pwfsloop_sim_free(void *h)
{
    pwfsloop_sim *s = h;
    if (!s) return;
    pwfs_pyramid_work_free(s->w);
    pwfs_pyramid_free(s->py);
    pwfs_calibration_free(&s->cal);
    free(s);
}

/* geometry[0..3] = pupil_px, detector_px, n_modes, n_valid */
void pwfsloop_sim_geometry(const void *h, int geometry[4])
{
    const pwfsloop_sim *s = h;
    geometry[0] = s->cal.p.pupil_px;
    geometry[1] = s->cal.p.detector_px;
    geometry[2] = s->cal.p.n_modes;
    geometry[3] = s->cal.n_valid;
}

/* The calibration's fingerprint (16 hex digits + NUL). */
void pwfsloop_sim_id(const void *h, char out[17])
{
    const pwfsloop_sim *s = h;
    memcpy(out, s->cal.id, 17);
}

double pwfsloop_sim_photons(const void *h, double magnitude)
{
    const pwfsloop_sim *s = h;
    return pwfs_params_photons(&s->cal.p, magnitude);
}

/* frame[detector_px^2]: fractions of the entering photons, from opd_nm[pupil_px^2]. One handle per
 * thread (each holds its own work arrays). */
void pwfsloop_sim_frame(void *h, const double *opd_nm, float *frame)
{
    pwfsloop_sim *s = h;
    pwfs_pyramid_frame(s->py, s->w, opd_nm, frame);
}

/* EMCCD exposure of a noiseless frame at `photons` entering photons, noise stream (seed, index):
 * with index 0 it is `pwfs-sim frame --magnitude M --seed S`. */
void pwfsloop_sim_expose(const void *h, const float *frame_frac, double photons, unsigned long long seed,
                         unsigned long long index, uint16_t *adu)
{
    const pwfsloop_sim *s = h;
    pwfs_rng rng;
    pwfs_rng_init(&rng, (uint64_t)seed, (uint64_t)index, PWFS_STREAM_NOISE);
    pwfs_detector_expose(&s->cal.p, frame_frac, s->cal.p.detector_px * s->cal.p.detector_px, photons, &rng, adu);
}

/* The same exposure with one noise stream per pixel, keyed by (seed, index, pixel): common random
 * numbers for paired loops. Poisson and gamma sampling by rejection draw a number of uniforms that
 * depends on the photon count, so with one stream per frame a change in one pixel's count shifts
 * the noise of every pixel after it. Two loops whose residuals differ slightly then see unrelated
 * noise from then on, and their Strehl ratios differ by the noise of the mean rather than by what
 * their reconstructors do. With one stream per pixel, pixels whose mean counts agree (nearly all,
 * when the residuals are close) draw the same electrons, and two loops that reach the same state
 * stay together. Each pixel's distribution is the same as with pwfsloop_sim_expose. */
void pwfsloop_sim_expose_per_pixel(const void *h, const float *frame_frac, double photons,
                                   unsigned long long seed, unsigned long long index, uint16_t *adu)
{
    const pwfsloop_sim *s = h;
    const int n = s->cal.p.detector_px * s->cal.p.detector_px;
    for (int i = 0; i < n; i++) {
        pwfs_rng rng;
        pwfs_rng_init(&rng, (uint64_t)seed, (uint64_t)index * (uint64_t)n + (uint64_t)i, PWFS_STREAM_PIXEL_NOISE);
        pwfs_detector_expose(&s->cal.p, frame_frac + i, 1, photons, &rng, adu + i);
    }
}
