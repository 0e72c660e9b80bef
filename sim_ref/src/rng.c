#include "rng.h"

#include <math.h>

/* splitmix64: turns (seed, index, stream) into well-mixed, independent xoshiro states. */
static uint64_t splitmix64(uint64_t *x)
{
    uint64_t z = (*x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

void pwfs_rng_init(pwfs_rng *r, uint64_t seed, uint64_t index, uint64_t stream)
{
    uint64_t x = seed;
    uint64_t h = splitmix64(&x);
    x = h ^ (index * 0xD1B54A32D192ED03ULL);
    h = splitmix64(&x);
    x = h ^ (stream * 0xABC98388FB8FAC03ULL + 0x8CB92BA72F3D8DD7ULL);
    for (int i = 0; i < 4; i++) r->s[i] = splitmix64(&x);
}

static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

uint64_t pwfs_rng_next(pwfs_rng *r)
{
    uint64_t *s = r->s;
    const uint64_t result = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

double pwfs_rng_uniform(pwfs_rng *r)
{
    /* 53 random bits, offset by half a step so 0 and 1 never occur (logs stay finite). */
    return ((double)(pwfs_rng_next(r) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
}

double pwfs_rng_normal(pwfs_rng *r)
{
    /* Box-Muller, one value per call: stateless, so a stream's draws depend only on their order. */
    const double two_pi = 6.283185307179586476925;
    double u1 = pwfs_rng_uniform(r), u2 = pwfs_rng_uniform(r);
    return sqrt(-2.0 * log(u1)) * cos(two_pi * u2);
}

double pwfs_rng_gamma(pwfs_rng *r, double shape)
{
    if (shape < 1.0) {
        /* Boost: Gamma(a) = Gamma(a + 1) U^(1/a). */
        double u = pwfs_rng_uniform(r);
        return pwfs_rng_gamma(r, shape + 1.0) * pow(u, 1.0 / shape);
    }
    /* Marsaglia & Tsang (2000). */
    const double d = shape - 1.0 / 3.0, c = 1.0 / sqrt(9.0 * d);
    for (;;) {
        double x, v;
        do {
            x = pwfs_rng_normal(r);
            v = 1.0 + c * x;
        } while (v <= 0.0);
        v = v * v * v;
        double u = pwfs_rng_uniform(r);
        if (u < 1.0 - 0.0331 * x * x * x * x) return d * v;
        if (log(u) < 0.5 * x * x + d * (1.0 - v + log(v))) return d * v;
    }
}

/* ln(k!) without lgamma, which writes the global signgam and so races between threads: exact sums
 * below 64, Stirling's series above (truncation < 1e-16 relative there). */
static double log_factorial(double k)
{
    if (k < 64) {
        double s = 0;
        for (int i = 2; i <= (int)k; i++) s += log((double)i);
        return s;
    }
    const double half_log_two_pi = 0.91893853320467274178;
    const double k2 = k * k;
    return (k + 0.5) * log(k) - k + half_log_two_pi +
           (1.0 / 12.0 - (1.0 / 360.0 - 1.0 / (1260.0 * k2)) / k2) / k;
}

uint32_t pwfs_rng_poisson(pwfs_rng *r, double mean)
{
    if (!(mean > 0.0)) return 0;
    if (mean < 10.0) {
        /* Inversion by sequential search: exact, and cheap at the few photons per pixel of faint stars. */
        double u = pwfs_rng_uniform(r), p = exp(-mean), cdf = p;
        uint32_t k = 0;
        while (u > cdf && k < 1000) {
            k++;
            p *= mean / k;
            cdf += p;
        }
        return k;
    }
    /* Hoermann (1993) transformed rejection with squeeze (PTRS), exact for mean >= 10. */
    const double smu = sqrt(mean), b = 0.931 + 2.53 * smu, a = -0.059 + 0.02483 * b;
    const double inv_alpha = 1.1239 + 1.1328 / (b - 3.4), vr = 0.9277 - 3.6224 / (b - 2.0);
    const double log_mean = log(mean);
    for (;;) {
        double u = pwfs_rng_uniform(r) - 0.5, v = pwfs_rng_uniform(r);
        double us = 0.5 - fabs(u);
        double k = floor((2.0 * a / us + b) * u + mean + 0.43);
        if (us >= 0.07 && v <= vr) return (uint32_t)k;
        if (k < 0.0 || (us < 0.013 && v > us)) continue;
        if (log(v) + log(inv_alpha) - log(a / (us * us) + b) <=
            -mean + k * log_mean - log_factorial(k))
            return (uint32_t)k;
    }
}
