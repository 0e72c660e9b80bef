#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>
#include "commands.h"

double pwfs_now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

int pwfs_default_threads(void)
{
    long n = sysconf(_SC_NPROCESSORS_ONLN);
    return n < 1 ? 1 : n > 64 ? 64 : (int)n;
}

int pwfs_parse_int(const char *flag, const char *s, long min, long max, long *out, char *err,
                   size_t errlen)
{
    char *end;
    errno = 0;
    long v = s ? strtol(s, &end, 10) : 0;
    if (!s || end == s || *end || errno || v < min || v > max) {
        snprintf(err, errlen, "%s expects an integer in [%ld, %ld], got '%s'", flag, min, max,
                 s ? s : "");
        return -1;
    }
    *out = v;
    return 0;
}

int pwfs_parse_double(const char *flag, const char *s, double *out, char *err, size_t errlen)
{
    char *end;
    double v = s ? strtod(s, &end) : 0;
    if (!s || end == s || *end || !isfinite(v)) {
        snprintf(err, errlen, "%s expects a number, got '%s'", flag, s ? s : "");
        return -1;
    }
    *out = v;
    return 0;
}
