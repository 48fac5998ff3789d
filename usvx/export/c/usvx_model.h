/* Plant of usvx (docs/method.md sections 1 and 7): eta_dot = R(psi) nu + d(t), shared by the FMI 2.0 and 3.0 wrappers.
 *
 * eta = [x, y, psi] (states and outputs), nu = [u, v, r] (inputs), d(t) the disturbance
 *   d_i = a_i sin(w_i t + phi_i) + [Vc cos beta, Vc sin beta, 0]_i
 * whose parameters are tunable. The right-hand side and the RK4 step are CasADi-generated
 * (usvx_plant.c); usvx_config.h (generated) holds the value references and start values.
 */
#ifndef USVX_MODEL_H
#define USVX_MODEL_H

#include "usvx_config.h"

/* Everything that defines the state of an instance: an FMU state is a copy of this struct. */
typedef struct {
    double time;
    double eta[3];            /* x, y, psi */
    double nu[3];             /* u, v, r */
    double pose0[3];          /* x0, y0, psi0 */
    double p[USVX_N_PARAMS];  /* disturbance parameters, in value-reference order */
    double max_step;          /* longest RK4 sub-step of doStep, s */
    int initialized;          /* 1 after exit of initialization mode: fixed parameters are frozen */
} UsvxModel;

/* Status of usvx_set / usvx_get: 0 ok, else an error whose message is in *msg. */
void usvx_reset(UsvxModel *m);
int usvx_get(const UsvxModel *m, unsigned int vr, double *value, const char **msg);
int usvx_set(UsvxModel *m, unsigned int vr, double value, const char **msg);
void usvx_derivatives(const UsvxModel *m, double der[3]);
void usvx_disturbance(const UsvxModel *m, double d[3]);
/* Integrate from t0 over h with ceil(h / max_step) equal RK4 sub-steps, inputs held; time = t0 + h. */
int usvx_do_step(UsvxModel *m, double t0, double h, const char **msg);

#endif
