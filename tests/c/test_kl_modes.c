/* KL modes (sim_ref/src/kl_modes.c) on a reduced grid: the orthonormality contract (also after the
 * float32 rounding they are stored with), ordering, piston-freedom, and the low orders being the
 * expected aberrations. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kl_modes.h"
#include "params.h"
#include "pupil.h"

typedef struct {
    pwfs_params p;
    uint8_t *mask;
    int n_pup;
    double *modes; /* [n_modes][n_pup] */
    double *var;
    double *ramp_x, *ramp_y, *focus; /* unit-RMS, piston-free reference maps on the pupil */
} kl_fixture;

static void small_params(pwfs_params *p)
{
    pwfs_params_default(p);
    /* Small enough for a few seconds; 4 px per actuator pitch keeps the IFs well sampled. */
    p->pupil_px = 44;
    p->dm_act_across = 16;
    p->n_modes = 100;
    p->kl_oversample = 4;
}

static double pupil_mean(const double *a, const double *b, int n)
{
    double s = 0;
    for (int k = 0; k < n; k++) s += a[k] * b[k];
    return s / n;
}

/* Removes piston and scales to unit RMS over the pupil. */
static void normalise(double *m, int n)
{
    double mean = 0;
    for (int k = 0; k < n; k++) mean += m[k];
    mean /= n;
    for (int k = 0; k < n; k++) m[k] -= mean;
    const double rms = sqrt(pupil_mean(m, m, n));
    for (int k = 0; k < n; k++) m[k] /= rms;
}

static int setup(void **state)
{
    kl_fixture *f = calloc(1, sizeof *f);
    if (!f) return -1;
    small_params(&f->p);
    const int P = f->p.pupil_px;
    f->mask = malloc((size_t)P * P);
    f->n_pup = pwfs_pupil_mask(&f->p, f->mask);
    const int n = f->n_pup, nm = f->p.n_modes;
    f->modes = malloc((size_t)nm * n * sizeof *f->modes);
    f->var = malloc((size_t)nm * sizeof *f->var);
    f->ramp_x = malloc((size_t)n * sizeof(double));
    f->ramp_y = malloc((size_t)n * sizeof(double));
    f->focus = malloc((size_t)n * sizeof(double));
    if (!f->mask || !f->modes || !f->var || !f->ramp_x || !f->ramp_y || !f->focus) return -1;
    int k = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) {
            if (!f->mask[r * P + c]) continue;
            const double x = c + 0.5 - 0.5 * P, y = r + 0.5 - 0.5 * P;
            f->ramp_x[k] = x;
            f->ramp_y[k] = y;
            f->focus[k] = x * x + y * y;
            k++;
        }
    normalise(f->ramp_x, n);
    normalise(f->ramp_y, n);
    normalise(f->focus, n);
    char err[256] = "";
    if (pwfs_kl_modes(&f->p, f->mask, f->modes, f->var, err, sizeof err) != 0) {
        fprintf(stderr, "pwfs_kl_modes: %s\n", err);
        return -1;
    }
    *state = f;
    return 0;
}

static int teardown(void **state)
{
    kl_fixture *f = *state;
    if (!f) return 0;
    free(f->mask);
    free(f->modes);
    free(f->var);
    free(f->ramp_x);
    free(f->ramp_y);
    free(f->focus);
    free(f);
    return 0;
}

static double gram_error(const double *m, int nm, int n)
{
    double worst = 0;
    for (int i = 0; i < nm; i++)
        for (int j = 0; j <= i; j++) {
            const double g = pupil_mean(m + (size_t)i * n, m + (size_t)j * n, n);
            const double e = fabs(g - (i == j ? 1.0 : 0.0));
            if (e > worst) worst = e;
        }
    return worst;
}

static void test_orthonormal(void **state)
{
    kl_fixture *f = *state;
    const int nm = f->p.n_modes, n = f->n_pup;
    const double e64 = gram_error(f->modes, nm, n);
    /* Stored as float32: the Gram of the rounded values, accumulated in double. */
    double *r32 = malloc((size_t)nm * n * sizeof *r32);
    assert_non_null(r32);
    for (size_t k = 0; k < (size_t)nm * n; k++) r32[k] = (double)(float)f->modes[k];
    const double e32 = gram_error(r32, nm, n);
    free(r32);
    print_message("max|G - I|: double %.3g, float32 %.3g\n", e64, e32);
    assert_true(e64 < 1e-6);
    assert_true(e32 < 1e-6);
}

static void test_variances(void **state)
{
    kl_fixture *f = *state;
    for (int i = 0; i < f->p.n_modes; i++) {
        assert_true(f->var[i] > 0);
        if (i > 0) assert_true(f->var[i] <= f->var[i - 1]);
    }
    print_message("variances (rad^2, r0 = 1 m): %.4g %.4g %.4g %.4g %.4g ... %.4g\n", f->var[0],
                  f->var[1], f->var[2], f->var[3], f->var[4], f->var[f->p.n_modes - 1]);
    /* Tip/tilt hold most of the turbulence: far above focus/astigmatism. */
    assert_true(f->var[1] > 5 * f->var[2]);
}

static void test_piston_free(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup;
    for (int i = 0; i < f->p.n_modes; i++) {
        double mean = 0;
        for (int k = 0; k < n; k++) mean += f->modes[(size_t)i * n + k];
        assert_true(fabs(mean / n) < 1e-9);
    }
}

static void test_tip_tilt(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup;
    for (int i = 0; i < 2; i++) {
        const double *m = f->modes + (size_t)i * n;
        const double px = pupil_mean(m, f->ramp_x, n), py = pupil_mean(m, f->ramp_y, n);
        print_message("mode %d: x-ramp %.4f, y-ramp %.4f\n", i, px, py);
        assert_true(px * px + py * py > 0.98);
    }
    /* The degenerate pair is rotated to x then y. */
    const double p0x = pupil_mean(f->modes, f->ramp_x, n);
    const double p1y = pupil_mean(f->modes + n, f->ramp_y, n);
    assert_true(p0x * p0x > 0.98);
    assert_true(p1y * p1y > 0.98);
}

static void test_focus(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup;
    double best = 0;
    for (int i = 2; i <= 4; i++) {
        const double pf = pupil_mean(f->modes + (size_t)i * n, f->focus, n);
        if (pf * pf > best) best = pf * pf;
        /* Neither tip nor tilt leaks into the second radial order. */
        const double px = pupil_mean(f->modes + (size_t)i * n, f->ramp_x, n);
        const double py = pupil_mean(f->modes + (size_t)i * n, f->ramp_y, n);
        assert_true(px * px + py * py < 1e-6);
    }
    print_message("best focus projection^2 among modes 2-4: %.4f\n", best);
    assert_true(best > 0.9);
}

static void test_sign_rule(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup;
    for (int i = 0; i < f->p.n_modes; i++) {
        const double *m = f->modes + (size_t)i * n;
        double amax = 0;
        for (int k = 0; k < n; k++)
            if (fabs(m[k]) > amax) amax = fabs(m[k]);
        /* Ties (symmetric modes) are settled by the first near-largest sample. */
        int k = 0;
        while (fabs(m[k]) < (1 - 1e-6) * amax) k++;
        assert_true(m[k] > 0);
    }
}

static void test_deterministic(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup, nm = f->p.n_modes;
    double *m2 = malloc((size_t)nm * n * sizeof *m2), *v2 = malloc((size_t)nm * sizeof *v2);
    assert_non_null(m2);
    assert_non_null(v2);
    char err[256] = "";
    assert_int_equal(pwfs_kl_modes(&f->p, f->mask, m2, v2, err, sizeof err), 0);
    /* Same library and thread count: identical up to BLAS-reduction-order noise. */
    double dm = 0, dv = 0;
    for (size_t k = 0; k < (size_t)nm * n; k++) dm = fmax(dm, fabs(m2[k] - f->modes[k]));
    for (int i = 0; i < nm; i++) dv = fmax(dv, fabs(v2[i] - f->var[i]) / f->var[i]);
    free(m2);
    free(v2);
    assert_true(dm < 1e-6);
    assert_true(dv < 1e-9);
}

/* Mirror parity of m under x -> -x (axis 0) or y -> -y (axis 1): +1 even, -1 odd, 0 neither
 * (to 1e-6 of the unit RMS). */
static int mirror_parity(const kl_fixture *f, const double *m, int axis)
{
    const int P = f->p.pupil_px;
    int *idx = malloc((size_t)P * P * sizeof *idx);
    assert_non_null(idx);
    int k = 0;
    for (int q = 0; q < P * P; q++) idx[q] = f->mask[q] ? k++ : -1;
    double de = 0, dodd = 0;
    k = 0;
    for (int r = 0; r < P; r++)
        for (int c = 0; c < P; c++) {
            if (!f->mask[(size_t)r * P + c]) continue;
            const int q = axis == 0 ? r * P + (P - 1 - c) : (P - 1 - r) * P + c;
            assert_true(idx[q] >= 0);
            de = fmax(de, fabs(m[k] - m[idx[q]]));
            dodd = fmax(dodd, fabs(m[k] + m[idx[q]]));
            k++;
        }
    free(idx);
    return de < 1e-6 ? 1 : dodd < 1e-6 ? -1 : 0;
}

/* Every exactly degenerate pair (the square grid's 2-D representation: odd azimuthal order) is
 * split into the mode odd in x / even in y, then the one even in x / odd in y, so the basis does not
 * depend on the eigensolver's arbitrary rotation. The non-degenerate modes are mirror eigenvectors
 * by symmetry alone, which checks that the parity test itself is meaningful. */
static void test_degenerate_pairs_canonical(void **state)
{
    kl_fixture *f = *state;
    const int n = f->n_pup, nm = f->p.n_modes;
    int pairs = 0;
    for (int i = 0; i < nm; i++) {
        const double *m = f->modes + (size_t)i * n;
        const int sx = mirror_parity(f, m, 0), sy = mirror_parity(f, m, 1);
        assert_true(sx != 0 && sy != 0);
        if (i + 1 < nm && fabs(f->var[i] - f->var[i + 1]) <= 1e-9 * f->var[i]) {
            const double *m1 = m + n;
            assert_int_equal(sx, -1);
            assert_int_equal(sy, 1);
            assert_int_equal(mirror_parity(f, m1, 0), 1);
            assert_int_equal(mirror_parity(f, m1, 1), -1);
            pairs++;
            i++;
        }
    }
    print_message("degenerate pairs among %d modes: %d\n", nm, pairs);
    assert_true(pairs >= 10); /* tip/tilt, coma, trefoil... all come in pairs */
}

static void test_too_many_modes(void **state)
{
    (void)state;
    pwfs_params p;
    small_params(&p);
    p.dm_act_across = 5; /* at most 25 actuators */
    p.n_modes = 40;
    const int P = p.pupil_px;
    uint8_t *mask = malloc((size_t)P * P);
    assert_non_null(mask);
    const int n = pwfs_pupil_mask(&p, mask);
    double *modes = malloc((size_t)p.n_modes * n * sizeof *modes);
    double *var = malloc((size_t)p.n_modes * sizeof *var);
    assert_non_null(modes);
    assert_non_null(var);
    char err[256] = "";
    assert_int_equal(pwfs_kl_modes(&p, mask, modes, var, err, sizeof err), -1);
    assert_true(strlen(err) > 0);
    assert_null(strchr(err, '\n'));
    assert_non_null(strstr(err, "n_modes"));
    print_message("error: %s\n", err);
    free(mask);
    free(modes);
    free(var);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_orthonormal),   cmocka_unit_test(test_variances),
        cmocka_unit_test(test_piston_free),   cmocka_unit_test(test_tip_tilt),
        cmocka_unit_test(test_focus),         cmocka_unit_test(test_sign_rule),
        cmocka_unit_test(test_deterministic), cmocka_unit_test(test_degenerate_pairs_canonical),
        cmocka_unit_test(test_too_many_modes),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
