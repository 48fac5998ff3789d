"""Tests for usvx.plant.builtin.interval_function and usvx.model.integrate.rk4_step (docs/method.md
sections 1, 3, 5.3 and 6.1).

The closed loop of one sampling interval is written here independently,

    eta_dot   = R(psi) nu + d(t),    nu = nu_bar + omega_bar + ancillary * K(t) (e - e_bar)
    e_bar_dot = A(t) e_bar + B(t) omega_bar,   e = eta - eta_bar,   K = R(psi_bar)^T (Lambda - A),

with an analytic, kinematically consistent reference (nu_bar = R(psi_bar)^T eta_bar_dot) and an
analytic disturbance d, and integrated with scipy's DOP853 at tight tolerances. The CasADi interval
function (RK4 on a half-substep node grid) must agree with it to what RK4 at 10 substeps achieves
(about 1e-11), its error must fall like h^4 (16x per halving of the substep) against that solution,
and so must rk4_step's on an ODE with a closed-form solution; the error must decay like
exp(Lambda t) to first order when nothing else acts, and the reported w must equal
e_dot - A e - B omega from finite differences of the independent solution.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from usvx.model.integrate import rk4_step
from usvx.plant.builtin import interval_function

DT, S = 0.1, 10
LAMBDA = np.array([-0.5, -0.8, -1.2])


# ------------------------------------------------------------------ independent model


def R(psi):
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def A_of(psi, u, v):
    A = np.zeros((3, 3))
    A[0, 2] = -u * np.sin(psi) - v * np.cos(psi)
    A[1, 2] = u * np.cos(psi) - v * np.sin(psi)
    return A


def eta_bar(t):
    return np.array([2 * np.sin(0.5 * t) + 0.3 * t, 1.5 * (1 - np.cos(0.4 * t)) + 0.2 * t,
                     0.5 * np.sin(0.3 * t) + 0.2 * t])


def eta_bar_dot(t):
    return np.array([np.cos(0.5 * t) + 0.3, 0.6 * np.sin(0.4 * t) + 0.2, 0.15 * np.cos(0.3 * t) + 0.2])


def nu_bar(t):
    return R(eta_bar(t)[2]).T @ eta_bar_dot(t)


def disturbance(t):
    return np.array([0.1 * np.sin(0.7 * t), 0.05 * np.cos(0.3 * t), 0.02 * np.sin(t)])


NO_DISTURBANCE = lambda t: np.zeros(3)  # noqa: E731


def control(t, eta, e_bar, omega_bar, anc):
    """omega, nu, and the reference matrices at time t."""
    pb, nb = eta_bar(t), nu_bar(t)
    A, B = A_of(pb[2], nb[0], nb[1]), R(pb[2])
    K = B.T @ (np.diag(LAMBDA) - A)
    omega = omega_bar + anc * K @ ((eta - pb) - e_bar)
    return omega, nb + omega, A, B


def closed_loop(omega_bar, anc, d):
    def rhs(t, x):
        eta, e_bar = x[:3], x[3:]
        _, nu, A, B = control(t, eta, e_bar, omega_bar, anc)
        return np.concatenate([R(eta[2]) @ nu + d(t), A @ e_bar + B @ omega_bar])

    return rhs


def nodes(t0, d, substeps=S):
    """9 x (2S+1): eta_bar, nu_bar, d at every half substep of [t0, t0 + DT]."""
    ts = t0 + np.arange(2 * substeps + 1) * DT / (2 * substeps)
    return np.array([np.concatenate([eta_bar(t), nu_bar(t), d(t)]) for t in ts]).T


@pytest.fixture(scope="module")
def interval():
    return interval_function(LAMBDA, DT, S)


def run_usvx(f, t0, eta0, e_bar0, omega_bars, anc, d):
    """Chain the interval function over len(omega_bars) intervals; outputs stacked (n, 3)."""
    out = {k: [] for k in ("eta", "e_bar", "nu", "omega", "w")}
    eta, e_bar = np.array(eta0, float), np.array(e_bar0, float)
    for k, wb in enumerate(omega_bars):
        res = f(eta, e_bar, wb, anc, nodes(t0 + k * DT, d))
        res = [np.array(r) for r in res]
        for r in res:
            assert r.shape == (3, S + 1)
        for key, r in zip(out, res):
            out[key].append(r[:, :-1].T if k < len(omega_bars) - 1 else r.T)
        eta, e_bar = res[0][:, -1], res[1][:, -1]
    times = t0 + np.concatenate([k * DT + np.arange(S + (k == len(omega_bars) - 1)) * DT / S
                                 for k in range(len(omega_bars))])
    return times, {k: np.vstack(v) for k, v in out.items()}


def run_scipy(t0, eta0, e_bar0, omega_bars, anc, d, rtol=1e-12):
    """Independent solution, restarted at every interval (omega_bar jumps there).

    Returns the dense solution of each interval (callable t -> [eta, e_bar])."""
    x = np.concatenate([eta0, e_bar0])
    pieces = []
    for k, wb in enumerate(omega_bars):
        a = t0 + k * DT
        sol = solve_ivp(closed_loop(np.asarray(wb, float), anc, d), (a, a + DT), x, method="DOP853",
                        rtol=rtol, atol=1e-13, dense_output=True)
        assert sol.success
        pieces.append(sol.sol)
        x = sol.y[:, -1]
    return pieces


OMEGA_BARS = [np.array(w) for w in ([0.2, -0.1, 0.05], [0.1, 0.0, -0.1], [-0.15, 0.2, 0.0],
                                    [0.0, 0.05, 0.1], [0.3, -0.2, -0.05])]


# ------------------------------------------------------------------ tests


@pytest.mark.parametrize("anc", [1.0, 0.0])
@pytest.mark.parametrize("t0", [0.0, 3.7])
def test_interval_function_matches_solve_ivp(interval, anc, t0):
    eta0 = eta_bar(t0) + np.array([0.3, -0.2, 0.15])
    e_bar0 = np.array([0.1, 0.05, -0.05])
    times, out = run_usvx(interval, t0, eta0, e_bar0, OMEGA_BARS, anc, disturbance)
    pieces = run_scipy(t0, eta0, e_bar0, OMEGA_BARS, anc, disturbance, rtol=1e-12)
    np.testing.assert_allclose(out["eta"][0], eta0, atol=1e-15)
    np.testing.assert_allclose(out["e_bar"][0], e_bar0, atol=1e-15)
    worst = 0.0
    for i, t in enumerate(times):
        k = min(i // S, len(OMEGA_BARS) - 1)  # row i belongs to interval k (its omega_bar acts)
        x = pieces[k](t)
        omega, nu, _, _ = control(t, x[:3], x[3:], OMEGA_BARS[k], anc)
        for key, ref in (("eta", x[:3]), ("e_bar", x[3:]), ("omega", omega), ("nu", nu)):
            worst = max(worst, np.abs(out[key][i] - ref).max())
    # RK4 at h = 0.01 s gives 1.6e-11 (closed loop) and 1.1e-13 (open loop) here; DOP853 at rtol
    # 1e-12 is two orders more accurate. A third-order step would give ~1e-8 (see the order tests).
    assert worst < {1.0: 5e-11, 0.0: 5e-13}[anc], worst
    if anc == 0.0:  # open loop: omega is exactly the held omega_bar
        held = np.vstack([np.tile(w, (S, 1)) for w in OMEGA_BARS] + [OMEGA_BARS[-1]])
        np.testing.assert_allclose(out["omega"], held, atol=1e-15)


def test_error_decays_like_exp_Lambda_t(interval):
    """omega_bar = 0, e_bar = 0, d = 0, consistent reference: z = e obeys z_dot = Lambda z + O(|e|^2)."""
    t0, n = 0.4, 40  # 4 s
    direction = np.array([0.6, -0.5, 0.62])
    errs = []
    for scale in (2e-2, 1e-2, 5e-3):
        e0 = scale * direction
        times, out = run_usvx(interval, t0, eta_bar(t0) + e0, np.zeros(3), [np.zeros(3)] * n, 1.0, NO_DISTURBANCE)
        e = out["eta"] - np.array([eta_bar(t) for t in times])
        linear = np.array([expm(np.diag(LAMBDA) * (t - t0)) @ e0 for t in times])
        np.testing.assert_allclose(out["e_bar"], 0.0, atol=1e-15)
        err = np.abs(e - linear).max()
        assert err < 0.05 * scale  # first order: relative error O(|e0|)
        errs.append(err)
        # the deviation really shrinks: ||e(4 s)|| ~ exp(-0.5 * 4) ||e0||
        assert np.linalg.norm(e[-1]) < 1.05 * np.exp(LAMBDA.max() * 4) * np.linalg.norm(e0)
    for a, b in zip(errs[:-1], errs[1:]):
        assert 3.0 < a / b < 5.0, errs  # the remainder is quadratic in e0


def derivative(f, t, h, a, b):
    """4th-order finite difference of f at t using only points in [a, b]."""
    if t - a >= 2 * h and b - t >= 2 * h:
        return (-f(t + 2 * h) + 8 * f(t + h) - 8 * f(t - h) + f(t - 2 * h)) / (12 * h)
    sgn = 1.0 if t - a < 2 * h else -1.0  # one-sided, into the interval
    g = [f(t + sgn * k * h) for k in range(5)]
    return sgn * (-25 * g[0] + 48 * g[1] - 36 * g[2] + 16 * g[3] - 3 * g[4]) / (12 * h)


def test_reported_w_is_the_lumped_disturbance(interval):
    """w = e_dot - A e - B omega, with e_dot by finite differences of the independent solution."""
    t0 = 1.3
    eta0 = eta_bar(t0) + np.array([0.4, -0.3, 0.25])
    e_bar0 = np.array([0.2, -0.1, 0.1])
    times, out = run_usvx(interval, t0, eta0, e_bar0, OMEGA_BARS, 1.0, disturbance)
    pieces = run_scipy(t0, eta0, e_bar0, OMEGA_BARS, 1.0, disturbance)
    h = 1e-3
    worst = 0.0
    for i, t in enumerate(times):
        k = min(i // S, len(OMEGA_BARS) - 1)  # the interval whose omega_bar acts at row i
        a, b = t0 + k * DT, t0 + (k + 1) * DT
        sol, wb = pieces[k], OMEGA_BARS[k]
        e_of = lambda s: sol(s)[:3] - eta_bar(s)  # noqa: E731
        e_dot = derivative(e_of, t, h, a, b)
        xt = sol(t)
        omega, _, A, B = control(t, xt[:3], xt[3:], wb, 1.0)
        w_fd = e_dot - A @ e_of(t) - B @ omega
        worst = max(worst, np.abs(out["w"][i] - w_fd).max())
    assert worst < 1e-5
    # w is not trivially small here: the disturbance and the nonlinearity both contribute
    assert np.abs(out["w"]).max() > 1e-2


def test_w_is_the_disturbance_on_the_reference(interval):
    """Started on the reference with e_bar = 0 and omega_bar = 0, e stays 0 except for d; w(t0) = d(t0)."""
    t0 = 2.0
    _, out = run_usvx(interval, t0, eta_bar(t0), np.zeros(3), [np.zeros(3)], 1.0, disturbance)
    np.testing.assert_allclose(out["w"][0], disturbance(t0), atol=1e-14)
    np.testing.assert_allclose(out["nu"][0], nu_bar(t0), atol=1e-14)
    _, out0 = run_usvx(interval, t0, eta_bar(t0), np.zeros(3), [np.zeros(3)], 1.0, NO_DISTURBANCE)
    # no disturbance, consistent reference: the vessel tracks it up to RK4's error (e ~ 1e-13 after
    # one interval, so nu - nu_bar = K e ~ 6e-13) and w, quadratic in e, is rounding
    np.testing.assert_allclose(out0["w"], 0.0, atol=1e-14)
    np.testing.assert_allclose(out0["nu"][-1], nu_bar(t0 + DT), atol=5e-12)


# ------------------------------------------------------------------ order of the integration


def _ode(t, x):
    """x0' = cos(t) x0, x1' = -x1 + sin(3 t): time-dependent, with the closed form below."""
    return np.array([np.cos(t) * x[0], -x[1] + np.sin(3 * t)])


def _ode_solution(t, t0, x0):
    particular = lambda s: (np.sin(3 * s) - 3 * np.cos(3 * s)) / 10  # noqa: E731
    return np.array([x0[0] * np.exp(np.sin(t) - np.sin(t0)),
                     (x0[1] - particular(t0)) * np.exp(-(t - t0)) + particular(t)])


def test_rk4_step_is_fourth_order():
    """Global error at t1 falls 16x when h is halved (a 3rd-order step: 8x, a 2nd-order one: 4x)."""
    t0, t1, x0 = 0.3, 2.3, np.array([1.5, -0.7])
    errors = []
    for n in (10, 20, 40, 80):
        h, x = (t1 - t0) / n, x0.copy()
        for i in range(n):
            x = rk4_step(_ode, t0 + i * h, x, h)
        errors.append(np.abs(x - _ode_solution(t1, t0, x0)).max())
    ratios = [a / b for a, b in zip(errors[:-1], errors[1:])]
    assert all(12 < r < 20 for r in ratios), (errors, ratios)
    assert errors[-1] < 1e-7  # and small in absolute terms (C h^4 with h = 0.025)


def test_rk4_step_of_a_scalar_linear_ode_is_the_taylor_polynomial():
    """For x' = lam x one step is exactly x (1 + z + z^2/2 + z^3/6 + z^4/24), z = lam h."""
    for lam, h in ((-0.7, 0.3), (2.0, 0.05), (-5.0, 0.4)):
        z = lam * h
        got = rk4_step(lambda t, x: lam * x, 1.0, 2.0, h)
        assert got == pytest.approx(2.0 * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rel=1e-14)


def _end_state(f, substeps, t0, eta0, e_bar0, anc):
    eta, e_bar = np.array(eta0, float), np.array(e_bar0, float)
    for k, wb in enumerate(OMEGA_BARS):
        res = f(eta, e_bar, wb, anc, nodes(t0 + k * DT, disturbance, substeps))
        eta, e_bar = np.array(res[0])[:, -1], np.array(res[1])[:, -1]
    return np.concatenate([eta, e_bar])


@pytest.mark.parametrize("anc", [1.0, 0.0])
def test_interval_function_is_fourth_order_in_the_substep(anc):
    """The closed loop over 5 intervals at S = 1, 2, 4 substeps against DOP853 (rtol 1e-12): the error
    at the end falls about 16x per doubling of S (measured 16.0-16.9; at S = 4 it is still 1e-12
    (open loop) and 4e-10 (closed loop), well above the reference's own error)."""
    t0 = 0.7
    eta0 = eta_bar(t0) + np.array([0.3, -0.2, 0.15])
    e_bar0 = np.array([0.1, 0.05, -0.05])
    pieces = run_scipy(t0, eta0, e_bar0, OMEGA_BARS, anc, disturbance, rtol=1e-12)
    exact = pieces[-1](t0 + len(OMEGA_BARS) * DT)
    errors = [np.abs(_end_state(interval_function(LAMBDA, DT, n), n, t0, eta0, e_bar0, anc) - exact).max()
              for n in (1, 2, 4)]
    ratios = [a / b for a, b in zip(errors[:-1], errors[1:])]
    assert all(12 < r < 20 for r in ratios), (errors, ratios)
