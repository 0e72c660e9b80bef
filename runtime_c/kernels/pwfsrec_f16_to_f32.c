/* Exact binary16 -> binary32 widening in portable C (every binary16 value, subnormals included,
 * is exactly representable in binary32). */
#include <string.h>

#include "pwfsrec_kernels.h"

float pwfsrec_f16_to_f32(uint16_t h)
{
    const uint32_t sign = (uint32_t)(h & 0x8000u) << 16;
    uint32_t exp = (h >> 10) & 0x1Fu, man = h & 0x3FFu, bits;
    if (exp == 0x1Fu) {
        bits = sign | 0x7F800000u | (man << 13);            /* Inf / NaN */
    } else if (exp != 0) {
        bits = sign | ((exp + 112u) << 23) | (man << 13);   /* normal: rebias 15 -> 127 */
    } else if (man == 0) {
        bits = sign;                                        /* +-0 */
    } else {                                                /* subnormal: normalise */
        exp = 113u;
        while ((man & 0x400u) == 0) { man <<= 1; exp--; }
        bits = sign | (exp << 23) | ((man & 0x3FFu) << 13);
    }
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}
