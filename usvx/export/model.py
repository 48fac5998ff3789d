"""The exported plant as CasADi functions (docs/method.md section 7): eq. 1 with a parametric disturbance.

    eta_dot = R(psi) nu + d(t, p),   d_i = a_i sin(w_i t + phi_i) + [Vc cos beta, Vc sin beta, 0]_i

The kinematics, the disturbance terms and the RK4 step are usvx's own (usvx.model); the disturbance covers the
kinds 'none', 'sinusoid', 'current' and their sum, its parameters p are a vector so that an FMU can
expose them as tunable parameters (ordered as in PARAMETERS).
"""
from __future__ import annotations

import casadi as ca

from ..model.disturbances import current, sinusoid
from ..model.integrate import rk4_step
from ..model.vessel import kinematics_sym

AXES = ("x", "y", "psi")
# (name, unit, description), in the order of the parameter vector p
PARAMETERS: tuple[tuple[str, str, str], ...] = (
    *((f"sin_amplitude_{a}", "rad/s" if a == "psi" else "m/s", f"Amplitude a of the sinusoidal disturbance on {a}_dot")
      for a in AXES),
    *((f"sin_frequency_{a}", "rad/s", f"Angular frequency w of the sinusoidal disturbance on {a}_dot") for a in AXES),
    *((f"sin_phase_{a}", "rad", f"Phase phi of the sinusoidal disturbance on {a}_dot") for a in AXES),
    ("current_speed", "m/s", "Current speed Vc: earth-frame drift [Vc cos beta, Vc sin beta, 0]"),
    ("current_direction", "rad", "Direction beta the current flows towards, earth frame"),
)
N_PARAMS = len(PARAMETERS)


def disturbance_sym(t, p):
    """d(t) for the parameter vector p, a CasADi 3-vector (earth frame, m/s, m/s, rad/s)."""
    a, w, phi, vc, beta = p[0:3], p[3:6], p[6:9], p[9], p[10]
    return sinusoid(t, a, w, phi) + current(vc, beta)


def plant_functions(prefix: str = "usvx_plant_") -> list[ca.Function]:
    """rhs(eta, nu, t, p) -> eta_dot, step(eta, nu, t, h, p) -> eta after one classical RK4 step of
    length h with nu held, disturbance(t, p) -> d."""
    eta, nu, p = ca.SX.sym("eta", 3), ca.SX.sym("nu", 3), ca.SX.sym("p", N_PARAMS)
    t, h = ca.SX.sym("t"), ca.SX.sym("h")

    def f(tau, e):
        return kinematics_sym(e, nu, disturbance_sym(tau, p))

    eta_next = rk4_step(f, t, eta, h)
    return [
        ca.Function(prefix + "rhs", [eta, nu, t, p], [f(t, eta)], ["eta", "nu", "t", "p"], ["eta_dot"]),
        ca.Function(prefix + "step", [eta, nu, t, h, p], [eta_next], ["eta", "nu", "t", "h", "p"], ["eta_next"]),
        ca.Function(prefix + "disturbance", [t, p], [disturbance_sym(t, p)], ["t", "p"], ["d"]),
    ]
