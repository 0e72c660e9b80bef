#include "phase_screen.h"

#include <complex.h>
#include <fftw3.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

struct pwfs_screen {
    int P, M;            /* pupil grid, screen grid (M = oversize * P) */
    double *amplitude;   /* sqrt(PSD) on the M x M FFT grid, 0 at f = 0 */
    const uint8_t *mask;
    int n_pup;
    fftw_plan plan;      /* in-place inverse FFT, executed on per-thread buffers */
};

pwfs_screen *pwfs_screen_new(const pwfs_params *p, const uint8_t *mask, char *err, size_t errlen)
{
    pwfs_screen *s = calloc(1, sizeof *s);
    if (!s) {
        snprintf(err, errlen, "out of memory (phase screen)");
        return NULL;
    }
    s->P = p->pupil_px;
    s->M = p->screen_oversize * p->pupil_px;
    s->mask = mask;
    for (int i = 0; i < s->P * s->P; i++) s->n_pup += mask[i];
    const int M = s->M;
    s->amplitude = malloc((size_t)M * M * sizeof *s->amplitude);
    fftw_complex *tmp = fftw_alloc_complex((size_t)M * M);
    if (!s->amplitude || !tmp) {
        fftw_free(tmp);
        pwfs_screen_free(s);
        snprintf(err, errlen, "out of memory (phase screen)");
        return NULL;
    }
    /* Frequencies in cycles per screen; the absolute scale is irrelevant since each map is rescaled
     * to its drawn RMS. */
    for (int ky = 0; ky < M; ky++) {
        const double fy = ky < M / 2 ? ky : ky - M;
        for (int kx = 0; kx < M; kx++) {
            const double fx = kx < M / 2 ? kx : kx - M;
            const double f2 = fx * fx + fy * fy;
            s->amplitude[(size_t)ky * M + kx] = f2 > 0 ? pow(f2, -0.25 * p->fvalue) : 0.0;
        }
    }
    s->plan = fftw_plan_dft_2d(M, M, tmp, tmp, FFTW_BACKWARD, FFTW_ESTIMATE);
    fftw_free(tmp);
    return s;
}

void pwfs_screen_free(pwfs_screen *s)
{
    if (!s) return;
    if (s->plan) fftw_destroy_plan(s->plan);
    free(s->amplitude);
    free(s);
}

void *pwfs_screen_work_new(const pwfs_screen *s)
{
    return fftw_alloc_complex((size_t)s->M * s->M);
}

void pwfs_screen_work_free(void *work) { fftw_free(work); }

void pwfs_screen_draw(const pwfs_screen *s, void *work, pwfs_rng *rng, double rms_nm, double *opd_nm)
{
    const int M = s->M, P = s->P;
    double complex *buf = work;
    for (size_t i = 0; i < (size_t)M * M; i++) {
        const double re = pwfs_rng_normal(rng), im = pwfs_rng_normal(rng);
        buf[i] = s->amplitude[i] * (re + I * im);
    }
    fftw_execute_dft(s->plan, (fftw_complex *)buf, (fftw_complex *)buf);
    /* The real part of a complex Gaussian field with this PSD is a real field with the same PSD. */
    double sum = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) {
            const double v = creal(buf[(size_t)r * M + c]);
            opd_nm[r * P + c] = v;
            if (s->mask[r * P + c]) sum += v;
        }
    const double mean = sum / s->n_pup;
    double ss = 0;
    for (int i = 0; i < P * P; i++) {
        if (s->mask[i]) {
            opd_nm[i] -= mean;
            ss += opd_nm[i] * opd_nm[i];
        } else {
            opd_nm[i] = 0.0;
        }
    }
    const double scale = ss > 0 ? rms_nm / sqrt(ss / s->n_pup) : 0.0;
    for (int i = 0; i < P * P; i++) opd_nm[i] *= scale;
}
