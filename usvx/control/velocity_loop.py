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

from ..model.vessel import rotation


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

    def body_velocity(self, measured, psi: float) -> np.ndarray:
        """nu (body) from the plant's velocity outputs: as they are, or R(psi)^T times earth-frame rates."""
        measured = np.asarray(measured, float)
        return measured if self.velocity_frame == "body" else rotation(psi).T @ measured

    def as_dict(self) -> dict:
        """Plain lists (to send to an isolated FMU's process)."""
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "VelocityLoopDesign":
        return cls(**{k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in d.items()})


class VelocityLoop:
    """The loop's state (the integral of e and the last e) over a run; construct once per run."""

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
        d = self.design
        nu_c, nu = np.asarray(nu_c, float), np.asarray(nu, float)
        e = nu_c - nu
        e_dot = np.zeros(3) if self.e_prev is None else (e - self.e_prev) / h
        tau = d.M @ np.asarray(nu_c_dot, float) + d.D @ nu_c + d.kp * e + d.ki * self.integral + d.kd * e_dot
        R = rotation(psi)
        if d.force_frame == "earth":
            tau = R @ tau
        lo, hi = -d.force_max, d.force_max
        if d.force_rate_max is not None:  # the slew limit: what the actuator can change within h
            lo = np.maximum(lo, self.tau_prev - d.force_rate_max * h)
            hi = np.minimum(hi, self.tau_prev + d.force_rate_max * h)
        sat = np.clip(tau, lo, hi)
        excess = tau - sat
        if d.force_frame == "earth":
            excess = R.T @ excess
        frozen = (np.abs(excess) > 0) & (excess * e > 0)  # integrating would push further into saturation
        self.integral = self.integral + np.where(frozen, 0.0, e * h)
        self.e_prev = e
        self.tau_prev = sat
        return sat
