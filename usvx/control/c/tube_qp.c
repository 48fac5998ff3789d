/* The tube MPC's QP with its structure (docs/method.md section 5.1):

       min 1/2 x'Hx   s.t.   e_{k+1} = Ad_k e_k + Bd_k w_k + c_k  (k = 0..N-1),   lb <= x <= ub,

   x = [e_0, w_0, e_1, w_1, ..., e_N] (3 + 3 per stage), H block diagonal (3 x 3 blocks Q_0, R_0, ...,
   Q_{N-1}, R_{N-1}, P), e_0 free within its bounds (equal bounds: fixed). c = NULL: c_k = 0 (the tube
   MPC); the NMPC's real-time iteration (nmpc.py) passes the affine term of its linearized shooting.

   The dynamics are never factorized as rows of a dense matrix. For the equality-constrained problem
   min 1/2 x'Hx + g'x (no bound) a Riccati recursion gives x = -Kinv g in O(N) (Kinv: the inverse of H on
   the dynamics' null space), factorized once per QP. The bounds are handled by a dual active-set
   iteration over the constraints c'x <= b (c = +-unit vector), the one DAQP runs on its LDP: with the
   working set W, the constrained stationary point of the dual, S_W lam = -(b_W - C_W x_c) with S_ab = c_a' Kinv c_b,
   is solved (Cholesky of the small S_W); a negative multiplier is removed by a step towards it, else
   x = x_c + sum_a lam_a Y_a (x_c: the optimum on the dynamics alone; Y_a = -Kinv c_a) and the most violated bound is added, until none is violated
   by more than PRIMAL_TOL (DAQP's default primal tolerance). The optimum of this strictly convex QP is
   unique, so x is DAQP's to round-off (tests/test_tube_qp.py checks 1e-9 on every QP of the golden runs).

   Returns 1 (optimal), or a negative code for the caller to fall back on the general solver:
   -1 the Riccati recursion met a matrix that is not positive definite, -2 the working set became
   linearly dependent (S_W singular), -3 the iteration limit, -4 a non-finite number.
   info: [1/2 x'Hx, the largest violation of a bound or of the dynamics, iterations]. */
#include <math.h>
#include <string.h>

#define PRIMAL_TOL 1e-6   /* DAQP's default primal_tol */
#define DUAL_TOL 1e-12    /* DAQP's default dual_tol */
#define PIVOT_TOL 1e-14   /* a smaller pivot of S_W's Cholesky (relative to its diagonal): singular */

/* y = M x (3x3 column-major) */
static void mv(const double *M, const double *x, double *y) {
    for (int r = 0; r < 3; r++) y[r] = M[r] * x[0] + M[r + 3] * x[1] + M[r + 6] * x[2];
}
/* y = M' x */
static void mtv(const double *M, const double *x, double *y) {
    for (int c = 0; c < 3; c++) y[c] = M[3 * c] * x[0] + M[3 * c + 1] * x[1] + M[3 * c + 2] * x[2];
}
/* C = A B (3x3 column-major) */
static void mm(const double *A, const double *B, double *C) {
    for (int c = 0; c < 3; c++) mv(A, B + 3 * c, C + 3 * c);
}
/* C = A' B */
static void mtm(const double *A, const double *B, double *C) {
    for (int c = 0; c < 3; c++) mtv(A, B + 3 * c, C + 3 * c);
}
/* Cholesky of a symmetric 3x3 (column-major) into lower L; 0 when not positive definite */
static int chol3(const double *S, double *L) {
    memset(L, 0, 9 * sizeof(double));
    for (int j = 0; j < 3; j++) {
        double d = S[j + 3 * j];
        for (int k = 0; k < j; k++) d -= L[j + 3 * k] * L[j + 3 * k];
        if (!(d > 0)) return 0;
        L[j + 3 * j] = sqrt(d);
        for (int i = j + 1; i < 3; i++) {
            double s = S[i + 3 * j];
            for (int k = 0; k < j; k++) s -= L[i + 3 * k] * L[j + 3 * k];
            L[i + 3 * j] = s / L[j + 3 * j];
        }
    }
    return 1;
}
/* solve L L' y = b in place (L lower 3x3) */
static void cholsolve3(const double *L, double *b) {
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < i; k++) b[i] -= L[i + 3 * k] * b[k];
        b[i] /= L[i + 3 * i];
    }
    for (int i = 2; i >= 0; i--) {
        for (int k = i + 1; k < 3; k++) b[i] -= L[k + 3 * i] * b[k];
        b[i] /= L[i + 3 * i];
    }
}

typedef struct {
    int N;
    const double *H, *ab;  /* H's blocks (2N+1) x 9; ab: per stage Ad (9) then Bd (9) */
    double *Lu, *K, *L0;   /* per stage: chol(R + B'PB), K = -(R + B'PB)^-1 B'PA; chol(P_0) */
    double *Ps;            /* the cost-to-go matrices P_1 .. P_N (for the affine term) */
    double *kk;            /* per stage: the feedforward of a linear solve */
} riccati;

/* The backward recursion; 0 when a matrix is not positive definite. */
static int factorize(riccati *r) {
    double P[9], PA[9], PB[9], Ruu[9], Rux[9], Sxx[9], T[9];
    memcpy(P, r->H + 9 * (2 * r->N), sizeof P);
    for (int k = r->N - 1; k >= 0; k--) {
        memcpy(r->Ps + 9 * k, P, sizeof P);  /* P_{k+1} */
        const double *A = r->ab + 18 * k, *B = A + 9, *Q = r->H + 9 * (2 * k), *R = Q + 9;
        mm(P, A, PA), mm(P, B, PB);
        mtm(B, PB, T);
        for (int i = 0; i < 9; i++) Ruu[i] = R[i] + T[i];
        mtm(B, PA, Rux);
        mtm(A, PA, T);
        for (int i = 0; i < 9; i++) Sxx[i] = Q[i] + T[i];
        double *Lu = r->Lu + 9 * k, *K = r->K + 9 * k;
        if (!chol3(Ruu, Lu)) return 0;
        for (int c = 0; c < 3; c++) {  /* K = -Ruu^-1 Rux, column by column */
            for (int i = 0; i < 3; i++) K[i + 3 * c] = -Rux[i + 3 * c];
            cholsolve3(Lu, K + 3 * c);
        }
        mtm(Rux, K, T);  /* P = Sxx + Rux' K, symmetrized */
        for (int c = 0; c < 3; c++)
            for (int i = 0; i < 3; i++) P[i + 3 * c] = Sxx[i + 3 * c] + 0.5 * (T[i + 3 * c] + T[c + 3 * i]);
    }
    return chol3(P, r->L0);
}

/* The forward pass: e_0 = -P_0^-1 p_0, then w_k = K_k e_k + kk_k, e_{k+1} = Ad_k e_k + Bd_k w_k (+ c_k). */
static void forward(const riccati *r, const double *p, const double *c, double *x) {
    for (int i = 0; i < 3; i++) x[i] = -p[i];
    cholsolve3(r->L0, x);
    for (int k = 0; k < r->N; k++) {
        const double *A = r->ab + 18 * k, *B = A + 9;
        double *e = x + 6 * k, *w = e + 3, *en = e + 6, a[3], b[3];
        mv(r->K + 9 * k, e, w);
        for (int i = 0; i < 3; i++) w[i] += r->kk[3 * k + i];
        mv(A, e, a), mv(B, w, b);
        for (int i = 0; i < 3; i++) en[i] = a[i] + b[i] + (c ? c[3 * k + i] : 0.0);
    }
}

/* x = argmin 1/2 x'Hx + g'x on the dynamics, for g zero but at entry `at` (value s): x = -s Kinv e_at. */
static void solve_unit(riccati *r, int at, double s, double *x) {
    int N = r->N, start = at / 6;  /* stages after at's contribute nothing */
    double p[3] = {0, 0, 0}, ru[3], t[3];
    if (start >= N) {  /* e_N */
        p[at - 6 * N] = s;
        start = N;
    }
    for (int k = N - 1; k >= 0; k--) {
        const double *A = r->ab + 18 * k, *B = A + 9;
        double *kk = r->kk + 3 * k;
        if (k > start) { kk[0] = kk[1] = kk[2] = 0; continue; }
        mtv(B, p, ru);
        if (k == start && at % 6 >= 3) ru[at % 6 - 3] += s;
        for (int i = 0; i < 3; i++) kk[i] = -ru[i];
        cholsolve3(r->Lu + 9 * k, kk);
        mtv(A, p, t);
        if (k == start && at % 6 < 3) t[at % 6] += s;
        double Kt[3];
        mtv(r->K + 9 * k, ru, Kt);
        for (int i = 0; i < 3; i++) p[i] = t[i] + Kt[i];
    }
    forward(r, p, NULL, x);
}

/* x = argmin 1/2 x'Hx on the affine dynamics e_{k+1} = Ad_k e_k + Bd_k w_k + c_k (no bound). */
static void solve_affine(riccati *r, const double *c, double *x) {
    int N = r->N;
    double p[3] = {0, 0, 0}, pc[3], ru[3], t[3], Kt[3];
    for (int k = N - 1; k >= 0; k--) {
        const double *A = r->ab + 18 * k, *B = A + 9;
        double *kk = r->kk + 3 * k;
        mv(r->Ps + 9 * k, c + 3 * k, pc);
        for (int i = 0; i < 3; i++) pc[i] += p[i];
        mtv(B, pc, ru);
        for (int i = 0; i < 3; i++) kk[i] = -ru[i];
        cholsolve3(r->Lu + 9 * k, kk);
        mtv(A, pc, t);
        mtv(r->K + 9 * k, ru, Kt);
        for (int i = 0; i < 3; i++) p[i] = t[i] + Kt[i];
    }
    forward(r, p, c, x);
}

/* Cholesky of the m x m S (row-major, lower L into L); 0 when singular */
static int cholm(const double *S, double *L, int m) {
    for (int j = 0; j < m; j++) {
        double d = S[j * m + j];
        for (int k = 0; k < j; k++) d -= L[j * m + k] * L[j * m + k];
        if (!(d > PIVOT_TOL * fabs(S[j * m + j])) || !(d > 0)) return 0;
        L[j * m + j] = sqrt(d);
        for (int i = j + 1; i < m; i++) {
            double s = S[i * m + j];
            for (int k = 0; k < j; k++) s -= L[i * m + k] * L[j * m + k];
            L[i * m + j] = s / L[j * m + j];
        }
    }
    return 1;
}

/* The working set's capacity: S_W is positive definite only for at most 3 + 3N constraints (the
   dimension of the dynamics' null space). */
static int capacity(int N) { return 3 * N + 4; }

/* Sizes of the caller's work arrays for horizon N: doubles, ints. */
long tube_qp_work_size(int N) {
    long nv = 6 * N + 3, cap = capacity(N);
    return 36 * N + 9 + 3 * N + nv + nv * cap + 2 * cap * cap + 3 * cap;
}
long tube_qp_iwork_size(int N) { return 3 * capacity(N); }

int tube_qp(int N, const double *H, const double *ab, const double *c, const double *lb, const double *ub, double *x,
            double *info, double *buf, int *ibuf) {
    const int nv = 6 * N + 3, cap = capacity(N), iter_limit = 4 * nv + 100;
    riccati r = {N, H, ab, NULL, NULL, NULL, NULL, NULL};
    /* working set: variable idx[a], sign sg[a] (+1 upper, -1 lower), equality eq[a]; Y: its primal
       responses Y_a = -Kinv c_a (nv each) */
    r.Lu = buf, r.K = r.Lu + 9 * N, r.L0 = r.K + 9 * N, r.kk = r.L0 + 9, r.Ps = r.kk + 3 * N;
    double *xc = r.Ps + 9 * N, *Y = xc + nv, *S = Y + (size_t)nv * cap, *L = S + (size_t)cap * cap, *lam = L + (size_t)cap * cap,
           *star = lam + cap, *rhs = star + cap;
    int *idx = ibuf, *sg = idx + cap, *eq = sg + cap, n = 0, flag = -3, it = 0;
    if (!factorize(&r)) { flag = -1; goto done; }
    if (c) solve_affine(&r, c, xc);  /* the point from which the bounds' multipliers move x */
    else memset(xc, 0, sizeof(double) * nv);
    for (int i = 0; i < nv; i++)  /* equal bounds: equalities, always in W */
        if (ub[i] - lb[i] <= 0) {
            if (n == cap) { flag = -2; goto done; }
            idx[n] = i, sg[n] = 1, eq[n] = 1, lam[n] = 0;
            solve_unit(&r, i, 1.0, Y + (size_t)n * nv);
            n++;
        }
    for (it = 1; it <= iter_limit; it++) {
        /* the constrained stationary point of the dual on W: S lam* = -(b - C x_c) */
        for (int a = 0; a < n; a++) {
            for (int b = 0; b < n; b++) S[a * n + b] = -sg[a] * Y[(size_t)b * nv + idx[a]];
            rhs[a] = -((sg[a] > 0 ? ub[idx[a]] : -lb[idx[a]]) - sg[a] * xc[idx[a]]);
        }
        for (int a = 0; a < n; a++)  /* symmetrize the round-off */
            for (int b = 0; b < a; b++) S[a * n + b] = S[b * n + a] = 0.5 * (S[a * n + b] + S[b * n + a]);
        if (n > 0 && !cholm(S, L, n)) { flag = -2; goto done; }
        for (int a = 0; a < n; a++) {
            double s = rhs[a];
            for (int k = 0; k < a; k++) s -= L[a * n + k] * star[k];
            star[a] = s / L[a * n + a];
        }
        for (int a = n - 1; a >= 0; a--) {
            double s = star[a];
            for (int k = a + 1; k < n; k++) s -= L[k * n + a] * star[k];
            star[a] = s / L[a * n + a];
        }
        /* a negative multiplier: step towards lam* until the first reaches zero, and remove it */
        int block = -1;
        double tau = 1.0;
        for (int a = 0; a < n; a++)
            if (!eq[a] && star[a] < -DUAL_TOL) {
                double t = lam[a] / (lam[a] - star[a]);
                if (block < 0 || t < tau) tau = t, block = a;
            }
        if (block >= 0) {
            for (int a = 0; a < n; a++) lam[a] += tau * (star[a] - lam[a]);
            n--;  /* remove `block`: move the last into its place */
            if (block != n) {
                idx[block] = idx[n], sg[block] = sg[n], eq[block] = eq[n], lam[block] = lam[n];
                memcpy(Y + (size_t)block * nv, Y + (size_t)n * nv, sizeof(double) * nv);
            }
            continue;
        }
        for (int a = 0; a < n; a++) lam[a] = star[a];
        /* the primal point and its most violated bound */
        memcpy(x, xc, sizeof(double) * nv);
        for (int a = 0; a < n; a++)
            for (int j = 0; j < nv; j++) x[j] += lam[a] * Y[(size_t)a * nv + j];
        int worst = -1, side = 0;
        double most = PRIMAL_TOL;
        for (int j = 0; j < nv; j++) {
            if (!isfinite(x[j])) { flag = -4; goto done; }
            if (x[j] - ub[j] > most) most = x[j] - ub[j], worst = j, side = 1;
            if (lb[j] - x[j] > most) most = lb[j] - x[j], worst = j, side = -1;
        }
        if (worst < 0) { flag = 1; break; }
        for (int a = 0; a < n; a++)
            if (idx[a] == worst) { flag = -2; goto done; }  /* active and violated: dependent */
        if (n == cap) { flag = -2; goto done; }
        idx[n] = worst, sg[n] = side, eq[n] = 0, lam[n] = 0;
        solve_unit(&r, worst, (double)side, Y + (size_t)n * nv);
        n++;
    }
    if (flag == 1) {  /* cost and the largest violation, as the caller's check takes them */
        double cost = 0, viol = -INFINITY, t[3];
        for (int b = 0; b < 2 * N + 1; b++) {
            mv(H + 9 * b, x + 3 * b, t);
            cost += 0.5 * (t[0] * x[3 * b] + t[1] * x[3 * b + 1] + t[2] * x[3 * b + 2]);
        }
        for (int j = 0; j < nv; j++) viol = fmax(viol, fmax(lb[j] - x[j], x[j] - ub[j]));
        for (int k = 0; k < N; k++) {
            double a[3], b[3];
            mv(ab + 18 * k, x + 6 * k, a), mv(ab + 18 * k + 9, x + 6 * k + 3, b);
            for (int i = 0; i < 3; i++) viol = fmax(viol, fabs(a[i] + b[i] + (c ? c[3 * k + i] : 0) - x[6 * k + 6 + i]));
        }
        info[0] = cost, info[1] = viol;
    }
done:
    info[2] = it;
    return flag;
}
