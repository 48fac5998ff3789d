"""Stage 3: tube sizing and constraint tightening (docs/method.md section 4; paper Lemma 1, eq. 16-17).

The deviation z = e - e_bar obeys z_dot = Lambda z + w, Lambda diagonal.
- ball (Lemma 1): ||w|| <= w_max  =>  {||z|| <= rho}, rho = w_max / sqrt(eps (2 lambda - eps)),
  lambda = min |a_ii|, invariant. In the QP the initial constraint e - e_bar_0 in Omega uses the
  inscribed box |z_i| <= rho / sqrt(3) (a polytopic inner approximation, so Omega still holds).
- box: |w_i| <= w_i_max  =>  {|z_i| <= w_i_max / |a_ii|}, invariant and exact in the QP.
Tightening: E (-) Omega shrinks |e_i| <= E_i by the tube's half-width h_i; V (-) K(t) Omega
shrinks each input row j by the support of K(t) Omega in that row: rho ||K_j||_2 (ball) or
sum_i |K_ji| h_i (box).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import FieldError

ZERO = 1e-9  # |z_i| below this counts as 0 (rounding in the integration)
W_FLOOR = 1e-4  # smallest per-axis bound 'auto' gives, m/s or rad/s: no zero-width tube axes


@dataclass(frozen=True)
class TubeDesign:
    """A sized tube. Units follow e: [m, m, rad]; w bounds in [m/s, m/s, rad/s]."""

    shape: str  # 'ball' or 'box'
    w_axes: np.ndarray  # per-axis bound on w (box); for a ball the norm bound on each axis
    w_norm: float  # norm bound on w (ball); for a box ||w_axes||
    halfwidth: np.ndarray  # extent of Omega along each axis
    initial_box: np.ndarray  # half-widths of the polytope used for e - e_bar_0 in the QP
    source: str  # 'given' or 'auto'

    @property
    def radius(self) -> float:
        return float(self.halfwidth[0]) if self.shape == "ball" else float(np.linalg.norm(self.halfwidth))

    def ratio(self, z: np.ndarray) -> np.ndarray:
        """Where z (..., 3) lies relative to Omega: <= 1 inside, > 1 outside.

        On an axis of zero width (a zero-radius ball, or a box axis with no disturbance) z = 0
        is only reachable up to rounding: |z| <= ZERO counts as on the centre (0), anything
        larger as outside (inf). Every other axis gives the plain ratio, however small z is.
        """
        z = np.asarray(z, float)
        if self.shape == "ball":
            n, rho = np.linalg.norm(z, axis=-1), float(self.halfwidth[0])
            return np.asarray(n / rho, float) if rho > 0 else np.where(n <= ZERO, 0.0, np.inf)
        h = self.halfwidth
        safe = np.where(h > 0, h, 1.0)
        r = np.where(h > 0, np.abs(z) / safe, np.where(np.abs(z) <= ZERO, 0.0, np.inf))
        return r.max(axis=-1)

    def support_K(self, K) -> np.ndarray:
        """Support of K Omega in each input row, numpy K (..., 3, 3) -> (..., 3)."""
        if self.shape == "ball":
            return self.halfwidth[0] * np.linalg.norm(K, axis=-1)
        return np.abs(K) @ self.halfwidth


def support_sym(shape: str, halfwidth, K):
    """TubeDesign.support_K for a CasADi 3x3 K: the support of K Omega in each input row, a 3x1
    expression; the half-widths numbers or symbols (3)."""
    if shape == "ball":
        return halfwidth[0] * ca.sqrt(ca.sum2(K * K))
    return ca.fabs(K) @ halfwidth


def design(shape: str, Lambda, w_axes, w_norm: float, epsilon: float | None = None, source: str = "given") -> TubeDesign:
    """Size Omega for the given bound on w."""
    lam = np.abs(np.asarray(Lambda, float))
    if shape == "ball":
        lmin = lam.min()
        eps = lmin if epsilon is None else epsilon
        if not 0 < eps < 2 * lmin:
            raise FieldError("tube.epsilon", f"epsilon must satisfy 0 < epsilon < 2 lambda = {2 * lmin:g}")
        rho = w_norm / np.sqrt(eps * (2 * lmin - eps))
        h = np.full(3, rho)
        return TubeDesign("ball", np.full(3, w_norm), float(w_norm), h, h / np.sqrt(3), source)
    w_axes = np.asarray(w_axes, float)
    h = w_axes / lam
    return TubeDesign("box", w_axes, float(np.linalg.norm(w_axes)), h, h.copy(), source)


def given_bounds(shape: str, w_max) -> tuple[np.ndarray, float]:
    """Per-axis and norm bounds from the scenario's w_max (number or 3-list)."""
    if isinstance(w_max, list):
        w = np.abs(np.asarray(w_max, float))
        return w, float(np.linalg.norm(w))
    w = float(w_max)
    return np.full(3, w), (w if shape == "ball" else float(np.sqrt(3) * w))


def linearization_error_bound(eps_psi: float, speed: float, lam_xy: float, e_xy: float, extra_xy: float = 0.0) -> float:
    """Bound on ||(w_x, w_y)|| of the linearization remainder of eq. 1.

    w_lin = [R(psi_bar + e_psi) - R(psi_bar) - R'(psi_bar) e_psi] nu_bar + [R(psi_bar + e_psi) - R(psi_bar)] omega,
    with ||second-order remainder|| <= e_psi^2 / 2, ||R(a) - R(b)|| <= |a - b| and
    ||omega_uv|| <= lam_xy e_xy + speed |e_psi| (omega = K e along the nominal plus the tube):
    => ||w_lin|| <= 1.5 speed eps^2 + lam_xy e_xy eps. The psi channel is linear: no remainder.
    extra_xy bounds any further planar term of omega (the offset-free compensation R^T d_hat): + extra_xy eps.
    """
    bound = 1.5 * speed * eps_psi**2 + lam_xy * e_xy * eps_psi
    return bound + extra_xy * eps_psi if extra_xy else bound


def auto(shape: str, Lambda, disturbance_bound: tuple, speed: float, e0, error_max, margin: float = 1.1,
         epsilon: float | None = None, extra_xy: float = 0.0) -> TubeDesign:
    """Size the tube for w = disturbance + linearization error, by fixed-point iteration.

    Assumes |e_bar| stays within |e(0)| (the nominal error starts at the initial error and
    is driven to 0); every run checks the bound a posteriori against the w it saw.
    disturbance_bound: (per-axis sup |d_i|, sup ||d||) of the part of w that is not the linearization
    error (the disturbance, or for the offset-free law the estimation error); speed:
    sup ||(u_bar, v_bar)|| along the reference (m/s); e0: initial error e(0); extra_xy: see
    linearization_error_bound.
    """
    d_axes, d_norm = disturbance_bound
    lam = np.abs(np.asarray(Lambda, float))
    e0 = np.abs(np.asarray(e0, float))
    e0_xy = float(np.linalg.norm(e0[:2]))
    d_axes = np.maximum(d_axes, W_FLOOR)
    d_norm = max(d_norm, float(np.linalg.norm(d_axes)))
    w_axes, w_norm = margin * d_axes, margin * d_norm
    for _ in range(500):
        tube = design(shape, Lambda, w_axes, w_norm, epsilon, source="auto")
        h = tube.halfwidth
        if np.any(h >= np.asarray(error_max, float)):
            break
        lin = linearization_error_bound(e0[2] + h[2], speed, lam[:2].max(), e0_xy + float(np.linalg.norm(h[:2])), extra_xy)
        new_axes = margin * (d_axes + np.array([lin, lin, 0.0]))
        new_norm = margin * (d_norm + lin)
        if np.allclose(new_axes, w_axes, rtol=1e-10, atol=1e-12) and abs(new_norm - w_norm) <= 1e-12 + 1e-10 * w_norm:
            return design(shape, Lambda, new_axes, new_norm, epsilon, source="auto")
        w_axes, w_norm = new_axes, new_norm
    raise FieldError(
        "tube.w_max",
        f"'auto' found no tube inside constraints.error_max: the bound on the linearization error grows "
        f"faster than the tube (reference speed up to {speed:.3g} m/s). Give w_max as a number, "
        f"use shape: box, or make Lambda faster.",
    )
