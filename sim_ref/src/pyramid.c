#include "pyramid.h"

#include <complex.h>
#include <fftw3.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define TWO_PI 6.283185307179586476925

typedef struct {
    int first;   /* first simulation sample overlapping the detector pixel */
    int count;   /* samples overlapping it */
    float w[8];  /* overlap lengths (q < 8 samples per detector pixel) */
} rebin_row;

struct pwfs_pyramid {
    int N, P, det, n_pup, n_lambda, total_points;
    int offset;                 /* pupil placement on the N grid */
    int32_t *pupil_idx;         /* pupil samples, flat on the P grid */
    float complex *ramp;        /* half-pixel centring ramp per pupil sample, on the N grid */
    double lambda_nm[64];
    int n_points[64];
    float point_weight[64];     /* w_k / n_k / (N^4 n_pup) */
    float complex *mask_x;      /* [total_points][N]: separable pyramid factor along x per point */
    float complex *mask_y;      /* [total_points][N] */
    float *u;                   /* [N] focal coordinate of each FFT bin, focal px */
    float stop_r2[64];          /* squared field-stop radius per sub-band, focal px^2 (0 = none) */
    float point_mx[512], point_my[512]; /* modulation offsets per point, focal px */
    rebin_row *rebin;           /* [det], the same along both axes */
    int rebin_lo, rebin_hi;     /* simulation rows/columns that reach the detector */
    /* The inverse 2-D FFT is done as FFTW's 2-D plan does it, rows then columns, so that the rows
     * the field stop blanks can be skipped: bwd_row (one row, out of place from the row scratch)
     * and bwd_cols (every column, in place). bwd_2d is the plain 2-D plan (PWFS_INVERSE_PLAIN_2D);
     * on the CPUs measured it gives the same bits, but FFTW may factor the two differently
     * elsewhere (tests/c/test_pyramid.c). */
    fftwf_plan fwd, bwd_row, bwd_cols, bwd_2d;
    pwfs_inverse_form inverse_form;
};

struct pwfs_pyramid_work {
    float complex *focal;  /* N x N */
    float complex *row;    /* N: one masked focal-plane row, the input of bwd_row */
    float complex *row_out; /* N: bwd_row's output where a row of out is not SIMD-aligned (odd N) */
    float complex *out;    /* N x N */
    float *intensity;      /* N x N, accumulated over wavelengths and points */
    float *rows;           /* (rebin_hi - rebin_lo) x det: intensity rebinned along x */
};

/* Focal coordinate of FFT bin k in focal pixels: u = kappa + 1/2 (docs/optics.md step 2). */
static double focal_u(int k, int N) { return (k < N / 2 ? k : k - N) + 0.5; }

pwfs_pyramid *pwfs_pyramid_new(const pwfs_params *p, const uint8_t *pupil_mask, double mod_radius_ld,
                               int monochromatic, char *err, size_t errlen)
{
    pwfs_pyramid *py = calloc(1, sizeof *py);
    if (!py) goto oom;
    const int N = p->fft_px, P = p->pupil_px;
    py->N = N;
    py->P = P;
    py->det = p->detector_px;
    py->offset = (N - P) / 2;
    py->n_lambda = monochromatic ? 1 : p->n_lambda;
    for (int i = 0; i < P * P; i++) py->n_pup += pupil_mask[i];
    py->pupil_idx = malloc((size_t)py->n_pup * sizeof *py->pupil_idx);
    py->ramp = malloc((size_t)py->n_pup * sizeof *py->ramp);
    if (!py->pupil_idx || !py->ramp) goto oom;
    for (int i = 0, k = 0; i < P * P; i++) {
        if (!pupil_mask[i]) continue;
        const int X = i % P + py->offset, Y = i / P + py->offset;
        py->pupil_idx[k] = i;
        py->ramp[k] = (float complex)cexp(-I * (TWO_PI / 2) * (double)(X + Y) / N);
        k++;
    }

    /* Modulation points per sub-band: a fixed angle on the sky, so the radius in lambda/D and the
     * number of points scale with lambda0 / lambda. */
    const double px_per_ld = (double)N / P;
    for (int k = 0; k < py->n_lambda; k++) {
        py->lambda_nm[k] = monochromatic ? p->lambda0_nm : pwfs_params_lambda_nm(p, k);
        const double r_ld = mod_radius_ld * p->lambda0_nm / py->lambda_nm[k];
        py->n_points[k] = r_ld > 0 ? 4 * (int)ceil(TWO_PI * r_ld / 4.0 - 1e-9) : 1;
        if (py->n_points[k] < 4 && r_ld > 0) py->n_points[k] = 4;
        py->total_points += py->n_points[k];
    }
    if (py->total_points > 512) {
        snprintf(err, errlen, "more than 512 modulation points (lower mod_radius_ld or n_lambda)");
        pwfs_pyramid_free(py);
        return NULL;
    }
    py->u = malloc((size_t)N * sizeof *py->u);
    if (!py->u) goto oom;
    for (int q = 0; q < N; q++) py->u[q] = (float)focal_u(q, N);
    py->mask_x = malloc((size_t)py->total_points * N * sizeof *py->mask_x);
    py->mask_y = malloc((size_t)py->total_points * N * sizeof *py->mask_y);
    if (!py->mask_x || !py->mask_y) goto oom;
    const double s = (double)p->pupil_offset_det_px * P / p->pupil_det_px;
    const double n4 = (double)N * N * (double)N * N;
    for (int k = 0, pt = 0; k < py->n_lambda; k++) {
        const double rho = mod_radius_ld * p->lambda0_nm / py->lambda_nm[k] * px_per_ld;
        py->point_weight[k] = (float)(1.0 / py->n_lambda / py->n_points[k] / (n4 * py->n_pup));
        /* The stop is a fixed angle on the sky, like the modulation. */
        const double stop_r = 0.5 * p->field_stop_ld * p->lambda0_nm / py->lambda_nm[k] * px_per_ld;
        py->stop_r2[k] = p->field_stop_ld > 0 ? (float)(stop_r * stop_r) : 0.0f;
        for (int j = 0; j < py->n_points[k]; j++, pt++) {
            const double t = TWO_PI * j / py->n_points[k];
            const double mx = rho * cos(t), my = rho * sin(t);
            py->point_mx[pt] = (float)mx;
            py->point_my[pt] = (float)my;
            for (int q = 0; q < N; q++) {
                const double u = focal_u(q, N);
                py->mask_x[(size_t)pt * N + q] = (float complex)cexp(-I * TWO_PI * s * fabs(u + mx) / N);
                py->mask_y[(size_t)pt * N + q] = (float complex)cexp(-I * TWO_PI * s * fabs(u + my) / N);
            }
        }
    }

    /* Flux-conserving rebinning: detector pixel c spans [X0 + c q, X0 + (c+1) q). */
    const double q = pwfs_params_sim_per_det(p), X0 = 0.5 * N - 0.5 * py->det * q;
    py->rebin = calloc((size_t)py->det, sizeof *py->rebin);
    if (!py->rebin) goto oom;
    py->rebin_lo = N;
    py->rebin_hi = 0;
    for (int c = 0; c < py->det; c++) {
        const double a = X0 + c * q, b = X0 + (c + 1) * q;
        int first = (int)floor(a), last = (int)ceil(b) - 1;
        if (first < 0 || last >= N || last - first + 1 > 8) {
            snprintf(err, errlen, "detector does not fit the FFT grid (fft_px too small)");
            pwfs_pyramid_free(py);
            return NULL;
        }
        py->rebin[c].first = first;
        py->rebin[c].count = last - first + 1;
        for (int X = first; X <= last; X++) {
            const double lo = X > a ? X : a, hi = X + 1 < b ? X + 1 : b;
            py->rebin[c].w[X - first] = (float)(hi > lo ? hi - lo : 0.0);
        }
        if (first < py->rebin_lo) py->rebin_lo = first;
        if (last + 1 > py->rebin_hi) py->rebin_hi = last + 1;
    }

    /* FFTW_ESTIMATE: deterministic plans, so frames are identical across runs and processes
     * (measured on this machine: as fast as FFTW_MEASURE at 432^2). The work buffers come from
     * fftwf_alloc_*, aligned as these planning buffers; a row of out starts 8 N y bytes in, as
     * aligned where N is even, else bwd_row writes to row_out (new-array execution needs the
     * planned alignment). */
    float complex *tmp = fftwf_alloc_complex((size_t)N * N);
    float complex *tmp_row = fftwf_alloc_complex((size_t)N);
    if (!tmp || !tmp_row) {
        fftwf_free(tmp);
        fftwf_free(tmp_row);
        goto oom;
    }
    py->fwd = fftwf_plan_dft_2d(N, N, (fftwf_complex *)tmp, (fftwf_complex *)tmp, FFTW_FORWARD,
                                FFTW_ESTIMATE);
    py->bwd_row = fftwf_plan_dft_1d(N, (fftwf_complex *)tmp_row, (fftwf_complex *)tmp, FFTW_BACKWARD,
                                    FFTW_ESTIMATE);
    py->bwd_cols = fftwf_plan_many_dft(1, &N, N, (fftwf_complex *)tmp, NULL, N, 1, (fftwf_complex *)tmp,
                                       NULL, N, 1, FFTW_BACKWARD, FFTW_ESTIMATE);
    py->bwd_2d = fftwf_plan_dft_2d(N, N, (fftwf_complex *)tmp, (fftwf_complex *)tmp, FFTW_BACKWARD,
                                   FFTW_ESTIMATE);
    fftwf_free(tmp);
    fftwf_free(tmp_row);
    if (!py->fwd || !py->bwd_row || !py->bwd_cols || !py->bwd_2d) {
        snprintf(err, errlen, "FFTW could not plan a %d x %d transform", N, N);
        pwfs_pyramid_free(py);
        return NULL;
    }
    return py;
oom:
    pwfs_pyramid_free(py);
    snprintf(err, errlen, "out of memory (pyramid set-up)");
    return NULL;
}

void pwfs_pyramid_free(pwfs_pyramid *py)
{
    if (!py) return;
    if (py->fwd) fftwf_destroy_plan(py->fwd);
    if (py->bwd_row) fftwf_destroy_plan(py->bwd_row);
    if (py->bwd_cols) fftwf_destroy_plan(py->bwd_cols);
    if (py->bwd_2d) fftwf_destroy_plan(py->bwd_2d);
    free(py->pupil_idx);
    free(py->ramp);
    free(py->u);
    free(py->mask_x);
    free(py->mask_y);
    free(py->rebin);
    free(py);
}

pwfs_pyramid_work *pwfs_pyramid_work_new(const pwfs_pyramid *py)
{
    pwfs_pyramid_work *w = calloc(1, sizeof *w);
    if (!w) return NULL;
    const size_t n2 = (size_t)py->N * py->N;
    w->focal = fftwf_alloc_complex(n2);
    w->row = fftwf_alloc_complex((size_t)py->N);
    w->row_out = fftwf_alloc_complex((size_t)py->N);
    w->out = fftwf_alloc_complex(n2);
    w->intensity = fftwf_alloc_real(n2);
    w->rows = malloc((size_t)(py->rebin_hi - py->rebin_lo) * py->det * sizeof *w->rows);
    if (!w->focal || !w->row || !w->row_out || !w->out || !w->intensity || !w->rows) {
        pwfs_pyramid_work_free(w);
        return NULL;
    }
    return w;
}

void pwfs_pyramid_work_free(pwfs_pyramid_work *w)
{
    if (!w) return;
    fftwf_free(w->focal);
    fftwf_free(w->row);
    fftwf_free(w->row_out);
    fftwf_free(w->out);
    fftwf_free(w->intensity);
    free(w->rows);
    free(w);
}

/* One row y of the masked focal field of point pt into o[2N] (interleaved re, im). Real arithmetic
 * on interleaved pairs: C99 complex '*' checks for NaN/Inf on every product (Annex G), which costs
 * more than the FFT here. rx2 is the row's squared half-width of the field stop (row_stop_rx2). */
static void mask_row(const pwfs_pyramid *py, const pwfs_pyramid_work *w, int pt, int y, float rx2, float *o)
{
    const int N = py->N;
    const float *mxf = (const float *)(py->mask_x + (size_t)pt * N);
    const float complex my = py->mask_y[(size_t)pt * N + y];
    const float cr = crealf(my), ci = cimagf(my), pmx = py->point_mx[pt];
    const float *f = (const float *)(w->focal + (size_t)y * N);
    for (int x = 0; x < N; x++) {
        const float dx = py->u[x] + pmx;
        const float pass = dx * dx <= rx2 ? 1.0f : 0.0f;
        const float mr = pass * (cr * mxf[2 * x] - ci * mxf[2 * x + 1]);
        const float mi = pass * (cr * mxf[2 * x + 1] + ci * mxf[2 * x]);
        o[2 * x] = f[2 * x] * mr - f[2 * x + 1] * mi;
        o[2 * x + 1] = f[2 * x] * mi + f[2 * x + 1] * mr;
    }
}

/* Field stop centred on the apex: the PSF sits at -m_j relative to the mask, so in these
 * coordinates the stop is the disc |u + m_j| <= r; row y passes the x with dx^2 <= rx2. */
static float row_stop_rx2(const pwfs_pyramid *py, int k, int pt, int y)
{
    const float r2 = py->stop_r2[k], dy = py->u[y] + py->point_my[pt];
    return r2 > 0 ? r2 - dy * dy : 1e30f;
}

/* w->out = inverse 2-D FFT of the masked focal field of point pt, in one of the forms of
 * pwfs_inverse_form. PRUNED skips the rows the stop blanks: such a row (rx2 < 0: no dx^2 passes)
 * is zero and so is its transform (zeros of either sign: the same intensities), a third to a half
 * of the rows at the paper's stop, 15 % of a frame. ALL_ROWS is the same computation without the
 * skipping; PLAIN_2D masks every row and runs the 2-D plan. */
static void inverse_fft(const pwfs_pyramid *py, pwfs_pyramid_work *w, int k, int pt)
{
    const int N = py->N;
    if (py->inverse_form == PWFS_INVERSE_PLAIN_2D) {
        for (int y = 0; y < N; y++)
            mask_row(py, w, pt, y, row_stop_rx2(py, k, pt, y), (float *)(w->out + (size_t)y * N));
        fftwf_execute_dft(py->bwd_2d, (fftwf_complex *)w->out, (fftwf_complex *)w->out);
        return;
    }
    for (int y = 0; y < N; y++) {
        float complex *out_row = w->out + (size_t)y * N;
        const float rx2 = row_stop_rx2(py, k, pt, y);
        if (rx2 < 0 && py->inverse_form == PWFS_INVERSE_PRUNED) {
            memset(out_row, 0, (size_t)N * sizeof *out_row);
            continue;
        }
        mask_row(py, w, pt, y, rx2, (float *)w->row);
        if (fftwf_alignment_of((float *)out_row) == 0) {
            fftwf_execute_dft(py->bwd_row, (fftwf_complex *)w->row, (fftwf_complex *)out_row);
        } else {
            fftwf_execute_dft(py->bwd_row, (fftwf_complex *)w->row, (fftwf_complex *)w->row_out);
            memcpy(out_row, w->row_out, (size_t)N * sizeof *out_row);
        }
    }
    fftwf_execute_dft(py->bwd_cols, (fftwf_complex *)w->out, (fftwf_complex *)w->out);
}

void pwfs_pyramid_frame(const pwfs_pyramid *py, pwfs_pyramid_work *w, const double *opd_nm,
                        float *frame)
{
    const int N = py->N, P = py->P, det = py->det;
    const size_t n2 = (size_t)N * N;
    memset(w->intensity, 0, n2 * sizeof *w->intensity);
    for (int k = 0, pt = 0; k < py->n_lambda; k++) {
        memset(w->focal, 0, n2 * sizeof *w->focal);
        const double k_rad_per_nm = TWO_PI / py->lambda_nm[k];
        for (int i = 0; i < py->n_pup; i++) {
            const int idx = py->pupil_idx[i];
            const int X = idx % P + py->offset, Y = idx / P + py->offset;
            const double ph = k_rad_per_nm * opd_nm[idx];
            const float c = (float)cos(ph), sn = (float)sin(ph);
            const float rr = crealf(py->ramp[i]), ri = cimagf(py->ramp[i]);
            w->focal[(size_t)Y * N + X] = (c * rr - sn * ri) + I * (c * ri + sn * rr);
        }
        fftwf_execute_dft(py->fwd, (fftwf_complex *)w->focal, (fftwf_complex *)w->focal);
        const float weight = py->point_weight[k];
        for (int j = 0; j < py->n_points[k]; j++, pt++) {
            inverse_fft(py, w, k, pt);
            /* Only the rows the rebinning reads (all columns: they are contiguous). */
            const float *of = (const float *)(w->out + (size_t)py->rebin_lo * N);
            float *inten = w->intensity + (size_t)py->rebin_lo * N;
            const size_t n_used = (size_t)(py->rebin_hi - py->rebin_lo) * N;
            for (size_t i = 0; i < n_used; i++)
                inten[i] += weight * (of[2 * i] * of[2 * i] + of[2 * i + 1] * of[2 * i + 1]);
        }
    }
    /* Separable rebinning: along x into rows[], then along y into the frame. */
    const int ny = py->rebin_hi - py->rebin_lo;
    for (int Y = 0; Y < ny; Y++) {
        const float *src = w->intensity + (size_t)(Y + py->rebin_lo) * N;
        for (int c = 0; c < det; c++) {
            const rebin_row *rb = &py->rebin[c];
            float acc = 0;
            for (int t = 0; t < rb->count; t++) acc += rb->w[t] * src[rb->first + t];
            w->rows[(size_t)Y * det + c] = acc;
        }
    }
    for (int r = 0; r < det; r++) {
        const rebin_row *rb = &py->rebin[r];
        for (int c = 0; c < det; c++) {
            float acc = 0;
            for (int t = 0; t < rb->count; t++)
                acc += rb->w[t] * w->rows[(size_t)(rb->first + t - py->rebin_lo) * det + c];
            frame[r * det + c] = acc;
        }
    }
}

void pwfs_pyramid_set_inverse_form(pwfs_pyramid *py, pwfs_inverse_form form) { py->inverse_form = form; }

int pwfs_pyramid_n_lambda(const pwfs_pyramid *py) { return py->n_lambda; }
double pwfs_pyramid_lambda_nm(const pwfs_pyramid *py, int k) { return py->lambda_nm[k]; }
int pwfs_pyramid_n_points(const pwfs_pyramid *py, int k) { return py->n_points[k]; }
