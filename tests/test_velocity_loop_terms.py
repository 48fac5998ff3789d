"""Two terms of the velocity loop (docs/method.md section 6.4) that tests/test_velocity_loop.py leaves open,
each against an independent reference on the linear plant M nu_dot + D nu = tau_body:

- the derivative term Kd e_dot: with exact M, D and a constant command (e_dot = -nu_dot),
  tau = D nu_c + Kp e + Kd e_dot gives M nu_dot = (D + Kp) e + Kd e_dot, i.e. (M + Kd) e_dot = -(D + Kp) e: e(t) =
  expm(-(M + Kd)^-1 (D + Kp) t) e(0): the derivative slows the response by the factor (M + Kd) / M (a
  flipped sign would speed it up, by M / (M - Kd));
- the anti-windup of the earth force frame: at psi = +-pi/2 or pi, R(psi) maps the earth box
  |tau_i| <= F_i onto a body box (X and Y limits swapped at +-pi/2, the same at pi), so the loop
  saturating in the earth frame must behave exactly as the body-frame loop with that body box: the same
  force (rotated), the same integrator (frozen on the same body axes, at the same steps).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from test_velocity_loop import D_DIAG, D_FULL, M_DIAG, M_FULL, _zoh  # the plant data and its exact one-step map
from usvx.control.velocity_loop import VelocityLoop, VelocityLoopDesign



def _rotation(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("M, D", [(np.diag(M_DIAG), np.diag(D_DIAG)), (M_FULL, D_FULL)], ids=["diagonal", "full"])
def test_the_derivative_term_slows_the_error_response_by_M_plus_Kd(M, D):
    wb, Td, h, T = 0.5, 1.0, 1e-3, 8.0  # Kd = Kp Td = M_ii wb Td = M_ii / 2
    nu_c = np.array([0.3, -0.1, 0.05])
    design = VelocityLoopDesign.from_bandwidth(M, D, wb, None, Td, [1e6] * 3)
    assert np.allclose(design.kd, 0.5 * np.diag(M))
    Phi, Gamma = _zoh(M, D, h)
    loop, nu = VelocityLoop(design), np.zeros(3)
    errors = [nu_c - nu]
    for _ in range(int(round(T / h))):
        nu = Phi @ nu + Gamma @ loop.force(nu_c, np.zeros(3), nu, 0.0, h)
        errors.append(nu_c - nu)
    errors = np.array(errors)
    rate = -np.linalg.solve(M + np.diag(design.kd), D + np.diag(design.kp))  # the continuous PD response
    without_d = -np.linalg.solve(M, D + np.diag(design.kp))
    scale = np.abs(nu_c).max()
    for t in (1.0, 2.0, 4.0, 8.0):
        i = int(round(t / h))
        expected = expm(rate * t) @ nu_c
        np.testing.assert_allclose(errors[i], expected, atol=2e-3 * scale)
        # and the derivative's effect is far larger than that tolerance (it is what is being checked)
        assert np.abs(expm(without_d * t) @ nu_c - expected).max() > 10 * 2e-3 * scale


def _run_on_body_plant(loop: VelocityLoop, nu_c, psi: float, earth: bool, T: float = 60.0, h: float = 0.02):
    """The loop on M nu_dot + D nu = tau_body (diagonal M, D), its force rotated to the body frame when earth."""
    Phi, Gamma = _zoh(np.diag(M_DIAG), np.diag(D_DIAG), h)
    R = _rotation(psi)
    nu, forces, integrals = np.zeros(3), [], []
    for _ in range(int(round(T / h))):
        f = loop.force(nu_c, np.zeros(3), nu, psi, h)
        nu = Phi @ nu + Gamma @ (R.T @ f if earth else f)
        forces.append(R.T @ f if earth else f)
        integrals.append(loop.integral.copy())
    return np.array(forces), np.array(integrals)


@pytest.mark.parametrize("psi, body_of_earth", [(np.pi / 2, [1, 0, 2]), (-np.pi / 2, [1, 0, 2]), (np.pi, [0, 1, 2])],
                         ids=["pi/2", "-pi/2", "pi"])
@pytest.mark.parametrize("nu_c", [[1.0, 0.0, 0.2], [0.0, 0.6, 0.2]], ids=["surge", "sway"])
def test_earth_frame_saturation_at_right_angles_is_the_body_loop_with_the_rotated_box(psi, body_of_earth, nu_c):
    """The earth box F = (3, 1, 0.5) seen from a body at psi: body axis i is limited by earth axis
    body_of_earth[i]. Each commanded speed is reachable (D nu_c within the box) but the step saturates."""
    F_earth = np.array([3.0, 1.0, 0.5])
    F_body = F_earth[body_of_earth]
    kw = dict(M=np.diag(M_DIAG), D=np.diag(D_DIAG), bandwidth=2.0, integral_time=1.0, derivative_time=0.0)
    earth = VelocityLoop(VelocityLoopDesign.from_bandwidth(**kw, force_max=F_earth, force_frame="earth"))
    body = VelocityLoop(VelocityLoopDesign.from_bandwidth(**kw, force_max=F_body))
    nu_c = np.array(nu_c)
    f_e, int_e = _run_on_body_plant(earth, nu_c, psi, earth=True)
    f_b, int_b = _run_on_body_plant(body, nu_c, psi, earth=False)
    saturated = np.abs(f_b) >= F_body - 1e-12
    assert saturated[:, :2].any(axis=1).sum() > 20  # a translational axis sat in its limit for a while
    np.testing.assert_allclose(f_e, f_b, atol=1e-9)
    np.testing.assert_allclose(int_e, int_b, atol=1e-9)
