"""The velocity loop of a force-driven plant (docs/method.md section 6.4).

The tube MPC and its ancillary law (eq. 27) command a body velocity nu_c = [u, v, r]. A plant whose
inputs are forces gets, at every communication point t_i (held over [t_i, t_i + h]),

    tau_body = M nu_c_dot + D nu_c + Kp e + Ki int_0^t e ds + Kd e_dot,   e = nu_c - nu,

with nu the measured body velocity (from body outputs, or nu = R(psi)^T eta_dot from earth-frame
rates), nu_c_dot the feedforward's rate over the step, and e_dot a backward difference. In the
earth force frame tau = R(psi) tau_body. Each component is saturated at +-force_max (in the force
frame) and, with force_rate_max, changes by at most force_rate_max h per step (the actuator's slew
rate); the integrator is frozen on a body axis while its error pushes further into either limit
(conditional integration: no windup). Units: N, N, N m; m/s, m/s, rad/s; s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.vessel import rotation, rotation_sym


def _matrix(m) -> np.ndarray:
    m = np.asarray(m, float)
    return np.diag(m) if m.ndim == 1 else m


def _per_axis(v) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (3,)).copy()


@dataclass(frozen=True)
class VelocityLoopDesign:
    """The loop's numbers: M, D (3x3), gains kp, ki, kd (3,) on the body axes, force_max (3,) in the force
    frame, and the frames of the force inputs and velocity outputs ('body' or 'earth')."""

    M: np.ndarray
    D: np.ndarray
    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    force_max: np.ndarray
    force_frame: str = "body"
    velocity_frame: str = "body"
    force_rate_max: np.ndarray | None = None  # |d tau_i / dt| <= force_rate_max_i [N/s, N/s, N m/s], force frame

    @classmethod
    def from_bandwidth(cls, M, D, bandwidth, integral_time, derivative_time, force_max, force_frame="body",
                       velocity_frame="body", force_rate_max=None) -> "VelocityLoopDesign":
        """Kp = M_ii wb, Ki = Kp / Ti (0 without Ti), Kd = Kp Td, per body axis."""
        M, D = _matrix(M), _matrix(D)
        kp = np.diag(M) * _per_axis(bandwidth)
        ki = np.zeros(3) if integral_time is None else kp / _per_axis(integral_time)
        rate = None if force_rate_max is None else _per_axis(force_rate_max)
        return cls(M, D, kp, ki, kp * _per_axis(derivative_time), _per_axis(force_max), force_frame, velocity_frame,
                   rate)

    def body_velocity(self, measured, psi, ops=None):
        """nu (body) from the plant's velocity outputs: as they are, or R(psi)^T times earth-frame rates
        (numpy; with ops the casadi module, CasADi expressions)."""
        if ops is not None:
            return measured if self.velocity_frame == "body" else rotation_sym(psi).T @ measured
        measured = np.asarray(measured, float)
        return measured if self.velocity_frame == "body" else rotation(psi).T @ measured

    def as_dict(self) -> dict:
        """Plain lists (to send to an isolated FMU's process)."""
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "VelocityLoopDesign":
        return cls(**{k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in d.items()})


def loop_step(d: VelocityLoopDesign, state, nu_c, nu_c_dot, nu, psi, h, first, ops=None):
    """One step of the loop, written once for numpy (ops None) and CasADi (ops: the casadi module, SX inputs).

    state = (integral of e, last e, last force), each 3; first: 1 on the run's first step (no e_dot yet).
    Returns the force to hold over the next h s (force frame) and the next state."""
    integral, e_prev, tau_prev = state
    if ops is None:
        R, fmin, fmax, absolute = rotation(psi), np.minimum, np.maximum, np.abs
        M, D, kp, ki, kd, fmax_ = d.M, d.D, d.kp, d.ki, d.kd, d.force_max

        def unless(frozen, value):
            return np.where(frozen, 0.0, value)
    else:
        R, fmin, fmax, absolute = rotation_sym(psi), ops.fmin, ops.fmax, ops.fabs
        M, D, kp, ki, kd, fmax_ = (ops.DM(x) for x in (d.M, d.D, d.kp, d.ki, d.kd, d.force_max))

        def unless(frozen, value):
            return ops.if_else(frozen, 0.0, value)
    e = nu_c - nu
    e_dot = (1.0 - first) * (e - e_prev) / h
    tau = M @ nu_c_dot + D @ nu_c + kp * e + ki * integral + kd * e_dot
    if d.force_frame == "earth":
        tau = R @ tau
    lo, hi = -fmax_, fmax_
    if d.force_rate_max is not None:  # the slew limit: what the actuator can change within h
        rate = d.force_rate_max if ops is None else ops.DM(d.force_rate_max)
        lo = fmax(lo, tau_prev - rate * h)
        hi = fmin(hi, tau_prev + rate * h)
    sat = fmin(fmax(tau, lo), hi)
    excess = tau - sat
    if d.force_frame == "earth":
        excess = R.T @ excess
    if ops is None:
        frozen = (absolute(excess) > 0) & (excess * e > 0)  # integrating would push further into saturation
    else:
        frozen = ops.logic_and(absolute(excess) > 0, excess * e > 0)
    return sat, (integral + unless(frozen, e * h), e, sat)


def loop_function(d: VelocityLoopDesign, name: str = "velocity_loop"):
    """loop_step as a CasADi Function (nu_c, nu_c_dot, measured, psi, h, first, state (9)) -> (force, state (9)):
    measured is the plant's velocity output in the design's velocity frame, psi the measured heading."""
    import casadi as ca

    nu_c, nu_c_dot, meas, state = (ca.SX.sym(n, k) for n, k in (("nu_c", 3), ("nu_c_dot", 3), ("measured", 3),
                                                                 ("state", 9)))
    psi, h, first = ca.SX.sym("psi"), ca.SX.sym("h"), ca.SX.sym("first")
    nu = d.body_velocity(meas, psi, ca)
    force, nxt = loop_step(d, (state[0:3], state[3:6], state[6:9]), nu_c, nu_c_dot, nu, psi, h, first, ca)
    return ca.Function(name, [nu_c, nu_c_dot, meas, psi, h, first, state], [force, ca.vertcat(*nxt)],
                       ["nu_c", "nu_c_dot", "measured", "psi", "h", "first", "state"], ["force", "state_next"])


class VelocityLoop:
    """The loop's state (the integral of e, the last e and the last force) over a run; construct once per run."""

    def __init__(self, design: VelocityLoopDesign):
        self.design = design
        self.integral = np.zeros(3)
        self.tau_prev = np.zeros(3)  # the force held over the last step (force frame), for the rate limit
        self.e_prev: np.ndarray | None = None

    def body_velocity(self, measured, psi: float) -> np.ndarray:
        """VelocityLoopDesign.body_velocity of this loop's design."""
        return self.design.body_velocity(measured, psi)

    def force(self, nu_c, nu_c_dot, nu, psi: float, h: float) -> np.ndarray:
        """The force to hold over the next step of h s (force frame), and the integrator's update."""
        first = self.e_prev is None
        state = (self.integral, np.zeros(3) if first else self.e_prev, self.tau_prev)
        sat, (self.integral, self.e_prev, self.tau_prev) = loop_step(
            self.design, state, np.asarray(nu_c, float), np.asarray(nu_c_dot, float), np.asarray(nu, float), psi, h,
            1.0 if first else 0.0)
        return sat
