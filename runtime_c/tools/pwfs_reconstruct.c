/* pwfs-reconstruct --frames FRAMES.npy --out MODES.npy [--path cnn|slopes|frame|slopes_gc|hybrid|hybrid_gated] [--threads 1|2]
 *                  [--kernels auto|ref|avx2|avx512|avx512bf16] [--status-out STATUS.npy]
 * pwfs-reconstruct --info [--kernels ...]
 * Runs the built library (the model linked into libpwfsrec) over a stack of frames, uint16
 * [N, H, W] (or float32, through the float entry) and writes float32 [N, n_modes]. This is how
 * evaluation uses the exact C implementation. A bad frame stops the run with one line naming it
 * and exit status 2, nothing written; with --status-out its row is NaN instead and the int32
 * status of every frame is written there.
 * --info prints the linked model's identity as one JSON object on stdout (names and hashes as
 * docs/model-format.md defines them), so that a caller can tell what a binary computes without
 * the generated header it was built with. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pwfsrec_npy.h"
#include "pwfsrec.h"
#include "pwfsrec_kernels.h"

extern const pwfsrec_model PWFS_MODEL;
static const char *const PATH_NAME[PWFSREC_N_PATHS] = {"cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"};

static int usage(const char *msg, const char *arg)
{
    fprintf(stderr, "pwfs-reconstruct: %s%s\nusage: pwfs-reconstruct --frames F.npy --out M.npy "
                    "[--path cnn|slopes|frame|slopes_gc|hybrid|hybrid_gated] [--threads 1|2] [--kernels auto|ref|avx2|avx512|avx512bf16] "
                    "[--status-out S.npy]\n       pwfs-reconstruct --info [--kernels ...]\n", msg, arg ? arg : "");
    return 2;
}

/* s as a JSON string (null for NULL): the model name is the manifest's, any text. */
static void json_string(const char *s)
{
    if (!s) { fputs("null", stdout); return; }
    putchar('"');
    for (const unsigned char *p = (const unsigned char *)s; *p; p++) {
        if (*p == '"' || *p == '\\') printf("\\%c", *p);
        else if (*p < 0x20) printf("\\u%04x", *p);
        else putchar(*p);
    }
    putchar('"');
}

/* The identity of the linked model, and the kernels this CPU runs and the ones init picks for opt. */
static int print_info(const pwfsrec_model *m, const pwfsrec_options *opt)
{
    pwfsrec_options o = *opt;
    o.threads = 1;                      /* only the kernel choice is wanted: no worker */
    void *mem = NULL;
    if (posix_memalign(&mem, 64, pwfsrec_ctx_bytes(m)) != 0) { fprintf(stderr, "pwfs-reconstruct: out of memory\n"); return 2; }
    pwfsrec_ctx *ctx = mem;
    pwfsrec_status st = pwfsrec_init(ctx, pwfsrec_ctx_bytes(m), m, &o);
    if (st != PWFSREC_OK) { fprintf(stderr, "pwfs-reconstruct: init: %s\n", pwfsrec_status_string(st)); free(mem); return 2; }
    const char *selected = (ctx->info & PWFSREC_INFO_AVX512_BF16) ? "avx512bf16"
                         : (ctx->info & PWFSREC_INFO_AVX512) ? "avx512" : (ctx->info & PWFSREC_INFO_AVX2) ? "avx2" : "ref";
    pwfsrec_shutdown(ctx);
    free(mem);
    fputs("{\"model_name\": ", stdout);
    json_string(m->name);
    fputs(", \"model_sha256\": ", stdout);
    json_string(m->model_hash_hex);
    fputs(", \"calib_sha256\": ", stdout);
    json_string(m->calib_hash_hex);
    fputs(", \"build_hash\": ", stdout);
    json_string(m->hash_hex);
    fputs(", \"options\": ", stdout);
    json_string(m->options);
    printf(", \"abi\": %u, \"frame_h\": %d, \"frame_w\": %d, \"saturation_adu\": %u, \"paths\": {",
           (unsigned)m->abi, (int)m->frame_h, (int)m->frame_w, (unsigned)m->saturation_adu);
    for (int p = 0, first = 1; p < PWFSREC_N_PATHS; p++) {
        const int n = pwfsrec_n_modes(m, (pwfsrec_path)p);
        if (n == 0) continue;
        printf("%s\"%s\": %d", first ? "" : ", ", PATH_NAME[p], n);
        first = 0;
    }
    printf("}, \"kernels\": {\"cpu\": [\"ref\"%s%s%s], \"selected\": \"%s\"}}\n",
           pwfsrec_cpu_has_avx2() ? ", \"avx2\"" : "", pwfsrec_cpu_has_avx512() ? ", \"avx512\"" : "",
           pwfsrec_cpu_has_avx512_bf16() ? ", \"avx512bf16\"" : "", selected);
    return fflush(stdout) == 0 ? 0 : 2;
}

static const char *const OPTIONS[] = {"--frames", "--out", "--status-out", "--path", "--threads", "--kernels"};

int main(int argc, char **argv)
{
    const char *frames_path = NULL, *out_path = NULL, *status_path = NULL;
    int info = 0;
    pwfsrec_path path = PWFSREC_PATH_CNN;
    pwfsrec_options opt;
    pwfsrec_options_default(&opt);
    opt.idle = PWFSREC_IDLE_YIELD;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = (i + 1 < argc) ? argv[i + 1] : NULL;
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) { usage("reconstruct modes from frames", NULL); return 0; }
        if (!strcmp(a, "--info")) { info = 1; continue; }
        int known = 0;
        for (size_t k = 0; k < sizeof OPTIONS / sizeof OPTIONS[0]; k++) known |= !strcmp(a, OPTIONS[k]);
        if (!known) return usage("unknown option ", a);
        if (v == NULL) return usage("missing value after ", a);
        if (!strcmp(a, "--frames")) frames_path = v;
        else if (!strcmp(a, "--out")) out_path = v;
        else if (!strcmp(a, "--status-out")) status_path = v;
        else if (!strcmp(a, "--path")) {
            if (!strcmp(v, "cnn")) path = PWFSREC_PATH_CNN;
            else if (!strcmp(v, "slopes")) path = PWFSREC_PATH_SLOPES;
            else if (!strcmp(v, "frame")) path = PWFSREC_PATH_FRAME;
            else if (!strcmp(v, "slopes_gc")) path = PWFSREC_PATH_SLOPES_GC;
            else if (!strcmp(v, "hybrid")) path = PWFSREC_PATH_HYBRID;
            else if (!strcmp(v, "hybrid_gated")) path = PWFSREC_PATH_HYBRID_GATED;
            else return usage("--path must be cnn, slopes, frame, slopes_gc, hybrid or hybrid_gated", NULL);
        } else if (!strcmp(a, "--threads")) {
            if (strcmp(v, "1") && strcmp(v, "2")) return usage("--threads must be 1 or 2", NULL);
            opt.threads = atoi(v);
        } else if (!strcmp(a, "--kernels")) {
            if (!strcmp(v, "auto")) opt.kernels = PWFSREC_KERNELS_AUTO;
            else if (!strcmp(v, "ref")) opt.kernels = PWFSREC_KERNELS_REF;
            else if (!strcmp(v, "avx512")) opt.kernels = PWFSREC_KERNELS_AVX512;
            else if (!strcmp(v, "avx2")) opt.kernels = PWFSREC_KERNELS_AVX2;
            else if (!strcmp(v, "avx512bf16")) opt.kernels = PWFSREC_KERNELS_AVX512_BF16;
            else return usage("--kernels must be auto, ref, avx2, avx512 or avx512bf16", NULL);
        }
        i++;
    }
    const pwfsrec_model *m = &PWFS_MODEL;
    if (info) {
        if (frames_path || out_path || status_path) return usage("--info reads no frames and writes no file", NULL);
        return print_info(m, &opt);
    }
    if (!frames_path || !out_path) return usage("--frames and --out are required", NULL);
    const int n_modes = pwfsrec_n_modes(m, path);
    if (n_modes == 0) {
        fprintf(stderr, "pwfs-reconstruct: --path %s: %s\n", PATH_NAME[path], pwfsrec_status_string(PWFSREC_E_PATH));
        return 2;
    }
    char err[512];
    pwfsrec_npy_array fr;
    if (pwfsrec_npy_read(frames_path, &fr, err, sizeof err) != 0) { fprintf(stderr, "pwfs-reconstruct: %s\n", err); return 2; }
    const int is_f32 = !strcmp(fr.dtype, "<f4");
    if ((!is_f32 && strcmp(fr.dtype, "<u2")) || fr.ndim != 3 || fr.shape[1] != m->frame_h || fr.shape[2] != m->frame_w) {
        fprintf(stderr, "pwfs-reconstruct: %s: expected uint16 or float32 [N, %d, %d], got %s with %d dims\n",
                frames_path, m->frame_h, m->frame_w, fr.dtype, fr.ndim);
        return 2;
    }
    const int64_t n = fr.shape[0];
    const size_t npx = (size_t)m->frame_h * m->frame_w;
    void *mem = NULL;
    if (posix_memalign(&mem, 64, pwfsrec_ctx_bytes(m)) != 0) { fprintf(stderr, "pwfs-reconstruct: out of memory\n"); return 2; }
    pwfsrec_ctx *ctx = mem;
    pwfsrec_status st = pwfsrec_init(ctx, pwfsrec_ctx_bytes(m), m, &opt);
    if (st != PWFSREC_OK) { fprintf(stderr, "pwfs-reconstruct: init: %s\n", pwfsrec_status_string(st)); return 2; }
    float *modes = malloc((size_t)(n ? n : 1) * (size_t)n_modes * sizeof(float));
    int32_t *status = malloc((size_t)(n ? n : 1) * sizeof(int32_t));
    int rc = 0;
    for (int64_t i = 0; i < n && modes && status; i++) {
        float *row = modes + (size_t)i * n_modes;
        st = is_f32 ? pwfsrec_reconstruct_f32(ctx, m, path, (const float *)fr.data + (size_t)i * npx, row)
                    : pwfsrec_reconstruct(ctx, m, path, (const uint16_t *)fr.data + (size_t)i * npx, row);
        status[i] = (int32_t)st;
        if (st != PWFSREC_OK) {
            if (!status_path) {
                fprintf(stderr, "pwfs-reconstruct: %s: frame %lld: %s\n", frames_path, (long long)i, pwfsrec_status_string(st));
                rc = 2;
                break;
            }
            for (int k = 0; k < n_modes; k++) row[k] = NAN;
        }
    }
    pwfsrec_shutdown(ctx);
    if (rc == 0) {
        const int64_t shape[2] = {n, n_modes};
        if (pwfsrec_npy_write(out_path, "<f4", 2, shape, modes, 4, err, sizeof err) != 0 ||
            (status_path && pwfsrec_npy_write(status_path, "<i4", 1, shape, status, 4, err, sizeof err) != 0)) {
            fprintf(stderr, "pwfs-reconstruct: %s\n", err);
            rc = 2;
        }
    }
    free(modes); free(status); free(fr.data); free(mem);
    return rc;
}
