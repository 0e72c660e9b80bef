/* .npy round trips, rejection of bad files, and atomic writes. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>
#include "npy.h"

static void test_round_trip_all_dtypes(void **state)
{
    (void)state;
    char err[256], path[64];
    snprintf(path, sizeof path, "/tmp/test_npy_%ld.npy", (long)getpid());
    const size_t shape[3] = {2, 3, 5};
    double d[30];
    for (int i = 0; i < 30; i++) d[i] = i * 0.25 - 3;
    const npy_dtype types[] = {NPY_U8, NPY_U16, NPY_I32, NPY_F32, NPY_F64};
    for (size_t t = 0; t < 5; t++) {
        unsigned char buf[240];
        for (int i = 0; i < 30; i++) {
            switch (types[t]) {
            case NPY_U8: buf[i] = (unsigned char)i; break;
            case NPY_U16: ((uint16_t *)(void *)buf)[i] = (uint16_t)(i * 1000); break;
            case NPY_I32: ((int32_t *)(void *)buf)[i] = -i * 7; break;
            case NPY_F32: ((float *)(void *)buf)[i] = (float)d[i]; break;
            case NPY_F64: ((double *)(void *)buf)[i] = d[i]; break;
            }
        }
        assert_int_equal(npy_write(path, types[t], 3, shape, buf, err, sizeof err), 0);
        npy_array a;
        assert_int_equal(npy_read(path, &a, err, sizeof err), 0);
        assert_int_equal(a.dtype, types[t]);
        assert_int_equal(a.ndim, 3);
        assert_int_equal(a.shape[0], 2);
        assert_int_equal(a.shape[2], 5);
        assert_memory_equal(a.data, buf, 30 * npy_dtype_size(types[t]));
        npy_free(&a);
    }
    /* Header padded so data starts on a 64-byte boundary, as NumPy writes it. */
    FILE *f = fopen(path, "rb");
    assert_non_null(f);
    fseek(f, 0, SEEK_END);
    assert_int_equal((ftell(f) - 30 * 8) % 64, 0);
    fclose(f);
    remove(path);
}

static void test_rejects_bad_files(void **state)
{
    (void)state;
    char err[256], path[64];
    snprintf(path, sizeof path, "/tmp/test_npy_bad_%ld.npy", (long)getpid());
    FILE *f = fopen(path, "wb");
    fputs("not a numpy file at all", f);
    fclose(f);
    npy_array a;
    assert_int_equal(npy_read(path, &a, err, sizeof err), -1);
    assert_non_null(strstr(err, "not a valid .npy"));
    /* Truncated data. */
    const size_t shape[1] = {100};
    float x[100] = {0};
    assert_int_equal(npy_write(path, NPY_F32, 1, shape, x, err, sizeof err), 0);
    assert_int_equal(truncate(path, 200), 0);
    assert_int_equal(npy_read(path, &a, err, sizeof err), -1);
    assert_non_null(strstr(err, "truncated"));
    /* Wrong shape for the caller. */
    assert_int_equal(npy_write(path, NPY_F32, 1, shape, x, err, sizeof err), 0);
    const size_t want[2] = {10, 10};
    double *d = NULL;
    assert_int_equal(npy_read_as_f64(path, 2, want, &d, err, sizeof err), -1);
    assert_null(d);
    remove(path);
    assert_int_equal(npy_read("/nonexistent/x.npy", &a, err, sizeof err), -1);
}

static void test_failed_write_leaves_nothing(void **state)
{
    (void)state;
    char err[256];
    const size_t shape[1] = {4};
    float x[4] = {1, 2, 3, 4};
    assert_int_equal(npy_write("/nonexistent-dir/x.npy", NPY_F32, 1, shape, x, err, sizeof err), -1);
    assert_true(access("/nonexistent-dir/x.npy", F_OK) != 0);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_round_trip_all_dtypes),
        cmocka_unit_test(test_rejects_bad_files),
        cmocka_unit_test(test_failed_write_leaves_nothing),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
