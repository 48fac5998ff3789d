/* The usvx controller FMU (see usvx_controller.h): sampling, the fallback of Theorem 1, eq. 27 between samples. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "usvx_controller.h"
#include "usvx_ctrl.h"

#if !UC_REF_INPUTS
extern const double usvx_reference[UC_N_NODES][9]; /* eta_bar (x, y, psi), nu_bar (u, v, r), eta_bar_dot per node */
#endif

static const double POSE0[3] = UC_POSE0;
static const double PAR0[UC_N_PAR] = UC_PAR0;  /* the parameters at export */
#define VMIN(m) ((m)->par + UC_PAR_VELOCITY_MIN)  /* the velocity limits */
#define VMAX(m) ((m)->par + UC_PAR_VELOCITY_MAX)
#define ERROR_MAX(m) ((m)->par + UC_PAR_ERROR_MAX)  /* the state limits on e: the tube's reach */
static const char *const AXES[3] = {"x", "y", "psi"};
#if UC_REF_INPUTS
static int predict(UsvxModel *m, long k);
#endif
#define HSUB (UC_DT / UC_S)           /* the substep, s */
#define HNODE (UC_DT / (2.0 * UC_S))  /* the reference table's spacing, s */

typedef int (*CasadiFn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*CasadiWork)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);

/* Call a generated Function with its work arrays on the heap (the QP's are large). 0 on success. */
static int call(CasadiFn f, CasadiWork work, int (*checkout)(void), void (*release)(int), int n_in, int n_out,
                const double **in, double **out) {
    casadi_int na, nr, niw, nw;
    const casadi_real **arg;
    casadi_real **res, *w;
    casadi_int *iw;
    int mem, flag = -1, k;
    work(&na, &nr, &niw, &nw);
    arg = (const casadi_real **)calloc((size_t)na + 1, sizeof(*arg));
    res = (casadi_real **)calloc((size_t)nr + 1, sizeof(*res));
    iw = (casadi_int *)calloc((size_t)niw + 1, sizeof(*iw));
    w = (casadi_real *)calloc((size_t)nw + 1, sizeof(*w));
    if (arg && res && iw && w) {
        for (k = 0; k < n_in; k++) arg[k] = in[k];
        for (k = 0; k < n_out; k++) res[k] = out[k];
        mem = checkout();
        if (mem >= 0) {
            flag = f(arg, res, iw, w, mem);
            release(mem);
        }
    }
    free(arg); free(res); free(iw); free(w);
    return flag;
}

#define CALL(name, n_in, n_out, in, out) \
    call(name, name##_work, name##_checkout, name##_release, n_in, n_out, in, out)

/* Queue a message for the wrapper's logger (dropped if UC_LOG_SLOTS are pending: the wrapper takes them all
 * after every call, so that only happens if one call says more than that). */
static void say(UsvxModel *m, const char *fmt, ...) {
    va_list ap;
    if (m->log_pending >= UC_LOG_SLOTS) return;
    va_start(ap, fmt);
    vsnprintf(m->log[(m->log_head + m->log_pending) % UC_LOG_SLOTS], sizeof(m->log[0]), fmt, ap);
    va_end(ap);
    m->log_pending++;
}

int usvx_take_log(UsvxModel *m, const char **text) {
    if (m->log_pending <= 0) return 0;
    *text = m->log[m->log_head];
    m->log_head = (m->log_head + 1) % UC_LOG_SLOTS;
    m->log_pending--;
    return 1;
}

void usvx_reset(UsvxModel *m) {
    memset(m, 0, sizeof(*m));
    memcpy(m->pose, POSE0, sizeof(m->pose));
    memcpy(m->par, PAR0, sizeof(m->par));
#if UC_TUNABLE
    {
        static const double P0[UC_P_SIZE] = UC_P0, H0[UC_H_NNZ] = UC_H0;
        memcpy(m->p, P0, sizeof(m->p));
        memcpy(m->hnz, H0, sizeof(m->hnz));
    }
#endif
    m->h = HSUB;
#if UC_REF_INPUTS
    {
        static const double COM0[3] = UC_COM0;
        memcpy(m->com, COM0, sizeof(m->com));
        m->kf = -1;
        predict(m, 0);  /* the rows the parameters' checks see before the first decision */
        m->kf = -1;
    }
#endif
    m->evaluated_at = NAN;
    m->dirty = 1;
    m->k = -1;
}

static int finite3(const double v[3]) { return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]); }

/* The first axis on which |e| exceeds error_max, or -1 (also for a NaN e: that is a bad input, not an excursion). */
static int outside(const UsvxModel *m, const double e[3]) {
    int c;
    for (c = 0; c < 3; c++)
        if (fabs(e[c]) > ERROR_MAX(m)[c]) return c;
    return -1;
}

/* The command nu = nu_bar + omega saturated at the scenario's limits: with 'absolute' bounds nu itself in
 * [VMIN, VMAX], with 'deviation' bounds omega = nu - nu_bar in [VMIN, VMAX] (usvx.control.mpc's constraint on
 * the same quantity). Within the limits it is nu_bar + omega, bit for bit. */
static void saturate(const UsvxModel *m, const double nu_bar[3], const double omega[3], double nu[3]) {
    int c;
    for (c = 0; c < 3; c++)
#if UC_BOUNDS_ABSOLUTE
        nu[c] = fmin(fmax(nu_bar[c] + omega[c], VMIN(m)[c]), VMAX(m)[c]);
#else
        nu[c] = nu_bar[c] + fmin(fmax(omega[c], VMIN(m)[c]), VMAX(m)[c]);
#endif
}

/* The index of the point of the grid of spacing `step` that t is on (within 1e-9 (1 + index) spacings: the rounding of a sum of steps), or -1. */
static long on_grid(double t, double step) {
    double n = t / step;
    long r = lround(n);
    return (r >= 0 && fabs(n - (double)r) <= 1e-9 * (1.0 + fabs(n))) ? r : -1;
}

static long substep_of(double t) { return on_grid(t, HSUB); }

/* The last sample index k with k dt <= t (a time within 1e-9 of a sample, relative, counts as on it). */
static long sample_due(double t) {
    double x = t / UC_DT;
    return (long)floor(x + 1e-9 * (1.0 + fabs(x)));
}

/* The reference's row at usvx's node j (eta_bar, nu_bar, eta_bar_dot), clamped to what is known: the table, or
 * with UC_REF_INPUTS the prediction of the last sample (from its node m->row0 on). */
static const double *node(const UsvxModel *m, long j) {
#if UC_REF_INPUTS
    j -= m->row0;
    if (j < 0) j = 0;
    if (j > UC_N_ROWS - 1) j = UC_N_ROWS - 1;
    return m->rows[j];
#else
    (void)m;
    if (j < 0) j = 0;
    if (j > UC_N_NODES - 1) j = UC_N_NODES - 1;
    return usvx_reference[j];
#endif
}

/* The last node whose row is known. */
static long last_node(const UsvxModel *m) {
#if UC_REF_INPUTS
    return m->row0 + UC_N_ROWS - 1;
#else
    (void)m;
    return UC_N_NODES - 1;
#endif
}

#if UC_REF_INPUTS
/* The reference from the command input (docs/method.md section 7.2, "A reference from the master"): the
 * command filter's state at sample k (m->xk) and its prediction over the horizon with the command held at its
 * value now (usvx_ctrl_predict), into m->rows from node 2 k S on. The filter starts at the vessel's initial
 * pose (filter.start: vessel) or at the first command; between samples it follows the prediction. */
static int predict(UsvxModel *m, long k) {
    const double *in[2] = {m->xk, m->com};
    double *out[2] = {&m->rows[0][0], m->xnext};
    long n;
    if (m->kf < 0 || k < m->kf) {  /* the first decision (or an FMU state from before it): start the filter */
        int c;
        memset(m->xk, 0, sizeof(m->xk));
        for (c = 0; c < 3; c++) m->xk[c * UC_FILTER_ORDER] = UC_FILTER_START_VESSEL ? POSE0[c] : m->com[c];
        for (n = 0; n < k; n++) {  /* started late: the filter from t = 0 under the command held */
            if (CALL(usvx_ctrl_predict, 2, 2, in, out)) return -1;
            memcpy(m->xk, m->xnext, sizeof(m->xk));
        }
    } else if (k > m->kf) {  /* the state at sample k: the last prediction's one interval on, then held commands */
        const double *held[2] = {m->xk, m->com_held};
        memcpy(m->xk, m->xnext, sizeof(m->xk));
        for (n = m->kf + 1; n < k; n++) {
            if (CALL(usvx_ctrl_predict, 2, 2, held, out)) return -1;
            memcpy(m->xk, m->xnext, sizeof(m->xk));
        }
    }
    if (CALL(usvx_ctrl_predict, 2, 2, in, out)) return -1;
    memcpy(m->com_held, m->com, sizeof(m->com_held));
    m->kf = k;
    m->row0 = 2 * k * UC_S;
    return 0;
}
#endif

/* The reference eta_bar, nu_bar at time t, clamped to what is known: on a node its row (bit for bit), between two
 * nodes usvx_ctrl_refat (cubic Hermite of eta_bar on eta_bar_dot, nu_bar = R(psi_bar)^T eta_bar_dot). */
static int reference_at(const UsvxModel *m, double t, double eta_bar[3], double nu_bar[3]) {
    long j = on_grid(t, HNODE);
    double s, x;
    if (j < 0 && t > 0.0) {
        s = t / HNODE;
        j = (long)floor(s);
        if (j < last_node(m)) {
            const double *in[3] = {node(m, j), node(m, j + 1), &x};
            double *out[2] = {eta_bar, nu_bar};
            x = s - (double)j;
            return CALL(usvx_ctrl_refat, 3, 2, in, out);
        }
    }
    memcpy(eta_bar, node(m, j < 0 ? 0 : j), 3 * sizeof(double));
    memcpy(nu_bar, node(m, j < 0 ? 0 : j) + 3, 3 * sizeof(double));
    return 0;
}

/* e_bar*(t) of the decision d for sample k, t in [t_k, t_k+1]: on a substep its point of d->traj (bit for bit),
 * between two substeps usvx_ctrl_ebar (cubic Hermite on the nominal rate A e_bar + B omega_bar at both ends). */
static int ebar_at(const UsvxModel *m, const UcDecision *d, long k, double t, double e_bar[3]) {
    double tau = t - (double)k * UC_DT, s, x;
    long i = on_grid(tau, HSUB), j;
    if (i < 0 && tau > 0.0) {
        s = tau / HSUB;
        i = (long)floor(s);
        if (i < UC_S) {
            double r0[3], r1[3];
            const double *in[6] = {d->traj + 3 * i, d->traj + 3 * (i + 1), d->omega_bar, r0, r1, &x};
            double *out[1] = {e_bar};
            int c;
            j = 2 * (k * UC_S + i);
            for (c = 0; c < 3; c++) {
                r0[c] = node(m, j)[2 + c];
                r1[c] = node(m, j + 2)[2 + c];
            }
            x = s - (double)i;
            return CALL(usvx_ctrl_ebar, 6, 1, in, out);
        }
    }
    if (i < 0) i = 0;
    if (i > UC_S) i = UC_S;
    memcpy(e_bar, d->traj + 3 * i, 3 * sizeof(double));
    return 0;
}

/* omega = omega_bar + on K(ref3) (e - e_bar) - R(psi_c)^T d_hat: the law of eq. 27 with K at the reference
 * ref3 = (psi_bar, u_bar, v_bar) of the point, and the offset-free cancellation at the heading psi_c where the
 * feedforward is taken (usvx_ctrl_law; d_hat NULL: none). */
static int law(const double omega_bar[3], const double e[3], const double e_bar[3], double on, const double ref3[3],
               const double *d_hat, double psi_c, double omega[3]) {
    const double zero[3] = {0.0, 0.0, 0.0};
    const double *in[7] = {omega_bar, e, e_bar, &on, ref3, d_hat ? d_hat : zero, &psi_c};
    double *out[1] = {omega};
    return CALL(usvx_ctrl_law, 7, 1, in, out);
}

#if UC_OBSERVER
/* The pending step's part of Q_k: h [sinc(dpsi / 2) R(psi_mid) (u, v); r] from its start heading to the pose's
 * heading now, with the command held over it (usvx_ctrl_held; docs/method.md section 5.6). */
static int held_step(const UsvxModel *m, double dQ[3]) {
    const double *in[4] = {&m->pend_psi, &m->pose[2], m->pend_nu, &m->pend_h};
    double *out[1] = {dQ};
    return CALL(usvx_ctrl_held, 4, 1, in, out);
}

/* The sampled observer at the sample of m->cur (usvx.control.observer.Estimator.update): from the estimate of
 * the decision before, the interval's Q (the committed steps plus the pending one, which ends at the pose now)
 * and the pose. The first sample, one after a jump in time or after a non-finite pose starts eta_hat at the pose
 * (A3 of section 5.6) and keeps d_hat (d_hat0 at first). Reads the committed state only: re-deciding at the same
 * sample gives the same estimate from the same pose. */
static int observe(UsvxModel *m) {
    static const double D_HAT0[3] = UC_D_HAT0;
    UcDecision *d = &m->cur;
    const UcDecision *p = &m->prev;
    double Q[3], eh[3], dh[3];
    int c, finite = finite3(m->pose);
    memcpy(d->d_hat, p->has_estimate ? p->d_hat : D_HAT0, sizeof(d->d_hat));
    d->has_estimate = 1;
    if (finite && p->valid && p->has_estimate && p->eta_hat_ok && m->obs_pending) {
        if (held_step(m, Q)) return -1;
        for (c = 0; c < 3; c++) Q[c] += m->obs_acc[c];
        {
            /* the interval's length: dt, or the time between two decisions made off the sample times */
            double T = m->time - p->t_dec;
            const double *in[5] = {p->eta_hat, p->d_hat, Q, m->pose, &T};
            double *out[2] = {eh, dh};
            if (fabs(T - UC_DT) <= 1e-9 * UC_DT) T = UC_DT;
            if (CALL(usvx_ctrl_observe, 5, 2, in, out)) return -1;
        }
        if (finite3(eh) && finite3(dh)) {
            memcpy(d->eta_hat, eh, sizeof(eh));
            memcpy(d->d_hat, dh, sizeof(dh));
            d->eta_hat_ok = 1;
            return 0;
        }
    }
    memcpy(d->eta_hat, m->pose, sizeof(d->eta_hat));
    d->eta_hat_ok = finite;
    return 0;
}
#endif

/* The decision at sample k from the pose now and the decision before it (the fallback of Theorem 1). */
static int decide(UsvxModel *m, long k) {
    long j0 = 2 * k * UC_S, j, c;
    UcDecision *d = &m->cur;
    const UcDecision *p = &m->prev;
    double e[3], x[UC_NV], cost = NAN, viol = NAN, empty = NAN, window[4 * (2 * UC_N + 1)], nodes[9 * (2 * UC_S + 1)];
    const double zero[3] = {0.0, 0.0, 0.0};
    int finite = finite3(m->pose), ok = 0, flag;
    struct timespec t0, t1;

#if UC_REF_INPUTS
    if (predict(m, k)) return -1;
#endif
    {   /* e at the decision's point (the first communication point at or after t_k), on the reference there */
        double eta_bar[3], nu_bar[3];
        if (reference_at(m, m->time, eta_bar, nu_bar)) return -1;
        for (c = 0; c < 3; c++) e[c] = m->pose[c] - eta_bar[c];
    }
#if UC_OBSERVER
    if (observe(m)) return -1;
#endif
    d->has_plan = p->valid && p->has_plan;
    d->shift = p->valid ? p->shift : 0;
    if (d->has_plan) memcpy(d->plan, p->plan, sizeof(d->plan));
    m->out[UC_OUT_SOLVE] = 0.0;
    if (finite) {
        for (c = 0; c <= 2 * UC_N; c++)
            for (j = 0; j < 4; j++) window[4 * c + j] = node(m, j0 + c * UC_S)[2 + j];
#if UC_NMPC
        {   /* usvx.control.nmpc.Nmpc.solve: SQP from the shifted last plan (UC_COLD_ROUNDS from a cold start) */
            double x0[UC_NV], defect = NAN;
            int round, rounds = (p->valid && p->has_guess) ? 1 : UC_COLD_ROUNDS;
            if (rounds == 1) memcpy(x0, p->guess, sizeof(x0)); else memset(x0, 0, sizeof(x0));
            memcpy(x0, e, 3 * sizeof(double));
            clock_gettime(CLOCK_MONOTONIC, &t0);
            for (round = 0, flag = 0; round < rounds && flag == 0; round++) {
                const double *in[3] = {e, window, x0};
                double *out[5] = {x, &cost, &viol, &empty, &defect};
                flag = CALL(usvx_ctrl_sqp, 3, 5, in, out);
                memcpy(x0, x, sizeof(x0));
            }
            clock_gettime(CLOCK_MONOTONIC, &t1);
            if (!(defect <= UC_DEFECT_TOL)) viol = NAN;  /* a plan with a large shooting defect is not accepted */
        }
#else
        {   /* x = 0 when the bounds admit it (it is then the solution), else the QP */
            const double *in[4] = {e, window, m->p, m->hnz};  /* the numbers and weights: the parameters' */
            double *out[4] = {x, &cost, &viol, &empty}, admits_zero = 0.0, *zout[1] = {&admits_zero};
            clock_gettime(CLOCK_MONOTONIC, &t0);
            flag = CALL(usvx_ctrl_zero, 3, 1, in, zout);
            if (flag == 0 && admits_zero == 1.0) {
                memset(x, 0, sizeof(x));
                cost = viol = empty = 0.0;
            } else if (flag == 0) {
                flag = CALL(usvx_ctrl_step, 4, 4, in, out);
            }
            clock_gettime(CLOCK_MONOTONIC, &t1);
        }
#endif
        m->out[UC_OUT_SOLVE] = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
        ok = flag == 0 && !(empty > UC_EMPTY_TOL) && viol <= UC_VIOLATION_TOL;  /* usvx.control.mpc.plan_status */
        for (c = 0; ok && c < UC_NV; c++) ok = isfinite(x[c]);
    }
#if UC_NMPC
    d->has_guess = ok;
    if (ok) {  /* one interval on, the last one repeated */
        memcpy(d->guess, x + 6, (UC_NV - 6) * sizeof(double));
        memcpy(d->guess + UC_NV - 6, x + UC_NV - 6, 6 * sizeof(double));
    }
#endif
    if (ok) {
        for (c = 0; c < UC_N; c++) memcpy(d->plan + 3 * c, x + 6 * c + 3, 3 * sizeof(double));
        memcpy(d->e_bar0, x, 3 * sizeof(double));
        memcpy(d->omega_bar, x + 3, 3 * sizeof(double));
        d->has_plan = 1;
        d->shift = 0;
        m->out[UC_OUT_STATUS] = 0.0;
        m->out[UC_OUT_COST] = cost;
        if (outside(m, e) < 0) m->excursion = m->overflow_logged = 0;  /* the tube MPC holds e again */
    } else if (d->has_plan && p->valid) {  /* the shifted previous plan from the carried nominal state */
        const double *carried = p->traj + 3 * UC_S;
        d->shift += 1;
        memcpy(d->e_bar0, (UC_TUBE || !finite) ? carried : e, 3 * sizeof(double));
        if (d->shift < UC_N) memcpy(d->omega_bar, d->plan + 3 * d->shift, 3 * sizeof(double));
        else if (law(zero, d->e_bar0, zero, 1.0, node(m, j0) + 2, NULL, 0.0, d->omega_bar)) return -1;  /* K(t) e_bar beyond the horizon */
        m->out[UC_OUT_STATUS] = finite ? 1.0 : 2.0;
        m->out[UC_OUT_COST] = NAN;
        if (!finite) say(m, "t = %g s: the pose input is not finite (%s); applying the shifted previous plan", m->time,
                         "NaN or inf");
    } else {  /* nothing to fall back on: no command beyond the reference's own */
        memcpy(d->e_bar0, finite ? e : zero, 3 * sizeof(double));
        memset(d->omega_bar, 0, sizeof(d->omega_bar));
        m->out[UC_OUT_STATUS] = 2.0;
        m->out[UC_OUT_COST] = NAN;
        say(m, "t = %g s: %s and there is no earlier plan: commanding the reference velocity alone", m->time,
            finite ? (empty > UC_EMPTY_TOL ? "the QP is infeasible" : "the QP failed") : "the pose input is not finite");
    }
    for (c = 0; c <= 2 * UC_S; c++) {
        for (j = 0; j < 6; j++) nodes[9 * c + j] = node(m, j0 + c)[j];
        nodes[9 * c + 6] = nodes[9 * c + 7] = nodes[9 * c + 8] = 0.0;  /* d: unused by the nominal model */
    }
    {
        const double *in[3] = {d->e_bar0, d->omega_bar, nodes};
        double *out[1] = {d->traj};
        if (CALL(usvx_ctrl_nominal, 3, 1, in, out)) return -1;
    }
    for (c = 0; c < 3 * (UC_S + 1) && isfinite(d->traj[c]); c++) {}
    if (c < 3 * (UC_S + 1)) {  /* e_bar*(t) overflowed: e_bar_0 = e of a pose near the largest double */
        for (c = 0; c <= UC_S; c++) memcpy(d->traj + 3 * c, finite3(d->e_bar0) ? d->e_bar0 : zero, 3 * sizeof(double));
        m->out[UC_OUT_STATUS] = 2.0;
    }
    d->valid = 1;
    d->t_dec = m->time;
    return 0;
}

/* The outputs at the current communication point (deciding first at the first point at or after a sample). */
static int evaluate(UsvxModel *m, const char **msg) {
    double t = m->time, e[3], omega[3], eta_bar[3], nu_bar[3], eta_mid[3], nu_mid[3], e_bar[3], nu[3], ref3[3];
    const double zero[3] = {0.0, 0.0, 0.0};
    long k = sample_due(t), c;
    int finite = finite3(m->pose), axis, at_decision;
    const char *failed = "a generated function failed (out of memory?)";
#if !UC_REF_INPUTS
    if (k > UC_N_SAMPLES) { *msg = "the time is past the end of the exported reference (simulation.duration)"; return -1; }
#endif
    if (k != m->k) {  /* the first point at or after sample k: decide */
        m->prev = m->cur;
        if (m->k >= 0 && k != m->k + 1) m->prev.valid = 0;  /* a jump in time: no carried state */
        m->k = k;
        m->nan_logged = 0;
        if (decide(m, k)) { *msg = failed; return -1; }
    } else if (m->dirty && m->cur.t_dec == t) {  /* a new pose at the decision's point: decide again */
        if (decide(m, k)) { *msg = failed; return -1; }
    }
    at_decision = m->cur.t_dec == t;
    /* the reference at t (e, K) and at the held step's midpoint t + h/2 (the feedforward); e_bar*(t) */
    if (reference_at(m, t, eta_bar, nu_bar) || reference_at(m, t + 0.5 * m->h, eta_mid, nu_mid)
        || ebar_at(m, &m->cur, k, t, e_bar)) { *msg = failed; return -1; }
    for (c = 0; c < 3; c++) e[c] = m->pose[c] - eta_bar[c];
    ref3[0] = eta_bar[2]; ref3[1] = nu_bar[0]; ref3[2] = nu_bar[1];
    if (!finite && !at_decision) {
        m->out[UC_OUT_STATUS] = 2.0;
        if (!m->nan_logged) say(m, "t = %g s: the pose input is not finite (%s); holding omega_bar without feedback",
                                m->time, "NaN or inf");
        m->nan_logged = 1;
    }
    if (finite && !m->excursion && (axis = outside(m, e)) >= 0) {  /* once per excursion, not at every step */
        m->excursion = 1;
        say(m, "t = %g s: the tracking error e = (%g m, %g m, %g rad) is outside constraints.error_max = (%g, %g, %g) "
            "on %s: the tube's guarantee no longer holds; the command is kept within the velocity limits (logged once "
            "per excursion)", m->time, e[0], e[1], e[2], ERROR_MAX(m)[0], ERROR_MAX(m)[1], ERROR_MAX(m)[2], AXES[axis]);
    }
#if UC_OBSERVER
    if (law(m->cur.omega_bar, finite ? e : zero, e_bar, finite ? UC_ANCILLARY : 0.0, ref3, m->cur.d_hat, eta_mid[2],
            omega)) {
#else
    if (law(m->cur.omega_bar, finite ? e : zero, e_bar, finite ? UC_ANCILLARY : 0.0, ref3, NULL, eta_mid[2], omega)) {
#endif
        *msg = failed;
        return -1;
    }
    if (!finite3(omega)) {  /* K (e - e_bar*) overflowed (a pose near the largest double), or e_bar* did */
        memcpy(omega, finite3(m->cur.omega_bar) ? m->cur.omega_bar : zero, sizeof(omega));
        m->out[UC_OUT_STATUS] = 2.0;
        if (!m->overflow_logged) say(m, "t = %g s: the feedback K (e - e_bar) is not finite (the pose is too far off): "
                                     "holding omega_bar without feedback (logged once per excursion)", m->time);
        m->overflow_logged = 1;
    }
    saturate(m, nu_mid, omega, nu);
#if UC_LOOP
    {   /* the force that the velocity loop holds over the coming step: usvx.fmi.session.run_interval's rule, the
         * next feedforward at the next point's midpoint, or at the next point itself when that is a sample */
        double nu_c_dot[3], first = m->loop_started ? 0.0 : 1.0, hh = m->h, t_next = t + hh, eta_n[3], nu_n[3];
        if (reference_at(m, on_grid(t_next, UC_DT) >= 0 ? t_next : t_next + 0.5 * hh, eta_n, nu_n)) {
            *msg = failed;
            return -1;
        }
        for (c = 0; c < 3; c++) nu_c_dot[c] = (nu_n[c] - nu_mid[c]) / hh;
        if (finite && finite3(m->vel)) {  /* with the saturated command */
            const double *in[7] = {nu, nu_c_dot, m->vel, &m->pose[2], &hh, &first, m->loop_state};
            double *out[2] = {m->out + UC_OUT_TAU, m->loop_next};
            if (CALL(usvx_ctrl_loop, 7, 2, in, out)) { *msg = failed; return -1; }
        } else {  /* hold the last force, freeze the loop */
            memcpy(m->loop_next, m->loop_state, sizeof(m->loop_next));
            memcpy(m->out + UC_OUT_TAU, m->loop_state + 6, 3 * sizeof(double));
            if (finite) {
                m->out[UC_OUT_STATUS] = 2.0;
                say(m, "t = %g s: the velocity input is not finite (%s); holding the last force", m->time, "NaN or inf");
            }
        }
    }
#endif
    for (c = 0; c < 3; c++) {
        m->out[UC_OUT_NU + c] = nu[c];
        m->out[UC_OUT_EBAR + c] = e_bar[c];
        m->out[UC_OUT_REF + c] = eta_bar[c];
#if UC_OBSERVER
        m->out[UC_OUT_DHAT + c] = m->cur.d_hat[c];
#endif
    }
    m->evaluated_at = m->time;
    m->dirty = 0;
    return 0;
}

int usvx_do_step(UsvxModel *m, double t0, double h, const char **msg) {
    double t1 = m->time + h;
    long n1 = substep_of(t1);
#if UC_OBSERVER
    int c;
#endif
    if (!(h > 0.0) || !isfinite(h)) {
        *msg = "the communication step must be a positive finite number";
        return -1;
    }
    if (h > UC_DT * (1.0 + 1e-9)) {
        *msg = "the communication step is longer than the controller's sample time dt: it decides only from a measured "
               "pose, at least once per dt, so it does not sub-sample without one; use a step <= dt";
        return -1;
    }
    if (fabs(t0 - m->time) > 1e-9 * (1.0 + fabs(t0))) {
        *msg = "the step does not start at the controller's current communication point";
        return -1;
    }
    if (n1 >= 0) t1 = (double)n1 * HSUB;  /* on usvx's grid: exactly its point */
#if !UC_REF_INPUTS
    if (n1 >= 0 ? n1 > UC_N_SAMPLES * UC_S : t1 > (double)UC_N_SAMPLES * UC_DT) {
        *msg = "the step ends past the end of the exported reference (simulation.duration): re-export with a longer "
               "duration, or export with --reference inputs";
        return -1;
    }
#endif
    if (m->dirty || !(m->evaluated_at == m->time)) {  /* not yet evaluated here (t0 is the master's m->time) */
        m->h = h;
        if (evaluate(m, msg)) return -1;
    }
#if UC_OBSERVER
    {   /* the step before this one ends at this point's pose, now committed: it joins Q_k unless this point is the
         * decision's (which used it); the step taken now is pending until the next point's pose */
        double dQ[3];
        if (m->cur.t_dec == m->time) memset(m->obs_acc, 0, sizeof(m->obs_acc));
        else if (m->obs_pending) {
            if (held_step(m, dQ)) { *msg = "a generated function failed (out of memory?)"; return -1; }
            for (c = 0; c < 3; c++) m->obs_acc[c] += dQ[c];
        }
        m->obs_pending = 1;
        m->pend_psi = m->pose[2];
        memcpy(m->pend_nu, m->out + UC_OUT_NU, sizeof(m->pend_nu));
        m->pend_h = h;
    }
#endif
    m->time = t1;
    m->h = h;
#if UC_LOOP
    memcpy(m->loop_state, m->loop_next, sizeof(m->loop_state));
    m->loop_started = 1;
#endif
    return 0;
}

#if UC_TUNABLE
static const int PVAR_INDEX[UC_N_PVARS] = UC_PVAR_INDEX, PVAR_FIXED[UC_N_PVARS] = UC_PVAR_FIXED;
static const char *const PVAR_NAMES[UC_N_PVARS] = UC_PVAR_NAMES;

/* Check the parameters par: 0 and the QP's numbers p and H's nonzeros h from them, else -1 and why in m->why.
 * The conditions are usvx's build's (usvx.experiment.checks): weights > 0, the tube inside error_max, E_f
 * inside the tightened state set E (-) Omega, the input set V (-) K Omega not empty over any interval of the
 * table (the QP's bounds on omega_bar, crossed by more than UC_EMPTY_TOL: infeasible). */
static int check_parameters(UsvxModel *m, const double par[UC_N_PAR], double p[UC_P_SIZE], double h[UC_H_NNZ]) {
    static const double H_SCALE[UC_H_NNZ] = UC_H_SCALE;
    static const int H_SRC[UC_H_NNZ] = UC_H_SRC;
    double sb[3], ext[3], crossed[3], window[12];
    const double *in[5] = {par + UC_PAR_ERROR_MAX, par + UC_PAR_VELOCITY_MIN, par + UC_PAR_VELOCITY_MAX,
                           par + UC_PAR_P, par + UC_PAR_TUBE_HALFWIDTH};
    double *out[3] = {p, sb, ext};
    long k, i;
    int c, j;
    for (c = 0; c < UC_N_PAR; c++)
        if (!isfinite(par[c])) { snprintf(m->why, sizeof(m->why), "the value is not finite"); return -1; }
#if UC_WEIGHTS
    for (c = 0; c < 9; c++)
        if (!(par[UC_PAR_Q + c] > 0.0)) {
            snprintf(m->why, sizeof(m->why), "the weights Q, R, P must be > 0 (the QP's Hessian positive definite)");
            return -1;
        }
#endif
    for (c = 0; c < 3; c++)
        if (par[UC_PAR_TUBE_HALFWIDTH + c] < 0.0) {
            snprintf(m->why, sizeof(m->why), "the tube's half-widths must be >= 0");
            return -1;
        }
    if (CALL(usvx_ctrl_numbers, 5, 3, in, out)) { snprintf(m->why, sizeof(m->why), "a generated function failed"); return -1; }
    for (c = 0; c < 3; c++)
        if (!(sb[c] > 0.0)) {
            snprintf(m->why, sizeof(m->why), "the tube (half-widths %g, %g, %g) does not fit inside error_max (%g, %g, %g) "
                     "on %s", par[UC_PAR_TUBE_HALFWIDTH], par[UC_PAR_TUBE_HALFWIDTH + 1], par[UC_PAR_TUBE_HALFWIDTH + 2],
                     par[UC_PAR_ERROR_MAX], par[UC_PAR_ERROR_MAX + 1], par[UC_PAR_ERROR_MAX + 2], AXES[c]);
            return -1;
        }
#if UC_CHECK_TERMINAL
    for (c = 0; c < 3; c++)
        if (!(ext[c] <= sb[c] + UC_TERMINAL_TOL)) {
            snprintf(m->why, sizeof(m->why), "the terminal set E_f (extent %g, %g, %g) leaves the tightened state set "
                     "E (-) Omega (limits %g, %g, %g) on %s", ext[0], ext[1], ext[2], sb[0], sb[1], sb[2], AXES[c]);
            return -1;
        }
#endif
#if UC_REF_INPUTS
    for (k = m->row0 / (2 * UC_S); k < m->row0 / (2 * UC_S) + UC_N; k++) {  /* the horizon predicted last */
#else
    for (k = 0; k < UC_N_SAMPLES + UC_N; k++) {  /* every interval the QPs of the run can see */
#endif
        const double *iin[2] = {window, p};
        double *iout[1] = {crossed};
        for (i = 0; i < 3; i++)
            for (j = 0; j < 4; j++) window[4 * i + j] = node(m, 2 * k * UC_S + i * UC_S)[2 + j];
        if (CALL(usvx_ctrl_inputs, 2, 1, iin, iout)) { snprintf(m->why, sizeof(m->why), "a generated function failed"); return -1; }
        for (c = 0; c < 3; c++)
            if (crossed[c] > UC_EMPTY_TOL) {
                snprintf(m->why, sizeof(m->why), "the tightened input set V (-) K Omega is empty for %c over t = %g-%g s "
                         "(the QP would be infeasible): the velocity limits leave no room for the tube and the reference",
                         "uvr"[c], (double)k * UC_DT, (double)(k + 1) * UC_DT);
                return -1;
            }
    }
    for (i = 0; i < UC_H_NNZ; i++) h[i] = UC_WEIGHTS ? H_SCALE[i] * par[H_SRC[i]] : m->hnz[i];
    return 0;
}

/* Set parameter number i (of the FMI parameters after dt) to value, if the parameters then pass
 * check_parameters; else keep the previous values and return -1 with the reason. */
static int set_parameter(UsvxModel *m, int i, double value, const char **msg) {
    double par[UC_N_PAR], p[UC_P_SIZE], h[UC_H_NNZ];
    int c, k = PVAR_INDEX[i];
    if (PVAR_FIXED[i] && m->initialized) {
        snprintf(m->why, sizeof(m->why), "%s is a fixed parameter: set it before initialization ends (it is %g)",
                 PVAR_NAMES[i], m->par[k]);
        *msg = m->why;
        return -1;
    }
    memcpy(par, m->par, sizeof(par));
    par[k] = value;
#if UC_TUBE_BALL
    if (k == UC_PAR_TUBE_HALFWIDTH) par[k + 1] = par[k + 2] = value;  /* tube_radius: every axis */
#endif
    if (check_parameters(m, par, p, h)) {
        char why[sizeof(m->why)];
        memcpy(why, m->why, sizeof(why));
        snprintf(m->why, sizeof(m->why), "%s = %g refused, %s; keeping %s = %g", PVAR_NAMES[i], value, why,
                 PVAR_NAMES[i], m->par[k]);
        *msg = m->why;
        return -1;
    }
    memcpy(m->par, par, sizeof(par));
    memcpy(m->p, p, sizeof(p));
    memcpy(m->hnz, h, sizeof(h));
    m->dirty = 1;  /* at a decision's point the decision is made again with the new values */
    (void)c;
    return 0;
}
#endif

int usvx_get(UsvxModel *m, unsigned int vr, double *value, const char **msg) {
    if (vr == UC_VR_TIME) *value = m->time;
    else if (vr >= UC_VR_POSE && vr < UC_VR_POSE + 3) *value = m->pose[vr - UC_VR_POSE];
    else if (vr >= UC_VR_OUT && vr < UC_VR_OUT + UC_N_OUT) {
        if (m->dirty || isnan(m->evaluated_at)) {
            if (evaluate(m, msg)) return -1;
        }
        *value = m->out[vr - UC_VR_OUT];
    }
    else if (vr == UC_VR_DT) *value = UC_DT;
#if UC_TUNABLE
    else if (vr >= UC_VR_PAR && vr < UC_VR_PAR + UC_N_PVARS) *value = m->par[PVAR_INDEX[vr - UC_VR_PAR]];
#endif
#if UC_LOOP
    else if (vr >= UC_VR_VEL && vr < UC_VR_VEL + 3) *value = m->vel[vr - UC_VR_VEL];
#endif
#if UC_REF_INPUTS
    else if (vr >= UC_VR_COM && vr < UC_VR_COM + 3) *value = m->com[vr - UC_VR_COM];
#endif
    else { *msg = "unknown value reference of a Real variable"; return -1; }
    return 0;
}

int usvx_set(UsvxModel *m, unsigned int vr, double value, const char **msg) {
    if (vr >= UC_VR_POSE && vr < UC_VR_POSE + 3) {  /* NaN and inf are accepted: the status reports them */
        m->pose[vr - UC_VR_POSE] = value;
        m->dirty = 1;  /* the outputs follow the inputs (direct feedthrough), at a sample the decision too */
    }
#if UC_LOOP
    else if (vr >= UC_VR_VEL && vr < UC_VR_VEL + 3) {
        m->vel[vr - UC_VR_VEL] = value;
        m->dirty = 1;
    }
#endif
#if UC_REF_INPUTS
    else if (vr >= UC_VR_COM && vr < UC_VR_COM + 3) {  /* taken at the next decision (and again at its point) */
        if (!isfinite(value)) { *msg = "the command input must be finite"; return -1; }
        m->com[vr - UC_VR_COM] = value;
        m->dirty = 1;
    }
#endif
    else if (vr == UC_VR_DT) {
        if (value != UC_DT) { *msg = "dt is fixed at export (the QP, the tube and the reference table are built for it): "
                                     "re-export with the scenario's mpc.dt"; return -1; }
    }
#if UC_TUNABLE
    else if (vr >= UC_VR_PAR && vr < UC_VR_PAR + UC_N_PVARS) return set_parameter(m, (int)(vr - UC_VR_PAR), value, msg);
#endif
    else if (vr == UC_VR_TIME || (vr >= UC_VR_OUT && vr < UC_VR_OUT + UC_N_OUT)) {
        *msg = "time and the outputs cannot be set"; return -1;
    }
    else { *msg = "unknown value reference of a Real variable"; return -1; }
    return 0;
}
