"""Stage 2: trajectory linearization and the ancillary gain (docs/method.md section 3, paper eq. 4-10).

Error e = eta - eta_bar (earth frame), omega = nu - nu_bar (body frame):
    e_dot = A(t) e + B(t) omega + w(t),   B(t) = R(psi_bar)
    A(t)  = [[0, 0, -u_bar sin psi_bar - v_bar cos psi_bar],
             [0, 0,  u_bar cos psi_bar - v_bar sin psi_bar],
             [0, 0,  0]]
    K(t)  = R(psi_bar)^T (Lambda - A(t))   so that A + B K = Lambda.
A(t) A(s) = 0 for all t, s, so the transition matrix over an interval is exactly
I + integral of A. Functions take numpy arrays (leading time axis) or CasADi scalars.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..model.vessel import rotation, rotation_sym


def a_column(psi_bar, u_bar, v_bar):
    """The non-zero third column (a13, a23) of A(t), numpy: shape (..., 2)."""
    s, c = np.sin(psi_bar), np.cos(psi_bar)
    return np.stack([-u_bar * s - v_bar * c, u_bar * c - v_bar * s], axis=-1)


def A_matrix(psi_bar, u_bar, v_bar) -> np.ndarray:
    """A(t) for arrays of reference values: shape (..., 3, 3)."""
    col = a_column(np.asarray(psi_bar, float), np.asarray(u_bar, float), np.asarray(v_bar, float))
    A = np.zeros(col.shape[:-1] + (3, 3))
    A[..., 0, 2], A[..., 1, 2] = col[..., 0], col[..., 1]
    return A


def K_matrix(Lambda: np.ndarray, psi_bar, u_bar, v_bar) -> np.ndarray:
    """K(t) = R(psi_bar)^T (Lambda - A(t)): shape (..., 3, 3)."""
    R = rotation(psi_bar)
    return np.swapaxes(R, -1, -2) @ (np.diag(Lambda) - A_matrix(psi_bar, u_bar, v_bar))


def lumped_w(e, e_next, h: float, A_mid, B_mid, omega):
    """The lumped disturbance over one step of h s from the measured error (docs/method.md section 6.3):
    w = (e_next - e) / h - A_mid (e + e_next) / 2 - B_mid omega, at the step's midpoint (earth frame)."""
    return (e_next - e) / h - A_mid @ (0.5 * (e + e_next)) - B_mid @ omega


def A_sym(psi, u, v):
    A = ca.SX.zeros(3, 3)
    A[0, 2] = -u * ca.sin(psi) - v * ca.cos(psi)
    A[1, 2] = u * ca.cos(psi) - v * ca.sin(psi)
    return A


def K_sym(Lambda, psi, u, v):
    """K(t) as a CasADi expression; Lambda (3) numbers or a CasADi symbol."""
    L = ca.diag(Lambda) if isinstance(Lambda, (ca.SX, ca.MX)) else ca.DM(np.diag(np.asarray(Lambda, float)))
    return rotation_sym(psi).T @ (L - A_sym(psi, u, v))


def discretize_sym(nodes, dt: float, method: str):
    """Discrete (Ad, Bd) of one interval with omega_bar held constant (zero-order hold).

    nodes: three (psi_bar, u_bar, v_bar) tuples at the start, middle and end of the interval.
    'exact': Ad = I + int A, Bd = int Phi(t1, s) B(s) ds, by Simpson's rule on the nodes.
    'euler': A, B frozen at the start, forward Euler: Ad = I + dt A0, Bd = dt B0.
    """
    if method not in ("exact", "euler"):
        raise ValueError(f"unknown discretization {method!r} (allowed: exact, euler)")
    I = ca.SX.eye(3)
    (A0, Am, A1) = (A_sym(*n) for n in nodes)
    (B0, Bm, B1) = (rotation_sym(n[0]) for n in nodes)
    if method == "euler":
        return I + dt * A0, dt * B0
    Phi = I + dt / 6 * (A0 + 4 * Am + A1)
    Phi_mid = I + dt / 2 * (-A0 + 8 * Am + 5 * A1) / 12  # integral of A over the second half
    Bd = dt / 6 * (Phi @ B0 + 4 * Phi_mid @ Bm + B1)
    return Phi, Bd
