/* `pwfs-sim dataset` and `pwfs-sim noise`: frames, true coefficients and the linear reconstructor's
 * output. Frame g (global index) draws its map from stream (seed, g, 0), or takes map g of --maps,
 * and its detector noise from (seed, g, 1), so thread count and shard split never change a byte. */
#include <cblas.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "calibration.h"
#include "commands.h"
#include "detector.h"
#include "metadata.h"
#include "npy.h"
#include "opd_maps.h"
#include "outdir.h"
#include "parallel.h"
#include "phase_screen.h"
#include "pyramid.h"
#include "rng.h"
#include "slopes.h"

typedef struct {
    const pwfs_calibration *cal;
    const pwfs_params *p;       /* calibration params with the dataset's overrides */
    const pwfs_pyramid *py;     /* NULL for `noise` */
    const pwfs_screen *screen;  /* NULL with --maps */
    const pwfs_opd_maps *given; /* --maps, else NULL */
    uint64_t seed;
    long first;                 /* global index of local frame 0 */
    int noisy;
    double photons;
    int npix, ns, nm, P2;
    /* per thread */
    void **screen_work;
    pwfs_pyramid_work **py_work;
    double **opd;
    float **opd_pup, **frac, **fbuf, **slopes;
    /* outputs, by local frame index */
    uint16_t *frames;
    float *noiseless;           /* [n][npix]: written (dataset) or read (noise) */
    float *maps;                /* optional [n][P2] */
    float *coeffs, *rms, *rss, *flux, *linear;
} ds_job;

/* Detector noise and the linear reconstructor, shared by `dataset` and `noise`. */
static void expose_and_reconstruct(ds_job *j, int t, long local, const float *frac)
{
    const long g = j->first + local;
    const float *signal = frac;
    if (j->noisy) {
        pwfs_rng rng;
        pwfs_rng_init(&rng, j->seed, (uint64_t)g, PWFS_STREAM_NOISE);
        uint16_t *adu = j->frames + (size_t)local * j->npix;
        pwfs_detector_expose(j->p, frac, j->npix, j->photons, &rng, adu);
        for (int i = 0; i < j->npix; i++) j->fbuf[t][i] = adu[i];
        signal = j->fbuf[t];
    }
    pwfs_slopes(j->cal->valid, j->cal->n_valid, signal, j->cal->ref_slopes, j->slopes[t]);
    cblas_sgemv(CblasRowMajor, CblasNoTrans, j->nm, j->ns, 1.0f, j->cal->R_slopes, j->ns,
                j->slopes[t], 1, 0.0f, j->linear + (size_t)local * j->nm, 1);
}

static void dataset_item(void *ctx, int t, int local)
{
    ds_job *j = ctx;
    const pwfs_calibration *c = j->cal;
    const long g = j->first + local;
    double *opd = j->opd[t];
    double rms;
    if (j->given) {
        /* The optics take the map as given: a piston only multiplies the field by a constant phase.
         * Its RMS is the piston-free one, as a drawn map's is. */
        pwfs_opd_maps_get(j->given, (size_t)g, c->pupil, opd);
        double sum = 0, ss = 0;
        for (int i = 0; i < j->P2; i++) sum += opd[i];
        const double mean = sum / c->n_pup;
        for (int i = 0; i < j->P2; i++)
            if (c->pupil[i]) ss += (opd[i] - mean) * (opd[i] - mean);
        rms = sqrt(ss / c->n_pup);
    } else {
        pwfs_rng rng;
        pwfs_rng_init(&rng, j->seed, (uint64_t)g, PWFS_STREAM_WAVEFRONT);
        rms = j->p->rms_min_nm + (j->p->rms_max_nm - j->p->rms_min_nm) * pwfs_rng_uniform(&rng);
        pwfs_screen_draw(j->screen, j->screen_work[t], &rng, rms, opd);
    }
    if (j->maps)
        for (int i = 0; i < j->P2; i++) j->maps[(size_t)local * j->P2 + i] = (float)opd[i];
    /* True coefficients: projection on the orthonormal modes, c_i = mean_pupil(m_i opd). */
    for (int i = 0, k = 0; i < j->P2; i++)
        if (c->pupil[i]) j->opd_pup[t][k++] = (float)opd[i];
    float *coef = j->coeffs + (size_t)local * j->nm;
    cblas_sgemv(CblasRowMajor, CblasNoTrans, j->nm, c->n_pup, 1.0f / (float)c->n_pup, c->modes,
                c->n_pup, j->opd_pup[t], 1, 0.0f, coef, 1);
    double ss = 0;
    for (int i = 0; i < j->nm; i++) ss += (double)coef[i] * coef[i];
    j->rms[local] = (float)rms;
    j->rss[local] = (float)sqrt(ss);
    float *frac = j->noiseless ? j->noiseless + (size_t)local * j->npix : j->frac[t];
    pwfs_pyramid_frame(j->py, j->py_work[t], opd, frac);
    j->flux[local] = (float)pwfs_flux_fraction(c->footprint, frac, j->npix);
    expose_and_reconstruct(j, t, local, frac);
}

static void noise_item(void *ctx, int t, int local)
{
    ds_job *j = ctx;
    expose_and_reconstruct(j, t, local, j->noiseless + (size_t)local * j->npix);
}

/* Parameters a dataset may change without invalidating its calibration. */
static int dataset_param(const char *name)
{
    static const char *OK[] = {"fvalue", "rms_min_nm", "rms_max_nm", "screen_oversize",
                               "zero_point_ph_s_m2_nm", "throughput", "frame_time_s", "em_gain",
                               "read_noise_e", "e_per_adu", "dark_e"};
    char norm[64];
    size_t i = 0;
    for (; name[i] && i + 1 < sizeof norm; i++) norm[i] = name[i] == '-' ? '_' : name[i];
    norm[i] = 0;
    for (size_t k = 0; k < sizeof OK / sizeof OK[0]; k++)
        if (!strcmp(OK[k], norm)) return 1;
    return 0;
}

/* Of those, the ones that only shape drawn maps: meaningless with --maps. */
static int drawn_only_param(const char *name)
{
    static const char *DRAWN[] = {"fvalue", "rms_min_nm", "rms_max_nm", "screen_oversize"};
    char norm[64];
    size_t i = 0;
    for (; name[i] && i + 1 < sizeof norm; i++) norm[i] = name[i] == '-' ? '_' : name[i];
    norm[i] = 0;
    for (size_t k = 0; k < sizeof DRAWN / sizeof DRAWN[0]; k++)
        if (!strcmp(DRAWN[k], norm)) return 1;
    return 0;
}

static int already_done(const char *dir, const char *id)
{
    char path[4400], err[256], have[17];
    pwfs_path(path, sizeof path, dir, "metadata.json");
    char *json = pwfs_read_text(path, err, sizeof err);
    if (!json) return 0;
    int same = pwfs_json_string(json, "dataset_id", have, sizeof have) == 0 && !strcmp(have, id);
    free(json);
    return same;
}

static int alloc_threads(ds_job *j, int threads)
{
    j->screen_work = calloc((size_t)threads, sizeof *j->screen_work);
    j->py_work = calloc((size_t)threads, sizeof *j->py_work);
    j->opd = calloc((size_t)threads, sizeof *j->opd);
    j->opd_pup = calloc((size_t)threads, sizeof *j->opd_pup);
    j->frac = calloc((size_t)threads, sizeof *j->frac);
    j->fbuf = calloc((size_t)threads, sizeof *j->fbuf);
    j->slopes = calloc((size_t)threads, sizeof *j->slopes);
    if (!j->screen_work || !j->py_work || !j->opd || !j->opd_pup || !j->frac || !j->fbuf || !j->slopes)
        return -1;
    for (int t = 0; t < threads; t++) {
        if (j->py) {
            j->screen_work[t] = j->screen ? pwfs_screen_work_new(j->screen) : NULL;
            j->py_work[t] = pwfs_pyramid_work_new(j->py);
            j->opd[t] = malloc((size_t)j->P2 * sizeof(double));
            j->opd_pup[t] = malloc((size_t)j->cal->n_pup * sizeof(float));
            j->frac[t] = malloc((size_t)j->npix * sizeof(float));
            if ((j->screen && !j->screen_work[t]) || !j->py_work[t] || !j->opd[t] || !j->opd_pup[t] || !j->frac[t])
                return -1;
        }
        j->fbuf[t] = malloc((size_t)j->npix * sizeof(float));
        j->slopes[t] = malloc((size_t)j->ns * sizeof(float));
        if (!j->fbuf[t] || !j->slopes[t]) return -1;
    }
    return 0;
}

static void free_threads(ds_job *j, int threads)
{
    for (int t = 0; t < threads; t++) {
        if (j->screen_work && j->screen_work[t]) pwfs_screen_work_free(j->screen_work[t]);
        if (j->py_work) pwfs_pyramid_work_free(j->py_work[t]);
        if (j->opd) free(j->opd[t]);
        if (j->opd_pup) free(j->opd_pup[t]);
        if (j->frac) free(j->frac[t]);
        if (j->fbuf) free(j->fbuf[t]);
        if (j->slopes) free(j->slopes[t]);
    }
    free(j->screen_work), free(j->py_work), free(j->opd), free(j->opd_pup), free(j->frac);
    free(j->fbuf), free(j->slopes);
}

typedef struct {
    const char *calib, *out, *from, *maps;
    long frames_total, seed, shard_i, shard_n, threads;
    double magnitude;
    int have_magnitude, noiseless, save_noiseless, save_maps, have_seed, have_frames;
    const char *drawn_only; /* the first option given that only drawn maps use */
} ds_args;

/* A JSON string: the paths given are written as they are, so quote what JSON needs quoted. */
static void json_string(FILE *f, const char *s)
{
    fputc('"', f);
    for (; *s; s++) {
        const unsigned char ch = (unsigned char)*s;
        if (ch == '"' || ch == '\\')
            fprintf(f, "\\%c", ch);
        else if (ch < 0x20)
            fprintf(f, "\\u%04x", ch);
        else
            fputc(ch, f);
    }
    fputc('"', f);
}

/* The "source" object of a dataset's metadata: its end, for `noise` to copy it from its input. */
static const char *source_end(const char *json, const char **start)
{
    const char *s = strstr(json, "\"source\": {");
    if (!s) return NULL;
    /* a path may hold a brace: skip the strings */
    int in_string = 0;
    for (const char *e = strchr(s, '{'); *e; e++) {
        if (in_string && *e == '\\' && e[1]) {
            e++;
        } else if (*e == '"') {
            in_string = !in_string;
        } else if (!in_string && *e == '}') {
            *start = s;
            return e + 1;
        }
    }
    return NULL;
}

static int write_metadata(const char *dir, const ds_args *a, const ds_job *j, const char *group,
                          const char *id, long n, double seconds, const char *from,
                          const char *src_json, char *err, size_t errlen)
{
    char path[4400];
    pwfs_path(path, sizeof path, dir, "metadata.json");
    pwfs_textfile tf;
    if (pwfs_textfile_open(&tf, path, err, errlen)) return -1;
    FILE *f = tf.f;
    fprintf(f, "{\n  \"kind\": \"pwfs-dataset\",\n  \"format_version\": 1,\n");
    fprintf(f, "  \"dataset_id\": \"%s\",\n  \"dataset_group\": \"%s\",\n", id, group);
    fprintf(f, "  \"code_version\": \"%s\",\n", pwfs_code_version());
    fprintf(f, "  \"calibration\": {\"id\": \"%s\", \"path\": \"%s\"},\n", j->cal->id,
            a->calib ? a->calib : "");
    fprintf(f, "  \"params\": {\n");
    pwfs_params_write_json(j->p, f, "    ");
    fprintf(f, "  },\n");
    fprintf(f, "  \"seed\": %ld,\n", a->seed);
    if (j->given) {
        fprintf(f, "  \"source\": {\"kind\": \"maps\", \"path\": ");
        json_string(f, j->given->path);
        fprintf(f, ", \"sha256\": \"%s\", \"shape\": [%zu, %zu, %zu], \"dtype\": \"%s\"},\n",
                j->given->sha256, j->given->n, j->given->P, j->given->P, pwfs_opd_maps_dtype(j->given));
    } else if (src_json) {
        const char *start, *end = source_end(src_json, &start);
        if (end) fprintf(f, "  %.*s,\n", (int)(end - start), start);
    } else {
        fprintf(f, "  \"source\": {\"kind\": \"phase_screen\"},\n");
    }
    if (j->noisy)
        fprintf(f, "  \"noiseless\": false,\n  \"magnitude\": %.17g,\n  \"photons_per_frame\": %.9g,\n",
                a->magnitude, j->photons);
    else
        fprintf(f, "  \"noiseless\": true,\n  \"magnitude\": null,\n");
    fprintf(f, "  \"n_frames_total\": %ld,\n  \"first_frame\": %ld,\n  \"n_frames\": %ld,\n",
            a->frames_total, j->first, n);
    fprintf(f, "  \"shard\": {\"index\": %ld, \"count\": %ld},\n", a->shard_i, a->shard_n);
    fprintf(f, "  \"n_modes\": %d,\n  \"n_valid\": %d,\n  \"detector_shape\": [%d, %d],\n", j->nm,
            j->cal->n_valid, j->p->detector_px, j->p->detector_px);
    if (from) fprintf(f, "  \"noiseless_from\": \"%s\",\n", from);
    fprintf(f, "  \"has_frames_noiseless\": %s,\n  \"has_maps\": %s,\n",
            (a->save_noiseless || !j->noisy) && !from ? "true" : "false",
            a->save_maps ? "true" : "false");
    fprintf(f, "  \"timing_s\": {\"total\": %.3f, \"per_frame_per_thread\": %.5f, \"threads\": %ld}\n}\n",
            seconds, n > 0 ? seconds * a->threads / n : 0.0, a->threads);
    return pwfs_textfile_commit(&tf, err, errlen);
}

static int parse_args(int argc, char **argv, int is_noise, ds_args *a, char *set_names[],
                      char *set_values[], int *n_set, char *err, size_t errlen)
{
    memset(a, 0, sizeof *a);
    a->threads = pwfs_default_threads();
    a->shard_n = 1;
    *n_set = 0;
    for (int i = 0; i < argc; i++) {
        const char *f = argv[i];
        if (!strcmp(f, "--noiseless") && !is_noise) {
            a->noiseless = 1;
            continue;
        }
        if (!strcmp(f, "--save-noiseless") && !is_noise) {
            a->save_noiseless = 1;
            continue;
        }
        if (!strcmp(f, "--save-maps") && !is_noise) {
            a->save_maps = 1;
            continue;
        }
        if (strncmp(f, "--", 2) != 0 || i + 1 >= argc) {
            snprintf(err, errlen, "unexpected argument '%s'", f);
            return -1;
        }
        const char *v = argv[++i];
        if (!strcmp(f, "--calib") && !is_noise) {
            a->calib = v;
        } else if (!strcmp(f, "--from") && is_noise) {
            a->from = v;
        } else if (!strcmp(f, "--out")) {
            a->out = v;
        } else if (!strcmp(f, "--maps") && !is_noise) {
            a->maps = v;
        } else if (!strcmp(f, "--frames") && !is_noise) {
            if (pwfs_parse_int(f, v, 1, 100000000, &a->frames_total, err, errlen)) return -1;
            a->have_frames = 1;
        } else if (!strcmp(f, "--seed")) {
            if (pwfs_parse_int(f, v, 0, 0x7fffffffffffffffL, &a->seed, err, errlen)) return -1;
            a->have_seed = 1;
        } else if (!strcmp(f, "--threads")) {
            if (pwfs_parse_int(f, v, 1, 64, &a->threads, err, errlen)) return -1;
        } else if (!strcmp(f, "--magnitude")) {
            if (pwfs_parse_double(f, v, &a->magnitude, err, errlen)) return -1;
            if (a->magnitude < -5 || a->magnitude > 30) {
                snprintf(err, errlen, "--magnitude %s is outside [-5, 30]", v);
                return -1;
            }
            a->have_magnitude = 1;
        } else if (!strcmp(f, "--shard") && !is_noise) {
            char *slash = strchr(v, '/');
            char num[32];
            if (!slash || (size_t)(slash - v) >= sizeof num) {
                snprintf(err, errlen, "--shard expects i/n, got '%s'", v);
                return -1;
            }
            memcpy(num, v, (size_t)(slash - v));
            num[slash - v] = 0;
            if (pwfs_parse_int("--shard count", slash + 1, 1, 1000000, &a->shard_n, err, errlen) ||
                pwfs_parse_int("--shard index", num, 0, a->shard_n - 1, &a->shard_i, err, errlen))
                return -1;
        } else if (!is_noise && dataset_param(f + 2)) {
            if (!a->drawn_only && drawn_only_param(f + 2)) a->drawn_only = f;
            if (*n_set >= 32) {
                snprintf(err, errlen, "too many parameter overrides");
                return -1;
            }
            set_names[*n_set] = (char *)(f + 2);
            set_values[*n_set] = (char *)v;
            (*n_set)++;
        } else {
            pwfs_params probe;
            pwfs_params_default(&probe);
            if (!is_noise && pwfs_params_set(&probe, f + 2, v, err, errlen) == 1)
                snprintf(err, errlen, "'%s' is a calibration parameter: calibrate again with it", f);
            else
                snprintf(err, errlen, "unknown option '%s'", f);
            return -1;
        }
    }
    if (!a->out || (!is_noise && !a->calib) || (is_noise && !a->from) || !a->have_seed ||
        (!is_noise && !a->have_frames && !a->maps)) {
        snprintf(err, errlen, is_noise ? "--from DIR, --out DIR, --magnitude M and --seed S are required"
                                       : "--calib DIR, --out DIR, --frames N (or --maps) and --seed S are required");
        return -1;
    }
    if (a->maps && a->drawn_only) {
        snprintf(err, errlen, "%s sets how maps are drawn: it cannot be given with --maps", a->drawn_only);
        return -1;
    }
    if (is_noise ? !a->have_magnitude : a->have_magnitude == a->noiseless) {
        snprintf(err, errlen, is_noise ? "--magnitude M is required"
                                       : "give exactly one of --magnitude M and --noiseless");
        return -1;
    }
    return 0;
}

static int run(int argc, char **argv, int is_noise)
{
    const char *cmd = is_noise ? "noise" : "dataset";
    char err[512];
    ds_args a;
    char *set_names[32], *set_values[32];
    int n_set = 0;
    pwfs_params p;
    pwfs_calibration cal;
    memset(&cal, 0, sizeof cal);
    int rc = 1;
    pwfs_pyramid *py = NULL;
    pwfs_screen *screen = NULL;
    pwfs_opd_maps given;
    memset(&given, 0, sizeof given);
    pwfs_outdir od;
    memset(&od, 0, sizeof od);
    ds_job j;
    memset(&j, 0, sizeof j);
    if (parse_args(argc, argv, is_noise, &a, set_names, set_values, &n_set, err, sizeof err)) {
        fprintf(stderr, "pwfs-sim %s: %s\n", cmd, err);
        return 2;
    }

    /* `noise` reads its frames, coefficients and seed layout from a dataset with noiseless frames. */
    char *src_json = NULL;
    long src_first = 0, src_n = 0;
    char calib_path[4096] = "";
    if (is_noise) {
        char path[4400];
        pwfs_path(path, sizeof path, a.from, "metadata.json");
        src_json = pwfs_read_text(path, err, sizeof err);
        double v1, v2, v3;
        if (!src_json) goto bad;
        if (pwfs_json_number(src_json, "first_frame", &v1) ||
            pwfs_json_number(src_json, "n_frames", &v2) ||
            pwfs_json_number(src_json, "n_frames_total", &v3) ||
            pwfs_json_string(src_json, "path", calib_path, sizeof calib_path)) {
            snprintf(err, sizeof err, "%.300s is not a pwfs-sim dataset", path);
            goto bad;
        }
        src_first = (long)v1;
        src_n = (long)v2;
        a.frames_total = (long)v3;
        a.calib = calib_path;
    }
    if (pwfs_calibration_load(a.calib, PWFS_LOAD_RECONSTRUCTOR | (is_noise ? 0 : PWFS_LOAD_MODES), &cal,
                              err, sizeof err))
        goto bad;
    p = cal.p;
    if (is_noise) {
        pwfs_params src_p = p;
        if (pwfs_json_read_params(src_json, &src_p, err, sizeof err)) goto bad;
        p = src_p;
    }
    for (int k = 0; k < n_set; k++)
        if (pwfs_params_set(&p, set_names[k], set_values[k], err, sizeof err) != 1) goto bad;
    if (pwfs_params_validate(&p, err, sizeof err)) goto bad;
    if (a.maps) {
        if (pwfs_opd_maps_load(a.maps, p.pupil_px, cal.pupil, &given, err, sizeof err)) goto bad;
        if (!a.have_frames) a.frames_total = (long)given.n;
        if ((size_t)a.frames_total > given.n) {
            snprintf(err, sizeof err, "--frames %ld: --maps %s holds only %zu maps", a.frames_total,
                     a.maps, given.n);
            goto bad;
        }
        j.given = &given;
    }

    j.cal = &cal;
    j.p = &p;
    j.seed = (uint64_t)a.seed;
    j.noisy = !a.noiseless;
    j.photons = j.noisy ? pwfs_params_photons(&p, a.magnitude) : 0.0;
    j.npix = p.detector_px * p.detector_px;
    j.ns = 2 * cal.n_valid;
    j.nm = p.n_modes;
    j.P2 = p.pupil_px * p.pupil_px;
    long n;
    if (is_noise) {
        j.first = src_first;
        n = src_n;
    } else {
        j.first = a.frames_total * a.shard_i / a.shard_n;
        n = a.frames_total * (a.shard_i + 1) / a.shard_n - j.first;
    }

    /* Identity of this output: everything that determines its bytes. */
    char group[17], id[17];
    {
        char buf[8192];
        FILE *f = fmemopen(buf, sizeof buf - 1, "w");
        if (!f) {
            snprintf(err, sizeof err, "out of memory");
            goto fail;
        }
        pwfs_params_write_json(&p, f, "");
        fprintf(f, "%s|%s|%ld|%ld|%d|%.17g|%d|%d|%s", cal.id, cmd, a.seed, a.frames_total, j.noisy,
                a.magnitude, a.save_noiseless, a.save_maps, is_noise ? a.from : "");
        /* Given maps are named by their bytes; drawn datasets keep the ids they always had. */
        if (j.given) fprintf(f, "|maps:%s", given.sha256);
        long len = ftell(f);
        fclose(f);
        buf[len < (long)sizeof buf ? len : (long)sizeof buf - 1] = 0;
        pwfs_fingerprint(buf, group);
        char buf2[64];
        snprintf(buf2, sizeof buf2, "%s|%ld/%ld", group, a.shard_i, a.shard_n);
        pwfs_fingerprint(buf2, id);
    }
    if (already_done(a.out, id)) {
        fprintf(stderr, "%s: %s is complete (dataset %s)\n", cmd, a.out, id);
        pwfs_calibration_free(&cal);
        pwfs_opd_maps_free(&given);
        free(src_json);
        return 0;
    }

    /* Claim the output first, so an unwritable path fails before the frames are computed. */
    if (pwfs_outdir_begin(&od, a.out, err, sizeof err)) goto fail;
    const int keep_noiseless = !j.noisy || a.save_noiseless || is_noise;
    if (j.noisy) j.frames = malloc((size_t)n * j.npix * sizeof *j.frames);
    if (keep_noiseless) j.noiseless = malloc((size_t)n * j.npix * sizeof *j.noiseless);
    if (a.save_maps) j.maps = malloc((size_t)n * j.P2 * sizeof *j.maps);
    j.coeffs = malloc((size_t)n * j.nm * sizeof *j.coeffs);
    j.rms = malloc((size_t)n * sizeof *j.rms);
    j.rss = malloc((size_t)n * sizeof *j.rss);
    j.flux = malloc((size_t)n * sizeof *j.flux);
    j.linear = malloc((size_t)n * j.nm * sizeof *j.linear);
    if ((j.noisy && !j.frames) || (keep_noiseless && !j.noiseless) || (a.save_maps && !j.maps) ||
        !j.coeffs || !j.rms || !j.rss || !j.flux || !j.linear)
        goto oom;

    const size_t s_n[1] = {(size_t)n}, s_nm[2] = {(size_t)n, (size_t)j.nm};
    const size_t s_frames[3] = {(size_t)n, (size_t)p.detector_px, (size_t)p.detector_px};
    if (is_noise) {
        /* Reload the source arrays that the noise does not change. */
        struct {
            const char *name;
            npy_dtype t;
            int ndim;
            const size_t *shape;
            void *dst;
            size_t bytes;
        } IN[] = {
            {"frames_noiseless.npy", NPY_F32, 3, s_frames, j.noiseless, (size_t)n * j.npix * 4},
            {"coeffs.npy", NPY_F32, 2, s_nm, j.coeffs, (size_t)n * j.nm * 4},
            {"rms_nm.npy", NPY_F32, 1, s_n, j.rms, (size_t)n * 4},
            {"rss_nm.npy", NPY_F32, 1, s_n, j.rss, (size_t)n * 4},
            {"pupil_flux_fraction.npy", NPY_F32, 1, s_n, j.flux, (size_t)n * 4},
        };
        for (size_t k = 0; k < sizeof IN / sizeof IN[0]; k++) {
            char path[4400];
            npy_array arr;
            pwfs_path(path, sizeof path, a.from, IN[k].name);
            if (npy_read(path, &arr, err, sizeof err)) goto fail;
            int ok = arr.dtype == IN[k].t && arr.ndim == IN[k].ndim;
            for (int d = 0; ok && d < arr.ndim; d++) ok = arr.shape[d] == IN[k].shape[d];
            if (ok) memcpy(IN[k].dst, arr.data, IN[k].bytes);
            npy_free(&arr);
            if (!ok) {
                snprintf(err, sizeof err, "%.300s: shape does not match the dataset's metadata", path);
                goto fail;
            }
        }
    } else {
        py = pwfs_pyramid_new(&p, cal.pupil, p.mod_radius_ld, 0, err, sizeof err);
        if (!py) goto fail;
        if (!j.given) {
            screen = pwfs_screen_new(&p, cal.pupil, err, sizeof err);
            if (!screen) goto fail;
        }
        j.py = py;
        j.screen = screen;
    }
    if (alloc_threads(&j, (int)a.threads)) goto oom;

    /* Parallel over frames; BLAS single-threaded inside each so results never depend on threads. */
    openblas_set_num_threads(1);
    const double t0 = pwfs_now_s();
    if (pwfs_parallel_for((int)n, (int)a.threads, is_noise ? noise_item : dataset_item, &j, cmd)) {
        snprintf(err, sizeof err, "could not start worker threads");
        goto fail;
    }
    const double seconds = pwfs_now_s() - t0;

    {
        const size_t s_maps[3] = {(size_t)n, (size_t)p.pupil_px, (size_t)p.pupil_px};
        if ((j.noisy && npy_write_in(od.tmp, "frames.npy", NPY_U16, 3, s_frames, j.frames, err, sizeof err)) ||
            (keep_noiseless && !is_noise &&
             npy_write_in(od.tmp, "frames_noiseless.npy", NPY_F32, 3, s_frames, j.noiseless, err, sizeof err)) ||
            (a.save_maps && npy_write_in(od.tmp, "maps_nm.npy", NPY_F32, 3, s_maps, j.maps, err, sizeof err)) ||
            npy_write_in(od.tmp, "coeffs.npy", NPY_F32, 2, s_nm, j.coeffs, err, sizeof err) ||
            npy_write_in(od.tmp, "rms_nm.npy", NPY_F32, 1, s_n, j.rms, err, sizeof err) ||
            npy_write_in(od.tmp, "rss_nm.npy", NPY_F32, 1, s_n, j.rss, err, sizeof err) ||
            npy_write_in(od.tmp, "pupil_flux_fraction.npy", NPY_F32, 1, s_n, j.flux, err, sizeof err) ||
            npy_write_in(od.tmp, "linear_slopes.npy", NPY_F32, 2, s_nm, j.linear, err, sizeof err) ||
            write_metadata(od.tmp, &a, &j, group, id, n, seconds, is_noise ? a.from : NULL, src_json,
                           err, sizeof err))
            goto fail;
    }
    if (pwfs_outdir_commit(&od, err, sizeof err)) goto fail;
    fprintf(stderr, "%s: wrote %ld frames to %s in %.1f s (%.1f ms per frame per thread)\n", cmd, n,
            a.out, seconds, n ? 1e3 * seconds * a.threads / n : 0.0);
    rc = 0;
    goto done;
oom:
    snprintf(err, sizeof err, "out of memory for %ld frames (use --shard)", n);
fail:
    fprintf(stderr, "pwfs-sim %s: %s\n", cmd, err);
    if (od.tmp[0]) pwfs_outdir_abort(&od);
done:
    free_threads(&j, (int)a.threads);
    pwfs_pyramid_free(py);
    pwfs_screen_free(screen);
    free(j.frames), free(j.noiseless), free(j.maps), free(j.coeffs), free(j.rms), free(j.rss);
    free(j.flux), free(j.linear);
    pwfs_calibration_free(&cal);
    pwfs_opd_maps_free(&given);
    free(src_json);
    return rc;
bad:
    fprintf(stderr, "pwfs-sim %s: %s\n", cmd, err);
    pwfs_calibration_free(&cal);
    pwfs_opd_maps_free(&given);
    free(src_json);
    return 2;
}

int pwfs_cmd_dataset(int argc, char **argv) { return run(argc, argv, 0); }
int pwfs_cmd_noise(int argc, char **argv) { return run(argc, argv, 1); }
