/* Backward-pass kernels for ReLU MLP layers on CPU (float32 and bfloat16, row-major).
 *
 * Each kernel makes one pass over an (n, h) activation and does what would otherwise take
 * two or three memory-bound passes: the ReLU mask, the bias gradient (a column sum) and, for a
 * layer with one output, the outer product and the weight gradient.
 *
 * Rows come in groups of `group_rows` consecutive rows, one group per network of a stack
 * (n = groups * group_rows; one group for a single network). Sums are kept per group, in
 * float32, and per thread: the caller passes zeroed buffers of `threads` partial blocks
 * (colsum: groups x h floats per block; wgrad: groups x h, or groups x k x h for xtg) and adds
 * the blocks that the returned thread count filled. Rows are split over threads (see launch).
 * Built and loaded by train/kernels.py.
 */
#include <pthread.h>
#include <stdint.h>
#include <string.h>

enum { F32 = 0, BF16 = 1, MAX_THREADS = 64, MIN_ROWS_PER_THREAD = 2048 };

static inline float bf16_to_f32(uint16_t v) {
    uint32_t u = (uint32_t)v << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* Round to nearest even, as torch does; NaN stays a (quiet) NaN. */
static inline uint16_t f32_to_bf16(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    uint16_t rounded = (uint16_t)((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
    return (u & 0x7fffffffu) > 0x7f800000u ? (uint16_t)((u >> 16) | 0x40u) : rounded; /* NaN */
}

#if defined(__AVX512BF16__) && defined(__AVX512F__)
#include <immintrin.h>
#endif

/* dst = src rounded to bfloat16 as f32_to_bf16 does; with AVX512-BF16, 16 at a time in hardware. */
static void to_bf16(const float *src, uint16_t *dst, int64_t n) {
    int64_t c = 0;
#if defined(__AVX512BF16__) && defined(__AVX512F__)
    for (; c + 16 <= n; c += 16)
        _mm256_storeu_si256((__m256i *)(dst + c), (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(src + c)));
#endif
    for (; c < n; c++) dst[c] = f32_to_bf16(src[c]);
}

typedef struct {
    int dtype;
    const void *grad; /* relu, xtg: (n, h) incoming gradient; outer: (n,) */
    const float *w;   /* outer: (groups, h) weights of the one-output layers, as float32 */
    const void *y;    /* (n, h) ReLU outputs */
    void *out;        /* relu, outer: (n, h) result; relu: may be grad itself */
    const void *x;    /* xtg: (n, k) inputs of the layer below */
    float *colsum;    /* this thread's (groups, h) column sums of the masked gradient */
    float *wgrad;     /* outer: (groups, h) sums of y[i, c] * grad[i]; xtg: (groups, k, h) x.T @ masked */
    int64_t row0, row1, h, k, group_rows;
} job_t;

/* Rows are taken RB at a time (never across a group's end) and columns CB at a time: the
 * block's sums go into the float32 accumulators once per RB rows, not once per row, so the
 * accumulators' loads and stores no longer outnumber the arithmetic. A short block's missing
 * rows are zeros. */
enum { RB = 8, CB = 256 };

/* Element at of a float32 or bfloat16 array, as float32. */
static inline float element(int dtype, const void *p, int64_t at) {
    return dtype == F32 ? ((const float *)p)[at] : bf16_to_f32(((const uint16_t *)p)[at]);
}

/* The end of the block of rows that starts at i: RB rows, or fewer at its group's or range's end. */
static inline int64_t block_end(const job_t *job, int64_t i) {
    int64_t end = (i / job->group_rows + 1) * job->group_rows;
    if (end > job->row1) end = job->row1;
    return end - i < RB ? end : i + RB;
}

/* v[r][c] = grad[i + r, c0 + c] where y > 0, else 0, as float32, for the block's rows (zeros
 * after them); with job->out, the masked values are also stored there, in grad's dtype. */
static void masked_block(const job_t *job, int64_t i, int64_t nb, int64_t c0, int64_t cw, float v[RB][CB]) {
    const int64_t h = job->h;
    for (int64_t r = 0; r < nb; r++) {
        const int64_t at = (i + r) * h + c0;
        if (job->dtype == F32) {
            const float *gi = (const float *)job->grad + at, *yi = (const float *)job->y + at;
            for (int64_t c = 0; c < cw; c++) v[r][c] = yi[c] > 0.0f ? gi[c] : 0.0f;
            if (job->out) memcpy((float *)job->out + at, v[r], cw * sizeof(float));
        } else {
            const uint16_t *gi = (const uint16_t *)job->grad + at, *yi = (const uint16_t *)job->y + at;
            if (job->out) {
                uint16_t *restrict oi = (uint16_t *)job->out + at;
                for (int64_t c = 0; c < cw; c++) oi[c] = bf16_to_f32(yi[c]) > 0.0f ? gi[c] : (uint16_t)0;
                for (int64_t c = 0; c < cw; c++) v[r][c] = bf16_to_f32(oi[c]);
            } else {
                for (int64_t c = 0; c < cw; c++) v[r][c] = bf16_to_f32(yi[c]) > 0.0f ? bf16_to_f32(gi[c]) : 0.0f;
            }
        }
    }
    for (int64_t r = nb; r < RB; r++) memset(v[r], 0, cw * sizeof(float));
}

/* acc[c] += sum over the block's rows r of v[r][c] * s[r] (s NULL: of v[r][c]). */
static inline void add_rows(float *acc, const float v[RB][CB], const float *s, int64_t cw) {
    if (s == NULL) {
        for (int64_t c = 0; c < cw; c++)
            acc[c] += ((v[0][c] + v[1][c]) + (v[2][c] + v[3][c])) + ((v[4][c] + v[5][c]) + (v[6][c] + v[7][c]));
        return;
    }
    for (int64_t c = 0; c < cw; c++)
        acc[c] += ((v[0][c] * s[0] + v[1][c] * s[1]) + (v[2][c] * s[2] + v[3][c] * s[3])) +
                  ((v[4][c] * s[4] + v[5][c] * s[5]) + (v[6][c] * s[6] + v[7][c] * s[7]));
}

static void relu_rows(const job_t *job) {
    float v[RB][CB];
    for (int64_t i = job->row0, next; i < job->row1; i = next) {
        next = block_end(job, i);
        float *cs = job->colsum + (i / job->group_rows) * job->h;
        for (int64_t c0 = 0; c0 < job->h; c0 += CB) {
            const int64_t cw = job->h - c0 < CB ? job->h - c0 : CB;
            masked_block(job, i, next - i, c0, cw, v);
            add_rows(cs + c0, v, NULL, cw);
        }
    }
}

static void outer_rows(const job_t *job) {
    const int64_t h = job->h;
    float v[RB][CB], ys[RB][CB], g[RB];
    for (int64_t i = job->row0, next; i < job->row1; i = next) {
        next = block_end(job, i);
        const int64_t group = i / job->group_rows, nb = next - i;
        float *cs = job->colsum + group * h, *wg = job->wgrad + group * h;
        for (int64_t r = 0; r < RB; r++)
            g[r] = r < nb ? element(job->dtype, job->grad, i + r) : 0.0f;
        for (int64_t c0 = 0; c0 < h; c0 += CB) {
            const int64_t cw = h - c0 < CB ? h - c0 : CB;
            const float *w = job->w + group * h + c0;
            for (int64_t r = 0; r < nb; r++) {
                const int64_t at = (i + r) * h + c0;
                const float gr = g[r];
                if (job->dtype == F32) {
                    const float *yi = (const float *)job->y + at;
                    float *restrict oi = (float *)job->out + at;
                    for (int64_t c = 0; c < cw; c++) ys[r][c] = yi[c];
                    for (int64_t c = 0; c < cw; c++) v[r][c] = ys[r][c] > 0.0f ? gr * w[c] : 0.0f;
                    memcpy(oi, v[r], cw * sizeof(float));
                } else {
                    const uint16_t *yi = (const uint16_t *)job->y + at;
                    uint16_t *restrict oi = (uint16_t *)job->out + at;
                    for (int64_t c = 0; c < cw; c++) ys[r][c] = bf16_to_f32(yi[c]);
                    for (int64_t c = 0; c < cw; c++) v[r][c] = ys[r][c] > 0.0f ? gr * w[c] : 0.0f;
                    to_bf16(v[r], oi, cw);
                    for (int64_t c = 0; c < cw; c++) v[r][c] = bf16_to_f32(oi[c]); /* the sums add what is stored */
                }
            }
            for (int64_t r = nb; r < RB; r++) {
                memset(v[r], 0, cw * sizeof(float));
                memset(ys[r], 0, cw * sizeof(float));
            }
            add_rows(cs + c0, v, NULL, cw);
            add_rows(wg + c0, ys, g, cw);
        }
    }
}

/* The mask of relu_rows without storing it: colsum += masked grad, wgrad (k, h) += x.T @ masked. */
static void xtg_rows(const job_t *job) {
    const int64_t h = job->h, k = job->k;
    float v[RB][CB], xs[RB];
    for (int64_t i = job->row0, next; i < job->row1; i = next) {
        next = block_end(job, i);
        const int64_t group = i / job->group_rows, nb = next - i;
        float *cs = job->colsum + group * h, *acc = job->wgrad + group * k * h;
        for (int64_t c0 = 0; c0 < h; c0 += CB) {
            const int64_t cw = h - c0 < CB ? h - c0 : CB;
            masked_block(job, i, nb, c0, cw, v);
            add_rows(cs + c0, v, NULL, cw);
            for (int64_t j = 0; j < k; j++) {
                for (int64_t r = 0; r < RB; r++) xs[r] = r < nb ? element(job->dtype, job->x, (i + r) * k + j) : 0.0f;
                add_rows(acc + j * h + c0, v, xs, cw);
            }
        }
    }
}

static void *relu_thread(void *job) { relu_rows(job); return NULL; }
static void *outer_thread(void *job) { outer_rows(job); return NULL; }
static void *xtg_thread(void *job) { xtg_rows(job); return NULL; }

/* Runs fn over row blocks, one per thread; returns the number of partial blocks filled.
 * colsum_block / wgrad_block: floats per thread block of each buffer. Built with OpenMP, the
 * threads come from the process's OpenMP pool (torch's, when torch loaded libgomp first), so
 * they do not compete with its idle workers; without it, from pthread_create. */
static int launch(void *(*fn)(void *), job_t base, int64_t n, int threads, int64_t colsum_block,
                  int64_t wgrad_block) {
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > n / MIN_ROWS_PER_THREAD) threads = (int)(n / MIN_ROWS_PER_THREAD);
    if (threads < 1) threads = 1;
    job_t jobs[MAX_THREADS];
    for (int t = 0; t < threads; t++) {
        jobs[t] = base;
        jobs[t].row0 = n * t / threads;
        jobs[t].row1 = n * (t + 1) / threads;
        jobs[t].colsum = base.colsum + t * colsum_block;
        jobs[t].wgrad = base.wgrad ? base.wgrad + t * wgrad_block : NULL;
    }
    if (threads == 1) {
        fn(&jobs[0]);
        return 1;
    }
#ifdef _OPENMP
#pragma omp parallel for num_threads(threads) schedule(static, 1)
    for (int t = 0; t < threads; t++) fn(&jobs[t]);
#else
    pthread_t ids[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    for (int t = 1; t < threads; t++) started[t] = pthread_create(&ids[t], NULL, fn, &jobs[t]) == 0;
    fn(&jobs[0]);
    for (int t = 1; t < threads; t++) {
        if (started[t]) pthread_join(ids[t], NULL);
        else fn(&jobs[t]); /* no thread to be had: do its rows here */
    }
#endif
    return threads;
}

/* out = grad where y > 0, else 0 (out may be grad); colsum += per-group column sums of out. */
int relu_backward_colsum(int dtype, const void *grad, const void *y, void *out, float *colsum,
                         int64_t n, int64_t h, int64_t group_rows, int threads) {
    job_t base = {dtype, grad, NULL, y, out, NULL, colsum, NULL, 0, 0, h, 0, group_rows};
    return launch(relu_thread, base, n, threads, (n / group_rows) * h, 0);
}

/* out[i, c] = grad[i] * w[group(i), c] where y[i, c] > 0, else 0; colsum += per-group column
 * sums of out; wgrad[group(i), c] += y[i, c] * grad[i]. */
int outer_relu_backward(int dtype, const void *grad, const float *w, const void *y, void *out,
                        float *colsum, float *wgrad, int64_t n, int64_t h, int64_t group_rows, int threads) {
    job_t base = {dtype, grad, w, y, out, NULL, colsum, wgrad, 0, 0, h, 0, group_rows};
    return launch(outer_thread, base, n, threads, (n / group_rows) * h, (n / group_rows) * h);
}

/* With m = grad where y > 0, else 0 (not stored): colsum += per-group column sums of m and
 * xtg[group] (k, h) += x[rows of group].T @ m[rows of group], x (n, k). */
int relu_backward_xtg(int dtype, const void *grad, const void *y, const void *x, float *colsum, float *xtg,
                      int64_t n, int64_t h, int64_t k, int64_t group_rows, int threads) {
    job_t base = {dtype, grad, NULL, y, NULL, x, colsum, xtg, 0, 0, h, k, group_rows};
    return launch(xtg_thread, base, n, threads, (n / group_rows) * h, (n / group_rows) * k * h);
}
