"""Terminal ingredients of the tube MPC (docs/method.md section 5.2): the terminal set's QP box,
the conditions of paper eq. 20-22 checked numerically along the reference, and a P that
satisfies them.

Terminal set E_f = {e : e' P e <= level}; terminal law omega_bar = K(t) e_bar, under which
e_bar_dot = Lambda e_bar (eq. 21). Cost: l = 1/2 (e'Qe + omega'R omega), G = 1/2 e'Pe.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy import linalg

from .evaluate import Evaluator
from .linearization import K_matrix, discretize_sym


@dataclass(frozen=True)
class Check:
    id: str  # short key: '20-state', '20-input', '21', '22', '22-sampled', '20-input-sampled'
    name: str
    holds: bool
    worst: float  # the worst margin found (<= 0 where the condition holds, unless stated)
    detail: str


TERMINAL_FIT_TOL = 1e-12  # how far E_f's extent may pass the tightened state set (rounding), per axis


def terminal_box(P: np.ndarray, level: float) -> np.ndarray:
    """Half-widths of the box, scaled along P's diagonal, inscribed in {e'Pe <= level}."""
    return np.asarray(ca.evalf(terminal_box_sym(ca.DM(np.asarray(P, float)), level)), float).ravel()


def terminal_box_sym(P, level):
    """terminal_box for a CasADi 3x3 P (numbers or symbols: the controller FMU's tunable P); a 3x1 expression."""
    d = 1.0 / ca.sqrt(ca.diag(P))
    corners = [ca.DM(s) * d for s in itertools.product((-1, 1), repeat=3)]
    worst = corners[0].T @ P @ corners[0]
    for c in corners[1:]:
        worst = ca.fmax(worst, c.T @ P @ c)
    return d * ca.sqrt(level / worst)


def terminal_extent(P, level):
    """Extent of E_f = {e'Pe <= level} along each axis, sqrt(level diag(P^-1)): numpy P, or a CasADi 3x3."""
    if isinstance(P, (ca.SX, ca.MX, ca.DM)):
        return ca.sqrt(level * ca.diag(ca.inv(P)))
    return np.sqrt(level * np.diag(np.linalg.inv(P)))


def discrete_terminal_gain(Lambda, ref: np.ndarray, dt: float, method: str) -> np.ndarray:
    """Sampled terminal law omega_bar_k = K_d,k e_bar_k with Ad_k + Bd_k K_d,k = expm(Lambda dt).

    The discrete analogue of A + B K = Lambda (eq. 21): under it the nominal error contracts
    exactly as e_bar_dot = Lambda e_bar does at the samples. ref: (2n+1, 3) reference
    (psi, u, v) at half-sample nodes; returns (n, 3, 3).
    """
    M = np.diag(np.exp(np.asarray(Lambda, float) * dt))
    n = (len(ref) - 1) // 2
    if n == 0:
        return np.empty((0, 3, 3))
    # the three nodes of interval k side by side: a 3 x 3n input of one mapped call
    nodes = np.stack([ref[0:2 * n:2], ref[1:2 * n + 1:2], ref[2:2 * n + 2:2]], axis=1)  # (n, 3 nodes, 3)
    Ad, Bd = (np.asarray(m).reshape(3, n, 3).transpose(1, 0, 2)
              for m in _interval_map(float(dt), method, n)(np.hstack(list(nodes))))
    return np.linalg.solve(Bd, M - Ad)


@lru_cache(maxsize=32)
def _interval_map(dt: float, method: str, n: int) -> Evaluator:
    """(Ad, Bd) of n intervals in one call: input 3 x 3n (each interval's three nodes as rows)."""
    sym = ca.SX.sym("n", 3, 3)
    Ad, Bd = discretize_sym([tuple(sym[i, j] for j in range(3)) for i in range(3)], dt, method)
    return Evaluator(ca.Function("ab", [sym], [Ad, Bd]).map(n))


def _KtRK(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """K' R K for a stack of gains K (n, 3, 3)."""
    return np.einsum("nji,jk,nkl->nil", K, R, K)


def _sample_gains(Lambda, ref: np.ndarray) -> np.ndarray:
    """K(t) at the samples (every other half-sample node of ref)."""
    samples = ref[::2]
    return K_matrix(Lambda, samples[:, 0], samples[:, 1], samples[:, 2])


def check(P, Q, R, Lambda, level, ref: np.ndarray, dt: float, method: str,
          state_bound: np.ndarray, input_lo: np.ndarray, input_hi: np.ndarray) -> list[Check]:
    """Conditions 20-22 along the reference.

    ref: (n, 3) reference (psi_bar, u_bar, v_bar) at half-sample nodes over the run;
    input_lo/hi: tightened input bounds V (-) K Omega at the samples (n_samples, 3).
    """
    Lam = np.diag(Lambda)
    Pinv = np.linalg.inv(P)
    K = _sample_gains(Lambda, ref)
    checks = []
    ext = np.sqrt(level * np.diag(Pinv))
    m = float(np.max(ext - state_bound))
    checks.append(Check("20-state", "20: E_f inside E (-) Omega", m <= 0, m,
                        f"terminal set extent {np.round(ext, 4).tolist()} vs tightened limits {np.round(state_bound, 4).tolist()}"))
    sup = np.sqrt(level * np.einsum("nji,ik,njk->nj", K, Pinv, K))
    n_in = min(len(sup), len(input_lo))
    m = float(np.max(np.maximum(sup[:n_in] - input_hi[:n_in], sup[:n_in] + input_lo[:n_in])))
    checks.append(Check("20-input", "20: K E_f inside V (-) K Omega", m <= 0, m,
                        "support of K(t) E_f per input row against the tightened input bounds along the reference"))
    m = float(np.linalg.eigvalsh(Lam.T @ P + P @ Lam).max())
    checks.append(Check("21", "21: E_f invariant under e_dot = Lambda e", m <= 1e-12, m, "max eig(Lambda'P + P Lambda)"))
    KRK = _KtRK(K, R)
    m = float(np.linalg.eigvalsh(P @ Lam + Lam.T @ P + Q + KRK).max()) if len(KRK) else -np.inf
    checks.append(Check("22", "22: G decreases by at least the stage cost in E_f", m <= 1e-12, m,
                        "max over the reference of eig(P Lambda + Lambda'P + Q + K'RK)"))
    Kd = discrete_terminal_gain(Lambda, ref, dt, method)
    M = np.diag(np.exp(np.asarray(Lambda, float) * dt))
    KRKd = _KtRK(Kd, R)
    m = float(np.linalg.eigvalsh(M.T @ P @ M - P + dt * (Q + KRKd)).max()) if len(KRKd) else -np.inf
    checks.append(Check("22-sampled", "22 (sampled, as in the QP): G(M e) - G(e) + dt l(e, K_d e) <= 0", m <= 1e-12, m,
                        "max over the samples of eig(M'PM - P + dt (Q + K_d'R K_d)), M = expm(Lambda dt)"))
    sup = np.sqrt(level * np.einsum("nji,ik,njk->nj", Kd, Pinv, Kd))
    n_in = min(len(sup), len(input_lo))
    m = float(np.max(np.maximum(sup[:n_in] - input_hi[:n_in], sup[:n_in] + input_lo[:n_in])))
    checks.append(Check("20-input-sampled", "20 (sampled): K_d E_f inside V (-) K Omega", m <= 0, m,
                        "support of K_d E_f per input row against the tightened input bounds"))
    return checks


def lyapunov_P(Q, R, Lambda, ref: np.ndarray, dt: float, method: str) -> np.ndarray:
    """A P for which condition 22 holds along the reference, as sampled in the QP and in continuous time.

    Sampled: M'PM - P = -dt (Q + sigma I), M = expm(Lambda dt), sigma = max_k eig_max(K_d'R K_d)
    (a discrete Lyapunov equation). Continuous: Lambda'P + P Lambda = -(Q + sigma_c I) with
    sigma_c = max_t eig_max(K'RK). The larger of the two solutions (in the Loewner sense, by a
    common scale factor) satisfies both.
    """
    Lam = np.diag(Lambda)
    sigma_c = float(np.linalg.eigvalsh(_KtRK(_sample_gains(Lambda, ref), R)).max())
    sigma_d = float(np.linalg.eigvalsh(_KtRK(discrete_terminal_gain(Lambda, ref, dt, method), R)).max())
    M = np.diag(np.exp(np.asarray(Lambda, float) * dt))
    P_d = linalg.solve_discrete_lyapunov(M.T, dt * (Q + sigma_d * np.eye(3)))
    P_c = linalg.solve_continuous_lyapunov(Lam.T, -(Q + sigma_c * np.eye(3)))
    P_d, P_c = (P_d + P_d.T) / 2, (P_c + P_c.T) / 2
    # the smallest gamma >= 1 with gamma P_d >= P_c
    L = np.linalg.cholesky(P_d)
    Li = np.linalg.inv(L)
    gamma = max(1.0, float(np.linalg.eigvalsh(Li @ P_c @ Li.T).max()))
    return gamma * P_d
