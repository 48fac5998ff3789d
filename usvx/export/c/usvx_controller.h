/* The tube MPC controller of usvx as a Co-Simulation FMU (docs/method.md section 7.2), shared by the FMI 2.0
 * and 3.0 wrappers.
 *
 * Inputs: the measured pose x (m), y (m), psi (rad), earth frame. Outputs: the velocity command u, v (m/s),
 * r (rad/s), body frame; the nominal error e_bar*(t) (earth frame); the reference pose; the status (0 ok,
 * 1 fallback: the QP failed and the shifted previous plan is applied, 2 failed: a non-finite pose or no plan
 * to fall back on); the last QP's solve time (s) and cost. With UC_LOOP (a force-driven plant) the velocity
 * loop of docs/method.md section 6.4 runs here too (usvx_ctrl_loop): inputs the measured velocity, outputs
 * the force demand tau_X, tau_Y, tau_N, its state committed at each doStep.
 *
 * The command is saturated at the velocity limits (on omega = nu - nu_bar, or with UC_BOUNDS_ABSOLUTE on nu
 * itself) and is never NaN or infinite; a tracking error outside error_max is logged once per excursion, with
 * status Warning. With UC_TUNABLE (the tube MPC kinds) the weights (diagonals of Q, R, P), error_max, the
 * velocity limits (tunable) and the tube's half-widths (fixed) are parameters, in par[] (initially UC_PAR0):
 * each new value is checked as usvx's build checks the scenario (the tube inside error_max, the input set
 * V (-) K Omega not empty at any node of the table, E_f inside E (-) Omega) with the generated usvx_ctrl_numbers
 * and usvx_ctrl_inputs, and refused with a message (the previous values kept) when it fails; the QP takes the
 * numbers p and H's nonzeros as inputs.
 *
 * With UC_OBSERVER (controller.kind offset_free, docs/method.md section 5.6) the sampled disturbance observer runs
 * here: each doStep adds the held step's kinematic increment (usvx_ctrl_held, from the headings at its ends and
 * the saturated command held over it) to Q_k; at a sample it updates (eta_hat, d_hat) (usvx_ctrl_observe), and
 * the law subtracts R(psi_bar)^T d_hat before the saturation (usvx_ctrl_law).
 *
 * At the first communication point t_i at or after a sample t_k = k dt the controller solves the QP of sample k
 * from e = eta - eta_bar(t_i) (usvx_ctrl_step, data and DAQP in CasADi-generated C) and propagates e_bar*(t)
 * from t_k over the interval (usvx_ctrl_nominal); at every communication point t_i it applies eq. 27
 * (usvx_ctrl_law):
 *     nu = nu_bar(t_i + h/2) + omega_bar*_k + K(t_i) (e(t_i) - e_bar*(t_i)),
 * held by the plant over the next step h (the hold rule of usvx's FMU plants), with the reference and e_bar*
 * between usvx's nodes by cubic Hermite (usvx_ctrl_refat, usvx_ctrl_ebar). Any step 0 < h <= dt; a longer
 * one is refused (a sample inside it would have no measured pose). Outputs have direct
 * feedthrough: set the pose, then read the command (a Gauss-Seidel master); a master that steps all FMUs
 * before exchanging values (libcosim, ecos) applies each command one communication step later.
 * The reference eta_bar, nu_bar is the scenario's command filter, tabulated at export on usvx's grid of
 * dt / (2 S) (usvx_reference.c). usvx_config.h (generated) holds sizes, value references and constants,
 * usvx_kind.h (generated) the controller kind's flags and the tolerances by which a plan is accepted.
 */
#ifndef USVX_CONTROLLER_H
#define USVX_CONTROLLER_H

#include "usvx_config.h"
#include "usvx_kind.h"

#define UC_LOG_SLOTS 4  /* messages one call can leave for the logger: a decision, an excursion, a bad input */

/* What the controller applies over one sampling interval. */
typedef struct {
    int has_plan;                   /* a QP has succeeded: plan holds its omega_bar sequence */
    int shift;                      /* samples since that plan was computed */
    double plan[3 * UC_N];          /* omega_bar*_0..N-1 of the last successful QP */
    double e_bar0[3], omega_bar[3];
    double traj[3 * (UC_S + 1)];    /* e_bar*(t) at the S + 1 substep instants of the interval */
    int valid;                      /* 0 before the first decision */
    double t_dec;                   /* the communication point it was made at: the first at or after its sample */
#if UC_OBSERVER
    int has_estimate;               /* d_hat holds an estimate (d_hat0 before the first update) */
    int eta_hat_ok;                 /* eta_hat can be advanced (0 after a non-finite pose: re-started from the pose) */
    double eta_hat[3], d_hat[3];    /* the sampled observer after its update at this sample: d_hat held over the interval */
#endif
#if UC_NMPC
    int has_guess;                  /* the NMPC's warm start: the last accepted plan shifted by one interval */
    double guess[UC_NV];
#endif
} UcDecision;

/* Everything that defines the state of an instance: an FMU state is a copy of this struct. */
typedef struct {
    double time;                    /* the current communication point, s */
    double pose[3];                 /* inputs */
    double vel[3];                  /* with UC_LOOP: the measured velocity (inputs, the loop's velocity frame) */
    double loop_state[9];           /* with UC_LOOP: integral of e, last e, last force, after the last step */
    double loop_next[9];            /* ... and after the step from the current point (committed by doStep) */
    int loop_started;               /* a step has been taken: e_dot exists */
#if UC_OBSERVER
    double obs_acc[3];              /* Q of the interval so far: the steps whose both ends are committed */
    int obs_pending;                /* the last doStep's step, whose end is the current pose */
    double pend_psi, pend_nu[3], pend_h;  /* ... its start heading, the command held over it, its length */
#endif
    double par[UC_N_PAR];           /* the parameters (usvx.export.controller.PARAMETERS): diag Q, R, P, error_max,
                                     * velocity_min, velocity_max, the tube's half-widths */
#if UC_TUNABLE
    double p[UC_P_SIZE];            /* the QP's numbers from par (usvx.control.mpc.Numbers) */
    double hnz[UC_H_NNZ];           /* the nonzeros of its Hessian from the weights */
#endif
    char why[400];                  /* why the last parameter value was refused */
#if UC_REF_INPUTS
    double com[3];                  /* the command input eta_com (x m, y m, psi rad, earth frame) */
    double com_held[3];             /* ... as held by the last prediction */
    double xk[3 * UC_FILTER_ORDER]; /* the command filter's state at sample kf */
    double xnext[3 * UC_FILTER_ORDER];  /* ... one interval on along the prediction */
    long kf;                        /* the sample of the last prediction, -1 before the first */
    long row0;                      /* the node of rows[0]: 2 kf S */
    double rows[UC_N_ROWS][9];      /* the predicted reference from t_kf: eta_bar, nu_bar, eta_bar_dot per node */
#endif
    double out[UC_N_OUT];           /* outputs, in value-reference order */
    double h;                       /* the communication step the hold assumes: the last doStep's, first dt/S */
    double evaluated_at;            /* time of the outputs in out[], NAN before any */
    int dirty;                      /* inputs set since out[] was computed */
    int initialized;
    long k;                         /* the sample whose decision is cur, -1 before the first */
    UcDecision cur, prev;           /* the decision at sample k, and the one before it */
    int nan_logged;                 /* a non-finite pose between samples was logged in this interval */
    int excursion;                  /* e left error_max (logged once): until a QP is accepted with e inside */
    int overflow_logged;            /* ... and the feedback was not finite (logged once in the same span) */
    char log[UC_LOG_SLOTS][400];    /* messages for the wrapper's logger: a ring, from log_head */
    int log_head, log_pending;      /* the oldest message, and how many there are */
} UsvxModel;

/* Status of usvx_get / usvx_set / usvx_do_step: 0 ok, else an error whose message is in *msg. */
void usvx_reset(UsvxModel *m);
int usvx_get(UsvxModel *m, unsigned int vr, double *value, const char **msg);
int usvx_set(UsvxModel *m, unsigned int vr, double value, const char **msg);
int usvx_do_step(UsvxModel *m, double t0, double h, const char **msg);
/* 1 and the oldest pending message (then taken off the queue; valid until the next call), else 0. */
int usvx_take_log(UsvxModel *m, const char **text);

#endif
