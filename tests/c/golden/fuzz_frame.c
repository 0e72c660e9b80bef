/* libFuzzer target on the frame-input path: arbitrary bytes become a uint16 frame and a float frame
 * (zero-padded or truncated to the model's size) and go through every path with both kernel
 * variants. Invariants: the status is a known code; on PWFSREC_OK every mode is finite; on error
 * the output is untouched. Built with clang -fsanitize=fuzzer,address,undefined. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "pwfsrec.h"

extern const pwfsrec_model PWFS_MODEL;

static pwfsrec_ctx *ctx[2];
static float out[4096];

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    const pwfsrec_model *m = &PWFS_MODEL;
    const size_t npx = (size_t)m->frame_h * m->frame_w;
    if (ctx[0] == NULL) {
        for (int k = 0; k < 2; k++) {
            if (posix_memalign((void **)&ctx[k], 64, pwfsrec_ctx_bytes(m)) != 0) abort();
            pwfsrec_options o;
            pwfsrec_options_default(&o);
            o.threads = 1;
            o.kernels = k ? PWFSREC_KERNELS_AUTO : PWFSREC_KERNELS_REF;
            if (pwfsrec_init(ctx[k], pwfsrec_ctx_bytes(m), m, &o) != PWFSREC_OK) abort();
        }
    }
    static uint16_t fu[1 << 16];
    static float ff[1 << 16];
    if (npx > sizeof fu / sizeof fu[0]) abort();
    memset(fu, 0, npx * sizeof fu[0]);
    memset(ff, 0, npx * sizeof ff[0]);
    memcpy(fu, data, size < npx * 2 ? size : npx * 2);
    memcpy(ff, data, size < npx * 4 ? size : npx * 4);
    for (int k = 0; k < 2; k++) {
        for (int p = 0; p < 3; p++) {
            const int n = pwfsrec_n_modes(m, (pwfsrec_path)p);
            if (n == 0 || n > 4096) continue;
            for (int f32 = 0; f32 < 2; f32++) {
                for (int i = 0; i < n; i++) out[i] = 7.0f;
                const pwfsrec_status st = f32 ? pwfsrec_reconstruct_f32(ctx[k], m, (pwfsrec_path)p, ff, out)
                                              : pwfsrec_reconstruct(ctx[k], m, (pwfsrec_path)p, fu, out);
                if (st != PWFSREC_OK && st != PWFSREC_E_SATURATED && st != PWFSREC_E_NO_FLUX &&
                    st != PWFSREC_E_NONFINITE_INPUT && st != PWFSREC_E_NONFINITE_OUTPUT) abort();
                for (int i = 0; i < n; i++) {
                    if (st == PWFSREC_OK && !isfinite(out[i])) abort();
                    if (st != PWFSREC_OK && out[i] != 7.0f) abort();
                }
            }
        }
    }
    return 0;
}
