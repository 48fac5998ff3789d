"""Vessel kinematics (docs/method.md section 1, paper eq. 1): eta_dot = R(psi) nu + d(t).

eta = [x, y, psi] earth frame (m, m, rad); nu = [u, v, r] body frame (m/s, m/s, rad/s);
d earth frame (m/s, m/s, rad/s). R(psi) is given for numpy (stacks of headings) and as a
CasADi expression; the kinematics are written once, on top of it.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

# the unit of each signal: pose (earth frame) and body velocity
UNITS = {"x": "m", "y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s"}
POSE_MAX = 1e8  # |x|, |y| (m) and |psi| (rad) usvx takes: the scenario's limit on poses; a plant beyond it diverged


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
