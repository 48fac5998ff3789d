"""The control law between samples (docs/method.md section 5.3, paper eq. 27), written once.

Over [t_k, t_k+1) the controller holds omega_bar*_k and applies
    omega(t) = omega_bar*_k + K(t) (e(t) - e_bar*(t)),        nu = nu_bar(t) + omega(t),
with the nominal error propagated by e_bar_dot = A(t) e_bar + B(t) omega_bar*_k. The offset-free
law subtracts B(t)^-1 d_hat from omega (section 5.6).
Arithmetic only: numpy arrays and CasADi expressions alike. Earth frame for e, e_bar;
body frame for omega, nu.
"""
from __future__ import annotations


def ancillary(omega_bar, K, e, e_bar, on=1.0):
    """omega = omega_bar + on * K (e - e_bar); on = 0 holds omega_bar alone (the nominal MPC)."""
    return omega_bar + on * (K @ (e - e_bar))


def cancellation(B, d_hat):
    """The offset-free law's cancellation term (docs/method.md section 5.6): B(t)^-1 d_hat = B^T d_hat,
    B = R(psi_bar) (a rotation), d_hat in the earth frame; the result in the body frame."""
    return B.T @ d_hat


def compensate(omega, B, d_hat):
    """omega with the offset-free law's cancellation subtracted: omega - B(t)^-1 d_hat."""
    return omega - cancellation(B, d_hat)


def nominal_rate(A, B, e_bar, omega_bar):
    """e_bar_dot = A e_bar + B omega_bar: the nominal error model the QP plans with."""
    return A @ e_bar + B @ omega_bar
