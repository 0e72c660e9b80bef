/* Wavefront maps: exact RMS, no piston, zero outside the pupil, reproducible per stream. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>
#include <math.h>
#include <stdlib.h>
#include "phase_screen.h"
#include "pupil.h"

static void test_rms_piston_support(void **state)
{
    (void)state;
    pwfs_params p;
    pwfs_params_default(&p);
    p.pupil_px = 64;
    uint8_t mask[64 * 64];
    const int n_pup = pwfs_pupil_mask(&p, mask);
    char err[256];
    pwfs_screen *s = pwfs_screen_new(&p, mask, err, sizeof err);
    assert_non_null(s);
    void *w = pwfs_screen_work_new(s);
    double opd[64 * 64], opd2[64 * 64];
    pwfs_rng r;
    pwfs_rng_init(&r, 5, 9, PWFS_STREAM_WAVEFRONT);
    pwfs_screen_draw(s, w, &r, 123.0, opd);
    double sum = 0, ss = 0;
    for (int i = 0; i < 64 * 64; i++) {
        if (!mask[i]) assert_true(opd[i] == 0.0);
        sum += opd[i];
        ss += opd[i] * opd[i];
    }
    assert_true(fabs(sum / n_pup) < 1e-9);
    assert_true(fabs(sqrt(ss / n_pup) - 123.0) < 1e-9);
    pwfs_rng_init(&r, 5, 9, PWFS_STREAM_WAVEFRONT);
    pwfs_screen_draw(s, w, &r, 123.0, opd2);
    assert_memory_equal(opd, opd2, sizeof opd);
    pwfs_screen_work_free(w);
    pwfs_screen_free(s);
}

int main(void)
{
    const struct CMUnitTest tests[] = {cmocka_unit_test(test_rms_piston_support)};
    return cmocka_run_group_tests(tests, NULL, NULL);
}
