"""Stage 1: second-order command filter (docs/method.md section 2, paper eq. 2-3), the reference.

Each channel obeys eta_bar_ddot = wn^2 (eta_com - eta_bar) - 2 zeta wn eta_bar_dot.
The filter is linear and time-invariant, so it is solved exactly on the grid
(matrix exponential, the command linearly interpolated between grid points:
exact for constant and ramp commands). nu_bar = R(psi_bar)^T eta_bar_dot.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from ..model.vessel import rotation


@dataclass(frozen=True)
class Reference:
    """The filtered reference on a uniform time grid t (s), arrays (len(t), 3)."""

    t: np.ndarray
    eta_com: np.ndarray  # command [x m, y m, psi rad]
    eta_bar: np.ndarray  # filtered pose, earth frame
    eta_bar_dot: np.ndarray  # its rate, earth frame [m/s, m/s, rad/s]
    nu_bar: np.ndarray  # nominal body velocity [u, v, r]


def filter_command(t: np.ndarray, eta_com: np.ndarray, zeta: float, wn: float, eta0: np.ndarray) -> Reference:
    """Filter eta_com(t) from eta_bar(0) = eta0, eta_bar_dot(0) = 0."""
    a = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    b = np.array([[0.0], [wn**2]])
    A = np.kron(np.eye(3), a)
    B = np.kron(np.eye(3), b)
    system = signal.StateSpace(A, B, np.eye(6), np.zeros((6, 3)))
    x0 = np.zeros(6)
    x0[0::2] = eta0
    # lsim takes X0 at time 0: integrate on t - t[0] so that eta_bar(t[0]) = eta0
    _, states, _ = signal.lsim(system, eta_com, t - t[0], X0=x0, interp=True)
    states = np.atleast_2d(states)
    eta_bar, eta_bar_dot = states[:, 0::2], states[:, 1::2]
    nu_bar = np.einsum("nji,nj->ni", rotation(eta_bar[:, 2]), eta_bar_dot)
    return Reference(t, eta_com, eta_bar, eta_bar_dot, nu_bar)

