"""Stage 1: the command filter (docs/method.md section 2, paper eq. 2-3), the reference.

Each channel obeys eta_bar_ddot = wn^2 (eta_com - eta_bar) - 2 zeta wn eta_bar_dot (order 2, the paper's),
or, for a prediction model that needs a smoother reference (the ship dynamics, section 10), order 3 or
4: the same poles and one or two more at -wn, (s + wn)^(n-2) (s^2 + 2 zeta wn s + wn^2) eta_bar =
wn^n eta_com. Order 3: a continuous acceleration and a bounded jerk for a step command; order 4: a
continuous jerk, which starts at 0 (what an actuator with a rate limit can follow).
The filter is linear and time-invariant, so it is solved exactly on the grid
(matrix exponential, the command linearly interpolated between grid points:
exact for constant and ramp commands; scipy.signal.lsim's algorithm, without its 0.6 s import). nu_bar = R(psi_bar)^T eta_bar_dot.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ..model.vessel import rotation


def hermite(p0, p1, m0, m1, x, h):
    """The cubic Hermite interpolant on one step [t_j, t_j + h] (h in s) of the values p0, p1 and the rates
    m0, m1 at its ends, at x = (t - t_j) / h in [0, 1]: (p(t), p_dot(t)). Arithmetic only (numpy and CasADi):
    the controller FMU's reference and nominal error between its nodes (docs/method.md section 7.2)."""
    x2 = x * x
    x3 = x2 * x
    p = (2 * x3 - 3 * x2 + 1) * p0 + (x3 - 2 * x2 + x) * h * m0 + (3 * x2 - 2 * x3) * p1 + (x3 - x2) * h * m1
    p_dot = (6 * x2 - 6 * x) / h * (p0 - p1) + (3 * x2 - 4 * x + 1) * m0 + (3 * x2 - 2 * x) * m1
    return p, p_dot


@dataclass(frozen=True)
class Reference:
    """The filtered reference on a uniform time grid t (s), arrays (len(t), 3)."""

    t: np.ndarray
    eta_com: np.ndarray  # command [x m, y m, psi rad]
    eta_bar: np.ndarray  # filtered pose, earth frame
    eta_bar_dot: np.ndarray  # its rate, earth frame [m/s, m/s, rad/s]
    nu_bar: np.ndarray  # nominal body velocity [u, v, r]
    eta_bar_ddot: np.ndarray | None = None  # acceleration, earth frame [m/s^2, m/s^2, rad/s^2]
    eta_bar_dddot: np.ndarray | None = None  # jerk (orders 3 and 4; order 2 has none for a step) [m/s^3, ...]


def _lsim(A: np.ndarray, B: np.ndarray, U: np.ndarray, dt: float, x0: np.ndarray) -> np.ndarray:
    """x_dot = A x + B u from x(0) = x0 on a uniform grid of step dt, u linearly interpolated between the
    rows of U: the exact solution through the matrix exponential of the augmented system
        [x; u; u1 - u0]' = [[A dt, B dt, 0], [0, 0, I], [0, 0, 0]] [x; u; u1 - u0]
    (scipy.signal.lsim's discretization with interp=True, without importing scipy.signal). The
    recursion x_i = x_{i-1} Ad + u_{i-1} Bd0 + u_i Bd1 runs as a doubling scan: log2(len(U)) array
    products instead of one Python step per point. Row-vector states, as there: returns (len(U), n)."""
    n = A.shape[0]
    Ad, Bd0, Bd1 = discretize(A, B, dt)
    x = np.empty((len(U), n))
    x[0] = x0
    powers = [Ad]  # Ad^(2^r)
    while 2 ** len(powers) < min(len(U), CHUNK):
        powers.append(powers[-1] @ powers[-1])
    for s in range(1, len(U), CHUNK):  # chunks bound the temporaries on long grids
        e = min(s + CHUNK, len(U))
        # x_i = sum_j c_j Ad^(i-j) over the chunk, c_j = u_{j-1} Bd0 + u_j Bd1 (+ the carried x_{s-1} Ad)
        c = U[s - 1:e - 1] @ Bd0 + U[s:e] @ Bd1
        c[0] += x[s - 1] @ Ad
        off = 1
        for power in powers:
            if off >= len(c):
                break
            c[off:] = c[off:] + c[:-off] @ power
            off *= 2
        x[s:e] = c
    return x


CHUNK = 1 << 15  # rows per chunk of the scan


def discretize(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd0, Bd1) of x_i = x_{i-1} Ad + u_{i-1} Bd0 + u_i Bd1 (row vectors) for x_dot = A x + B u over a
    step dt with u linear between its ends (_lsim's recursion; the controller FMU's own filter too)."""
    from scipy.linalg import expm

    n, m = A.shape[0], B.shape[1]
    M = np.vstack([np.hstack([A * dt, B * dt, np.zeros((n, m))]),
                   np.hstack([np.zeros((m, n + m)), np.identity(m)]),
                   np.zeros((m, n + 2 * m))])
    E = expm(M.T)
    Ad, Bd1 = E[:n, :n], E[n + m:, :n]
    return Ad, E[n:n + m, :n] - Bd1, Bd1


def filter_coefficients(zeta: float, wn: float, order: int = 2) -> np.ndarray:
    """[a_0, ..., a_{n-1}] of the filter's characteristic polynomial s^n + a_{n-1} s^{n-1} + ... + a_0
    (a_0 = wn^n: unit gain): (s^2 + 2 zeta wn s + wn^2) (s + wn)^(n - 2), n = 2, 3 or 4."""
    if order not in (2, 3, 4):
        raise ValueError(f"filter order {order} (allowed: 2, 3, 4)")
    poly = np.array([1.0, 2 * zeta * wn, wn**2])
    for _ in range(order - 2):
        poly = np.convolve(poly, [1.0, wn])
    return poly[:0:-1].copy()


def filter_system(zeta: float, wn: float, order: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the three channels' filter, x_dot = A x + B eta_com, state x = (eta_bar, its derivatives up to
    order - 1) per axis, axis after axis."""
    a_coef = filter_coefficients(zeta, wn, order)
    a = np.zeros((order, order))
    a[:-1, 1:] = np.eye(order - 1)
    a[-1] = -a_coef
    b = np.zeros((order, 1))
    b[-1, 0] = a_coef[0]
    return np.kron(np.eye(3), a), np.kron(np.eye(3), b)


def filter_command(t: np.ndarray, eta_com: np.ndarray, zeta: float, wn: float, eta0: np.ndarray,
                   order: int = 2) -> Reference:
    """Filter eta_com(t) from eta_bar(0) = eta0 with every derivative 0 at t = 0 (t uniform)."""
    a_coef = filter_coefficients(zeta, wn, order)
    A, B = filter_system(zeta, wn, order)
    x0 = np.zeros(3 * order)
    x0[0::order] = eta0
    t = np.asarray(t, float)
    dt = t[1] - t[0] if len(t) > 1 else 0.0
    if len(t) > 1 and not np.allclose(np.diff(t), dt):
        raise ValueError("Time steps are not equally spaced.")
    com = np.atleast_2d(np.asarray(eta_com, float))
    states = _lsim(A, B, com, dt, x0)
    derivs = [states[:, j::order] for j in range(order)]  # eta_bar and its derivatives up to order - 1
    last = a_coef[0] * com - sum(a_coef[j] * derivs[j] for j in range(order))  # the highest derivative
    derivs.append(last)
    eta_bar, eta_bar_dot, eta_bar_ddot = derivs[0], derivs[1], derivs[2]
    nu_bar = np.einsum("nji,nj->ni", rotation(eta_bar[:, 2]), eta_bar_dot)
    return Reference(t, eta_com, eta_bar, eta_bar_dot, nu_bar, eta_bar_ddot, derivs[3] if order >= 3 else None)
