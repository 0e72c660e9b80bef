/* The slopes kernels (docs/arithmetic.md section 5) in every variant the CPU runs against the
 * reference, bit for bit: valid pixels at the frame's first and last index (the SIMD kernels gather
 * 32-bit words ending at each pixel, and read index 0 alone), every tail length of a 16-lane step,
 * 1 and 2 parts, and nothing written past 2 n_valid. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

#define H 13
#define W 11

typedef pwfsrec_status (*slopes_fn)(const pwfsrec_op *, const uint16_t *, float, float *, int, int);

static void check(int32_t nv, uint32_t seed)
{
    uint16_t *frame = malloc(sizeof(uint16_t) * H * W);   /* exactly the frame: overreads would show in ASan */
    int32_t *valid = malloc(sizeof(int32_t) * 4 * (size_t)nv);
    float *ref = malloc(sizeof(float) * 2 * (size_t)nv);
    for (int i = 0; i < H * W; i++) {
        seed = seed * 1664525u + 1013904223u;
        frame[i] = (uint16_t)(seed >> 16);
    }
    for (int32_t i = 0; i < 4 * nv; i++) {
        seed = seed * 1664525u + 1013904223u;
        valid[i] = (int32_t)((seed >> 8) % (H * W));
    }
    valid[0] = 0;                   /* the first pixel, in pupil 1 */
    valid[nv + nv / 2] = 0;         /* and in pupil 2 */
    valid[4 * nv - 1] = H * W - 1;  /* the last pixel */
    for (int32_t i = 0; i < 2 * nv; i++) ref[i] = (float)i * 0.37f - 3.0f;
    pwfsrec_op op;
    memset(&op, 0, sizeof op);
    op.type = PWFSREC_OP_PRE_SLOPES;
    op.u.pre.ref = ref;
    op.u.pre.valid = valid;
    op.u.pre.n_valid = nv;
    const float inv_n = 1.0f / 77777.0f;
    float *want = malloc(sizeof(float) * (2 * (size_t)nv + 16)), *got = malloc(sizeof(float) * (2 * (size_t)nv + 16));
    memset(want, 0x5a, sizeof(float) * (2 * (size_t)nv + 16));
    assert_int_equal(pwfsrec_slopes_u16_ref(&op, frame, inv_n, want, 0, 1), PWFSREC_OK);
    const struct { slopes_fn fn; int (*has)(void); const char *name; } v[] = {
        {pwfsrec_slopes_u16_avx2, pwfsrec_cpu_has_avx2, "avx2"},
        {pwfsrec_slopes_u16_avx512, pwfsrec_cpu_has_avx512, "avx512"},
    };
    for (size_t k = 0; k < sizeof v / sizeof v[0]; k++) {
        if (!v[k].has()) continue;
        for (int parts = 1; parts <= 2; parts++) {
            memset(got, 0x5a, sizeof(float) * (2 * (size_t)nv + 16));
            for (int p = 0; p < parts; p++) assert_int_equal(v[k].fn(&op, frame, inv_n, got, p, parts), PWFSREC_OK);
            if (memcmp(got, want, sizeof(float) * (2 * (size_t)nv + 16)) != 0)
                fail_msg("%s, n_valid %d, %d parts: differs from the reference", v[k].name, (int)nv, parts);
        }
    }
    free(frame), free(valid), free(ref), free(want), free(got);
}

static void test_slopes_variants(void **state)
{
    (void)state;
    for (int32_t nv = 1; nv <= 40; nv++) check(nv, 7u + (uint32_t)nv);
    check(2808, 99u);
}

int main(void)
{
    const struct CMUnitTest tests[] = {cmocka_unit_test(test_slopes_variants)};
    return cmocka_run_group_tests(tests, NULL, NULL);
}
