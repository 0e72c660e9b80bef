/* c99-run-part --dir GOLDEN_DIR
 *
 * An integrator with threads of its own, linked against the plain-C99 core alone
 * (libpwfsrec_c99.a: no POSIX layer): two threads of this program call pwfsrec_run_part with part
 * 0 and part 1 for every golden frame of every path, raw and float, and must give the golden
 * model's bits and statuses (pwfs_codegen/golden.py, the vectors in GOLDEN_DIR) and leave the output
 * untouched on error; so must one thread with a threads = 1 context, through pwfsrec_run_part and
 * through pwfsrec_reconstruct(_f32). Without the POSIX layer,
 * init refuses the worker (PWFSREC_E_THREAD) and does not lock or pin, and reconstruct on a
 * two-part context without a worker is PWFSREC_E_ARG. The threads here are this program's: the
 * library below it starts none. Exit status 0 only when every check passes. */
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pwfsrec.h"
#include "pwfsrec_npy.h"

extern const pwfsrec_model PWFS_MODEL;
#define MODEL (&PWFS_MODEL)

static const char *const PATH_NAMES[PWFSREC_N_PATHS] = {"cnn", "slopes", "frame", "slopes_gc", "hybrid", "hybrid_gated"};
static const uint32_t SENTINEL = 0x7FC0DEADu;   /* a NaN pattern no output has */
static int g_fail;

#define CHECK(cond, ...) do { if (!(cond)) { fprintf(stderr, "c99-run-part: " __VA_ARGS__); fputc('\n', stderr); g_fail = 1; } } while (0)

static pwfsrec_ctx *new_ctx(const pwfsrec_options *o, pwfsrec_status *st)
{
    /* plain malloc: the context needs no more than its struct's alignment (init aligns the workspace) */
    pwfsrec_ctx *c = malloc(pwfsrec_ctx_bytes(MODEL));
    *st = c ? pwfsrec_init(c, pwfsrec_ctx_bytes(MODEL), MODEL, o) : PWFSREC_E_NULL;
    if (*st != PWFSREC_OK) { free(c); return NULL; }
    return c;
}

/* One part's run over every frame of one (path, input kind), as the integrator's thread would. */
typedef struct {
    pwfsrec_ctx *ctx;
    pwfsrec_path path;
    const void *frames;
    int is_f32;
    int64_t n;
    size_t frame_bytes;
    int n_modes, part;
    int whole;                /* 1: pwfsrec_reconstruct(_f32) instead of run_part (threads = 1) */
    uint32_t *out;            /* [n][n_modes] */
    int32_t *status;          /* [n] */
} job;

static void *run_frames(void *arg)
{
    job *j = arg;
    for (int64_t i = 0; i < j->n; i++) {
        const void *f = (const char *)j->frames + i * j->frame_bytes;
        float *modes = (float *)(j->out + i * j->n_modes);
        j->status[i] = (int32_t)(!j->whole ? pwfsrec_run_part(j->ctx, MODEL, j->path, f, j->is_f32, modes, j->part)
                                 : j->is_f32 ? pwfsrec_reconstruct_f32(j->ctx, MODEL, j->path, f, modes)
                                             : pwfsrec_reconstruct(j->ctx, MODEL, j->path, f, modes));
    }
    return NULL;
}

static int load(const char *dir, const char *name, pwfsrec_npy_array *a)
{
    char path[4096], err[512];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    if (pwfsrec_npy_read(path, a, err, sizeof err) == 0) return 0;
    CHECK(0, "%s", err);
    return -1;
}

static void check_path(const char *dir, pwfsrec_path path, int is_f32, pwfsrec_ctx *two, pwfsrec_ctx *one, long *frames)
{
    const char *kind = is_f32 ? "f32" : "u16";
    char name[256];
    pwfsrec_npy_array fr = {0}, ex = {0}, stx = {0};
    snprintf(name, sizeof name, "frames_%s.npy", kind);
    if (load(dir, name, &fr)) goto done;
    snprintf(name, sizeof name, "expected_%s_%s.npy", PATH_NAMES[path], kind);
    if (load(dir, name, &ex)) goto done;
    snprintf(name, sizeof name, "status_%s_%s.npy", PATH_NAMES[path], kind);
    if (load(dir, name, &stx)) goto done;
    const int n_modes = pwfsrec_n_modes(MODEL, path);
    const int64_t n = fr.shape[0];
    if (ex.ndim != 2 || ex.shape[0] != n || ex.shape[1] != n_modes || stx.count != (size_t)n) {
        CHECK(0, "%s %s: the golden arrays do not match the model", PATH_NAMES[path], kind);
        goto done;
    }
    const size_t cells = (size_t)n * (size_t)n_modes;
    uint32_t *out = malloc(cells * sizeof *out);
    int32_t *st0 = malloc((size_t)n * sizeof *st0), *st1 = malloc((size_t)n * sizeof *st1);
    /* run 0: two threads, run_part; 1: one thread, run_part; 2: one thread, reconstruct */
    for (int run = 0; run < 3; run++) {
        const int threads = run == 0 ? 2 : 1;
        for (size_t k = 0; k < cells; k++) out[k] = SENTINEL;
        job j0 = {threads == 2 ? two : one, path, fr.data, is_f32, n,
                  (size_t)MODEL->frame_h * MODEL->frame_w * (is_f32 ? sizeof(float) : sizeof(uint16_t)),
                  n_modes, 0, run == 2, out, st0};
        job j1 = j0;
        j1.part = 1;
        j1.status = st1;
        pthread_t t;
        /* part 1 on a thread of ours, part 0 on this one; each goes from frame to frame on its own */
        if (threads == 2 && pthread_create(&t, NULL, run_frames, &j1) != 0) {
            CHECK(0, "pthread_create");       /* part 0 alone would wait at the first barrier for ever */
            break;
        }
        run_frames(&j0);
        if (threads == 2) pthread_join(t, NULL);
        for (int64_t i = 0; i < n; i++) {
            const int32_t want = ((const int32_t *)stx.data)[i];
            const uint32_t *o = out + i * n_modes, *e = (const uint32_t *)ex.data + i * n_modes;
            CHECK(st0[i] == want && (threads == 1 || st1[i] == want), "%s %s run %d frame %lld: status %d/%d, golden %d",
                  PATH_NAMES[path], kind, run, (long long)i, (int)st0[i], threads == 2 ? (int)st1[i] : -1, (int)want);
            for (int k = 0; k < n_modes; k++)
                if (o[k] != (want == PWFSREC_OK ? e[k] : SENTINEL)) {
                    CHECK(0, "%s %s run %d frame %lld: mode %d bits %08x, want %08x", PATH_NAMES[path], kind,
                          run, (long long)i, k, (unsigned)o[k], (unsigned)(want == PWFSREC_OK ? e[k] : SENTINEL));
                    break;
                }
        }
        *frames += (long)n;
    }
    free(out); free(st0); free(st1);
done:
    free(fr.data); free(ex.data); free(stx.data);
}

int main(int argc, char **argv)
{
    if (argc != 3 || strcmp(argv[1], "--dir") != 0) {
        fprintf(stderr, "usage: c99-run-part --dir GOLDEN_DIR\n");
        return 2;
    }
    pwfsrec_options o;
    pwfsrec_status st;
    pwfsrec_options_default(&o);           /* threads = 2 with the worker: the POSIX layer's */
    CHECK(new_ctx(&o, &st) == NULL && st == PWFSREC_E_THREAD, "init with start_worker: %d, want E_THREAD", (int)st);
    o.start_worker = 0;
    o.lock_memory = 1;
    o.caller_cpu = 0;
    pwfsrec_ctx *two = new_ctx(&o, &st);
    CHECK(two != NULL, "init threads=2 start_worker=0: %s", pwfsrec_status_string(st));
    o.threads = 1;
    pwfsrec_ctx *one = new_ctx(&o, &st);
    CHECK(one != NULL, "init threads=1: %s", pwfsrec_status_string(st));
    if (!two || !one) return 1;
    const unsigned platform = PWFSREC_INFO_WORKER_PINNED | PWFSREC_INFO_MEMORY_LOCKED | PWFSREC_INFO_SCHED_FIFO;
    CHECK((two->info & platform) == 0 && (one->info & platform) == 0, "info %#x: no layer locked or pinned", two->info);

    static uint16_t frame[1 << 16];
    float modes[4096];
    CHECK(pwfsrec_reconstruct(two, MODEL, PWFSREC_PATH_CNN, frame, modes) == PWFSREC_E_ARG, "reconstruct without a worker");
    CHECK(pwfsrec_run_part(one, MODEL, PWFSREC_PATH_CNN, frame, 0, modes, 1) == PWFSREC_E_ARG, "part 1 of threads=1");

    long frames = 0;
    int paths = 0;
    for (int p = 0; p < PWFSREC_N_PATHS; p++) {
        if (pwfsrec_n_modes(MODEL, (pwfsrec_path)p) == 0) continue;
        paths++;
        for (int is_f32 = 0; is_f32 <= 1; is_f32++) check_path(argv[2], (pwfsrec_path)p, is_f32, two, one, &frames);
    }
    CHECK(pwfsrec_shutdown(two) == PWFSREC_OK && pwfsrec_shutdown(one) == PWFSREC_OK, "shutdown");
    free(two);
    free(one);
    if (g_fail) return 1;
    printf("c99-run-part: %d paths, %ld frames with the golden bits and statuses on the core alone "
           "(run_part on 2 caller threads and on 1, reconstruct on 1)\n", paths, frames);
    return 0;
}
