/* Plant of usvx shared by the FMI wrappers: variable access, right-hand side, RK4 doStep. */
#include <math.h>
#include <string.h>

#include "usvx_model.h"
#include "usvx_plant.h"

static const double PARAM_START[USVX_N_PARAMS] = USVX_PARAM_START;
static const double POSE0_START[3] = USVX_POSE0_START;

#define IN_RANGE(vr, first, n) ((vr) >= (first) && (vr) < (first) + (n))

void usvx_reset(UsvxModel *m) {
    memset(m, 0, sizeof(*m));
    memcpy(m->pose0, POSE0_START, sizeof(m->pose0));
    memcpy(m->eta, POSE0_START, sizeof(m->eta));
    memcpy(m->p, PARAM_START, sizeof(m->p));
    m->max_step = USVX_MAX_STEP_START;
}

void usvx_disturbance(const UsvxModel *m, double d[3]) {
    const casadi_real *arg[usvx_plant_disturbance_SZ_ARG + 1] = {&m->time, m->p};
    casadi_real *res[usvx_plant_disturbance_SZ_RES + 1] = {d};
    casadi_int iw[usvx_plant_disturbance_SZ_IW + 1];
    casadi_real w[usvx_plant_disturbance_SZ_W + 1];
    usvx_plant_disturbance(arg, res, iw, w, 0);
}

void usvx_derivatives(const UsvxModel *m, double der[3]) {
    const casadi_real *arg[usvx_plant_rhs_SZ_ARG + 1] = {m->eta, m->nu, &m->time, m->p};
    casadi_real *res[usvx_plant_rhs_SZ_RES + 1] = {der};
    casadi_int iw[usvx_plant_rhs_SZ_IW + 1];
    casadi_real w[usvx_plant_rhs_SZ_W + 1];
    usvx_plant_rhs(arg, res, iw, w, 0);
}

int usvx_do_step(UsvxModel *m, double t0, double h, const char **msg) {
    long n, k;
    double hs, t, next[3];
    const casadi_real *arg[usvx_plant_step_SZ_ARG + 1] = {m->eta, m->nu, &t, &hs, m->p};
    casadi_real *res[usvx_plant_step_SZ_RES + 1] = {next};
    casadi_int iw[usvx_plant_step_SZ_IW + 1];
    casadi_real w[usvx_plant_step_SZ_W + 1];

    if (!(h >= 0.0) || !isfinite(h)) {
        *msg = "the communication step size must be a finite number >= 0";
        return -1;
    }
    /* the tolerance keeps h / max_step = 10.000000000000002 at 10 sub-steps */
    n = (long)ceil(h / m->max_step - 1e-9);
    if (n < 1) n = 1;
    hs = h / (double)n;
    for (k = 0; k < n; k++) {
        t = t0 + (double)k * hs;
        usvx_plant_step(arg, res, iw, w, 0);
        memcpy(m->eta, next, sizeof(next));
    }
    m->time = t0 + h;
    return 0;
}

int usvx_get(const UsvxModel *m, unsigned int vr, double *value, const char **msg) {
    double buf[3];
    if (vr == USVX_VR_TIME) *value = m->time;
    else if (IN_RANGE(vr, USVX_VR_X, 3)) *value = m->eta[vr - USVX_VR_X];
    else if (IN_RANGE(vr, USVX_VR_DER, 3)) { usvx_derivatives(m, buf); *value = buf[vr - USVX_VR_DER]; }
    else if (IN_RANGE(vr, USVX_VR_U, 3)) *value = m->nu[vr - USVX_VR_U];
    else if (IN_RANGE(vr, USVX_VR_POSE0, 3)) *value = m->pose0[vr - USVX_VR_POSE0];
    else if (IN_RANGE(vr, USVX_VR_PARAM, USVX_N_PARAMS)) *value = m->p[vr - USVX_VR_PARAM];
    else if (vr == USVX_VR_MAX_STEP) *value = m->max_step;
    else if (IN_RANGE(vr, USVX_VR_D, 3)) { usvx_disturbance(m, buf); *value = buf[vr - USVX_VR_D]; }
    else { *msg = "unknown value reference of a Real variable"; return -1; }
    return 0;
}

int usvx_set(UsvxModel *m, unsigned int vr, double value, const char **msg) {
    if (!isfinite(value)) { *msg = "values must be finite"; return -1; }
    if (IN_RANGE(vr, USVX_VR_U, 3)) m->nu[vr - USVX_VR_U] = value;
    else if (IN_RANGE(vr, USVX_VR_PARAM, USVX_N_PARAMS)) m->p[vr - USVX_VR_PARAM] = value;
    else if (IN_RANGE(vr, USVX_VR_POSE0, 3) || vr == USVX_VR_MAX_STEP) {
        if (m->initialized) { *msg = "x0, y0, psi0 and max_step are fixed: set them before the end of initialization"; return -1; }
        if (vr == USVX_VR_MAX_STEP) {
            if (!(value > 0.0)) { *msg = "max_step must be > 0"; return -1; }
            m->max_step = value;
        } else {
            m->pose0[vr - USVX_VR_POSE0] = value;
            m->eta[vr - USVX_VR_POSE0] = value;  /* the initial state follows the initial pose */
        }
    }
    else if (vr == USVX_VR_TIME || IN_RANGE(vr, USVX_VR_X, 3) || IN_RANGE(vr, USVX_VR_DER, 3) || IN_RANGE(vr, USVX_VR_D, 3)) {
        *msg = "time, the states, their derivatives and the outputs cannot be set (use the states functions of Model Exchange)";
        return -1;
    }
    else { *msg = "unknown value reference of a Real variable"; return -1; }
    return 0;
}
