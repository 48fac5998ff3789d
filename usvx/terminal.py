"""Terminal ingredients of the tube MPC: the terminal set's QP box, the conditions of
paper eq. 20-22 checked numerically along the reference, and a P that satisfies them.

Terminal set E_f = {e : e' P e <= level}; terminal law omega_bar = K(t) e_bar, under which
e_bar_dot = Lambda e_bar (eq. 21). Cost: l = 1/2 (e'Qe + omega'R omega), G = 1/2 e'Pe.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy import linalg

from .pipeline.linearization import K_matrix, discretize_sym


@dataclass(frozen=True)
class Check:
    name: str
    holds: bool
    worst: float  # the worst margin found (<= 0 where the condition holds, unless stated)
    detail: str


def terminal_box(P: np.ndarray, level: float) -> np.ndarray:
    """Half-widths of the box, scaled along P's diagonal, inscribed in {e'Pe <= level}."""
    d = 1.0 / np.sqrt(np.diag(P))
    worst = max(float((np.array(s) * d) @ P @ (np.array(s) * d)) for s in itertools.product((-1, 1), repeat=3))
    return d * np.sqrt(level / worst)


def discrete_closed_loop(Lambda, ref: np.ndarray, dt: float, method: str) -> np.ndarray:
    """M_k = Ad_k + Bd_k K(t_k) for each interval; ref (n, 3) at half-sample nodes (psi, u, v)."""
    sym = ca.SX.sym("n", 3, 3)
    Ad, Bd = discretize_sym([tuple(sym[i, j] for j in range(3)) for i in range(3)], dt, method)
    f = ca.Function("ab", [sym], [Ad, Bd])
    n = (len(ref) - 1) // 2
    out = []
    for k in range(n):
        Ad_k, Bd_k = (np.asarray(m) for m in f(ref[2 * k:2 * k + 3]))
        out.append(Ad_k + Bd_k @ K_matrix(Lambda, *ref[2 * k]))
    return np.array(out)


def check(P, Q, R, Lambda, level, ref: np.ndarray, dt: float, method: str,
          state_bound: np.ndarray, input_lo: np.ndarray, input_hi: np.ndarray) -> list[Check]:
    """Conditions 20-22 along the reference.

    ref: (n, 3) reference (psi_bar, u_bar, v_bar) at half-sample nodes over the run;
    input_lo/hi: tightened input bounds V (-) K Omega at the samples (n_samples, 3).
    """
    Lam = np.diag(Lambda)
    Pinv = np.linalg.inv(P)
    samples = ref[::2]
    K = K_matrix(Lambda, samples[:, 0], samples[:, 1], samples[:, 2])
    checks = []
    ext = np.sqrt(level * np.diag(Pinv))
    m = float(np.max(ext - state_bound))
    checks.append(Check("20: E_f inside E (-) Omega", m <= 0, m,
                        f"terminal set extent {np.round(ext, 4).tolist()} vs tightened limits {np.round(state_bound, 4).tolist()}"))
    sup = np.sqrt(level * np.einsum("nji,ik,njk->nj", K, Pinv, K))
    n_in = min(len(sup), len(input_lo))
    m = float(np.max(np.maximum(sup[:n_in] - input_hi[:n_in], sup[:n_in] + input_lo[:n_in])))
    checks.append(Check("20: K E_f inside V (-) K Omega", m <= 0, m,
                        "support of K(t) E_f per input row against the tightened input bounds along the reference"))
    m = float(np.linalg.eigvalsh(Lam.T @ P + P @ Lam).max())
    checks.append(Check("21: E_f invariant under e_dot = Lambda e", m <= 1e-12, m, "max eig(Lambda'P + P Lambda)"))
    KRK = np.einsum("nji,jk,nkl->nil", K, R, K)
    m = float(max(np.linalg.eigvalsh(P @ Lam + Lam.T @ P + Q + M).max() for M in KRK))
    checks.append(Check("22: G decreases by at least the stage cost in E_f", m <= 1e-12, m,
                        "max over the reference of eig(P Lambda + Lambda'P + Q + K'RK)"))
    M = discrete_closed_loop(Lambda, ref, dt, method)
    n = min(len(M), len(KRK))
    m = float(max(np.linalg.eigvalsh(M[k].T @ P @ M[k] - P + dt * (Q + KRK[k])).max() for k in range(n)))
    checks.append(Check("22 (sampled, as in the QP): V_f(M e) - V_f(e) + dt l(e, K e) <= 0", m <= 1e-12, m,
                        "max over the samples of eig(M'PM - P + dt (Q + K'RK)), M = Ad + Bd K"))
    b = terminal_box(P, level)
    m = float(max(np.max(np.abs(Mk) @ b / b) for Mk in M[:n])) - 1.0
    checks.append(Check("21 (sampled, as in the QP): terminal box invariant under M", m <= 1e-12, m,
                        "max_k max_i (|M_k| b)_i / b_i - 1"))
    return checks


def lyapunov_P(Q, R, Lambda, ref: np.ndarray, dt: float, method: str) -> np.ndarray:
    """A P for which condition 22 holds along the reference, in continuous time and as sampled.

    Solve Lambda'P + P Lambda = -(Q + sigma I) with sigma = max_t eig_max(K'RK), then scale P
    up until the sampled condition holds too.
    """
    Lam = np.diag(Lambda)
    samples = ref[::2]
    K = K_matrix(Lambda, samples[:, 0], samples[:, 1], samples[:, 2])
    KRK = np.einsum("nji,jk,nkl->nil", K, R, K)
    sigma = max(float(np.linalg.eigvalsh(Mk).max()) for Mk in KRK)
    P0 = linalg.solve_continuous_lyapunov(Lam.T, -(Q + sigma * np.eye(3)))
    P0 = (P0 + P0.T) / 2
    M = discrete_closed_loop(Lambda, ref, dt, method)
    n = min(len(M), len(KRK))
    for gamma in np.arange(1.0, 4.0, 0.01):
        P = gamma * P0
        if max(np.linalg.eigvalsh(M[k].T @ P @ M[k] - P + dt * (Q + KRK[k])).max() for k in range(n)) <= 0:
            return P
    return 4.0 * P0
