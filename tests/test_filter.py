"""Tests for usvx.control.reference.filter_command (docs/method.md section 2).

The filter is eta_bar_ddot = wn^2 (eta_com - eta_bar) - 2 zeta wn eta_bar_dot per channel,
from eta_bar(t0) = eta0, eta_bar_dot(t0) = 0. It is checked against
- a closed-form underdamped step response written here (amplitude-phase form, independent of
  the cos/sin form in `step_response`), and against `step_response` itself;
- scipy.integrate.solve_ivp of the same ODE for ramp and piecewise-linear commands (the
  implementation interpolates the command linearly, so these are solved exactly);
- the kinematics nu_bar = R(psi_bar)^T eta_bar_dot written out by hand, and eta_bar_dot being
  the time derivative of eta_bar.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from usvx.control.reference import filter_command


def step_response(t: np.ndarray, zeta: float, wn: float) -> tuple[np.ndarray, np.ndarray]:
    """Analytic unit-step response (value, rate) of the second-order filter for 0 < zeta < 1."""
    wd = wn * np.sqrt(1 - zeta**2)
    decay = np.exp(-zeta * wn * t)
    y = 1 - decay * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))
    ydot = decay * wn**2 / wd * np.sin(wd * t)
    return y, ydot

ZETA_WN = [(0.5, 4.0), (0.1, 1.0), (0.3, 2.5), (0.707, 4.0), (0.9, 10.0), (0.99, 0.7)]


def closed_form_step(t, zeta, wn):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), 0 < zeta < 1, amplitude-phase form."""
    beta = np.sqrt(1.0 - zeta**2)
    wd = wn * beta
    phi = np.arccos(zeta)
    decay = np.exp(-zeta * wn * t)
    y = 1.0 - decay / beta * np.sin(wd * t + phi)
    ydot = wn / beta * decay * np.sin(wd * t)
    return y, ydot


def filter_rhs(zeta, wn, command):
    """Right-hand side of the three decoupled filters, state [eta_bar(3), eta_bar_dot(3)]."""

    def rhs(t, x):
        eta, rate = x[:3], x[3:]
        return np.concatenate([rate, wn**2 * (command(t) - eta) - 2 * zeta * wn * rate])

    return rhs


def integrate(t, eta0, zeta, wn, command, breaks=()):
    """solve_ivp of the filter at tight tolerances, restarted at every kink of the command."""
    edges = [t[0], *[b for b in breaks if t[0] < b < t[-1]], t[-1]]
    x = np.concatenate([eta0, np.zeros(3)])
    out = np.empty((len(t), 6))
    for a, b in zip(edges[:-1], edges[1:]):
        mask = (t >= a) & (t <= b)
        sol = solve_ivp(filter_rhs(zeta, wn, command), (a, b), x, method="DOP853", rtol=1e-12, atol=1e-13,
                        t_eval=t[mask], dense_output=True)
        assert sol.success
        out[mask] = sol.y.T
        x = sol.sol(b)
    return out[:, :3], out[:, 3:]


@pytest.mark.parametrize("zeta, wn", ZETA_WN)
def test_closed_form_agrees_with_step_response(zeta, wn):
    t = np.linspace(0.0, 10.0, 2001)
    y, ydot = step_response(t, zeta, wn)
    y2, ydot2 = closed_form_step(t, zeta, wn)
    np.testing.assert_allclose(y, y2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ydot, ydot2, rtol=0, atol=1e-12)
    # sanity of the closed form itself: y(0)=0, y'(0)=0, y(inf)=1, ydot = dy/dt
    assert abs(y2[0]) < 1e-14 and abs(ydot2[0]) < 1e-14
    assert abs(closed_form_step(np.array([200.0 / (zeta * wn)]), zeta, wn)[0][0] - 1.0) < 1e-12
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(y2, t, edge_order=2), ydot2, atol=wn**3 * dt**2)


@pytest.mark.parametrize("zeta, wn", ZETA_WN)
def test_step_command_matches_analytic(zeta, wn):
    eta0 = np.array([0.3, -1.2, 0.4])
    target = np.array([2.0, 2.0, np.pi / 4])
    t = np.linspace(0.0, 8.0, 801)
    ref = filter_command(t, np.tile(target, (len(t), 1)), zeta, wn, eta0)
    for y, ydot in (step_response(t, zeta, wn), closed_form_step(t, zeta, wn)):
        expected = eta0 + (target - eta0) * y[:, None]
        expected_rate = (target - eta0) * ydot[:, None]
        assert np.max(np.abs(ref.eta_bar - expected)) < 1e-8
        assert np.max(np.abs(ref.eta_bar_dot - expected_rate)) < 1e-8
    np.testing.assert_array_equal(ref.t, t)
    np.testing.assert_array_equal(ref.eta_com, np.tile(target, (len(t), 1)))


def test_step_command_on_shifted_grid_starts_at_first_sample():
    """The initial condition holds at t[0], whatever t[0] is (time invariance).

    The pipeline itself always uses a grid from t = 0 (usvx/experiment.py), so this only bites
    direct callers of filter_command.
    """
    zeta, wn = 0.5, 4.0
    eta0 = np.array([1.0, 0.0, -0.5])
    target = np.array([-1.0, 3.0, 1.0])
    t = 5.0 + np.linspace(0.0, 4.0, 401)
    ref = filter_command(t, np.tile(target, (len(t), 1)), zeta, wn, eta0)
    y, ydot = closed_form_step(t - t[0], zeta, wn)
    assert np.max(np.abs(ref.eta_bar - (eta0 + (target - eta0) * y[:, None]))) < 1e-8
    assert np.max(np.abs(ref.eta_bar_dot - (target - eta0) * ydot[:, None])) < 1e-8


@pytest.mark.parametrize("zeta, wn", [(0.5, 4.0), (0.2, 1.5), (0.8, 6.0)])
def test_ramp_command_against_solve_ivp(zeta, wn):
    eta0 = np.array([0.5, -0.2, 0.1])
    a = np.array([1.0, -2.0, 0.3])
    b = np.array([0.4, 0.25, -0.15])
    command = lambda s: a + b * s  # noqa: E731
    t = np.linspace(0.0, 6.0, 301)
    ref = filter_command(t, command(t[:, None]), zeta, wn, eta0)
    eta, rate = integrate(t, eta0, zeta, wn, command)
    assert np.max(np.abs(ref.eta_bar - eta)) < 1e-8
    assert np.max(np.abs(ref.eta_bar_dot - rate)) < 1e-8
    # steady state of a ramp through a type-1 loop: lag 2 zeta / wn * slope
    lag = a + b * t[-1] - 2 * zeta / wn * b - ref.eta_bar[-1]
    if zeta * wn * t[-1] > 20:
        assert np.max(np.abs(lag)) < 1e-6


def test_piecewise_linear_command_with_kinks_on_grid():
    """Linear interpolation of the command is exact when the kinks are grid points."""
    zeta, wn = 0.5, 4.0
    t = np.linspace(0.0, 5.0, 251)  # step 0.02, kinks at 1.0 and 2.5 are grid points
    knots = np.array([0.0, 1.0, 2.5, 5.0])
    values = np.array([[0.0, 0.0, 0.0], [2.0, -1.0, 0.5], [2.0, 1.0, -0.5], [0.0, 3.0, 1.0]])

    def command(s):
        return np.array([np.interp(s, knots, values[:, i]) for i in range(3)])

    ref = filter_command(t, command(t).T, zeta, wn, np.zeros(3))
    eta, rate = integrate(t, np.zeros(3), zeta, wn, command, breaks=knots[1:-1])
    assert np.max(np.abs(ref.eta_bar - eta)) < 1e-8
    assert np.max(np.abs(ref.eta_bar_dot - rate)) < 1e-8


@given(
    zeta=st.floats(0.05, 0.98),
    wn=st.floats(0.3, 8.0),
    eta0=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    target=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
)
def test_step_command_property(zeta, wn, eta0, target):
    eta0, target = np.array(eta0), np.array(target)
    t = np.linspace(0.0, 5.0, 251)
    ref = filter_command(t, np.tile(target, (len(t), 1)), zeta, wn, eta0)
    y, ydot = closed_form_step(t, zeta, wn)
    assert np.max(np.abs(ref.eta_bar - (eta0 + (target - eta0) * y[:, None]))) < 1e-8
    assert np.max(np.abs(ref.eta_bar_dot - (target - eta0) * ydot[:, None])) < 1e-8


def test_nu_bar_is_body_frame_rate_and_r_is_heading_rate():
    zeta, wn = 0.5, 4.0
    t = np.linspace(0.0, 6.0, 6001)
    com = np.stack([3 * np.cos(0.5 * t), 2 * np.sin(t), 0.8 * np.sin(0.7 * t) + 0.3 * t], axis=1)
    eta0 = np.array([3.0, 0.0, 0.0])
    ref = filter_command(t, com, zeta, wn, eta0)
    psi = ref.eta_bar[:, 2]
    xd, yd, psid = ref.eta_bar_dot.T
    u = np.cos(psi) * xd + np.sin(psi) * yd
    v = -np.sin(psi) * xd + np.cos(psi) * yd
    np.testing.assert_allclose(ref.nu_bar[:, 0], u, atol=1e-12)
    np.testing.assert_allclose(ref.nu_bar[:, 1], v, atol=1e-12)
    np.testing.assert_allclose(ref.nu_bar[:, 2], psid, atol=1e-12)
    # speed is preserved by the rotation
    np.testing.assert_allclose(np.hypot(ref.nu_bar[:, 0], ref.nu_bar[:, 1]), np.hypot(xd, yd), atol=1e-12)
    # eta_bar_dot really is the derivative of eta_bar (second-order finite differences)
    fd = np.gradient(ref.eta_bar, t, axis=0, edge_order=2)
    assert np.max(np.abs(fd - ref.eta_bar_dot)) < 1e-4
    # initial conditions
    np.testing.assert_allclose(ref.eta_bar[0], eta0, atol=1e-15)
    np.testing.assert_allclose(ref.eta_bar_dot[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(ref.nu_bar[0], 0.0, atol=1e-15)


@pytest.mark.parametrize("zeta, wn", [(0.5, 4.0), (1.0, 0.05), (2.0, 1.0)])
@pytest.mark.parametrize("points", [2, 3, 4401, 70001])
def test_the_doubling_scan_equals_scipy_lsim(zeta, wn, points):
    """The filter's recursion runs as a chunked doubling scan; scipy.signal.lsim (interp=True) runs the same
    exact discretization as a loop: they agree to 1e-12 relative, across chunk boundaries too (70001 points)."""
    from scipy import signal

    t = np.arange(points) * 0.005
    com = np.column_stack([2.0 + np.sin(t), np.cos(2 * t), np.minimum(t, 22.0)])
    eta0 = np.array([0.3, -0.5, 0.1])
    ref = filter_command(t, com, zeta, wn, eta0)
    a = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    system = signal.StateSpace(np.kron(np.eye(3), a), np.kron(np.eye(3), [[0.0], [wn**2]]), np.eye(6), np.zeros((6, 3)))
    x0 = np.zeros(6)
    x0[0::2] = eta0
    _, _, x = signal.lsim(system, com, t, X0=x0, interp=True)
    x = np.atleast_2d(x)
    scale = max(1.0, np.abs(x).max())
    assert np.abs(ref.eta_bar - x[:, 0::2]).max() <= 1e-12 * scale
    assert np.abs(ref.eta_bar_dot - x[:, 1::2]).max() <= 1e-12 * scale
