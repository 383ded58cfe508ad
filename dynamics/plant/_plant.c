/* Control periods of the plant for a batch of command sequences, in float64: Plant.period
 * (dynamics/plant/equations.py) in C, for the planners that plan on a plant (the oracles and the
 * nominal-model rows). dynamics/plant/fast.py builds the per-period arrays and binds it; the numpy and
 * torch code stays the fallback and the reference the tests check this against.
 *
 * Per period, under that period's conditions: the thruster speeds follow the commands through the
 * lag (a share alpha of the gap closed per RK4 sub-step, at most rate per sub-step, saturated, held
 * at zero where stuck), the thrust maps and efficiencies give the force, and RK4 integrates
 *     nu_dot = T + [nu_r (x) nu_r, nu_r, |nu_r| nu_r] W + (r v_c, -r u_c, 0),   nu_r = nu - nu_c,
 * T = (sum_j g_j(n_j) e_j b_j + extra) M^-T, with the heading integrated alongside (the current's
 * direction in the body frame depends on it). */

#include <math.h>
#include <stdint.h>
#include <string.h>

#define AUV_PLANT_VERSION 2
#define MAXN 64 /* thrusters at most */

typedef struct {
    int64_t K, H, N, substeps; /* sequences, periods, thrusters, RK4 steps per period */
    double h;                  /* sub-step length [s] */
    const double *W;           /* [H][15][3] the folded bilinear, linear and |nu| nu terms, per period */
    const double *MinvT;       /* [H][3][3] */
    const double *BT;          /* [N][3] thruster j's force direction and moment arm */
    const double *k;           /* [N][4] the thrust map: forward linear, quadratic; reverse linear, quadratic */
    const double *dz;          /* [N] the dead band: no thrust for |n| <= dz, the map at sign(n) (|n| - dz) beyond */
    const double *eff;         /* [H][N] thrust efficiency */
    const uint8_t *stuck;      /* [H][N] speed held at zero */
    const double *extra;       /* [H][3] constant force: the bias and any extra force */
    const double *current;     /* [H][2] world-frame water current (Vx, Vy) */
    const double *lo, *hi;     /* [N] speed saturation */
    const double *alpha;       /* [N] share of the gap to the command closed per sub-step */
    const double *rate;        /* [N] largest change per sub-step (INFINITY: none) */
    const double *nu0;         /* [K][3] starts (shared: stride 0) */
    const double *n0;          /* [K][N] */
    const double *psi0;        /* [K] */
    int64_t shared_start;      /* 1: one start for every sequence (row 0 of nu0, n0, psi0) */
    const double *U;           /* [K][H][N] commands */
    const double *drift;       /* [3] added to nu after each period, or NULL */
    double *nu_out;            /* [K][H + 1][3] */
    double *n_out;             /* [K][N] the speeds after the last period */
    double *psi_out;           /* [K] */
} auv_periods;

int auv_plant_version(void) { return AUV_PLANT_VERSION; }

static inline double thrust(const double *k, double dz, double n) {
    if (dz > 0.0) n = n > dz ? n - dz : (n < -dz ? n + dz : 0.0);
    const double a = fabs(n);
    return n >= 0.0 ? k[0] * n + k[1] * n * a : k[2] * n + k[3] * n * a;
}

/* nu_dot at state x and heading p, force term T, the period's W and current */
static inline void deriv(const double *x, double p, const double *T, const double *W, double Vx, double Vy,
                         int current, double *out) {
    double xr[3] = {x[0], x[1], x[2]}, uc = 0.0, vc = 0.0;
    if (current) {
        const double cp = cos(p), sp = sin(p);
        uc = Vx * cp + Vy * sp;
        vc = -Vx * sp + Vy * cp;
        xr[0] -= uc;
        xr[1] -= vc;
    }
    double f[15];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) f[3 * a + b] = xr[a] * xr[b];
    for (int a = 0; a < 3; a++) {
        f[9 + a] = xr[a];
        f[12 + a] = fabs(xr[a]) * xr[a];
    }
    for (int c = 0; c < 3; c++) {
        double s = T[c];
        for (int q = 0; q < 15; q++) s += f[q] * W[3 * q + c];
        out[c] = s;
    }
    if (current) {
        out[0] += xr[2] * vc;
        out[1] -= xr[2] * uc;
    }
}

int auv_plant_periods(const auv_periods *a) {
    const int64_t K = a->K, H = a->H, N = a->N, m = a->substeps;
    if (K < 0 || H < 0 || N < 1 || N > MAXN || m < 1) return 1;
    const double h = a->h;
    for (int64_t s = 0; s < K; s++) {
        const int64_t st = a->shared_start ? 0 : s;
        double nu[3], n[MAXN], psi = a->psi0[st];
        memcpy(nu, a->nu0 + 3 * st, sizeof nu);
        memcpy(n, a->n0 + N * st, sizeof(double) * (size_t)N);
        double *out = a->nu_out + s * (H + 1) * 3;
        memcpy(out, nu, sizeof nu);
        for (int64_t t = 0; t < H; t++) {
            const double *W = a->W + t * 45, *Mi = a->MinvT + t * 9, *e = a->eff + t * N, *cmd = a->U + (s * H + t) * N;
            const uint8_t *stuck = a->stuck + t * N;
            const double Vx = a->current[2 * t], Vy = a->current[2 * t + 1];
            const int current = Vx != 0.0 || Vy != 0.0;
            for (int64_t j = 0; j < m; j++) {
                double tau[3] = {a->extra[3 * t], a->extra[3 * t + 1], a->extra[3 * t + 2]};
                for (int64_t i = 0; i < N; i++) { /* the lag toward the saturated command, then the thrust */
                    const double target = fmin(fmax(cmd[i], a->lo[i]), a->hi[i]);
                    double step = a->alpha[i] * (target - n[i]);
                    step = fmin(fmax(step, -a->rate[i]), a->rate[i]);
                    n[i] = stuck[i] ? 0.0 : fmin(fmax(n[i] + step, a->lo[i]), a->hi[i]);
                    const double g = thrust(a->k + 4 * i, a->dz[i], n[i]) * e[i];
                    for (int c = 0; c < 3; c++) tau[c] += g * a->BT[3 * i + c];
                }
                double T[3];
                for (int c = 0; c < 3; c++) T[c] = tau[0] * Mi[c] + tau[1] * Mi[3 + c] + tau[2] * Mi[6 + c];
                double k1[3], k2[3], k3[3], k4[3], s2[3], s3[3], s4[3];
                deriv(nu, psi, T, W, Vx, Vy, current, k1);
                for (int c = 0; c < 3; c++) s2[c] = nu[c] + 0.5 * h * k1[c];
                deriv(s2, psi + 0.5 * h * nu[2], T, W, Vx, Vy, current, k2);
                for (int c = 0; c < 3; c++) s3[c] = nu[c] + 0.5 * h * k2[c];
                deriv(s3, psi + 0.5 * h * s2[2], T, W, Vx, Vy, current, k3);
                for (int c = 0; c < 3; c++) s4[c] = nu[c] + h * k3[c];
                deriv(s4, psi + h * s3[2], T, W, Vx, Vy, current, k4);
                psi += h / 6.0 * (nu[2] + 2.0 * s2[2] + 2.0 * s3[2] + s4[2]);
                for (int c = 0; c < 3; c++) nu[c] += h / 6.0 * (k1[c] + 2.0 * k2[c] + 2.0 * k3[c] + k4[c]);
            }
            if (a->drift)
                for (int c = 0; c < 3; c++) nu[c] += a->drift[c];
            memcpy(out + 3 * (t + 1), nu, sizeof nu);
        }
        memcpy(a->n_out + N * s, n, sizeof(double) * (size_t)N);
        a->psi_out[s] = psi;
    }
    return 0;
}
