"""The 3-DOF vessel dynamics with a first-order actuator (docs/method.md section 10.1).

State x = [eta, nu, tau]: pose eta = [x, y, psi] (earth frame; m, m, rad), body velocity nu = [u, v, r]
(m/s, m/s, rad/s), the force the actuators deliver tau = [X, Y, N] (body frame; N, N, N m). Input: the
commanded force tau_c (body frame). With a bias b (body frame, N, N, N m: current, wave drift, model error):

    eta_dot = R(psi) nu
    M nu_dot + C(nu) nu + D nu = tau + b
    T_i tau_i_dot = tau_c,i - tau_i            (a first-order lag per axis, time constant T_i s)

M = [[m11, 0, 0], [0, m22, m23], [0, m23, m33]] (symmetric, positive definite: a hull symmetric about
its centre plane), D the linear damping (3x3), C(nu) the Coriolis-centripetal matrix of M,
    C(nu) = [[0, 0, -(m22 v + m23 r)], [0, 0, m11 u], [m22 v + m23 r, -m11 u, 0]].
The actuators also have limits: |tau_i| <= force_max_i and |tau_i_dot| <= force_rate_max_i.
Each formula is written once, for numpy arrays and for CasADi expressions.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import InputError
from .vessel import rotation, rotation_sym


def _symbolic(*values) -> bool:
    return any(isinstance(v, (ca.SX, ca.MX)) for v in values)


def _vector(parts, symbolic: bool):
    return ca.vertcat(*parts) if symbolic else np.array(parts, dtype=float)


class ModelError(InputError, ValueError):
    """A ship model whose numbers cannot describe a vessel: `name` is the number at fault (M, D, T, force_max,
    force_rate_max), the message what is wrong."""

    def __init__(self, name: str, message: str):
        super().__init__(message)
        self.name = name  # experiment.ship names the scenario's field from it


@dataclass(frozen=True)
class ShipModel:
    """M (kg, kg, kg m^2 and couplings), D (kg/s, ...), T actuator time constants (3, s), force_max (3,
    N, N, N m) and force_rate_max (3, N/s, N/s, N m/s). Arrays; construct with `ShipModel.of`."""

    M: np.ndarray
    D: np.ndarray
    T: np.ndarray
    force_max: np.ndarray
    force_rate_max: np.ndarray

    @classmethod
    def of(cls, M, D, T, force_max, force_rate_max) -> "ShipModel":
        """Checked construction: M and D as 3x3 (a list of 3 is a diagonal), the rest per axis (a number
        for all three). ModelError names what is wrong."""
        def matrix(name, m):
            m = np.asarray(m, float)
            m = np.diag(m) if m.ndim == 1 else m
            if m.shape != (3, 3) or not np.all(np.isfinite(m)):
                raise ModelError(name, f"{name} must be 3 finite numbers (a diagonal) or a finite 3x3 matrix")
            return m

        def axes(name, v):
            v = np.broadcast_to(np.asarray(v, float), (3,)).copy()
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ModelError(name, f"{name} must be positive and finite on every axis, got {v.tolist()}")
            return v

        M, D = matrix("M", M), matrix("D", D)
        if not np.allclose(M, M.T, rtol=1e-12, atol=0) or M[0, 1] or M[0, 2]:
            raise ModelError("M", "M must be symmetric with m12 = m13 = 0 (a hull symmetric about its centre plane)")
        eig = np.linalg.eigvalsh(M)
        if eig.min() <= 0:
            raise ModelError("M", f"M must be positive definite: its smallest eigenvalue is {eig.min():.4g}")
        poles = np.linalg.eigvals(-np.linalg.solve(M, D))
        if poles.real.max() >= 0:
            raise ModelError("D", f"M and D give an open loop that is not stable at rest (a pole of -M^-1 D at "
                             f"{poles[np.argmax(poles.real)]:.4g}): a negative or zero damping")
        return cls(M, D, axes("T", T), axes("force_max", force_max), axes("force_rate_max", force_rate_max))

    def key(self) -> tuple:
        """The model's numbers as a hashable key (caches of Functions built from it)."""
        return tuple(np.concatenate([self.M.ravel(), self.D.ravel(), self.T, self.force_max,
                                     self.force_rate_max]).tolist())

    def coriolis(self, nu):
        """C(nu) nu, body frame (N, N, N m)."""
        m11, m22, m23 = self.M[0, 0], self.M[1, 1], self.M[1, 2]
        u, v, r = nu[0], nu[1], nu[2]
        a = m22 * v + m23 * r
        return _vector([-a * r, m11 * u * r, a * u - m11 * u * v], _symbolic(nu))

    def inverse(self, nu, nu_dot):
        """The force that gives the acceleration nu_dot at nu without bias: M nu_dot + C(nu) nu + D nu."""
        M, D = (ca.DM(self.M), ca.DM(self.D)) if _symbolic(nu, nu_dot) else (self.M, self.D)
        return M @ nu_dot + self.coriolis(nu) + D @ nu

    def f(self, x, tau_c, b=None):
        """x_dot at the state x (9) under the command tau_c (3) and the bias b (3, default 0)."""
        symbolic = _symbolic(x, tau_c, b)
        eta, nu, tau = x[0:3], x[3:6], x[6:9]
        R = rotation_sym(eta[2]) if symbolic else rotation(eta[2])
        if symbolic:
            Minv, D, T = ca.DM(np.linalg.inv(self.M)), ca.DM(self.D), ca.DM(self.T)
            bias = ca.DM.zeros(3) if b is None else b
            return ca.vertcat(R @ nu, Minv @ (tau + bias - self.coriolis(nu) - D @ nu), (tau_c - tau) / T)
        bias = np.zeros(3) if b is None else np.asarray(b, float)
        nu_dot = np.linalg.solve(self.M, tau + bias - self.coriolis(nu) - self.D @ nu)
        return np.concatenate([R @ nu, nu_dot, (np.asarray(tau_c, float) - tau) / self.T])

    def actuator_step(self, tau, tau_c, h: float) -> np.ndarray:
        """The delivered force after h s from tau under tau_c held (numpy): `actuator_step` with this model's
        time constants and rate limits."""
        return actuator_step(tau, tau_c, h, self.T, self.force_rate_max)


def actuator_step(tau, tau_c, h: float, T, rate) -> np.ndarray:
    """The first-order lag T tau_dot = tau_c - tau with |tau_dot| <= rate, solved exactly over h s per axis
    with tau_c held (numpy): a ramp at the rate limit while |tau_c - tau| > T rate, then the exponential
    approach. T (s) and rate (force per s) per axis."""
    tau, tau_c = np.asarray(tau, float), np.asarray(tau_c, float)
    T, rate = np.asarray(T, float), np.asarray(rate, float)
    gap = tau_c - tau
    band = T * rate  # the gap below which the lag, not the rate, limits
    ramp_time = np.clip((np.abs(gap) - band) / rate, 0.0, h)
    tau = tau + np.sign(gap) * rate * ramp_time
    return tau_c + (tau - tau_c) * np.exp(-(h - ramp_time) / T)
