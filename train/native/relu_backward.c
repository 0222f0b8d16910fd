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
#include <math.h>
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
    return isnan(f) ? (uint16_t)((u >> 16) | 0x40u) : rounded;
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

static void relu_rows(const job_t *job) {
    const int64_t h = job->h;
    for (int64_t i = job->row0; i < job->row1; i++) {
        float *cs = job->colsum + (i / job->group_rows) * h;
        if (job->dtype == F32) {
            const float *gi = (const float *)job->grad + i * h, *yi = (const float *)job->y + i * h;
            float *oi = (float *)job->out + i * h;
            for (int64_t c = 0; c < h; c++) {
                float v = yi[c] > 0.0f ? gi[c] : 0.0f;
                oi[c] = v;
                cs[c] += v;
            }
        } else {
            const uint16_t *gi = (const uint16_t *)job->grad + i * h, *yi = (const uint16_t *)job->y + i * h;
            uint16_t *oi = (uint16_t *)job->out + i * h;
            for (int64_t c = 0; c < h; c++) {
                uint16_t v = bf16_to_f32(yi[c]) > 0.0f ? gi[c] : (uint16_t)0;
                oi[c] = v;
                cs[c] += bf16_to_f32(v);
            }
        }
    }
}

static void outer_rows(const job_t *job) {
    const int64_t h = job->h;
    for (int64_t i = job->row0; i < job->row1; i++) {
        const int64_t group = i / job->group_rows;
        float *cs = job->colsum + group * h, *wg = job->wgrad + group * h;
        const float *w = job->w + group * h;
        if (job->dtype == F32) {
            const float *yi = (const float *)job->y + i * h;
            float *oi = (float *)job->out + i * h;
            const float gi = ((const float *)job->grad)[i];
            for (int64_t c = 0; c < h; c++) {
                float v = yi[c] > 0.0f ? gi * w[c] : 0.0f;
                oi[c] = v;
                cs[c] += v;
                wg[c] += yi[c] * gi;
            }
        } else {
            const uint16_t *yi = (const uint16_t *)job->y + i * h;
            uint16_t *oi = (uint16_t *)job->out + i * h;
            const float gi = bf16_to_f32(((const uint16_t *)job->grad)[i]);
            for (int64_t c = 0; c < h; c++) {
                float yc = bf16_to_f32(yi[c]);
                uint16_t v = yc > 0.0f ? f32_to_bf16(gi * w[c]) : (uint16_t)0;
                oi[c] = v;
                cs[c] += bf16_to_f32(v);
                wg[c] += yc * gi;
            }
        }
    }
}

/* The mask of relu_rows without storing it: colsum += masked grad, wgrad (k, h) += x.T @ masked. */
static void xtg_rows(const job_t *job) {
    const int64_t h = job->h, k = job->k;
    float v[h];
    for (int64_t i = job->row0; i < job->row1; i++) {
        const int64_t group = i / job->group_rows;
        float *cs = job->colsum + group * h, *acc = job->wgrad + group * k * h;
        if (job->dtype == F32) {
            const float *gi = (const float *)job->grad + i * h, *yi = (const float *)job->y + i * h;
            for (int64_t c = 0; c < h; c++) v[c] = yi[c] > 0.0f ? gi[c] : 0.0f;
        } else {
            const uint16_t *gi = (const uint16_t *)job->grad + i * h, *yi = (const uint16_t *)job->y + i * h;
            for (int64_t c = 0; c < h; c++) v[c] = bf16_to_f32(yi[c]) > 0.0f ? bf16_to_f32(gi[c]) : 0.0f;
        }
        for (int64_t c = 0; c < h; c++) cs[c] += v[c];
        for (int64_t j = 0; j < k; j++) {
            const float xj = job->dtype == F32 ? ((const float *)job->x)[i * k + j]
                                               : bf16_to_f32(((const uint16_t *)job->x)[i * k + j]);
            float *aj = acc + j * h;
            for (int64_t c = 0; c < h; c++) aj[c] += xj * v[c];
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
