"""Tests for usvx.control.linearization (docs/method.md sections 3 and 3.1).

- A(t) + B(t) K(t) = diag(Lambda) with B = R(psi_bar), and A(t) A(s) = 0 (numpy, broadcasting);
- A is the Jacobian of eta_dot = R(psi) nu with respect to eta and B the one with respect to nu
  (central finite differences, and CasADi's automatic differentiation);
- discretize_sym 'exact' against solve_ivp of the LTV transition/input matrices over one interval
  of a smooth reference, its local error order (dt^5), and 'euler' being markedly worse.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from usvx.model.vessel import kinematics_sym, rotation
from usvx.control.linearization import A_matrix, K_matrix, discretize_sym

finite = dict(allow_nan=False, allow_infinity=False)
angle = st.floats(-4 * np.pi, 4 * np.pi, **finite)
speed = st.floats(-5.0, 5.0, **finite)
lam = st.floats(-5.0, -0.01, **finite)


def plant(eta, nu):
    """eta_dot = R(psi) nu written out by hand."""
    c, s = np.cos(eta[2]), np.sin(eta[2])
    return np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]])


def my_A(psi, u, v):
    A = np.zeros((3, 3))
    A[0, 2] = -u * np.sin(psi) - v * np.cos(psi)
    A[1, 2] = u * np.cos(psi) - v * np.sin(psi)
    return A


@given(psi=angle, u=speed, v=speed, Lambda=st.lists(lam, min_size=3, max_size=3))
def test_A_plus_BK_is_Lambda(psi, u, v, Lambda):
    Lambda = np.array(Lambda)
    A = A_matrix(psi, u, v)
    K = K_matrix(Lambda, psi, u, v)
    B = rotation(psi)
    assert A.shape == K.shape == (3, 3)
    np.testing.assert_allclose(A + B @ K, np.diag(Lambda), rtol=0, atol=1e-10)
    np.testing.assert_allclose(A, my_A(psi, u, v), rtol=0, atol=1e-12)


@given(
    psi=st.lists(angle, min_size=12, max_size=12),
    u=st.lists(speed, min_size=12, max_size=12),
    v=st.lists(speed, min_size=12, max_size=12),
    Lambda=st.lists(lam, min_size=3, max_size=3),
)
def test_broadcast_over_leading_axes(psi, u, v, Lambda):
    psi, u, v = (np.reshape(x, (3, 4)) for x in (psi, u, v))
    Lambda = np.array(Lambda)
    A = A_matrix(psi, u, v)
    K = K_matrix(Lambda, psi, u, v)
    B = rotation(psi)
    assert A.shape == K.shape == B.shape == (3, 4, 3, 3)
    np.testing.assert_allclose(A + B @ K, np.broadcast_to(np.diag(Lambda), A.shape), rtol=0, atol=1e-10)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(A[i, j], my_A(psi[i, j], u[i, j], v[i, j]), rtol=0, atol=1e-12)
            np.testing.assert_allclose(K[i, j], K_matrix(Lambda, psi[i, j], u[i, j], v[i, j]), rtol=0, atol=1e-12)


@given(p1=angle, u1=speed, v1=speed, p2=angle, u2=speed, v2=speed)
def test_A_products_vanish(p1, u1, v1, p2, u2, v2):
    A1, A2 = A_matrix(p1, u1, v1), A_matrix(p2, u2, v2)
    np.testing.assert_array_equal(A1 @ A2, np.zeros((3, 3)))
    np.testing.assert_array_equal(A2 @ A1, np.zeros((3, 3)))


@given(x=speed, y=speed, psi=angle, u=speed, v=speed, r=speed)
def test_linearization_is_the_jacobian(x, y, psi, u, v, r):
    eta, nu = np.array([x, y, psi]), np.array([u, v, r])
    h = 1e-6
    J_eta = np.column_stack([(plant(eta + h * d, nu) - plant(eta - h * d, nu)) / (2 * h) for d in np.eye(3)])
    J_nu = np.column_stack([(plant(eta, nu + h * d) - plant(eta, nu - h * d)) / (2 * h) for d in np.eye(3)])
    np.testing.assert_allclose(A_matrix(psi, u, v), J_eta, rtol=0, atol=1e-8)
    np.testing.assert_allclose(rotation(psi), J_nu, rtol=0, atol=1e-8)


def test_linearization_matches_casadi_jacobian():
    eta, nu = ca.SX.sym("eta", 3), ca.SX.sym("nu", 3)
    f = kinematics_sym(eta, nu, ca.DM.zeros(3))
    jac = ca.Function("kin_jacobians", [eta, nu], [ca.jacobian(f, eta), ca.jacobian(f, nu)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        e, n = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
        Je, Jn = (np.array(m) for m in jac(e, n))
        np.testing.assert_allclose(A_matrix(e[2], n[0], n[1]), Je, atol=1e-14)
        np.testing.assert_allclose(rotation(e[2]), Jn, atol=1e-14)


# ---------------------------------------------------------------- discretization


def reference(coef):
    """psi_bar, u_bar, v_bar quadratic in t: coef is (3, 3) rows [c0, c1, c2]."""
    return lambda t: np.array([c[0] + c[1] * t + c[2] * t**2 for c in coef])


def true_discretization(ref, t0, dt):
    """Phi(t1, t0) and Gamma = int Phi(t1, s) B(s) ds by solve_ivp of the matrix ODEs."""

    def rhs(t, x):
        psi, u, v = ref(t)
        A, B = my_A(psi, u, v), rotation(psi)
        Phi, Gam = x[:9].reshape(3, 3), x[9:].reshape(3, 3)
        return np.concatenate([(A @ Phi).ravel(), (A @ Gam + B).ravel()])

    x0 = np.concatenate([np.eye(3).ravel(), np.zeros(9)])
    sol = solve_ivp(rhs, (t0, t0 + dt), x0, method="DOP853", rtol=1e-13, atol=1e-14)
    assert sol.success
    return sol.y[:9, -1].reshape(3, 3), sol.y[9:, -1].reshape(3, 3)


def usvx_discretization(ref, t0, dt, method):
    nodes = [tuple(float(x) for x in ref(t0 + f * dt)) for f in (0.0, 0.5, 1.0)]
    Ad, Bd = discretize_sym(nodes, dt, method)
    return np.array(ca.DM(Ad)), np.array(ca.DM(Bd))


def error(ref, t0, dt, method):
    Phi, Gam = true_discretization(ref, t0, dt)
    Ad, Bd = usvx_discretization(ref, t0, dt, method)
    return max(np.abs(Ad - Phi).max(), np.abs(Bd - Gam).max())


# moderate rates on t0 in [0, 0.5]: |psi_dot| <= 1, |psi_ddot| <= 0.5, |u|, |v| <= 2.5. The Simpson
# error is dt^5 / 2880 * |d^4 A / dt^4|, <= 1e-7 here (faster references: see the order test; e.g.
# psi = t + t^2 / 2, v = 1 + t already gives 1.15e-7)
coef_strategy = st.tuples(
    st.tuples(st.floats(-np.pi, np.pi), st.floats(-0.5, 0.5), st.floats(-0.25, 0.25)),  # psi
    st.tuples(st.floats(0.5, 2.0), st.floats(-0.5, 0.5), st.floats(-0.25, 0.25)),  # u (a moving vessel)
    st.tuples(st.floats(-1, 1), st.floats(-0.5, 0.5), st.floats(-0.25, 0.25)),  # v
)


@given(coef=coef_strategy, t0=st.floats(0.0, 0.5))
def test_exact_discretization_against_solve_ivp(coef, t0):
    ref, dt = reference(coef), 0.1
    err_exact = error(ref, t0, dt, "exact")
    err_euler = error(ref, t0, dt, "euler")
    assert err_exact < 2e-7  # the worst corner of these ranges gives about 9e-8
    # Euler's Bd misses dt^2/2 (A0 B0 + B0'), and ||A0 B0|| = ||(u, v)|| >= 0.5 - (rates) here
    assert err_euler > 1e-3
    assert err_euler > 100 * err_exact


def test_exact_discretization_order():
    """Local error of 'exact' falls like dt^5 (Simpson), of 'euler' like dt^2."""
    ref = reference(((0.3, 2.0, -1.5), (2.0, 1.5, -2.0), (0.5, -1.0, 1.0)))
    dts = [0.4, 0.2, 0.1]
    ex = [error(ref, 0.2, dt, "exact") for dt in dts]
    eu = [error(ref, 0.2, dt, "euler") for dt in dts]
    for a, b in zip(ex[:-1], ex[1:]):
        assert 2**4 < a / b < 2**6, ex
    for a, b in zip(eu[:-1], eu[1:]):
        assert 2**1.5 < a / b < 2**2.5, eu


def test_constant_reference_is_discretized_exactly():
    """Constant psi, u, v: A is constant, nilpotent, so Ad = I + dt A and Bd = dt B + dt^2/2 A B."""
    psi, u, v, dt = 0.7, 1.3, -0.4, 0.25
    Ad, Bd = usvx_discretization(lambda t: np.array([psi, u, v]), 0.0, dt, "exact")
    A, B = my_A(psi, u, v), rotation(psi)
    np.testing.assert_allclose(Ad, np.eye(3) + dt * A, atol=1e-14)
    np.testing.assert_allclose(Bd, dt * B + dt**2 / 2 * A @ B, atol=1e-14)


def test_symbolic_nodes_give_the_same_matrices():
    """discretize_sym is meant to be built on CasADi symbols: same numbers as with constants."""
    sym = [ca.SX.sym(f"n{i}", 3) for i in range(3)]
    Ad, Bd = discretize_sym([(s[0], s[1], s[2]) for s in sym], 0.1, "exact")
    f = ca.Function("disc", sym, [Ad, Bd])
    ref = reference(((0.3, 0.8, -0.5), (2.0, 0.5, 0.3), (0.1, -0.2, 0.4)))
    vals = [ref(f_ * 0.1) for f_ in (0.0, 0.5, 1.0)]
    Ad_s, Bd_s = (np.array(m) for m in f(*vals))
    Ad_n, Bd_n = usvx_discretization(ref, 0.0, 0.1, "exact")
    np.testing.assert_allclose(Ad_s, Ad_n, atol=1e-15)
    np.testing.assert_allclose(Bd_s, Bd_n, atol=1e-15)

