"""Trajectory linearization on the ship's dynamics (docs/method.md section 10.2-10.4).

The reference pose eta_bar(t) (a third-order command filter: continuous acceleration, bounded jerk)
gives the rest of the reference state by inverse dynamics of usvx.model.dynamics.ShipModel:

    nu_bar     = R(psi_bar)^T eta_bar_dot
    nu_bar_dot = d/dt nu_bar                        (from eta_bar_dot, eta_bar_ddot)
    tau_bar    = M nu_bar_dot + C(nu_bar) nu_bar + D nu_bar
    tau_c_bar  = tau_bar + T tau_bar_dot            (the command that makes the lagged actuator deliver tau_bar)

so that x_bar = [eta_bar, nu_bar, tau_bar] solves the model exactly under tau_c_bar (with b = 0). The
deviation x~ = x - x_bar, u~ = tau_c - tau_c_bar obeys, to first order,

    x~_dot = A(t) x~ + B u~ + w,    A(t) = df/dx at x_bar(t),   B = df/dtau_c = [0; 0; diag(1 / T)],

A(t) depending on psi_bar(t) and nu_bar(t) only. Over one sampling interval with u~ held,
(Ad, Bd) come from RK4 on the transition matrix, A(t) interpolated through the interval's three nodes
(start, middle, end). The ancillary gain K(t) = K0 blockdiag(R(psi_bar)^T, I, I): K0 is the discrete LQR gain of the
model at rest (nu_bar = 0) in the reference's body frame, where the model is time-invariant.
Derivatives are CasADi's (jtimes, jacobian) of the one model: no formula is written twice. The
intervals of a horizon are discretized at once (numpy, batched).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import expm, solve_discrete_are

from ..model.dynamics import ShipModel
from ..model.vessel import rotation, rotation_sym
from .reference import Reference

NX, NU = 9, 3
REF_ROWS = 10  # rows of a reference window: psi_bar, nu_bar (3), tau_bar (3), tau_c_bar (3)


@dataclass(frozen=True)
class ShipReference:
    """The reference state on the filter's grid, arrays (len(t), 3): nu_bar, nu_bar_dot (body frame),
    tau_bar, tau_c_bar (body frame, N, N, N m)."""

    eta_bar: np.ndarray
    nu_bar: np.ndarray
    nu_bar_dot: np.ndarray
    tau_bar: np.ndarray
    tau_c_bar: np.ndarray

    def window(self, start: int, width: int, stride: int) -> np.ndarray:
        """Rows psi_bar, nu_bar, tau_bar, tau_c_bar (REF_ROWS x width) at grid points start + j stride
        (the last point repeated past the grid's end)."""
        idx = np.minimum(start + stride * np.arange(width), len(self.eta_bar) - 1)
        return np.vstack([self.eta_bar[idx, 2][None], self.nu_bar[idx].T, self.tau_bar[idx].T, self.tau_c_bar[idx].T])

    def state(self, i: int) -> np.ndarray:
        """x_bar at grid point i: [eta_bar, nu_bar, tau_bar] (9)."""
        return np.concatenate([self.eta_bar[i], self.nu_bar[i], self.tau_bar[i]])


def _inverse_function(model: ShipModel) -> ca.Function:
    """(eta, eta_dot, eta_ddot, eta_dddot) -> (nu, nu_dot, tau, tau_c) of the inverse dynamics."""
    q = [ca.SX.sym(n, 3) for n in ("eta", "eta_dot", "eta_ddot", "eta_dddot")]
    nu = rotation_sym(q[0][2]).T @ q[1]
    nu_dot = ca.jtimes(nu, ca.vertcat(q[0], q[1]), ca.vertcat(q[1], q[2]))
    tau = model.inverse(nu, nu_dot)
    tau_dot = ca.jtimes(tau, ca.vertcat(q[0], q[1], q[2]), ca.vertcat(q[1], q[2], q[3]))
    tau_c = tau + ca.DM(model.T) * tau_dot
    return ca.Function("ship_inverse", q, [nu, nu_dot, tau, tau_c])


def ship_reference(model: ShipModel, ref: Reference) -> ShipReference:
    """Inverse dynamics along a filtered reference; it needs the jerk (a third-order filter)."""
    if ref.eta_bar_dddot is None:
        raise ValueError("the ship model needs a reference with a bounded jerk: filter.order 3")
    f = _inverse_function(model).map(len(ref.t))
    nu, nu_dot, tau, tau_c = (np.asarray(v).T for v in f(ref.eta_bar.T, ref.eta_bar_dot.T, ref.eta_bar_ddot.T,
                                                          ref.eta_bar_dddot.T))
    return ShipReference(ref.eta_bar, nu, nu_dot, tau, tau_c)


def jacobian_function(model: ShipModel) -> ca.Function:
    """(psi, nu) -> A = df/dx (9x9) at x_bar = (any position, heading psi, velocity nu, any force)."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    J = ca.Function("ship_J", [x, u], [ca.jacobian(model.f(x, u), x)])
    psi, nu = ca.SX.sym("psi"), ca.SX.sym("nu", 3)
    return ca.Function("ship_A", [psi, nu], [J(ca.vertcat(0, 0, psi, nu, ca.DM.zeros(3)), ca.DM.zeros(3))])


def jacobian_sym(model: ShipModel, psi, nu):
    """A(t) at (psi_bar, nu_bar): a 9x9 CasADi expression (or DM for numbers)."""
    return jacobian_function(model)(psi, nu)


def jacobians(model: ShipModel, psi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """A(t) at n reference nodes: psi (n,), nu (n, 3) -> (n, 9, 9)."""
    psi = np.atleast_1d(np.asarray(psi, float))
    f = _jacobian_map(model, len(psi))
    out = np.asarray(f(psi[None, :], np.asarray(nu, float).reshape(-1, 3).T))
    return out.reshape(NX, len(psi), NX).transpose(1, 0, 2)


_MAPS: dict = {}


def _jacobian_map(model: ShipModel, n: int) -> ca.Function:
    key = (model.key(), n)
    if key not in _MAPS:
        if len(_MAPS) > 64:
            _MAPS.pop(next(iter(_MAPS)))
        _MAPS[key] = jacobian_function(model).map(n)
    return _MAPS[key]


def input_matrix(model: ShipModel) -> np.ndarray:
    """B = df/dtau_c (9x3), constant."""
    B = np.zeros((NX, NU))
    B[6:9] = np.diag(1.0 / model.T)
    return B


RK4_STEPS = 4  # RK4 steps per interval: 1.4e-5 relative to expm at dt / T = 1 (one step: 7e-3; eight: 8e-7)


def discretize(A_nodes: np.ndarray, B: np.ndarray, dt: float, steps: int = RK4_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of n intervals at once, u~ held over each: RK4 in `steps` steps on
    d/dt [Phi, Gamma] = A(t) [Phi, Gamma] + [0, B], A(t) the quadratic through each interval's nodes at its
    start, middle and end. A_nodes: (2n + 1, 9, 9), consecutive intervals sharing their end nodes.
    Returns Ad (n, 9, 9), Bd (n, 9, 3)."""
    A0, Am, A1 = A_nodes[0:-1:2], A_nodes[1::2], A_nodes[2::2]
    n = len(Am)

    def A(s):  # s in [0, 1] over each interval: Lagrange on the nodes 0, 1/2, 1
        return A0 * ((2 * s - 1) * (s - 1)) + Am * (4 * s * (1 - s)) + A1 * (s * (2 * s - 1))

    Bh = np.concatenate([np.zeros((NX, NX)), B], axis=1)
    X = np.broadcast_to(np.concatenate([np.eye(NX), np.zeros((NX, NU))], axis=1), (n, NX, NX + NU))
    h = dt / steps
    for i in range(steps):
        s0, s1 = i / steps, (i + 1) / steps
        Ab, Ah, Ae = A(s0), A(0.5 * (s0 + s1)), A(s1)
        k1 = Ab @ X + Bh
        k2 = Ah @ (X + h / 2 * k1) + Bh
        k3 = Ah @ (X + h / 2 * k2) + Bh
        k4 = Ae @ (X + h * k3) + Bh
        X = X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return X[:, :, :NX], X[:, :, NX:]


def _square(W) -> np.ndarray:
    W = np.asarray(W, float)
    return np.diag(W) if W.ndim == 1 else W


def lqr_at_rest(model: ShipModel, Q, R, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(K0, P0): the discrete LQR gain u~ = K0 x~ (3x9) and its cost matrix (9x9) of the model at rest in
    the reference's body frame, sampled at dt with u~ held (stage cost dt (x'Qx + u'Ru))."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    A = np.asarray(ca.Function("A", [x, u], [ca.jacobian(model.f(x, u), x)])(np.zeros(NX), np.zeros(NU)))
    B = input_matrix(model)
    Mx = expm(np.block([[A, B], [np.zeros((NU, NX + NU))]]) * dt)
    Ad, Bd = Mx[:NX, :NX], Mx[:NX, NX:]
    Qd, Rd = dt * _square(Q), dt * _square(R)
    P = solve_discrete_are(Ad, Bd, Qd, Rd)
    K = -np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return K, P


def frame(psi) -> np.ndarray:
    """F = blockdiag(R(psi_bar)^T, I, I) (..., 9, 9): the deviation in the reference's body frame."""
    psi = np.asarray(psi, float)
    F = np.broadcast_to(np.eye(NX), psi.shape + (NX, NX)).copy()
    F[..., 0:3, 0:3] = np.swapaxes(rotation(psi), -1, -2)
    return F


def gain(K0: np.ndarray, psi) -> np.ndarray:
    """K(t) = K0 F(psi_bar): (..., 3, 9) for an array of headings."""
    return K0 @ frame(psi)
