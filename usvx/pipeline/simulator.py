"""Stage 5: the nonlinear plant (eq. 1) in closed loop with the control law (eq. 27).

Over each sampling interval [t_k, t_k+1) the controller holds omega_bar*_k and applies
    omega(t) = omega_bar*_k + K(t) (e(t) - e_bar*(t)),   nu = nu_bar + omega
continuously, with e_bar*(t) the nominal error propagated by e_bar_dot = A e_bar + B omega_bar*.
The state (eta, e_bar) is integrated with classical RK4 at `substeps` steps per interval;
the reference and d(t) are sampled on a grid of half a substep, so every RK4 stage uses exact
reference values. The lumped disturbance w = e_dot - A e - B omega is evaluated at every substep.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ..models.vessel import kinematics_sym, rotation_sym
from .linearization import A_sym, K_sym


def interval_function(Lambda, dt: float, substeps: int) -> ca.Function:
    """CasADi Function for one sampling interval (built once per (Lambda, dt, substeps) and process).

    Inputs: eta0 (3), e_bar0 (3), omega_bar (3), ancillary (1: apply K(t) z, 0: hold omega_bar only),
            nodes (9 x 2S+1): per node eta_bar, nu_bar, d.
    Outputs (S+1 columns, at the substep instants): eta, e_bar, nu, omega, w.
    """
    return _interval_function(tuple(float(x) for x in np.asarray(Lambda, float)), float(dt), int(substeps))


@lru_cache(maxsize=32)
def _interval_function(Lambda: tuple, dt: float, substeps: int) -> ca.Function:
    Lambda = np.asarray(Lambda)
    S = substeps
    h = dt / S
    eta0, ebar0, wbar = (ca.SX.sym(n, 3) for n in ("eta0", "e_bar0", "omega_bar"))
    anc = ca.SX.sym("ancillary")
    nodes = ca.SX.sym("nodes", 9, 2 * S + 1)

    def signals(x, j):
        eta, ebar = x[:3], x[3:]
        eta_bar, nu_bar, d = nodes[0:3, j], nodes[3:6, j], nodes[6:9, j]
        psi_b, u_b, v_b = eta_bar[2], nu_bar[0], nu_bar[1]
        e = eta - eta_bar
        omega = wbar + anc * (K_sym(Lambda, psi_b, u_b, v_b) @ (e - ebar))
        nu = nu_bar + omega
        eta_dot = kinematics_sym(eta, nu, d)
        A, B = A_sym(psi_b, u_b, v_b), rotation_sym(psi_b)
        ebar_dot = A @ ebar + B @ wbar
        e_dot = eta_dot - B @ nu_bar
        w = e_dot - A @ e - B @ omega
        return ca.vertcat(eta_dot, ebar_dot), nu, omega, w

    x = ca.vertcat(eta0, ebar0)
    outs = {k: [] for k in ("eta", "e_bar", "nu", "omega", "w")}

    def record(x, j):
        _, nu, omega, w = signals(x, j)
        for k, v in zip(outs, (x[:3], x[3:], nu, omega, w)):
            outs[k].append(v)

    for i in range(S):
        record(x, 2 * i)
        k1 = signals(x, 2 * i)[0]
        k2 = signals(x + h / 2 * k1, 2 * i + 1)[0]
        k3 = signals(x + h / 2 * k2, 2 * i + 1)[0]
        k4 = signals(x + h * k3, 2 * i + 2)[0]
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    record(x, 2 * S)
    return ca.Function(
        "usv_interval", [eta0, ebar0, wbar, anc, nodes], [ca.horzcat(*outs[k]) for k in outs],
        ["eta0", "e_bar0", "omega_bar", "ancillary", "nodes"], list(outs),
    )


@lru_cache(maxsize=32)
def nominal_function(dt: float, substeps: int) -> ca.Function:
    """e_bar*(t) over one interval at the substep instants: RK4 of e_bar_dot = A(t) e_bar + B(t) omega_bar.

    Inputs: e_bar0 (3), omega_bar (3), nodes (9 x 2S+1) as for interval_function. Output: 3 x (S+1).
    The same integration interval_function applies to the nominal state (used with an FMU plant).
    """
    S, h = substeps, dt / substeps
    ebar0, wbar = ca.SX.sym("e_bar0", 3), ca.SX.sym("omega_bar", 3)
    nodes = ca.SX.sym("nodes", 9, 2 * S + 1)

    def f(x, j):
        psi, u, v = nodes[2, j], nodes[3, j], nodes[4, j]
        return A_sym(psi, u, v) @ x + rotation_sym(psi) @ wbar

    x, cols = ebar0, [ebar0]
    for i in range(S):
        k1 = f(x, 2 * i)
        k2 = f(x + h / 2 * k1, 2 * i + 1)
        k3 = f(x + h / 2 * k2, 2 * i + 1)
        k4 = f(x + h * k3, 2 * i + 2)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        cols.append(x)
    return ca.Function("usv_nominal", [ebar0, wbar, nodes], [ca.horzcat(*cols)], ["e_bar0", "omega_bar", "nodes"], ["e_bar"])
