/* One training epoch of E dense ReLU MLPs (an ensemble, or the members of many runs) in one call:
 * each member's shuffle, then mini-batch by mini-batch the forward pass, the MSE residual, the
 * hand-written backward pass and Adam, and the epoch's loss. The arithmetic is Trainer._fit's
 * (dynamics/learned/training.py) in another summation order, so the numbers agree to float32
 * rounding, not bit for bit. Each member is computed alone, in the same order whatever else is in
 * the call: a run gives the same bits batched or alone.
 *
 * Layout (parameter-major, as MLPStack.bind): for each layer i of fan-in a = dims[i] and fan-out
 * b = dims[i + 1], the weights of all members [E, a, b], then the biases [E, 1, b].
 * x [N, dims[0]] and y [N, dims[L]] are the points; group > 0: x [E / group, N, .] and y likewise,
 * member e training on block e / group (group 1: each member its own points; group E_run: the
 * runs of a sweep, each with its own buffer). keys [E, N]: member e visits its points in increasing keys[e, .] (torch's
 * argsort of the same uniform draws). The epoch cuts them into N / bs batches of bs rows and a last
 * one of N % bs. Batch j of member e steps with Adam's rate lr sqrt(1 - beta2^t) / (1 - beta1^t),
 * t = steps[e] + j + 1. loss[e]: the mean squared residual over the epoch (all rows, all outputs).
 * Members with active[e] == 0 are not touched. */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <xmmintrin.h>

#define MAXL 16

/* out[c] += sum_t x[t * xs] * M[t * b + c] for c < b: every product of the epoch is one of these.
 * Widths known at compile time keep out[] in registers across the sum (not 16: GCC's code for that
 * width was 2.5x slower than the generic loop's). */
#define AXPY_BODY(B)                                                                     \
    {                                                                                    \
        float acc[B];                                                                    \
        for (int c = 0; c < B; c++) acc[c] = out[c];                                     \
        for (int64_t t = 0; t < n; t++) {                                                \
            const float xt = x[t * xs];                                                  \
            const float *restrict Mt = M + t * B;                                        \
            for (int c = 0; c < B; c++) acc[c] += xt * Mt[c];                            \
        }                                                                                \
        for (int c = 0; c < B; c++) out[c] = acc[c];                                     \
        return;                                                                          \
    }

static inline void axpy_block(float *restrict out, const float *restrict x, int64_t xs, const float *restrict M,
                              int64_t n, int64_t b) {
    switch (b) {
    case 3: AXPY_BODY(3)
    case 4: AXPY_BODY(4)
    case 8: AXPY_BODY(8)
    case 32: AXPY_BODY(32)
    case 64: AXPY_BODY(64)
    default:
        for (int64_t t = 0; t < n; t++) {
            const float xt = x[t * xs];
            for (int64_t c = 0; c < b; c++) out[c] += xt * M[t * b + c];
        }
    }
}

/* sum_c p[c] q[c] in eight lanes (vectorised; the lanes are summed in a fixed order) */
static inline float dot(const float *restrict p, const float *restrict q, int64_t n) {
    float acc[8] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    int64_t c = 0;
    for (; c + 8 <= n; c += 8)
        for (int l = 0; l < 8; l++) acc[l] += p[c + l] * q[c + l];
    float s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (; c < n; c++) s += p[c] * q[c];
    return s;
}

typedef struct {
    float key;
    int64_t idx;
} keyed;

static int by_key(const void *p, const void *q) {
    const keyed *a = p, *b = q;
    if (a->key != b->key) return a->key < b->key ? -1 : 1;
    return a->idx < b->idx ? -1 : (a->idx > b->idx);
}

int auv_fused_epoch(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                    const float *y, int64_t group, int64_t N, int64_t bs, const float *keys, const double *steps,
                    double lr, double beta1, double beta2, const uint8_t *active, float eps, double *loss) {
    if (L < 1 || L > MAXL || bs < 1 || N < 1) return 1;
    int64_t offw[MAXL], offb[MAXL], pw[MAXL], pb[MAXL]; /* block offsets; a member's offsets in its grad */
    int64_t o = 0, P = 0, width = 0;
    for (int64_t i = 0; i < L; i++) {
        int64_t a = dims[i], b = dims[i + 1];
        offw[i] = o; o += E * a * b;
        offb[i] = o; o += E * b;
        pw[i] = P; P += a * b;
        pb[i] = P; P += b;
        if (a > width) width = a;
        if (b > width) width = b;
    }
    int64_t d0 = dims[0], dl = dims[L];
    int64_t full = N / bs, rest = N % bs, nb = full + (rest > 0);
    /* scratch: every layer's input activations (bs x width each), two gradient rows, one gradient */
    float *acts = malloc(sizeof(float) * (size_t)(L * bs * width));
    float *ga = malloc(sizeof(float) * (size_t)(bs * width));
    float *gb = malloc(sizeof(float) * (size_t)(bs * width));
    float *grad = malloc(sizeof(float) * (size_t)P);
    float *wt = malloc(sizeof(float) * (size_t)(width * width));
    float *xs = malloc(sizeof(float) * (size_t)(N * d0)), *ys = malloc(sizeof(float) * (size_t)(N * dl));
    float *d = malloc(sizeof(float) * (size_t)(bs * dl));
    keyed *order = malloc(sizeof(keyed) * (size_t)N);
    if (!acts || !ga || !gb || !grad || !wt || !xs || !ys || !d || !order) {
        free(acts); free(ga); free(gb); free(grad); free(wt); free(xs); free(ys); free(d); free(order);
        return 2;
    }
    const float a1 = (float)(1.0 - beta1), a2 = (float)(1.0 - beta2);
    unsigned int csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040); /* flush denormals to zero (as Trainer.fit) */
    for (int64_t e = 0; e < E; e++) {
        if (!active[e]) continue;
        const float b1 = a1, b2 = a2;
        const int64_t blk = group > 0 ? e / group : 0;
        const float *xe = x + blk * N * d0, *ye = y + blk * N * dl;
        for (int64_t i = 0; i < N; i++) {
            order[i].key = keys[e * N + i];
            order[i].idx = i;
        }
        qsort(order, (size_t)N, sizeof(keyed), by_key);
        for (int64_t i = 0; i < N; i++) {
            memcpy(xs + i * d0, xe + order[i].idx * d0, sizeof(float) * (size_t)d0);
            memcpy(ys + i * dl, ye + order[i].idx * dl, sizeof(float) * (size_t)dl);
        }
        double sq = 0.0;
        for (int64_t j = 0; j < nb; j++) {
            int64_t rows = j < full ? bs : rest;
            const float *xb = xs + j * bs * d0;
            const float *yb = ys + j * bs * dl;
            const float scale = (float)(2.0 / (double)(rows * dl));
            /* forward: acts[i] holds layer i's input (rows x dims[i]); the output goes to ga */
            memcpy(acts, xb, sizeof(float) * (size_t)(rows * d0));
            for (int64_t i = 0; i < L; i++) {
                int64_t a = dims[i], b = dims[i + 1];
                const float *W = theta + offw[i] + e * a * b, *bias = theta + offb[i] + e * b;
                const float *h = acts + i * bs * width;
                float *z = i + 1 < L ? acts + (i + 1) * bs * width : ga;
                for (int64_t r = 0; r < rows; r++) {
                    float *zr = z + r * b;
                    const float *hr = h + r * a;
                    for (int64_t c = 0; c < b; c++) zr[c] = bias[c];
                    axpy_block(zr, hr, 1, W, a, b);
                    if (i + 1 < L)
                        for (int64_t c = 0; c < b; c++) zr[c] = zr[c] > 0.0f ? zr[c] : 0.0f;
                }
            }
            /* residual d = out - y, and the loss gradient g = scale * d (in ga) */
            for (int64_t q = 0; q < rows * dl; q++) {
                float r_ = ga[q] - yb[q];
                d[q] = r_;
                ga[q] = r_ * scale;
            }
            for (int64_t q = 0; q < rows * dl; q++) sq += (double)d[q] * (double)d[q];
            /* backward, last layer first: g (rows x b) in ga */
            for (int64_t i = L - 1; i >= 0; i--) {
                int64_t a = dims[i], b = dims[i + 1];
                const float *W = theta + offw[i] + e * a * b;
                const float *h = acts + i * bs * width;
                float *gW = grad + pw[i], *gB = grad + pb[i];
                memset(gW, 0, sizeof(float) * (size_t)(a * b));
                memset(gB, 0, sizeof(float) * (size_t)b);
                for (int64_t r = 0; r < rows; r++)
                    for (int64_t c = 0; c < b; c++) gB[c] += ga[r * b + c];
                for (int64_t k = 0; k < a; k++) axpy_block(gW + k * b, h + k, a, ga, rows, b); /* h^T g */
                if (i == 0) break;
                /* the gradient of the input, through the ReLU: g W^T as dot products for a few rows,
                 * else as axpys over W transposed [b, a] (the transpose pays off from 4 rows) */
                if (rows < 4) {
                    for (int64_t r = 0; r < rows; r++)
                        for (int64_t k = 0; k < a; k++)
                            gb[r * a + k] = h[r * a + k] > 0.0f ? dot(ga + r * b, W + k * b, b) : 0.0f;
                } else {
                    for (int64_t k = 0; k < a; k++)
                        for (int64_t c = 0; c < b; c++) wt[c * a + k] = W[k * b + c];
                    for (int64_t r = 0; r < rows; r++) {
                        const float *hr = h + r * a;
                        float *out = gb + r * a;
                        for (int64_t k = 0; k < a; k++) out[k] = 0.0f;
                        axpy_block(out, ga + r * b, 1, wt, b, a);
                        for (int64_t k = 0; k < a; k++) out[k] = hr[k] > 0.0f ? out[k] : 0.0f;
                    }
                }
                float *t = ga; ga = gb; gb = t;
            }
            /* Adam, PyTorch's lerp form of the moments; the member's step size of this batch */
            const double t = steps[e] + (double)(j + 1);
            const float step = (float)(lr * sqrt(1.0 - pow(beta2, t)) / (1.0 - pow(beta1, t)));
            for (int64_t i = 0; i < L; i++) {
                int64_t a = dims[i], b = dims[i + 1];
                for (int part = 0; part < 2; part++) {
                    int64_t n = part ? b : a * b, off = part ? offb[i] + e * b : offw[i] + e * a * b;
                    const float *g = grad + (part ? pb[i] : pw[i]);
                    float *th = theta + off, *mm = m + off, *vv = v + off;
                    for (int64_t q = 0; q < n; q++) {
                        float gq = g[q];
                        float mq = mm[q] + b1 * (gq - mm[q]);
                        float vq = vv[q] + b2 * (gq * gq - vv[q]);
                        mm[q] = mq;
                        vv[q] = vq;
                        th[q] = th[q] - (mq * step) / (sqrtf(vq) + eps);
                    }
                }
            }
        }
        loss[e] = sq / (double)(N * dl);
    }
    _mm_setcsr(csr);
    free(acts); free(ga); free(gb); free(grad); free(wt); free(xs); free(ys); free(d); free(order); /* ga and gb may have swapped: both still owned */
    return 0;
}
