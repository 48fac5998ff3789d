"""The disturbance observer of the offset-free tube MPC (docs/method.md section 5.6).

The kinematic model eta_dot = R(psi) nu + d is exact apart from d, and both eta and the applied
nu are known, so a Luenberger observer per earth-frame axis i estimates d with a slowly varying
disturbance state:

    eta_hat_dot = R(psi) nu + d_hat + L1 (eta - eta_hat)
    d_hat_dot   = L2 (eta - eta_hat)

Its errors eps = eta - eta_hat, d_tilde = d - d_hat obey, per axis, the stable second-order system

    eps_dot = d_tilde - L1 eps,    d_tilde_dot = d_dot - L2 eps      (L1, L2 > 0)

so d_tilde = g * d_dot + (initial transient), with the transfer function from d_dot to d_tilde
G(s) = (s + L1) / (s^2 + L1 s + L2). With |d_dot_i| <= rho_i, eps(0) = 0 and
|d_tilde_i(0)| <= c_i:  |d_tilde_i(t)| <= |g_i(t)| c_i + rho_i ||g_i||_1 <= sup|g_i| c_i + rho_i ||g_i||_1,
g the impulse response of G (which is also the free response of d_tilde from d_tilde(0) = 1).
Arithmetic in `rates` serves numpy and CasADi alike.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class Observer:
    """Gains per earth-frame axis [x, y, psi]: L1 (1/s), L2 (1/s^2); d_hat(0) (m/s, m/s, rad/s)."""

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
        """sup_t |d_tilde_i(t)| <= sup|g_i| c_i + rho_i ||g_i||_1, per axis (m/s, m/s, rad/s); stable gains only."""
        if not self.stable():
            raise ValueError("the observer is unstable (L1 and L2 must be > 0 on every axis): its error is unbounded")
        peak, l1 = np.array([_impulse_norms(float(a), float(b)) for a, b in zip(self.L1, self.L2)]).T
        return peak * np.abs(np.asarray(initial_error, float)) + l1 * np.abs(np.asarray(rate_bound, float))


def rates(obs_gains, eta, eta_hat, d_hat, kinematic_rate):
    """(eta_hat_dot, d_hat_dot) for the measured pose eta and kinematic_rate = R(psi) nu."""
    L1, L2 = obs_gains
    innovation = eta - eta_hat
    return kinematic_rate + d_hat + L1 * innovation, L2 * innovation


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
