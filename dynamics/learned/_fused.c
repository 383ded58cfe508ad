/* One training epoch of E dense ReLU MLPs (an ensemble, or the members of many runs) in one call:
 * each member's shuffle, then mini-batch by mini-batch the forward pass, the MSE residual, the
 * hand-written backward pass and Adam, and the epoch's loss; and the ensemble's prediction (mean
 * and spread over the members) for many rows. The arithmetic is Trainer._fit's
 * (dynamics/learned/training.py) in another summation order, so the numbers agree to float32
 * rounding, not bit for bit. Each member is computed alone, in the same order whatever else is in
 * the call: a run gives the same bits batched or alone. Compiled with -ffp-contract=off: every
 * product is rounded before it is added, whatever the compiler.
 *
 * Layout (parameter-major, as MLPStack.bind): for each layer i of fan-in a = dims[i] and fan-out
 * b = dims[i + 1], the weights of all members [E, a, b], then the biases [E, 1, b].
 * x [N, dims[0]] and y [N, dims[L]] are the points; group > 0: x [E / group, N, .] and y likewise,
 * member e training on block e / group (group 1: each member its own points; group E_run: the
 * runs of a sweep, each with its own buffer). keys [E, N]: member e visits its points in increasing keys[e, .] (torch's
 * argsort of the same uniform draws; the keys are torch.rand's, never negative zero or NaN). The
 * epoch cuts them into N / bs batches of bs rows and a last one of N % bs. Batch j of member e
 * steps with Adam's rate lr sqrt(1 - beta2^t) / (1 - beta1^t), t = steps[e] + j + 1. loss[e]: the
 * mean squared residual over the epoch (all rows, all outputs). Members with active[e] == 0 are
 * not touched. */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <xmmintrin.h>
#ifdef __AVX__
#include <immintrin.h>
#endif

#define MAXL 16

/* -- the one product of the file ------------------------------------------------------------------
 * z[i, c] = init[c] + sum_{t < n} X(i, t) M[t, c], t in increasing order (init: 0 when NULL), for
 * the rows i of a tile and the columns c of a chunk of 8 V lanes (M's row stride ms);
 * X(i, t) = x[i xr + t xt].
 * Forward (x: activations, M: weights), the weight gradient (x: activations transposed, M: the
 * output gradient) and the input gradient (x: the output gradient, M: the weights transposed) are
 * all this loop. Every element is the same sequence of roundings whatever the tile: the tiles only
 * keep R x V vectors of sums in registers and share each loaded row of M between R rows.
 * Stored: the ReLU of the sum (relu 1: NaN to zero, as the training has always done; relu 2: NaN
 * kept, as torch's), or the sum where mask[i mr + c] > 0 and zero elsewhere (mask != NULL), or the
 * sum. */
typedef float v8 __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

static inline v8 ld8(const float *p) {
    v8 r;
    memcpy(&r, p, sizeof r);
    return r;
}

static inline void st8(float *p, v8 r) { memcpy(p, &r, sizeof r); }

static inline v8 keep_positive(v8 value, v8 test) {
    const v8 zero = {0};
    return (v8)((v8i)value & (v8i)(test > zero));
}

/* torch's relu: the positive values and NaN kept, the rest zero (the prediction's, so that a NaN
 * reaches the output and the caller sees a broken prediction; training keeps keep_positive) */
static inline v8 keep_positive_or_nan(v8 value) {
    const v8 zero = {0};
    return (v8)((v8i)value & ((v8i)(value > zero) | (v8i)(value != value)));
}

#define DEF_TILE(R, V)                                                                                         \
    static void tile_##R##_##V(const float *restrict x, int64_t xr, int64_t xt, int64_t n,                  \
                               const float *restrict M, int64_t ms, const float *restrict init,              \
                               float *restrict z, int64_t zs, int relu, const float *restrict mask,          \
                               int64_t mr) {                                                                 \
        v8 acc[R][V];                                                                                          \
        for (int j = 0; j < V; j++) {                                                                          \
            const v8 a0 = init ? ld8(init + 8 * j) : (v8){0};                                                  \
            for (int i = 0; i < R; i++) acc[i][j] = a0;                                                        \
        }                                                                                                      \
        for (int64_t t = 0; t < n; t++) {                                                                      \
            v8 mt[V];                                                                                          \
            for (int j = 0; j < V; j++) mt[j] = ld8(M + t * ms + 8 * j);                                       \
            for (int i = 0; i < R; i++) {                                                                      \
                const float s = x[i * xr + t * xt];                                                            \
                const v8 sv = {s, s, s, s, s, s, s, s};                                                        \
                for (int j = 0; j < V; j++) acc[i][j] = acc[i][j] + sv * mt[j];                                \
            }                                                                                                  \
        }                                                                                                      \
        for (int i = 0; i < R; i++)                                                                            \
            for (int j = 0; j < V; j++) {                                                                      \
                v8 r = acc[i][j];                                                                              \
                if (relu == 1) r = keep_positive(r, r);                                                        \
                if (relu == 2) r = keep_positive_or_nan(r);                                                    \
                if (mask) r = keep_positive(r, ld8(mask + i * mr + 8 * j));                                    \
                st8(z + i * zs + 8 * j, r);                                                                    \
            }                                                                                                  \
    }

DEF_TILE(1, 2)
DEF_TILE(2, 2)
DEF_TILE(3, 2)
DEF_TILE(4, 2)
DEF_TILE(5, 2)
DEF_TILE(6, 2)
DEF_TILE(1, 1)
DEF_TILE(2, 1)
DEF_TILE(3, 1)
DEF_TILE(4, 1)
DEF_TILE(5, 1)
DEF_TILE(6, 1)
DEF_TILE(7, 1)
DEF_TILE(8, 1)

typedef void (*tile_fn)(const float *, int64_t, int64_t, int64_t, const float *, int64_t, const float *, float *,
                        int64_t, int, const float *, int64_t);
static const tile_fn TILES2[] = {tile_1_2, tile_2_2, tile_3_2, tile_4_2, tile_5_2, tile_6_2};
static const tile_fn TILES1[] = {tile_1_1, tile_2_1, tile_3_1, tile_4_1, tile_5_1, tile_6_1, tile_7_1, tile_8_1};

/* The same sums for the last nc < 8 columns (a layer's 3 outputs): rows of M are loaded as 8 lanes
 * of which the first nc count (lanes are independent: the others never touch them); the rows whose
 * 8 lanes would run past M's last element are copied, zero-padded, first. R rows a tile. */
static void tail(const float *restrict x, int64_t xr, int64_t xt, int64_t n, int64_t rows, const float *restrict M,
                 int64_t ms, int64_t nc, const float *restrict init, float *restrict z, int64_t zs, int relu,
                 const float *restrict mask, int64_t mr) {
    enum { R = 8, COPIED = 16 };
    if (n < 1) { /* an empty sum: init (or 0) */
        for (int64_t i = 0; i < rows; i++)
            for (int64_t c = 0; c < nc; c++) {
                float val = init ? init[c] : 0.0f;
                if (relu && !(val > 0.0f) && (relu == 1 || val == val)) val = 0.0f;
                if (mask && !(mask[i * mr + c] > 0.0f)) val = 0.0f;
                z[i * zs + c] = val;
            }
        return;
    }
    /* rows t < direct can be loaded in place: t ms + 8 <= (n - 1) ms + nc */
    int64_t last = (n - 1) * ms + nc, direct = last >= 8 ? (last - 8) / ms + 1 : 0;
    if (direct > n) direct = n;
    if (n - direct > COPIED) direct = n - COPIED; /* cannot happen for ms >= 1 (8 / ms + 1 <= 9) */
    float copied[COPIED][8], ini[8] = {0};
    for (int64_t t = direct; t < n; t++)
        for (int c = 0; c < 8; c++) copied[t - direct][c] = c < nc ? M[t * ms + c] : 0.0f;
    if (init)
        for (int64_t c = 0; c < nc; c++) ini[c] = init[c];
    const v8 a0 = ld8(ini);
    for (int64_t i0 = 0; i0 < rows; i0 += R) {
        const int64_t r = rows - i0 < R ? rows - i0 : R;
        const float *xi = x + i0 * xr;
        v8 acc[R];
        for (int i = 0; i < R; i++) acc[i] = a0;
        for (int64_t t = 0; t < n; t++) {
            const v8 mt = t < direct ? ld8(M + t * ms) : ld8(copied[t - direct]);
            for (int i = 0; i < R; i++) {
                const float s = i < r ? xi[i * xr + t * xt] : 0.0f;
                const v8 sv = {s, s, s, s, s, s, s, s};
                acc[i] = acc[i] + sv * mt;
            }
        }
        for (int64_t i = 0; i < r; i++) {
            float out[8];
            st8(out, acc[i]);
            for (int64_t c = 0; c < nc; c++) {
                float val = out[c];
                if (relu && !(val > 0.0f) && (relu == 1 || val == val)) val = 0.0f;
                if (mask && !(mask[(i0 + i) * mr + c] > 0.0f)) val = 0.0f;
                z[(i0 + i) * zs + c] = val;
            }
        }
    }
}

/* The same sums for nc < 8 columns with the rows in the lanes instead (tail keeps 8 rows x 8
 * lanes of which nc count, and broadcasts every X(i, t): for 3 outputs 3 of 8 lanes work). Here
 * xs[t rp + i] = X(i, t), the rows a whole number of RV-vector groups: for each t each column's
 * M[t, c] is broadcast against RV vectors of rows, three columns at a time. Every element is the
 * same sequence of roundings as tail's (a product is the same whichever operand comes first), so the
 * same bits; only a NaN's sign may differ (x NaN times M -NaN), which no ReLU or check tells apart. */
#define DEF_LANES(RV)                                                                                          \
    static void lanes_##RV(const float *restrict xs, int64_t rp, int64_t n, int64_t rows,                     \
                           const float *restrict M, int64_t ms, int64_t nc, const float *restrict init,        \
                           float *restrict z, int64_t zs, int relu, const float *restrict mask, int64_t mr) { \
        for (int64_t i0 = 0; i0 < rows; i0 += 8 * RV)                                                          \
            for (int64_t c0 = 0; c0 < nc; c0 += 3) {                                                           \
                const int64_t cn = nc - c0 < 3 ? nc - c0 : 3;                                                  \
                v8 acc[3][RV];                                                                                 \
                for (int j = 0; j < 3; j++) {                                                                  \
                    const float a = init && j < cn ? init[c0 + j] : 0.0f;                                      \
                    for (int k = 0; k < RV; k++) acc[j][k] = (v8){a, a, a, a, a, a, a, a};                     \
                }                                                                                              \
                for (int64_t t = 0; t < n; t++) {                                                              \
                    v8 xv[RV];                                                                                 \
                    for (int k = 0; k < RV; k++) xv[k] = ld8(xs + t * rp + i0 + 8 * k);                        \
                    for (int j = 0; j < 3; j++) {                                                              \
                        const float w = j < cn ? M[t * ms + c0 + j] : 0.0f;                                    \
                        const v8 wv = {w, w, w, w, w, w, w, w};                                                \
                        for (int k = 0; k < RV; k++) acc[j][k] = acc[j][k] + xv[k] * wv;                       \
                    }                                                                                          \
                }                                                                                              \
                for (int j = 0; j < cn; j++)                                                                   \
                    for (int k = 0; k < RV; k++) {                                                             \
                        float out[8];                                                                          \
                        st8(out, acc[j][k]);                                                                   \
                        for (int l = 0; l < 8; l++) {                                                          \
                            const int64_t i = i0 + 8 * k + l;                                                  \
                            if (i >= rows) break;                                                              \
                            float val = out[l];                                                                \
                            if (relu && !(val > 0.0f) && (relu == 1 || val == val)) val = 0.0f;                \
                            if (mask && !(mask[i * mr + c0 + j] > 0.0f)) val = 0.0f;                           \
                            z[i * zs + c0 + j] = val;                                                          \
                        }                                                                                      \
                    }                                                                                          \
            }                                                                                                  \
    }
DEF_LANES(1)
DEF_LANES(2)
DEF_LANES(4)

/* tail's sums through lanes_RV: in place where X's rows are already in the lanes, X(i, t) =
 * x[i + t xt] (xr == 1: the weight gradient h^T g, whose rows are the layer's inputs; 2-3x
 * faster than tail); else, for a contiguous block of at least 32 rows X(i, t) = x[i xr + t]
 * (xr == n: a layer's forward, as in the prediction's blocks of 64 rows), through a t-major copy
 * made by the 8 x 8 transposes (10-25% faster). 0 when neither applies: the caller uses tail. */
#define LANES_COPY 4096 /* floats of the t-major copy, on the stack */
static void transpose(const float *restrict M, int64_t a, int64_t b, float *restrict out);
static int tail_lanes(const float *restrict x, int64_t xr, int64_t xt, int64_t n, int64_t rows,
                      const float *restrict M, int64_t ms, int64_t nc, const float *restrict init, float *restrict z,
                      int64_t zs, int relu, const float *restrict mask, int64_t mr) {
    if (n < 1 || rows < 1) return 0;
    const float *xs = x;
    int64_t rp = xt;
    float copy[LANES_COPY] __attribute__((aligned(32)));
    if (xr == 1 && xt == rows && rows % 8 == 0) {
        /* in place */
    } else if (xt == 1 && xr == n && rows % 8 == 0 && rows >= 32 && n * rows <= LANES_COPY) {
        transpose(x, rows, n, copy); /* below 32 rows the copy costs what the lanes save */
        rp = rows;
        xs = copy;
    } else {
        return 0;
    }
    const int64_t groups = rp / 8; /* whole vectors of rows; lanes_RV needs rows in groups of RV */
    if (groups % 4 == 0) lanes_4(xs, rp, n, rows, M, ms, nc, init, z, zs, relu, mask, mr);
    else if (groups % 2 == 0) lanes_2(xs, rp, n, rows, M, ms, nc, init, z, zs, relu, mask, mr);
    else lanes_1(xs, rp, n, rows, M, ms, nc, init, z, zs, relu, mask, mr);
    return 1;
}

/* z [rows, b] (row stride zs) = init + X M over all rows and the b columns (M [n, b] with row
 * stride ms; init: b floats or NULL), in tiles of 6 rows x 16 columns, then 8 x 8, then the
 * lane-masked tail. (6 x 16 keeps 12 sums, the two vectors of M and the broadcast in 15 of the 16
 * AVX registers; the 3 x 32 tile it replaced reloaded M from memory for every row and was 10-25%
 * slower on 32- and 64-wide layers, with the same bits.) */
static void product(const float *x, int64_t xr, int64_t xt, int64_t n, int64_t rows, const float *M, int64_t ms,
                    const float *init, float *z, int64_t zs, int64_t b, int relu, const float *mask, int64_t mr) {
    int64_t c0 = 0;
    while (b - c0 >= 8) {
        int64_t V = b - c0 >= 16 ? 2 : 1, R = V == 2 ? 6 : 8;
        const tile_fn *tiles = V == 2 ? TILES2 : TILES1;
        const float *ini = init ? init + c0 : NULL;
        const float *mk = mask ? mask + c0 : NULL;
        for (int64_t i = 0; i < rows; i += R) {
            int64_t r = rows - i < R ? rows - i : R;
            tiles[r - 1](x + i * xr, xr, xt, n, M + c0, ms, ini, z + i * zs + c0, zs, relu,
                         mk ? mk + i * mr : NULL, mr);
        }
        c0 += 8 * V;
    }
    if (b > c0 && !tail_lanes(x, xr, xt, n, rows, M + c0, ms, b - c0, init ? init + c0 : NULL, z + c0, zs, relu,
                              mask ? mask + c0 : NULL, mr))
        tail(x, xr, xt, n, rows, M + c0, ms, b - c0, init ? init + c0 : NULL, z + c0, zs, relu, mask ? mask + c0 : NULL,
             mr);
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

/* out [b, a] = M [a, b] transposed (8 x 8 blocks in vector registers where AVX is there) */
static void transpose(const float *restrict M, int64_t a, int64_t b, float *restrict out) {
    int64_t k0 = 0, c0 = 0;
#ifdef __AVX__
    for (; k0 + 8 <= a; k0 += 8)
        for (c0 = 0; c0 + 8 <= b; c0 += 8) {
            __m256 r[8], t[8];
            for (int i = 0; i < 8; i++) r[i] = _mm256_loadu_ps(M + (k0 + i) * b + c0);
            for (int i = 0; i < 8; i += 2) {
                t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
                t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
            }
            for (int i = 0; i < 8; i += 4) {
                r[i] = _mm256_shuffle_ps(t[i], t[i + 2], 0x44);
                r[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], 0xEE);
                r[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0x44);
                r[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0xEE);
            }
            for (int i = 0; i < 4; i++) {
                _mm256_storeu_ps(out + (c0 + i) * a + k0, _mm256_permute2f128_ps(r[i], r[i + 4], 0x20));
                _mm256_storeu_ps(out + (c0 + i + 4) * a + k0, _mm256_permute2f128_ps(r[i], r[i + 4], 0x31));
            }
        }
#endif
    /* what the blocks left: rows k >= k0 (all columns), and columns c >= c0 of the rows k < k0 */
    for (int64_t c = 0; c < b; c++)
        for (int64_t k = c < c0 ? k0 : 0; k < a; k++) out[c * a + k] = M[k * b + c];
}

/* s + d[0]^2 + d[1]^2 + ... in double, in order (a function of its own: the sum stays in a register) */
__attribute__((noinline)) static double square_sum(const float *d, int64_t n, double s) {
    for (int64_t q = 0; q < n; q++) s += (double)d[q] * (double)d[q];
    return s;
}

/* order[0..N) = 0..N-1 sorted by (keys[i], i): a stable radix sort of the keys' bits, mapped so
 * that their unsigned order is the floats' order (the same order as comparing the floats, for keys
 * that are not NaN or negative zero) */
static void argsort_keys(const float *keys, int64_t N, uint32_t *bits, uint32_t *bits2, int32_t *order,
                         int32_t *order2) {
    for (int64_t i = 0; i < N; i++) {
        uint32_t u;
        memcpy(&u, keys + i, sizeof u);
        bits[i] = (u & 0x80000000u) ? ~u : (u | 0x80000000u);
        order[i] = (int32_t)i;
    }
    for (int shift = 0; shift < 32; shift += 8) {
        int64_t count[257] = {0};
        for (int64_t i = 0; i < N; i++) count[((bits[i] >> shift) & 0xffu) + 1]++;
        for (int d = 0; d < 256; d++) count[d + 1] += count[d];
        for (int64_t i = 0; i < N; i++) {
            int64_t at = count[(bits[i] >> shift) & 0xffu]++;
            bits2[at] = bits[i];
            order2[at] = order[i];
        }
        uint32_t *tb = bits; bits = bits2; bits2 = tb;
        int32_t *to = order; order = order2; order2 = to;
    }
    /* four passes: the sorted keys are back in the caller's first arrays */
}

static int epoch_impl(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                      const float *y, int64_t group, int64_t N, int64_t bs, const float *keys, const double *steps,
                      double lr, double beta1, double beta2, const uint8_t *active, float eps, double *loss,
                      const float *anchor, const float *anchor_rate) {
    if (L < 1 || L > MAXL || bs < 1 || N < 1 || N > INT32_MAX) return 1;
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
    /* scratch: every layer's input activations (bs x width each), two gradient rows, one gradient,
     * a transposed weight matrix, the sort's arrays */
    float *acts = malloc(sizeof(float) * (size_t)(L * bs * width));
    float *ga = malloc(sizeof(float) * (size_t)(bs * width));
    float *gb = malloc(sizeof(float) * (size_t)(bs * width));
    float *grad = malloc(sizeof(float) * (size_t)P);
    float *wt = malloc(sizeof(float) * (size_t)(width * width));
    float *xs = malloc(sizeof(float) * (size_t)(N * d0)), *ys = malloc(sizeof(float) * (size_t)(N * dl));
    float *d = malloc(sizeof(float) * (size_t)(bs * dl));
    uint32_t *kb = malloc(sizeof(uint32_t) * (size_t)(2 * N));
    int32_t *order = malloc(sizeof(int32_t) * (size_t)(2 * N));
    float *rates = malloc(sizeof(float) * (size_t)nb); /* Adam's step size of each batch */
    if (!acts || !ga || !gb || !grad || !wt || !xs || !ys || !d || !kb || !order || !rates) {
        free(acts); free(ga); free(gb); free(grad); free(wt);
        free(xs); free(ys); free(d); free(kb); free(order); free(rates);
        return 2;
    }
    double rate_base = NAN; /* the step count the rates were computed for (NaN: none yet) */
    int64_t rate_done = 0;  /* how many of them */
    const float a1 = (float)(1.0 - beta1), a2 = (float)(1.0 - beta2);
    unsigned int csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040); /* flush denormals to zero (as Trainer.fit) */
    for (int64_t e = 0; e < E; e++) {
        if (!active[e]) continue;
        const float b1 = a1, b2 = a2;
        const int64_t blk = group > 0 ? e / group : 0;
        const float *xe = x + blk * N * d0, *ye = y + blk * N * dl;
        argsort_keys(keys + e * N, N, kb, kb + N, order, order + N);
        for (int64_t i = 0; i < N; i++) {
            const float *xr = xe + (int64_t)order[i] * d0, *yr = ye + (int64_t)order[i] * dl;
            for (int64_t c = 0; c < d0; c++) xs[i * d0 + c] = xr[c];
            for (int64_t c = 0; c < dl; c++) ys[i * dl + c] = yr[c];
        }
        double sq = 0.0;
        if (!(steps[e] == rate_base)) { /* another step count than the last member's: new step sizes */
            rate_base = steps[e];
            rate_done = 0;
        }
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
                product(h, a, 1, a, rows, W, b, bias, z, b, b, i + 1 < L, NULL, 0);
            }
            /* residual d = out - y, and the loss gradient g = scale * d (in ga) */
            for (int64_t q = 0; q < rows * dl; q++) {
                float r_ = ga[q] - yb[q];
                d[q] = r_;
                ga[q] = r_ * scale;
            }
            sq = square_sum(d, rows * dl, sq);
            /* backward, last layer first: g (rows x b) in ga */
            for (int64_t i = L - 1; i >= 0; i--) {
                int64_t a = dims[i], b = dims[i + 1];
                const float *W = theta + offw[i] + e * a * b;
                const float *h = acts + i * bs * width;
                float *gW = grad + pw[i], *gB = grad + pb[i];
                memset(gB, 0, sizeof(float) * (size_t)b);
                for (int64_t r = 0; r < rows; r++)
                    for (int64_t c = 0; c < b; c++) gB[c] += ga[r * b + c];
                /* h^T g: rows of gW are the inputs k, the sum runs over the batch's rows */
                product(h, 1, a, rows, a, ga, b, NULL, gW, b, b, 0, NULL, 0);
                if (i == 0) break;
                /* the gradient of the input, through the ReLU: g W^T as dot products for a few rows,
                 * else as products with W transposed [b, a] (the transpose pays off from 4 rows) */
                if (rows < 4) {
                    for (int64_t r = 0; r < rows; r++)
                        for (int64_t k = 0; k < a; k++)
                            gb[r * a + k] = h[r * a + k] > 0.0f ? dot(ga + r * b, W + k * b, b) : 0.0f;
                } else {
                    transpose(W, a, b, wt);
                    product(ga, b, 1, b, rows, wt, a, NULL, gb, a, a, 0, h, a);
                }
                float *t = ga; ga = gb; gb = t;
            }
            /* Adam, PyTorch's lerp form of the moments; the member's step size of this batch (the
             * same for every member of the same step count: computed for the first, then reused) */
            if (j >= rate_done) {
                const double t = steps[e] + (double)(j + 1);
                rates[j] = (float)(lr * sqrt(1.0 - pow(beta2, t)) / (1.0 - pow(beta1, t)));
                rate_done = j + 1;
            }
            const float step = rates[j];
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
                    if (anchor) { /* the pull toward the anchor, at most all the way back */
                        const float *an = anchor + off, *ar = anchor_rate + off;
                        for (int64_t q = 0; q < n; q++) {
                            float k = step * ar[q];
                            if (k > 1.0f) k = 1.0f; /* torch's clamp(max=1): NaN stays NaN */
                            th[q] = th[q] - (th[q] - an[q]) * k;
                        }
                    }
                }
            }
        }
        loss[e] = sq / (double)(N * dl);
    }
    _mm_setcsr(csr);
    /* ga and gb may have swapped: both still owned */
    free(acts); free(ga); free(gb); free(grad); free(wt);
    free(xs); free(ys); free(d); free(kb); free(order); free(rates);
    return 0;
}

int auv_fused_epoch(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                    const float *y, int64_t group, int64_t N, int64_t bs, const float *keys, const double *steps,
                    double lr, double beta1, double beta2, const uint8_t *active, float eps, double *loss) {
    return epoch_impl(E, L, dims, theta, m, v, x, y, group, N, bs, keys, steps, lr, beta1, beta2, active, eps, loss,
                      NULL, NULL);
}

/* The epoch with each Adam step followed by a pull toward anchor [E P] (theta's layout), as
 * Trainer.set_anchor: theta -= min(1, rate * anchor_rate) (theta - anchor), rate the batch's Adam
 * step size (an L2-SP pull, decoupled as AdamW's weight decay). */
int auv_fused_epoch_anchored(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v,
                             const float *x, const float *y, int64_t group, int64_t N, int64_t bs, const float *keys,
                             const double *steps, double lr, double beta1, double beta2, const uint8_t *active,
                             float eps, double *loss, const float *anchor, const float *anchor_rate) {
    return epoch_impl(E, L, dims, theta, m, v, x, y, group, N, bs, keys, steps, lr, beta1, beta2, active, eps, loss,
                      anchor, anchor_rate);
}

/* -- a whole fit: the epochs, their shuffles and Keras's early stopping in one call ------------------
 * The shuffle draws are torch.rand's on the CPU: the trainer's generator is a 32-bit Mersenne twister
 * (at::mt19937, state as torch.Generator.get_state() holds it) and a float32 uniform draw is
 * (next() & (2^24 - 1)) 2^-24, one per element of the [E, N] draw in row-major order. The caller
 * passes the generator's state in and writes it back after, so the generator ends where torch's own
 * loop would leave it. */
typedef struct {
    uint32_t *state; /* [624] */
    int32_t left;
    uint64_t next;
} twister;

static inline uint32_t twist(uint32_t u, uint32_t v) {
    return (((u & 0x80000000u) | (v & 0x7fffffffu)) >> 1) ^ ((v & 1u) ? 0x9908b0dfu : 0u);
}

static uint32_t mt_next(twister *g) {
    enum { MT_N = 624, MT_M = 397 };
    if (--g->left == 0) {
        uint32_t *p = g->state;
        g->left = MT_N;
        g->next = 0;
        for (int j = MT_N - MT_M + 1; --j; p++) *p = p[MT_M] ^ twist(p[0], p[1]);
        for (int j = MT_M; --j; p++) *p = p[MT_M - MT_N] ^ twist(p[0], p[1]);
        *p = p[MT_M - MT_N] ^ twist(p[0], g->state[0]);
    }
    uint32_t y = g->state[g->next++];
    y ^= (y >> 11);
    y ^= (y << 7) & 0x9d2c5680u;
    y ^= (y << 15) & 0xefc60000u;
    y ^= (y >> 18);
    return y;
}

/* n draws of torch.rand (float32) */
int auv_mt_uniform(uint32_t *state, int32_t *left, uint64_t *next, int64_t n, float *out) {
    twister g = {state, *left, *next};
    for (int64_t i = 0; i < n; i++) out[i] = (float)((double)(mt_next(&g) & 0xffffffu) * (1.0 / 16777216.0));
    *left = g.left;
    *next = g.next;
    return 0;
}

/* Up to max_epochs epochs (auv_fused_epoch's arguments, keys drawn here) with early stopping per
 * member, exactly Trainer._fit's loop: after each epoch every running member counts the epoch, a
 * non-finite loss marks it diverged[e] = 1 and stops it (the caller rolls it back), a loss below its
 * best resets its wait, else the wait grows and it stops at ``patience``; the fit ends when no
 * member runs. steps[e] grows by the epoch's batches for the members that trained. best, wait,
 * epochs, last_loss, running: the early-stopping state, in and out. Returns 0, or the epoch's error. */
static int fit_impl(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                    const float *y, int64_t group, int64_t N, int64_t bs, double *steps, double lr, double beta1,
                    double beta2, float eps, int64_t max_epochs, int64_t patience, uint32_t *mt_state,
                    int32_t *mt_left, uint64_t *mt_next_index, double *best, int64_t *wait, int64_t *epochs,
                    double *last_loss, uint8_t *running, uint8_t *diverged, float *keys, double *loss,
                    const float *anchor, const float *anchor_rate) {
    twister g = {mt_state, *mt_left, *mt_next_index};
    const int64_t nb = N / bs + (N % bs > 0);
    int rc = 0;
    for (int64_t ep = 0; ep < max_epochs; ep++) {
        for (int64_t q = 0; q < E * N; q++) keys[q] = (float)((double)(mt_next(&g) & 0xffffffu) * (1.0 / 16777216.0));
        rc = epoch_impl(E, L, dims, theta, m, v, x, y, group, N, bs, keys, steps, lr, beta1, beta2, running, eps, loss,
                        anchor, anchor_rate);
        if (rc != 0) break;
        int any = 0;
        for (int64_t e = 0; e < E; e++) {
            if (!running[e]) continue;
            steps[e] += (double)nb;
            epochs[e] += 1;
            const double l = loss[e];
            if (!isfinite(l)) { /* loss[e] keeps the value (inactive members' entries are not written) */
                diverged[e] = 1;
                running[e] = 0;
            } else if (l < best[e]) {
                best[e] = l;
                wait[e] = 0;
                last_loss[e] = l;
            } else {
                wait[e] += 1;
                last_loss[e] = l;
                if (wait[e] >= patience) running[e] = 0;
            }
            any |= running[e];
        }
        if (!any) break;
    }
    *mt_left = g.left;
    *mt_next_index = g.next;
    return rc;
}

int auv_fused_fit(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                  const float *y, int64_t group, int64_t N, int64_t bs, double *steps, double lr, double beta1,
                  double beta2, float eps, int64_t max_epochs, int64_t patience, uint32_t *mt_state, int32_t *mt_left,
                  uint64_t *mt_next_index, double *best, int64_t *wait, int64_t *epochs, double *last_loss,
                  uint8_t *running, uint8_t *diverged, float *keys, double *loss) {
    return fit_impl(E, L, dims, theta, m, v, x, y, group, N, bs, steps, lr, beta1, beta2, eps, max_epochs, patience,
                    mt_state, mt_left, mt_next_index, best, wait, epochs, last_loss, running, diverged, keys, loss, NULL,
                    NULL);
}

/* The fit with auv_fused_epoch_anchored's pull toward anchor after every step. */
int auv_fused_fit_anchored(int64_t E, int64_t L, const int64_t *dims, float *theta, float *m, float *v, const float *x,
                           const float *y, int64_t group, int64_t N, int64_t bs, double *steps, double lr,
                           double beta1, double beta2, float eps, int64_t max_epochs, int64_t patience,
                           uint32_t *mt_state, int32_t *mt_left, uint64_t *mt_next_index, double *best, int64_t *wait,
                           int64_t *epochs, double *last_loss, uint8_t *running, uint8_t *diverged, float *keys,
                           double *loss, const float *anchor, const float *anchor_rate) {
    return fit_impl(E, L, dims, theta, m, v, x, y, group, N, bs, steps, lr, beta1, beta2, eps, max_epochs, patience,
                    mt_state, mt_left, mt_next_index, best, wait, epochs, last_loss, running, diverged, keys, loss,
                    anchor, anchor_rate);
}

/* The ensemble's prediction for x [N, dims[0]]: mean[n, c] = (sum_e out_e[n, c]) * (1 / E)
 * (members in increasing order) and std[n, c] = sqrt((sum_e (out_e[n, c] - mean[n, c])^2) * (1 / E))
 * (the population spread), out_e member e's output, all in float32 (torch divides by E: an ulp
 * apart for some elements); hidden layers' ReLU keeps NaN, as torch's. Rows go through in blocks
 * that stay in the cache, every member's layers one after the other.
 * Either written out (mean, std: [N, dims[L]]; std may be NULL), or scored (y != NULL): the mean in
 * the targets' units, (double) mean * ystd[c] + ymean[c], against y [N, dims[L]] (double), adding
 * each output's squared errors into sse[c] (in row order). Returns 0; 3 when scoring met a mean
 * that is not finite (sse is then not meaningful); 1 for bad sizes, 2 out of memory. */
static int ensemble_pass(int64_t E, int64_t L, const int64_t *dims, const float *theta, const float *x, int64_t N,
                         float *mean, float *std, const double *y, const double *ymean, const double *ystd,
                         double *sse, double *rowsum) {
    if (L < 1 || L > MAXL || E < 1 || N < 0) return 1;
    enum { BLOCK = 64 };
    int64_t offw[MAXL], offb[MAXL], o = 0, width = 0;
    for (int64_t i = 0; i < L; i++) {
        int64_t a = dims[i], b = dims[i + 1];
        offw[i] = o; o += E * a * b;
        offb[i] = o; o += E * b;
        if (a > width) width = a;
        if (b > width) width = b;
    }
    const int64_t dl = dims[L], d0 = dims[0];
    float *h1 = malloc(sizeof(float) * (size_t)(BLOCK * width)), *h2 = malloc(sizeof(float) * (size_t)(BLOCK * width));
    float *outs = malloc(sizeof(float) * (size_t)(E * BLOCK * dl));
    if (!h1 || !h2 || !outs) {
        free(h1); free(h2); free(outs);
        return 2;
    }
    unsigned int csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040);
    const float inv = 1.0f / (float)E;
    int rc = 0;
    for (int64_t n0 = 0; n0 < N && rc == 0; n0 += BLOCK) {
        int64_t rows = N - n0 < BLOCK ? N - n0 : BLOCK;
        for (int64_t e = 0; e < E; e++) {
            const float *h = x + n0 * d0;
            for (int64_t i = 0; i < L; i++) {
                int64_t a = dims[i], b = dims[i + 1];
                float *z = i + 1 < L ? (h == h1 ? h2 : h1) : outs + e * BLOCK * dl;
                product(h, a, 1, a, rows, theta + offw[i] + e * a * b, b, theta + offb[i] + e * b, z, b, b,
                        i + 1 < L ? 2 : 0, NULL, 0);
                h = z;
            }
        }
        for (int64_t q = 0; q < rows * dl; q++) {
            float s = 0.0f;
            for (int64_t e = 0; e < E; e++) s += outs[e * BLOCK * dl + q];
            const float mu = s * inv;
            if (y) {
                const int64_t c = q % dl;
                if (!isfinite(mu)) {
                    rc = 3;
                    break;
                }
                const double err = ((double)mu * ystd[c] + ymean[c]) - y[n0 * dl + q];
                sse[c] += err * err;
                rowsum[n0 + q / dl] = c == 0 ? err * err : rowsum[n0 + q / dl] + err * err;
                continue;
            }
            mean[n0 * dl + q] = mu;
            if (!std) continue;
            float s2 = 0.0f;
            for (int64_t e = 0; e < E; e++) {
                const float dv = outs[e * BLOCK * dl + q] - mu;
                s2 += dv * dv;
            }
            std[n0 * dl + q] = sqrtf(s2 * inv);
        }
    }
    _mm_setcsr(csr);
    free(h1); free(h2); free(outs);
    return rc;
}

int auv_fused_predict(int64_t E, int64_t L, const int64_t *dims, const float *theta, const float *x, int64_t N,
                      float *mean, float *std) {
    return ensemble_pass(E, L, dims, theta, x, N, mean, std, NULL, NULL, NULL, NULL, NULL);
}

/* numpy's sum of a contiguous float64 array (pairwise: blocks of at most 128 summed in eight
 * interleaved partial sums), so that the mean squared error below is numpy's to the bit */
static double pairwise_sum(const double *a, int64_t n) {
    if (n < 8) {
        double r = 0.0; /* numpy starts from -0.0 only for an empty reduction of no consequence here */
        for (int64_t i = 0; i < n; i++) r += a[i];
        return r;
    }
    if (n <= 128) {
        double r[8];
        for (int k = 0; k < 8; k++) r[k] = a[k];
        int64_t i = 8;
        for (; i < n - (n % 8); i += 8)
            for (int k = 0; k < 8; k++) r[k] += a[i + k];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum(a, n2) + pairwise_sum(a + n2, n - n2);
}

/* The ensemble mean's score on x [N, dims[0]] against y [N, dims[L]] (ensemble_pass's scoring):
 * sse[c] = sum over rows of output c's squared error (numpy's np.sum(err ** 2, axis=0): in row
 * order, pairwise for a single output), *mse = the mean over rows of each row's sum over outputs
 * (numpy's np.mean(np.sum(err ** 2, axis=1))), both bit for bit. Returns
 * ensemble_pass's code (3: a mean that is not finite). */
int auv_fused_score(int64_t E, int64_t L, const int64_t *dims, const float *theta, const float *x, int64_t N,
                    const double *y, const double *ymean, const double *ystd, double *sse, double *mse) {
    if (L < 1 || L > MAXL || N < 1) return 1;
    for (int64_t c = 0; c < dims[L]; c++) sse[c] = 0.0;
    double *rowsum = malloc(sizeof(double) * (size_t)N);
    if (!rowsum) return 2;
    int rc = ensemble_pass(E, L, dims, theta, x, N, NULL, NULL, y, ymean, ystd, sse, rowsum);
    *mse = rc == 0 ? pairwise_sum(rowsum, N) / (double)N : NAN;
    if (dims[L] == 1) sse[0] = pairwise_sum(rowsum, N); /* numpy sums one contiguous column pairwise */
    free(rowsum);
    return rc;
}
