/* Pyramid optics on a reduced grid: flux conservation, four equal pupil images for a flat
 * wavefront, the sign convention of docs/optics.md, the fixed-angle modulation, and the inverse FFT
 * that skips the rows the field stop blanks giving the bits of the unpruned one. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>
#include <math.h>
#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif
#include <stdlib.h>
#include <string.h>
#include "pupil.h"
#include "pyramid.h"
#include "slopes.h"

static void small_params(pwfs_params *p)
{
    pwfs_params_default(p);
    p->pupil_px = 48;
    p->pupil_det_px = 16;
    p->detector_px = 40;
    p->pupil_offset_det_px = 10;
    p->fft_px = 120;
    /* The reduced grid holds +/-24 lambda/D of focal field: no stop unless a test sets one. */
    p->field_stop_ld = 0;
}

typedef struct {
    pwfs_params p;
    uint8_t mask[48 * 48];
    double opd[48 * 48];
    float frame[40 * 40];
} fixture;

static void run(fixture *f, int mono)
{
    char err[256];
    pwfs_pyramid *py = pwfs_pyramid_new(&f->p, f->mask, f->p.mod_radius_ld, mono, err, sizeof err);
    assert_non_null(py);
    pwfs_pyramid_work *w = pwfs_pyramid_work_new(py);
    assert_non_null(w);
    pwfs_pyramid_frame(py, w, f->opd, f->frame);
    pwfs_pyramid_work_free(w);
    pwfs_pyramid_free(py);
}

static double image_flux(const fixture *f, int k)
{
    int r0, c0;
    pwfs_pupil_image_origin(&f->p, k, &r0, &c0);
    double s = 0;
    for (int r = 0; r < f->p.pupil_det_px; r++)
        for (int c = 0; c < f->p.pupil_det_px; c++) s += f->frame[(r0 + r) * f->p.detector_px + c0 + c];
    return s;
}

static void test_flat_four_equal_images(void **state)
{
    (void)state;
    fixture *f = calloc(1, sizeof *f);
    small_params(&f->p);
    pwfs_pupil_mask(&f->p, f->mask);
    run(f, 0);
    double total = 0;
    for (int i = 0; i < 40 * 40; i++) total += f->frame[i];
    /* All entering light is in the FFT plane; almost all of it reaches the detector. */
    assert_true(total <= 1.0 + 1e-5);
    assert_true(total > 0.97);
    double flux[4], mean = 0;
    for (int k = 0; k < 4; k++) mean += (flux[k] = image_flux(f, k)) / 4;
    for (int k = 0; k < 4; k++) assert_true(fabs(flux[k] / mean - 1) < 1e-4);
    /* Most of the light is inside the four pupil squares. */
    assert_true(4 * mean > 0.9 * total);
    free(f);
}

static void test_tip_sign(void **state)
{
    (void)state;
    fixture *f = calloc(1, sizeof *f);
    small_params(&f->p);
    pwfs_pupil_mask(&f->p, f->mask);
    /* 20 nm RMS-ish ramp increasing with x (columns). */
    for (int r = 0; r < 48; r++)
        for (int c = 0; c < 48; c++) f->opd[r * 48 + c] = f->mask[r * 48 + c] ? 1.5 * (c - 23.5) : 0;
    run(f, 1);
    const double i1 = image_flux(f, 0), i2 = image_flux(f, 1), i3 = image_flux(f, 2), i4 = image_flux(f, 3);
    const double sx = (i1 + i4 - i2 - i3) / (i1 + i2 + i3 + i4);
    const double sy = (i1 + i2 - i3 - i4) / (i1 + i2 + i3 + i4);
    /* Geometric-optics model of the modulated pyramid for a tilt alpha < r (both in lambda/D):
     * Sx = (2/pi) asin(alpha / r). Here alpha = 1.5 nm/px * 48 px / 750 nm = 0.096, r = 3. */
    const double alpha = 1.5 * 48 / 750.0, expected = 2 / M_PI * asin(alpha / 3.0);
    print_message("sx = %g (geometric model %g), sy = %g\n", sx, expected, sy);
    assert_true(sx > 0);
    assert_true(fabs(sx / expected - 1) < 0.1);
    assert_true(fabs(sy) < 1e-4);
    free(f);
}

static void test_monochromatic_equals_zero_bandwidth(void **state)
{
    (void)state;
    fixture *a = calloc(1, sizeof *a), *b = calloc(1, sizeof *b);
    small_params(&a->p);
    pwfs_pupil_mask(&a->p, a->mask);
    for (int i = 0; i < 48 * 48; i++) a->opd[i] = a->mask[i] ? 40.0 * sin(0.37 * i) : 0;
    *b = *a;
    b->p.n_lambda = 1;
    run(a, 1);
    run(b, 0);
    for (int i = 0; i < 40 * 40; i++) assert_true(fabs(a->frame[i] - b->frame[i]) <= 1e-7 * (1 + fabs(a->frame[i])));
    free(a);
    free(b);
}

static void test_modulation_points_scale_with_wavelength(void **state)
{
    (void)state;
    pwfs_params p;
    small_params(&p);
    uint8_t mask[48 * 48];
    pwfs_pupil_mask(&p, mask);
    char err[256];
    pwfs_pyramid *py = pwfs_pyramid_new(&p, mask, 3.0, 0, err, sizeof err);
    assert_non_null(py);
    assert_int_equal(pwfs_pyramid_n_lambda(py), 3);
    /* 3 lambda0/D at 650, 750, 850 nm: 3.46, 3, 2.65 lambda/D -> 4 ceil(2 pi r / 4) points. */
    assert_int_equal(pwfs_pyramid_n_points(py, 0), 24);
    assert_int_equal(pwfs_pyramid_n_points(py, 1), 20);
    assert_int_equal(pwfs_pyramid_n_points(py, 2), 20);
    assert_true(fabs(pwfs_pyramid_lambda_nm(py, 0) - 650) < 1e-9);
    pwfs_pyramid_free(py);
}

static double frame_sum(const fixture *f)
{
    double total = 0;
    for (int i = 0; i < 40 * 40; i++) total += f->frame[i];
    return total;
}

static void test_field_stop_blocks_light_beyond_it(void **state)
{
    (void)state;
    fixture *f = calloc(1, sizeof *f);
    small_params(&f->p);
    pwfs_pupil_mask(&f->p, f->mask);
    /* A 12 lambda0/D tilt (12 waves of OPD across D at 750 nm): through a 16 lambda0/D stop (radius 8)
     * it is blocked, without a stop it is transmitted. */
    for (int r = 0; r < 48; r++)
        for (int c = 0; c < 48; c++)
            f->opd[r * 48 + c] = f->mask[r * 48 + c] ? 12 * 750.0 * (c - 23.5) / 48 : 0;
    run(f, 1);
    const double open = frame_sum(f);
    f->p.field_stop_ld = 16;
    run(f, 1);
    const double stopped = frame_sum(f);
    f->p.field_stop_ld = 40;
    run(f, 1);
    const double wide = frame_sum(f);
    print_message("on-detector flux: no stop %.4f, 16 lambda/D stop %.4f, 40 lambda/D stop %.4f\n",
                  open, stopped, wide);
    assert_true(open > 0.95);
    assert_true(stopped < 0.02);
    assert_true(wide > 0.9);
    free(f);
}

static void test_rejects_too_small_fft(void **state)
{
    (void)state;
    pwfs_params p;
    small_params(&p);
    p.fft_px = 100; /* the detector spans 40 * 3 = 120 simulation px */
    char err[256];
    assert_int_equal(pwfs_params_validate(&p, err, sizeof err), -1);
}

static float *frame_with(pwfs_pyramid *py, pwfs_pyramid_work *w, const double *opd, int D, pwfs_inverse_form form)
{
    float *f = malloc((size_t)D * D * sizeof *f);
    assert_non_null(f);
    pwfs_pyramid_set_inverse_form(py, form);
    pwfs_pyramid_frame(py, w, opd, f);
    return f;
}

/* One frame of a random-ish wavefront in the three inverse forms: the pruned one gives the bytes of
 * the unpruned one on any CPU, and the plain 2-D plan's to rounding (the same bytes where FFTW factors
 * both alike: reported, not required). */
static void assert_pruned_equals_full(pwfs_params *p)
{
    char err[256];
    assert_int_equal(pwfs_params_validate(p, err, sizeof err), 0);
    const int P = p->pupil_px, D = p->detector_px;
    uint8_t *mask = malloc((size_t)P * P);
    double *opd = malloc((size_t)P * P * sizeof *opd);
    assert_true(mask && opd);
    pwfs_pupil_mask(p, mask);
    for (int i = 0; i < P * P; i++) opd[i] = mask[i] ? 120.0 * sin(0.37 * i) + 60.0 * cos(0.011 * i * i) : 0;
    pwfs_pyramid *py = pwfs_pyramid_new(p, mask, p->mod_radius_ld, 0, err, sizeof err);
    assert_non_null(py);
    pwfs_pyramid_work *w = pwfs_pyramid_work_new(py);
    assert_non_null(w);
    float *a = frame_with(py, w, opd, D, PWFS_INVERSE_PRUNED);
    float *b = frame_with(py, w, opd, D, PWFS_INVERSE_ALL_ROWS);
    float *c = frame_with(py, w, opd, D, PWFS_INVERSE_PLAIN_2D);
    double total = 0, peak = 0, dmax = 0;
    for (int i = 0; i < D * D; i++) {
        total += a[i];
        peak = fmax(peak, fabs(a[i]));
        dmax = fmax(dmax, fabs((double)a[i] - c[i]));
    }
    print_message("N = %d, stop %.1f lambda/D: on-detector flux %.4f; against the 2-D plan %s (max diff %.3g "
                  "of a peak %.3g)\n", p->fft_px, p->field_stop_ld, total,
                  memcmp(a, c, (size_t)D * D * sizeof *a) ? "to rounding" : "identical", dmax, peak);
    assert_true(total > 0.5);
    assert_memory_equal(a, b, (size_t)D * D * sizeof *a);
    assert_true(dmax <= 1e-5 * peak);
    pwfs_pyramid_work_free(w);
    pwfs_pyramid_free(py);
    free(mask);
    free(opd);
    free(a);
    free(b);
    free(c);
}

static void test_pruned_inverse_same_bits_as_full(void **state)
{
    (void)state;
    pwfs_params p;
    /* The paper's grid and stop (432 px, 103.4 lambda/D: 32-48 % of the rows blanked, by wavelength). */
    pwfs_params_default(&p);
    assert_pruned_equals_full(&p);
    /* The reduced grid with a stop of 16 lambda/D (radius 20 of 120 px). */
    small_params(&p);
    p.field_stop_ld = 16;
    assert_pruned_equals_full(&p);
    /* An odd grid: every other row of the output is not SIMD-aligned (the row_out path). */
    small_params(&p);
    p.pupil_px = 49;
    p.fft_px = 121;
    p.detector_px = 38;
    p.pupil_offset_det_px = 9;
    p.field_stop_ld = 16;
    assert_pruned_equals_full(&p);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_flat_four_equal_images),
        cmocka_unit_test(test_tip_sign),
        cmocka_unit_test(test_monochromatic_equals_zero_bandwidth),
        cmocka_unit_test(test_modulation_points_scale_with_wavelength),
        cmocka_unit_test(test_field_stop_blocks_light_beyond_it),
        cmocka_unit_test(test_rejects_too_small_fft),
        cmocka_unit_test(test_pruned_inverse_same_bits_as_full),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
