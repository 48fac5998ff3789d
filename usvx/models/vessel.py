"""Vessel kinematics (paper eq. 1): eta_dot = R(psi) nu + d(t).

eta = [x, y, psi] earth frame (m, m, rad); nu = [u, v, r] body frame
(m/s, m/s, rad/s); d earth frame (m/s, m/s, rad/s). The same formulas serve
numpy (arrays with a trailing axis of 3) and CasADi symbols.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def rotation(psi) -> np.ndarray:
    """R(psi) for an array of headings: shape (..., 3, 3), body -> earth."""
    psi = np.asarray(psi, float)
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros(psi.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def rotation_sym(psi):
    """R(psi) as a CasADi 3x3 expression."""
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def kinematics_sym(eta, nu, d):
    """eta_dot of eq. 1 as a CasADi expression."""
    return rotation_sym(eta[2]) @ nu + d


def kinematics_function() -> ca.Function:
    """The plant's right-hand side as a CasADi Function f(eta, nu, d) -> eta_dot."""
    eta, nu, d = (ca.SX.sym(n, 3) for n in ("eta", "nu", "d"))
    return ca.Function("usv_kinematics", [eta, nu, d], [kinematics_sym(eta, nu, d)], ["eta", "nu", "d"], ["eta_dot"])
