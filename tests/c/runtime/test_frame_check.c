/* The frame check (docs/arithmetic.md section 3, steps 1-2) in every variant: the SIMD kernels must
 * give the reference's verdict and its exact integer total on every length (tails of each vector
 * width, the 32,768- and 65,536-pixel flush boundaries), at the saturation threshold exactly, with
 * totals beyond 2^32, and with thresholds no uint16 pixel can reach. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "pwfsrec_kernels.h"

typedef pwfsrec_status (*check_fn)(const uint16_t *, int32_t, uint32_t, uint64_t *);

static int n_variants(check_fn v[3])
{
    int n = 0;
    if (pwfsrec_cpu_has_avx512()) v[n++] = pwfsrec_frame_check_u16_avx512;
    if (pwfsrec_cpu_has_avx2()) v[n++] = pwfsrec_frame_check_u16_avx2;
    return n;
}

/* every variant against the reference on frame[0..n) */
static void agree(const uint16_t *frame, int32_t n, uint32_t sat)
{
    uint64_t want = 12345, got;
    const pwfsrec_status ws = pwfsrec_frame_check_u16(frame, n, sat, &want);
    check_fn v[3];
    const int nv = n_variants(v);
    for (int i = 0; i < nv; i++) {
        got = 12345;
        const pwfsrec_status gs = v[i](frame, n, sat, &got);
        assert_int_equal(gs, ws);
        assert_true(got == want);       /* the total is written only on success, else left alone */
    }
}

static uint32_t lcg(uint32_t *s)
{
    *s = *s * 1664525u + 1013904223u;
    return *s >> 8;
}

static void test_lengths_and_random_values(void **state)
{
    (void)state;
    enum { N = 70000 };
    uint16_t *f = malloc(N * sizeof *f);
    assert_non_null(f);
    uint32_t s = 7;
    for (int i = 0; i < N; i++) f[i] = (uint16_t)(lcg(&s) & 0xFFFF);
    static const int32_t lengths[] = {1, 2, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 19600, 32767, 32768,
                                      32769, 65535, 65536, 65537, N};
    for (size_t k = 0; k < sizeof lengths / sizeof lengths[0]; k++) {
        agree(f, lengths[k], 70000u);                 /* nothing saturates: totals */
        agree(f + 3, lengths[k] - 3 > 0 ? lengths[k] - 3 : 1, 70000u);   /* unaligned start */
    }
    free(f);
}

static void test_totals_beyond_32_bits(void **state)
{
    (void)state;
    enum { N = 70000 };
    uint16_t *f = malloc(N * sizeof *f);
    assert_non_null(f);
    for (int i = 0; i < N; i++) f[i] = 65535;
    uint64_t t = 0;
    assert_int_equal(pwfsrec_frame_check_u16(f, N, 65536u, &t), PWFSREC_OK);
    assert_true(t == 65535ull * N);                   /* 4.6e9 > 2^32 */
    agree(f, N, 65536u);
    agree(f, N, 65535u);                              /* every pixel at the threshold: saturated */
    free(f);
}

static void test_threshold_exactly(void **state)
{
    (void)state;
    uint16_t f[1000];
    for (int i = 0; i < 1000; i++) f[i] = (uint16_t)(100 + i % 50);
    for (int pos = 0; pos < 1000; pos += 37) {       /* one pixel at / below the threshold, anywhere */
        const uint16_t keep = f[pos];
        f[pos] = 60000;
        agree(f, 1000, 60000u);                       /* == threshold: saturated */
        agree(f, 1000, 60001u);                       /* one below: fine */
        agree(f, pos + 1, 60000u);                    /* as the last pixel of a tail */
        f[pos] = keep;
    }
    agree(f, 1000, 0u);                               /* threshold 0: everything saturates */
    uint64_t t;
    assert_int_equal(pwfsrec_frame_check_u16(f, 1000, 0u, &t), PWFSREC_E_SATURATED);
}

static void test_no_flux_and_bad_arguments(void **state)
{
    (void)state;
    uint16_t z[100];
    memset(z, 0, sizeof z);
    uint64_t t = 5;
    assert_int_equal(pwfsrec_frame_check_u16(z, 100, 65535u, &t), PWFSREC_E_NO_FLUX);
    agree(z, 100, 65535u);
    check_fn v[3];
    const int nv = n_variants(v);
    for (int i = 0; i < nv; i++) {
        assert_int_equal(v[i](NULL, 100, 65535u, &t), PWFSREC_E_ARG);
        assert_int_equal(v[i](z, 0, 65535u, &t), PWFSREC_E_ARG);
        assert_int_equal(v[i](z, 100, 65535u, NULL), PWFSREC_E_ARG);
    }
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_lengths_and_random_values),
        cmocka_unit_test(test_totals_beyond_32_bits),
        cmocka_unit_test(test_threshold_exactly),
        cmocka_unit_test(test_no_flux_and_bad_arguments),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
