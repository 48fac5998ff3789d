"""The disturbance observer of the offset-free tube MPC (docs/method.md section 5.6): the controller's.

The kinematic model eta_dot = R(psi) nu + d is exact apart from d, and both the measured pose eta and
the applied body velocity nu are known to the controller, so per earth-frame axis a Luenberger
observer with a slowly varying disturbance state estimates d. Its design is continuous (`Observer`:
the error polynomial s^2 + L1 s + L2, from observer.bandwidth and damping or given gains); it runs
sampled (`SampledObserver`, design; `Estimator`, its state), once per sampling interval dt, on the
increment model of eq. 1 over [t_k, t_k+1]:

    eta_k+1 = eta_k + Q_k + dt a_k,      Q_k = the quadrature of integral R(psi) nu dt from the trace
                                         a_k = (integral of d over the interval + quadrature error) / dt

Q_k comes from the poses and velocities of the interval's trace (its S + 1 communication points):
with nu held over each step (an FMU or system plant) the exact integral for a heading linear in
time, h sinc(dpsi / 2) R(psi_mid) nu_uv per step; with nu applied continuously (the built-in plant)
composite Simpson on R(psi_i) nu_i. The update after interval k (the current-estimator form):

    innovation  i_k   = eta_k+1 - (eta_hat_k + Q_k + dt d_hat_k)
                eta_hat_k+1 = eta_hat_k + Q_k + dt d_hat_k + g1 i_k
                d_hat_k+1   = d_hat_k + (g2 / dt) i_k              eta_hat_0 = eta(0), d_hat_0 = d_hat0

d_hat_k is held over [t_k, t_k+1) by the law. The errors s_k = (eta_k - eta_hat_k) / dt and
e_k = a_k - d_hat_k obey, per axis, the LTI system

    [s; e]_k+1 = F [s; e]_k + [0; 1] (a_k+1 - a_k),    F = [[1 - g1, 1 - g1], [-g2, 1 - g2]]

with characteristic polynomial z^2 - (2 - g1 - g2) z + (1 - g1). Pole matching z = exp(s dt) with the
roots s1, s2 of s^2 + L1 s + L2 gives g1 = 1 - z1 z2 = 1 - exp(-L1 dt), g2 = (1 - z1)(1 - z2): L1, L2
keep their continuous meaning. With h_k = [0 1] F^k [0 1]^T (the free response of e from e_0 = 1,
also its response to a unit step of a), |e_k| <= sup|h| |e_0| + ||h||_1 sup|a_k+1 - a_k|
(`SampledObserver.error_bound`, which adds the drift of d within the interval).
The continuous observer's own bound (`Observer.error_bound`) is kept as the reference the sampled one
tends to as dt -> 0.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import linalg


@dataclass(frozen=True)
class Observer:
    """Gains per earth-frame axis [x, y, psi]: L1 (1/s), L2 (1/s^2); d_hat(0) (m/s, m/s, rad/s).

    The continuous design: the estimation error polynomial s^2 + L1 s + L2 per axis. `sampled(dt)` is
    the observer the controller runs."""

    L1: np.ndarray
    L2: np.ndarray
    d_hat0: np.ndarray

    @classmethod
    def from_bandwidth(cls, bandwidth, damping, d_hat0) -> "Observer":
        """Poles of s^2 + L1 s + L2 at bandwidth wo (rad/s) with damping zeta: L1 = 2 zeta wo, L2 = wo^2."""
        wo, z = np.broadcast_to(np.asarray(bandwidth, float), 3), np.broadcast_to(np.asarray(damping, float), 3)
        return cls(2 * z * wo, wo**2, np.asarray(d_hat0, float))

    def stable(self) -> bool:
        """Both poles in the open left half-plane (Routh-Hurwitz for a second-order polynomial)."""
        return bool(np.all(self.L1 > 0) and np.all(self.L2 > 0))

    def error_bound(self, rate_bound, initial_error) -> np.ndarray:
        """The continuous observer's sup_t |d_tilde_i(t)| <= sup|g_i| c_i + rho_i ||g_i||_1, per axis (m/s, m/s,
        rad/s); stable gains only. Not what the tube is sized for any more (SampledObserver.error_bound)."""
        if not self.stable():
            raise ValueError("the observer is unstable (L1 and L2 must be > 0 on every axis): its error is unbounded")
        peak, l1 = np.array([_impulse_norms(float(a), float(b)) for a, b in zip(self.L1, self.L2)]).T
        return peak * np.abs(np.asarray(initial_error, float)) + l1 * np.abs(np.asarray(rate_bound, float))

    def sampled(self, dt: float) -> "SampledObserver":
        """The observer run once per sampling interval dt (s), its poles matched to exp(s dt)."""
        if not self.stable():
            raise ValueError("the observer is unstable (L1 and L2 must be > 0 on every axis): its error is unbounded")
        g = np.array([_matched_gains(float(a), float(b), float(dt)) for a, b in zip(self.L1, self.L2)])
        return SampledObserver(g[:, 0].copy(), g[:, 1].copy(), float(dt), np.asarray(self.d_hat0, float), self)


@dataclass(frozen=True)
class SampledObserver:
    """The sampled observer's design: gains g1 (dimensionless), g2 (dimensionless) per axis, the period dt (s)
    and d_hat(0); `continuous`: the Observer it was matched to, if any. `start()` gives the running estimator."""

    g1: np.ndarray
    g2: np.ndarray
    dt: float
    d_hat0: np.ndarray
    continuous: Observer | None = None

    def F(self, axis: int) -> np.ndarray:
        """The error system's matrix of one axis (the state [s, e] of the module's docstring)."""
        return error_matrix(float(self.g1[axis]), float(self.g2[axis]))

    def norms(self) -> np.ndarray:
        """(sup_k |h_k|, sum_k |h_k|) per axis, shape (3, 2): the discrete impulse response's norms."""
        return np.array([_sampled_norms(float(a), float(b)) for a, b in zip(self.g1, self.g2)])

    def error_bound(self, rate_bound, initial_error, quadrature=0.0) -> np.ndarray:
        """sup over t of |d_i(t) - d_hat_i| with d_hat held over each interval, per axis (m/s, m/s, rad/s):

            W_i = sup|h| c_i + ||h||_1 (rho_i dt + 2 q_i) + rho_i dt / 2 + q_i

        rate_bound rho (|d_dot_i| <= rho_i), initial_error c (|a_0 - d_hat0| <= c_i: the caller passes
        D_i + |d_hat0_i| + q_i), quadrature q (|quadrature error of Q_k| / dt <= q_i, m/s). Derivation:
        docs/method.md section 5.6."""
        peak, l1 = self.norms().T
        rho, c, q = (np.broadcast_to(np.abs(np.asarray(x, float)), 3) for x in (rate_bound, initial_error, quadrature))
        step = rho * self.dt + 2 * q  # sup |a_k+1 - a_k|
        with np.errstate(invalid="ignore"):
            spread = np.where(step > 0, l1 * step, 0.0)  # an unbounded sum times a zero step is no error
        return peak * c + spread + rho * self.dt / 2 + q

    def start(self) -> "Estimator":
        """A fresh estimator: d_hat = d_hat0 until the first interval is observed."""
        return Estimator(self)


class Estimator:
    """The sampled observer's state (eta_hat, d_hat), advanced once per interval from its trace (`update`).

    The pose estimate starts at the first pose measured (the trace's first column), so eps_0 = 0."""

    def __init__(self, design: SampledObserver):
        self.design = design
        self.d_hat = np.array(design.d_hat0, float)
        self.eta_hat: np.ndarray | None = None

    def update(self, eta: np.ndarray, nu: np.ndarray, held: bool) -> np.ndarray:
        """Observe one sampling interval: eta, nu (3, S+1) the measured pose and the applied body velocity at
        its S+1 communication points, `held`: nu[:, i] held over [t_i, t_i+1] (else applied continuously).
        Returns d_hat for the next interval (a copy)."""
        o = self.design
        eta = np.asarray(eta, float)
        if self.eta_hat is None:
            self.eta_hat = eta[:, 0].copy()
        self.eta_hat, self.d_hat = observer_update(self.eta_hat, self.d_hat, kinematic_increment(eta, nu, o.dt, held),
                                                   eta[:, -1], o.g1, o.g2, o.dt)
        return self.d_hat.copy()


def observer_update(eta_hat, d_hat, Q, eta, g1, g2, dt: float):
    """One update of the sampled observer (the current-estimator form of the module's docstring) after an
    interval of dt s with kinematic increment Q and end pose eta (earth frame): (eta_hat_k+1, d_hat_k+1).
    Arithmetic only: numpy arrays and CasADi expressions alike (the controller FMU's C is generated from it)."""
    predicted = eta_hat + Q + dt * d_hat
    innovation = eta - predicted
    return predicted + g1 * innovation, d_hat + (g2 / dt) * innovation


def held_rates(psi_a, psi_b, u, v, r, cos, sin, sinc):
    """The mean of R(psi) nu over a step with nu = (u, v, r) held (body frame) and the heading linear from psi_a
    to psi_b (rad): [sinc(dpsi / 2) R(psi_mid) (u, v); r], earth frame (m/s, m/s, rad/s); sinc(x) = sin(x) / x.
    Arithmetic only, on the given cos, sin and sinc (numpy's or CasADi's)."""
    mid, half = 0.5 * (psi_a + psi_b), 0.5 * (psi_b - psi_a)
    k = sinc(half)
    c, s = cos(mid), sin(mid)
    return k * (c * u - s * v), k * (s * u + c * v), r


def np_sinc(x):
    """sin(x) / x, 1 at 0 (numpy's sinc is sin(pi x) / (pi x))."""
    return np.sinc(x / np.pi)


def kinematic_increment(eta, nu, dt: float, held: bool) -> np.ndarray:
    """Q = the quadrature of integral R(psi) nu dt over one interval of dt s, from the pose eta and the body
    velocity nu (3, S+1) at its S+1 equally spaced points (earth frame, m, m, rad).

    held: nu[:, i] constant over [t_i, t_i+1]; the heading taken linear between the measured psi_i, psi_i+1,
    the step's integral is exactly h [sinc(dpsi / 2) R(psi_mid) (u_i, v_i); r_i] (sinc(x) = sin(x) / x).
    Not held: R(psi_i) nu_i by composite Simpson (S even), Simpson and the 3/8 rule on the last three steps
    (S odd >= 3), the trapezoid (S = 1)."""
    eta, nu = np.asarray(eta, float), np.asarray(nu, float)
    S = eta.shape[1] - 1
    h = dt / S
    psi = eta[2]
    if held:
        fx, fy, fr = held_rates(psi[:-1], psi[1:], nu[0, :-1], nu[1, :-1], nu[2, :-1], np.cos, np.sin, np_sinc)
        return h * np.array([np.sum(fx), np.sum(fy), np.sum(fr)])
    c, s = np.cos(psi), np.sin(psi)
    f = np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]])
    return h * (f @ quadrature_weights(S))


@lru_cache(maxsize=64)
def _weights(S: int) -> tuple:
    if S == 1:
        return (0.5, 0.5)
    w = np.zeros(S + 1)
    even = S if S % 2 == 0 else S - 3
    for j in range(0, even, 2):  # Simpson on [j, j + 2]
        w[j:j + 3] += np.array([1.0, 4.0, 1.0]) / 3
    if even != S:  # Simpson's 3/8 on the last three steps
        w[S - 3:] += np.array([1.0, 3.0, 3.0, 1.0]) * 3 / 8
    return tuple(w)


def quadrature_weights(S: int) -> np.ndarray:
    """Weights (in units of the step h) of the continuous-nu quadrature over S steps (kinematic_increment)."""
    return np.array(_weights(int(S)))


@lru_cache(maxsize=256)
def _matched_gains(L1: float, L2: float, dt: float) -> tuple[float, float]:
    """(g1, g2) of the sampled observer whose error poles are exp(s dt), s the roots of s^2 + L1 s + L2."""
    s = np.roots([1.0, L1, L2]).astype(complex)
    z = np.exp(s * dt)
    g1 = -np.expm1(-L1 * dt)  # 1 - z1 z2, z1 z2 = exp((s1 + s2) dt) = exp(-L1 dt)
    g2 = float(np.real((1 - z[0]) * (1 - z[1])))
    return float(g1), g2


def error_matrix(g1: float, g2: float) -> np.ndarray:
    """F = [[1 - g1, 1 - g1], [-g2, 1 - g2]]: the sampled observer's error system [s; e]_k+1 = F [s; e]_k."""
    return np.array([[1 - g1, 1 - g1], [-g2, 1 - g2]])


BLOCK = 1024  # powers of F per block in _sampled_norms
MAX_STEPS = 1 << 22  # the impulse response summed this far at most; beyond it a tail bound


@lru_cache(maxsize=256)
def _sampled_norms(g1: float, g2: float) -> tuple[float, float]:
    """(sup_k |h_k|, sum_k |h_k|) of h_k = [0 1] F^k [0 1]^T, F = [[1 - g1, 1 - g1], [-g2, 1 - g2]].

    Summed in blocks of BLOCK powers until the bound on the rest is below 1e-15 of the sum (or K = MAX_STEPS
    steps were summed); the rest is bounded, not neglected. With P from the Lyapunov equation
    F^T P F - P = -I and gamma^2 = the largest eigenvalue of the pencil (F^T P F, P) (< 1), ||F v||_P <= gamma
    ||v||_P, so for k >= K |h_k| <= ||F^k [0 1]||_2 <= gamma^(k - K) ||v_K||_P / sqrt(lambda_min(P)): the sum
    from K on is at most that over (1 - gamma), and no h_k beyond K exceeds ||v_K||_P / sqrt(lambda_min(P)).
    (inf, inf) if the error system is not stable (spectral radius >= 1, or a Lyapunov P that is not positive
    definite in floating point)."""
    F = error_matrix(g1, g2)
    if max(abs(np.linalg.eigvals(F))) >= 1.0:
        return float("inf"), float("inf")
    with warnings.catch_warnings():  # an ill-conditioned P (poles near 1) is judged below, not warned about
        warnings.simplefilter("ignore", linalg.LinAlgWarning)
        P = linalg.solve_discrete_lyapunov(F.T, np.eye(2))  # F^T P F - P = -I
    P = 0.5 * (P + P.T)
    lo = float(np.linalg.eigvalsh(P).min())
    gamma = float(np.sqrt(max(linalg.eigh(F.T @ P @ F, P, eigvals_only=True).max(), 0.0))) if lo > 0 else 1.0
    if not (lo > 0 and gamma < 1 and np.all(np.isfinite(P))):
        return float("inf"), float("inf")
    reach = 1.0 / np.sqrt(lo)  # |h_k| <= reach ||v_K||_P from K on
    powers = np.empty((BLOCK, 2))  # rows [0 1] F^j, j < BLOCK
    row = np.array([0.0, 1.0])
    for j in range(BLOCK):
        powers[j] = row
        row = row @ F
    FB = np.linalg.matrix_power(F, BLOCK)
    v, peak, total, k = np.array([0.0, 1.0]), 0.0, 0.0, 0
    while True:
        h = np.abs(powers @ v)  # h_(k + j), j < BLOCK
        peak, total = max(peak, float(h.max())), total + float(h.sum())
        v, k = FB @ v, k + BLOCK
        rest = reach * float(np.sqrt(v @ P @ v))  # bounds every |h| from k on
        if rest / (1 - gamma) <= 1e-15 * total or k >= MAX_STEPS:
            return max(peak, rest), total + rest / (1 - gamma)


@lru_cache(maxsize=64)
def _impulse_norms(L1: float, L2: float) -> tuple[float, float]:
    """(sup |g|, integral |g|) of g, the impulse response of (s + L1) / (s^2 + L1 s + L2), L1, L2 > 0.

    Closed form. With real poles (L1^2 >= 4 L2) g > 0 and
    decreasing, so sup|g| = 1 and ||g||_1 = G(0) = L1 / L2. With complex poles -sigma +- j w,
    g = e^{-sigma t} (cos wt + (sigma / w) sin wt), whose extrema sit at wt = k pi with |g| = e^{-sigma k pi / w}
    (so sup|g| = 1), and whose lobes between the zeros t_k (wt_k = pi - atan(w / sigma) + k pi) integrate by
    the primitive F = e^{-sigma t} (a cos wt + b sin wt), a = -2 sigma / (sigma^2 + w^2),
    b = 2 w / (sigma^2 + w^2) - 1 / w; |F(t_k)| falls by r = e^{-sigma pi / w} per lobe and alternates in sign.
    """
    disc = L1 * L1 - 4 * L2
    if disc >= 0:
        return 1.0, L1 / L2
    sigma, w = L1 / 2, np.sqrt(-disc) / 2
    a = -2 * sigma / (sigma**2 + w**2)
    b = 2 * w / (sigma**2 + w**2) - 1 / w

    def F(t):
        return np.exp(-sigma * t) * (a * np.cos(w * t) + b * np.sin(w * t))

    t0 = (np.pi - np.arctan(w / sigma)) / w
    r = np.exp(-sigma * np.pi / w)
    f0 = abs(F(t0))
    return 1.0, float(abs(F(t0) - F(0.0)) + f0 + 2 * f0 * r / (1 - r))


def impulse_response(L1: float, L2: float, t: np.ndarray) -> np.ndarray:
    """g(t) of (s + L1) / (s^2 + L1 s + L2): d_tilde(t) from d_tilde(0) = 1, eps(0) = 0, d_dot = 0."""
    disc = L1 * L1 - 4 * L2
    if abs(disc) <= 1e-12 * L1 * L1:  # a double pole at -p
        p = L1 / 2
        return (1 + p * t) * np.exp(-p * t)
    if disc > 0:  # two real poles -p1, -p2: g = (L1 - p1) e^{-p1 t} / (p2 - p1) + (L1 - p2) e^{-p2 t} / (p1 - p2)
        r = np.sqrt(disc)
        p1, p2 = (L1 - r) / 2, (L1 + r) / 2
        return ((L1 - p1) * np.exp(-p1 * t) - (L1 - p2) * np.exp(-p2 * t)) / (p2 - p1)
    sigma, wd = L1 / 2, np.sqrt(-disc) / 2  # complex poles -sigma +- j wd
    return np.exp(-sigma * t) * (np.cos(wd * t) + (L1 - sigma) / wd * np.sin(wd * t))
