/* Random streams: reproducible per (seed, index, stream), and the distributions the detector
 * model relies on have the right first two moments. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>
#include <math.h>
#include "rng.h"

static void test_streams_reproducible_and_distinct(void **state)
{
    (void)state;
    pwfs_rng a, b, c;
    pwfs_rng_init(&a, 7, 123, 0);
    pwfs_rng_init(&b, 7, 123, 0);
    pwfs_rng_init(&c, 7, 124, 0);
    int same_ab = 1, same_ac = 0;
    for (int i = 0; i < 100; i++) {
        uint64_t x = pwfs_rng_next(&a), y = pwfs_rng_next(&b), z = pwfs_rng_next(&c);
        same_ab &= x == y;
        same_ac += x == z;
    }
    assert_true(same_ab);
    assert_int_equal(same_ac, 0);
}

static void moments(double *m, double *v, int n, double (*draw)(pwfs_rng *, double), double arg)
{
    pwfs_rng r;
    pwfs_rng_init(&r, 1, 2, 3);
    double s = 0, ss = 0;
    for (int i = 0; i < n; i++) {
        double x = draw(&r, arg);
        s += x;
        ss += x * x;
    }
    *m = s / n;
    *v = ss / n - *m * *m;
}

static double draw_poisson(pwfs_rng *r, double mean) { return pwfs_rng_poisson(r, mean); }
static double draw_gamma(pwfs_rng *r, double shape) { return pwfs_rng_gamma(r, shape); }
static double draw_normal(pwfs_rng *r, double unused)
{
    (void)unused;
    return pwfs_rng_normal(r);
}

static void test_poisson_moments(void **state)
{
    (void)state;
    /* Both branches: inversion (< 10) and PTRS (>= 10). Tolerances are ~5 standard errors. */
    const double means[] = {0.05, 2.0, 9.5, 10.0, 37.0, 1500.0};
    const int n = 200000;
    for (size_t k = 0; k < sizeof means / sizeof means[0]; k++) {
        double m, v, mu = means[k];
        moments(&m, &v, n, draw_poisson, mu);
        assert_true(fabs(m - mu) < 5 * sqrt(mu / n));
        assert_true(fabs(v / mu - 1) < 5 * sqrt(2.0 / n) + 0.01);
    }
}

static void test_gamma_moments(void **state)
{
    (void)state;
    const double shapes[] = {0.5, 1.0, 3.0, 40.0};
    const int n = 200000;
    for (size_t k = 0; k < sizeof shapes / sizeof shapes[0]; k++) {
        double m, v, a = shapes[k];
        moments(&m, &v, n, draw_gamma, a);
        assert_true(fabs(m - a) < 5 * sqrt(a / n));
        assert_true(fabs(v / a - 1) < 0.03);
    }
}

static void test_normal_moments(void **state)
{
    (void)state;
    double m, v;
    moments(&m, &v, 400000, draw_normal, 0);
    assert_true(fabs(m) < 0.01);
    assert_true(fabs(v - 1) < 0.01);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_streams_reproducible_and_distinct),
        cmocka_unit_test(test_poisson_moments),
        cmocka_unit_test(test_gamma_moments),
        cmocka_unit_test(test_normal_moments),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
