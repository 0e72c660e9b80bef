/* The channel-group walk every SIMD conv kernel shares: the output channels in the generator's
 * greedy groups of 8, 4, 2 and 1 (pwfs_codegen/layout.py), each group over this part's tiles
 * [t0, t1) as multi-tile blocks first, then the left-over tiles one by one, the group's weights
 * following the previous group's (`taps` weight elements per output channel). It calls the
 * including file's conv_tiles_<NC>_<NT>(a, x, out, wg, [ws,] c0, t0, t1), so each kernel file keeps
 * only its own inner loop. Internal. */
#ifndef PWFSREC_CONV_GROUPS_H
#define PWFSREC_CONV_GROUPS_H

/* AVX-512 blocks: 8 channels x 3 tiles, 4 x 4, 2 x 8, 1 x 8 (24, 16, 16 and 8 zmm accumulators) */
#define PWFSREC_CONV_GROUPS_AVX512(a, x, out, wg, taps, t0, t1)                                    \
    do {                                                                                         \
        int32_t c0_ = 0, left_ = (a)->cout;                                                      \
        for (int32_t g_ = 8; g_ >= 1; g_ /= 2) {                                                 \
            while (left_ >= g_) {                                                                \
                int32_t t_ = (t0);                                                               \
                switch (g_) {                                                                    \
                case 8:  conv_tiles_8_3(a, x, out, wg, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 3 * 3; \
                         conv_tiles_8_1(a, x, out, wg, c0_, t_, t1); break;                     \
                case 4:  conv_tiles_4_4(a, x, out, wg, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 4 * 4; \
                         conv_tiles_4_1(a, x, out, wg, c0_, t_, t1); break;                     \
                case 2:  conv_tiles_2_8(a, x, out, wg, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 8 * 8; \
                         conv_tiles_2_1(a, x, out, wg, c0_, t_, t1); break;                     \
                default: conv_tiles_1_8(a, x, out, wg, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 8 * 8; \
                         conv_tiles_1_1(a, x, out, wg, c0_, t_, t1); break;                     \
                }                                                                                \
                (wg) += (size_t)(taps) * g_;                                                     \
                c0_ += g_;                                                                       \
                left_ -= g_;                                                                     \
            }                                                                                    \
        }                                                                                        \
    } while (0)

/* AVX2 blocks (8 ymm accumulators per pass): the 8-channel group as two 4-channel passes of one
 * tile each (weight stride 8), 4 x 1, 2 x 2, 1 x 4; ws = the group's weight stride */
#define PWFSREC_CONV_GROUPS_AVX2(a, x, out, wg, taps, t0, t1)                                      \
    do {                                                                                         \
        int32_t c0_ = 0, left_ = (a)->cout;                                                      \
        for (int32_t g_ = 8; g_ >= 1; g_ /= 2) {                                                 \
            while (left_ >= g_) {                                                                \
                int32_t t_ = (t0);                                                               \
                switch (g_) {                                                                    \
                case 8:  conv_tiles_4_1(a, x, out, wg, 8, c0_, t0, t1);          /* channels 0..3 */ \
                         conv_tiles_4_1(a, x, out, (wg) + 4, 8, c0_ + 4, t0, t1); /* channels 4..7 */ \
                         break;                                                                  \
                case 4:  conv_tiles_4_1(a, x, out, wg, 4, c0_, t0, t1); break;                   \
                case 2:  conv_tiles_2_2(a, x, out, wg, 2, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 2 * 2; \
                         conv_tiles_2_1(a, x, out, wg, 2, c0_, t_, t1); break;                  \
                default: conv_tiles_1_4(a, x, out, wg, 1, c0_, t_, t1); t_ = (t0) + ((t1) - (t0)) / 4 * 4; \
                         conv_tiles_1_1(a, x, out, wg, 1, c0_, t_, t1); break;                  \
                }                                                                                \
                (wg) += (size_t)(taps) * g_;                                                     \
                c0_ += g_;                                                                       \
                left_ -= g_;                                                                     \
            }                                                                                    \
        }                                                                                        \
    } while (0)

/* The blocks each ISA's kernels instantiate: M(NC, NT) defines conv_tiles_<NC>_<NT> */
#define PWFSREC_CONV_BLOCKS_AVX512(M) M(8, 3) M(4, 4) M(2, 8) M(1, 8) M(8, 1) M(4, 1) M(2, 1) M(1, 1)
#define PWFSREC_CONV_BLOCKS_AVX2(M) M(4, 1) M(2, 2) M(2, 1) M(1, 4) M(1, 1)

/* `call` with MXCSR's FTZ (bit 15) and DAZ (bit 6) set, the caller's MXCSR restored after: the bf16
 * convs' FMA kernels. `call` must be a function the compiler does not inline (the writes of MXCSR
 * do not order the arithmetic around them). Needs <immintrin.h>. */
#define PWFSREC_WITH_FTZ_DAZ(call)                                                                 \
    do {                                                                                         \
        const unsigned int csr_ = _mm_getcsr();                                                  \
        _mm_setcsr(csr_ | 0x8040u);                                                              \
        call;                                                                                    \
        _mm_setcsr(csr_);                                                                        \
    } while (0)

#endif
