#include "params.h"

#include <math.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    const char *name;
    int is_int;
    size_t offset;
    double min, max;
    const char *doc;
} param_entry;

#define P_INT(field, lo, hi, doc) {#field, 1, offsetof(pwfs_params, field), lo, hi, doc}
#define P_DBL(field, lo, hi, doc) {#field, 0, offsetof(pwfs_params, field), lo, hi, doc}

static const param_entry TABLE[] = {
    P_DBL(diameter_m, 0.1, 100, "telescope diameter D, m"),
    P_DBL(obstruction_m, 0, 50, "central obstruction diameter, m"),
    P_INT(pupil_px, 8, 1024, "wavefront samples across D"),
    P_DBL(fvalue, 0.5, 5, "power law p of the wavefront PSD f^-p"),
    P_DBL(rms_min_nm, 0, 1e4, "smallest map RMS over the pupil, nm"),
    P_DBL(rms_max_nm, 0, 1e4, "largest map RMS over the pupil, nm"),
    P_INT(screen_oversize, 1, 16, "phase-screen grid / pupil grid"),
    P_INT(n_modes, 1, 100000, "KL modes kept (piston excluded)"),
    P_INT(dm_act_across, 3, 512, "DM actuators across D spanning the KL space"),
    P_DBL(dm_coupling, 0.01, 0.9, "Gaussian influence-function coupling at one pitch"),
    P_DBL(L0_m, 0.1, 1e6, "von Karman outer scale for the KL modes, m"),
    P_INT(kl_oversample, 2, 16, "FFT oversampling of the KL turbulence covariance"),
    P_DBL(lambda0_nm, 100, 5000, "band centre, nm"),
    P_DBL(bandwidth_nm, 0, 5000, "full bandwidth, nm"),
    P_INT(n_lambda, 1, 64, "sub-bands simulated across the band"),
    P_DBL(mod_radius_ld, 0, 100, "modulation radius, lambda0/D"),
    P_INT(fft_px, 16, 8192, "FFT grid side (focal px per lambda/D = fft_px / pupil_px)"),
    P_INT(detector_px, 4, 4096, "detector frame side, px"),
    P_INT(pupil_det_px, 2, 4096, "detector px across D in each pupil image"),
    P_INT(pupil_offset_det_px, 1, 4096, "pupil-image centre offset from frame centre, det px"),
    P_DBL(field_stop_ld, 0, 1000, "field stop diameter, lambda0/D (0 = none)"),
    P_DBL(valid_mod_ld, 0, 200, "modulation radius used to find valid pixels, lambda0/D"),
    P_DBL(valid_threshold, 0.01, 1, "valid pixel: summed-pupil flux >= this * max"),
    P_DBL(zero_point_ph_s_m2_nm, 1, 1e12, "magnitude-0 photon flux, photons/s/m^2/nm"),
    P_DBL(throughput, 1e-6, 1, "total throughput including QE"),
    P_DBL(frame_time_s, 1e-7, 100, "exposure per frame, s"),
    P_DBL(em_gain, 1, 1e5, "EMCCD mean multiplication gain"),
    P_DBL(read_noise_e, 0, 1e5, "read noise at the output, electrons rms"),
    P_DBL(e_per_adu, 1e-3, 1e6, "output electrons per ADU"),
    P_DBL(dark_e, 0, 1e3, "dark + clock-induced charge per pixel per frame, electrons"),
    P_DBL(push_nm, 1e-3, 1e3, "interaction-matrix push-pull amplitude, nm RMS"),
    P_DBL(svd_rcond, 0, 1, "SVD truncation: drop s < svd_rcond * s_max"),
};
#define N_PARAMS ((int)(sizeof TABLE / sizeof TABLE[0]))

void pwfs_params_default(pwfs_params *p)
{
    memset(p, 0, sizeof *p);
    p->diameter_m = 8.0;
    p->obstruction_m = 1.0;
    p->pupil_px = 176;
    p->fvalue = 2.0;
    p->rms_min_nm = 0.0;
    p->rms_max_nm = 200.0;
    p->screen_oversize = 2;
    p->n_modes = 1603;
    p->dm_act_across = 56;
    p->dm_coupling = 0.2;
    p->L0_m = 100.0;
    p->kl_oversample = 4;
    p->lambda0_nm = 750.0;
    p->bandwidth_nm = 300.0;
    p->n_lambda = 3;
    p->mod_radius_ld = 3.0;
    /* 432 = 2^4 3^3: FFTW's fastest size >= the 411 px the detector spans (measured). */
    p->fft_px = 432;
    p->detector_px = 140;
    p->pupil_det_px = 60;
    p->pupil_offset_det_px = 35;
    /* A finite field of view, as PASSATA (the paper's simulator) models it: 2.0 arcsec at
     * 750 nm on 8 m = 103.4 lambda0/D. Light scattered beyond it is lost. */
    p->field_stop_ld = 103.4;
    p->valid_mod_ld = 10.0;
    p->valid_threshold = 0.5;
    /* Vega, interpolated at 750 nm between R4 (670/300 nm, 2.08e10) and I (850/300 nm, 1.36e10)
     * photons/s/m^2 over the band. */
    p->zero_point_ph_s_m2_nm = 5.86e7;
    p->throughput = 0.25;
    p->frame_time_s = 1e-3;
    /* EMCCD220-like at high gain: 30 e- output read noise = 0.1 e- at the input. */
    p->em_gain = 300.0;
    p->read_noise_e = 30.0;
    p->e_per_adu = 30.0;
    p->dark_e = 0.01;
    p->push_nm = 10.0;
    p->svd_rcond = 1e-3;
}

static double get(const pwfs_params *p, const param_entry *e)
{
    const char *base = (const char *)p + e->offset;
    if (e->is_int) {
        int v;
        memcpy(&v, base, sizeof v);
        return v;
    }
    double v;
    memcpy(&v, base, sizeof v);
    return v;
}

int pwfs_params_validate(const pwfs_params *p, char *err, size_t errlen)
{
    for (int i = 0; i < N_PARAMS; i++) {
        double v = get(p, &TABLE[i]);
        if (!(v >= TABLE[i].min && v <= TABLE[i].max)) {
            snprintf(err, errlen, "parameter %s = %g is outside [%g, %g]", TABLE[i].name, v,
                     TABLE[i].min, TABLE[i].max);
            return -1;
        }
    }
    if (p->obstruction_m >= p->diameter_m) {
        snprintf(err, errlen, "obstruction_m must be smaller than diameter_m");
        return -1;
    }
    if (p->rms_min_nm > p->rms_max_nm) {
        snprintf(err, errlen, "rms_min_nm must not exceed rms_max_nm");
        return -1;
    }
    if ((p->fft_px - p->pupil_px) % 2 != 0) {
        snprintf(err, errlen, "fft_px - pupil_px must be even so the pupil sits centred");
        return -1;
    }
    if (p->fft_px < 2 * p->pupil_px) {
        snprintf(err, errlen, "fft_px must be >= 2 * pupil_px (>= 2 focal px per lambda/D)");
        return -1;
    }
    if (p->detector_px % 2 || p->pupil_det_px % 2) {
        snprintf(err, errlen, "detector_px and pupil_det_px must be even");
        return -1;
    }
    if (p->pupil_offset_det_px < p->pupil_det_px / 2 ||
        p->pupil_offset_det_px + p->pupil_det_px / 2 > p->detector_px / 2) {
        snprintf(err, errlen,
                 "pupil_offset_det_px must keep the four pupil images apart and on the detector");
        return -1;
    }
    if ((double)p->fft_px < ceil(p->detector_px * pwfs_params_sim_per_det(p) - 1e-9)) {
        snprintf(err, errlen,
                 "fft_px = %d is smaller than the %.1f simulation px the detector spans",
                 p->fft_px, p->detector_px * pwfs_params_sim_per_det(p));
        return -1;
    }
    if (p->field_stop_ld > 0 &&
        0.5 * p->field_stop_ld * p->lambda0_nm /
                (p->n_lambda > 1 ? p->lambda0_nm - 0.5 * p->bandwidth_nm : p->lambda0_nm) >
            0.5 * p->pupil_px) {
        snprintf(err, errlen, "field_stop_ld exceeds the focal field the pupil sampling holds "
                              "(pupil_px lambda/D across at the shortest wavelength)");
        return -1;
    }
    if (p->n_lambda > 1 && p->bandwidth_nm >= 2 * p->lambda0_nm) {
        snprintf(err, errlen, "bandwidth_nm must be below 2 * lambda0_nm");
        return -1;
    }
    return 0;
}

double pwfs_params_px_per_m(const pwfs_params *p) { return p->pupil_px / p->diameter_m; }

double pwfs_params_sim_per_det(const pwfs_params *p)
{
    return (double)p->pupil_px / (double)p->pupil_det_px;
}

double pwfs_params_lambda_nm(const pwfs_params *p, int k)
{
    if (p->n_lambda <= 1) return p->lambda0_nm;
    double sub = p->bandwidth_nm / p->n_lambda;
    return p->lambda0_nm - 0.5 * p->bandwidth_nm + (k + 0.5) * sub;
}

double pwfs_params_collecting_area_m2(const pwfs_params *p)
{
    const double pi = 3.14159265358979323846;
    return 0.25 * pi * (p->diameter_m * p->diameter_m - p->obstruction_m * p->obstruction_m);
}

double pwfs_params_photons(const pwfs_params *p, double magnitude)
{
    return p->zero_point_ph_s_m2_nm * pow(10.0, -0.4 * magnitude) * p->bandwidth_nm *
           pwfs_params_collecting_area_m2(p) * p->throughput * p->frame_time_s;
}

static int name_matches(const char *table_name, const char *name)
{
    for (; *table_name && *name; table_name++, name++) {
        char c = *name == '-' ? '_' : *name;
        if (c != *table_name) return 0;
    }
    return *table_name == 0 && *name == 0;
}

int pwfs_params_set(pwfs_params *p, const char *name, const char *value, char *err, size_t errlen)
{
    for (int i = 0; i < N_PARAMS; i++) {
        const param_entry *e = &TABLE[i];
        if (!name_matches(e->name, name)) continue;
        char *end = NULL;
        double v = strtod(value, &end);
        if (end == value || *end != 0 || !isfinite(v)) {
            snprintf(err, errlen, "--%s expects a number, got '%s'", name, value);
            return -1;
        }
        if (v < e->min || v > e->max) {
            snprintf(err, errlen, "--%s = %s is outside [%g, %g]", name, value, e->min, e->max);
            return -1;
        }
        char *base = (char *)p + e->offset;
        if (e->is_int) {
            if (v != floor(v)) {
                snprintf(err, errlen, "--%s expects an integer, got '%s'", name, value);
                return -1;
            }
            int iv = (int)v;
            memcpy(base, &iv, sizeof iv);
        } else {
            memcpy(base, &v, sizeof v);
        }
        return 1;
    }
    return 0;
}

void pwfs_params_write_json(const pwfs_params *p, FILE *f, const char *indent)
{
    for (int i = 0; i < N_PARAMS; i++) {
        const param_entry *e = &TABLE[i];
        if (e->is_int)
            fprintf(f, "%s\"%s\": %d%s\n", indent, e->name, (int)get(p, e),
                    i + 1 < N_PARAMS ? "," : "");
        else
            fprintf(f, "%s\"%s\": %.17g%s\n", indent, e->name, get(p, e),
                    i + 1 < N_PARAMS ? "," : "");
    }
}

int pwfs_params_count(void) { return N_PARAMS; }
const char *pwfs_params_name(int i) { return TABLE[i].name; }
const char *pwfs_params_doc(int i) { return TABLE[i].doc; }
