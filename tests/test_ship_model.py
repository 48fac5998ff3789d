"""The ship's dynamic model, its trajectory linearization and the tube MPC on it (docs/method.md section 10),
checked against independent computations: scipy's ODE solver on the nonlinear model, finite
differences, the matrix exponential, and the closed loop on a nonlinear plant with actuator lag, rate
limit and a constant bias."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from usvx.control.reference import filter_command
from usvx.control.ship import discretize, input_matrix, jacobian_sym, jacobians, lqr_at_rest, ship_reference
from usvx.control.ship_mpc import BiasObserver, ShipController, ShipMpc, ShipMpcProblem
from usvx.model.dynamics import ModelError, ShipModel

# CyberShip II (Skjetne, Fossen and Kokotovic 2004), its linear damping; an actuator lag and limits of our choosing
M = [[25.8, 0, 0], [0, 33.8, 1.0115], [0, 1.0115, 2.76]]
D = [[0.72, 0, 0], [0, 0.8896, 7.25], [0, 0.0313, 1.9]]
MODEL = ShipModel.of(M, D, T=[0.5, 0.5, 0.5], force_max=[2.0, 1.5, 1.0], force_rate_max=[2.0, 2.0, 1.0])


def plant_rhs(model, b):
    """The nonlinear plant written from the equations (not from ShipModel.f), actuator rate clipped."""
    Mi, Dm = np.linalg.inv(np.asarray(M, float)), np.asarray(D, float)

    def rhs(_, x, tau_c):
        psi, (u, v, r), tau = x[2], x[3:6], x[6:9]
        c, s = np.cos(psi), np.sin(psi)
        a = M[1][1] * v + M[1][2] * r
        C_nu = np.array([-a * r, M[0][0] * u * r, a * u - M[0][0] * u * v])
        nu = x[3:6]
        return np.concatenate([[c * u - s * v, s * u + c * v, r], Mi @ (tau + b - C_nu - Dm @ nu),
                               np.clip((tau_c - tau) / model.T, -model.force_rate_max, model.force_rate_max)])
    return rhs


def reference(duration, dt_grid, wn=0.2):
    t = np.arange(0.0, duration + 1e-9, dt_grid)
    com = np.zeros((len(t), 3))
    com[t >= 2, 0], com[t >= 12, 1], com[t >= 20, 2] = 3.0, 2.0, 0.5
    return filter_command(t, com, 1.0, wn, np.zeros(3), order=3)


def test_inverse_dynamics_drive_the_nonlinear_model_along_the_reference():
    ref = reference(40.0, 0.01)
    sr = ship_reference(MODEL, ref)
    rhs = plant_rhs(MODEL, np.zeros(3))

    def tau_c(t):
        return np.array([np.interp(t, ref.t, sr.tau_c_bar[:, j]) for j in range(3)])

    sol = solve_ivp(lambda t, x: rhs(t, x, tau_c(t)), (0, 40.0), np.zeros(9), t_eval=ref.t[::100], rtol=1e-10,
                    atol=1e-12, max_step=0.01)
    eta = sol.y[:3].T
    assert np.max(np.abs(eta - ref.eta_bar[::100])) < 2e-4  # tau_c_bar linear between 10 ms points
    assert np.max(np.abs(sol.y[3:6].T - sr.nu_bar[::100])) < 2e-4
    assert np.max(np.abs(sol.y[6:9].T - sr.tau_bar[::100])) < 2e-3


@settings(max_examples=30, deadline=None)
@given(psi=st.floats(-3.2, 3.2), nu=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
       direction=st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12))
def test_the_jacobian_is_the_first_order_term_of_the_model(psi, nu, direction):
    d = np.asarray(direction)
    if np.linalg.norm(d) < 1e-3:
        return
    d = d / np.linalg.norm(d)
    x_bar = np.concatenate([[0.3, -0.2, psi], nu, [0.1, 0.2, -0.1]])
    u_bar = np.array([0.2, -0.1, 0.05])
    A = np.asarray(jacobian_sym(MODEL, psi, np.asarray(nu)))
    B = input_matrix(MODEL)
    rests = []
    for eps in (1e-3, 5e-4):
        dx, du = eps * d[:9], eps * d[9:]
        rests.append(np.linalg.norm(MODEL.f(x_bar + dx, u_bar + du) - MODEL.f(x_bar, u_bar) - A @ dx - B @ du))
    assert rests[1] <= rests[0] / 4 * 1.05 + 1e-13  # second order: halving eps quarters the rest


def test_one_interval_matches_the_matrix_exponential_at_constant_velocity_and_the_ode_when_turning():
    dt = 0.5
    nu = np.array([0.4, 0.1, 0.0])  # constant heading and velocity: A constant, Phi = expm
    A = np.asarray(jacobian_sym(MODEL, 0.7, nu))
    Ad, Bd = (v[0] for v in discretize(np.stack([A] * 3), input_matrix(MODEL), dt))
    E = expm(np.block([[A, input_matrix(MODEL)], [np.zeros((3, 12))]]) * dt)
    assert np.max(np.abs(Ad - E[:9, :9])) < 3e-5 and np.max(np.abs(Bd - E[:9, 9:])) < 3e-5  # RK4_STEPS: 1.4e-5
    # turning: psi_bar = 0.3 t, nu_bar = (0.4, 0, 0.3); the transition matrix by scipy's solver
    psis, nus = [0.0, 0.3 * dt / 2, 0.3 * dt], np.array([0.4, 0.0, 0.3])
    Ad, Bd = (v[0] for v in discretize(jacobians(MODEL, psis, np.tile(nus, (3, 1))), input_matrix(MODEL), dt))
    Bc = input_matrix(MODEL)

    def rhs(t, X):
        X = X.reshape(9, 12)
        return (np.asarray(jacobian_sym(MODEL, 0.3 * t, nus)) @ X + np.hstack([np.zeros((9, 9)), Bc])).ravel()

    X = solve_ivp(rhs, (0, dt), np.hstack([np.eye(9), np.zeros((9, 3))]).ravel(), rtol=1e-11, atol=1e-13).y[:, -1]
    X = X.reshape(9, 12)
    assert np.max(np.abs(Ad - X[:, :9])) < 1e-4 and np.max(np.abs(Bd - X[:, 9:])) < 1e-4


@pytest.mark.parametrize("tau0,tau_c", [([0.0, 0.0, 0.0], [1.5, -1.0, 0.2]), ([1.0, -0.5, 0.0], [1.1, -0.4, -0.9])])
def test_actuator_step_is_the_rate_limited_lag(tau0, tau_c):
    tau0, tau_c = np.asarray(tau0), np.asarray(tau_c)
    rhs = lambda t, tau: np.clip((tau_c - tau) / MODEL.T, -MODEL.force_rate_max, MODEL.force_rate_max)  # noqa: E731
    for h in (0.05, 0.4, 2.0):
        ode = solve_ivp(rhs, (0, h), tau0, rtol=1e-12, atol=1e-14, max_step=1e-3).y[:, -1]
        assert np.max(np.abs(MODEL.actuator_step(tau0, tau_c, h) - ode)) < 1e-8


def test_the_lqr_gain_at_rest_stabilizes_the_sampled_model():
    K, P = lqr_at_rest(MODEL, [1] * 6 + [0.01] * 3, [1, 1, 1], 0.5)
    A = np.asarray(jacobian_sym(MODEL, 0.0, np.zeros(3)))
    E = expm(np.block([[A, input_matrix(MODEL)], [np.zeros((3, 12))]]) * 0.5)
    closed = E[:9, :9] + E[:9, 9:] @ K
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0
    assert np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) > 0


@pytest.mark.parametrize("kw,match", [
    ({"M": [[25.8, 0, 0], [0, -33.8, 0], [0, 0, 2.76]]}, "positive definite"),
    ({"M": [[25.8, 1, 0], [1, 33.8, 0], [0, 0, 2.76]]}, "m12 = m13 = 0"),
    ({"D": [-0.72, 0.9, 1.9]}, "not stable at rest"),
    ({"T": [0.5, 0.0, 0.5]}, "T must be positive"),
    ({"force_rate_max": [1, 1, -1]}, "force_rate_max must be positive"),
])
def test_a_model_that_is_not_a_vessel_is_refused(kw, match):
    args = dict(M=M, D=D, T=0.5, force_max=1.0, force_rate_max=1.0) | kw
    with pytest.raises(ModelError, match=match):
        ShipModel.of(**args)


def closed_loop(observer: bool, duration=40.0):
    dt, S, N = 0.5, 5, 20
    h = dt / S
    n = int(round(duration / dt))
    ref = reference(duration + N * dt, h / 2)
    sr = ship_reference(MODEL, ref)
    pb = ShipMpcProblem.of(MODEL, N, dt, Q=[1] * 6 + [0.01] * 3, R=[1, 1, 1], error_max=[2, 2, 0.5],
                           velocity_min=[-1, -1, -0.5], velocity_max=[1, 1, 0.5],
                           tube=[0.05, 0.05, 0.02, 0.02, 0.02, 0.01, 0.05, 0.05, 0.02], bias_max=[0.3, 0.3, 0.1])
    ctl = ShipController(ShipMpc(pb, "daqp"), sr, S, BiasObserver(MODEL, np.full(3, 0.5)) if observer else None)
    b = np.array([0.1, -0.05, 0.01])
    rhs = plant_rhs(MODEL, b)
    x = np.zeros(9)
    out = {"status": [], "e": [], "tube": [], "tau_c": [], "rate": []}
    for k in range(n):
        dev = ctl.deviation(k, 0, x[:3], x[3:6])
        plan = ctl.decide(k, x[:3], x[3:6])
        out["status"].append(plan.status)
        if plan.status == "ok":
            out["tube"].append(np.max(np.abs(dev - plan.x[0]) / pb.tube))
        for i in range(S):
            tau_c = ctl.command(k, i, x[:3], x[3:6], h)
            sol = solve_ivp(rhs, (0, h), x, args=(tau_c,), rtol=1e-10, atol=1e-12, dense_output=True)
            out["rate"].append(np.max(np.abs(rhs(0, x, tau_c)[6:9]) / MODEL.force_rate_max))
            x = sol.y[:, -1]
            out["tau_c"].append(tau_c)
        out["e"].append(x[:3] - sr.eta_bar[(k + 1) * 2 * S])
    out["b_hat"] = None if ctl.observer is None else ctl.observer.b_hat
    return {k: np.asarray(v) if k != "status" else v for k, v in out.items()}


@pytest.fixture(scope="module")
def with_observer():
    return closed_loop(True)


def test_the_ship_mpc_stays_feasible_and_within_its_limits_on_the_nonlinear_plant(with_observer):
    r = with_observer
    assert r["status"] == ["ok"] * len(r["status"])  # recursive feasibility, seen on this run
    assert np.all(np.abs(r["tau_c"]) <= MODEL.force_max + 1e-12)
    assert np.all(np.abs(r["e"]) <= [2, 2, 0.5])
    assert np.max(r["tube"]) <= 1 + 1e-9  # the QP keeps the measured deviation in the tube around x~_0


def test_the_bias_observer_finds_the_bias_and_removes_the_offset(with_observer):
    without = closed_loop(False, duration=20.0)
    b = np.array([0.1, -0.05, 0.01])
    assert np.max(np.abs(with_observer["b_hat"] - b)) < 1e-3
    # the hold before the yaw step (t in [16, 20] s: the surge move is over): the bias's offset is removed
    window = slice(32, 40)
    assert np.max(np.abs(with_observer["e"][window, 0])) < 0.3 * np.max(np.abs(without["e"][window, 0]))


@pytest.mark.parametrize("order", [3, 4])
def test_the_higher_order_filters_are_their_transfer_functions(order):
    """eta_bar and its derivatives against scipy's step response of wn^n / ((s^2 + 2 zeta wn s + wn^2)(s + wn)^(n-2))."""
    from scipy import signal

    zeta, wn, amp = 0.8, 0.5, 2.0
    t = np.arange(0.0, 30.0, 0.01)
    ref = filter_command(t, np.tile([amp, 0.0, 0.0], (len(t), 1)), zeta, wn, np.zeros(3), order=order)
    den = np.array([1.0, 2 * zeta * wn, wn**2])
    for _ in range(order - 2):
        den = np.convolve(den, [1.0, wn])
    for j, got in enumerate([ref.eta_bar, ref.eta_bar_dot, ref.eta_bar_ddot, ref.eta_bar_dddot]):
        num = np.zeros(j + 1)
        num[0] = amp * wn**order  # s^j times the filter: the j-th derivative
        _, y = signal.step(signal.lti(num, den), T=t)
        assert np.max(np.abs(got[:, 0] - y)) < 1e-9 * max(1.0, np.max(np.abs(y))), j


def test_the_condensed_qp_is_the_sparse_qp_solved_by_another_solver():
    """The condensed, scaled QP (ShipMpc.solve, DAQP) against the same problem written with every state as a
    variable and the dynamics as equality rows, solved by OSQP: the same plan."""
    import casadi as ca

    dt, S, N = 0.5, 5, 10
    ref = reference(30.0, dt / S / 2)
    sr = ship_reference(MODEL, ref)
    pb = ShipMpcProblem.of(MODEL, N, dt, Q=[1] * 6 + [0.01] * 3, R=[1, 1, 1], error_max=[2, 2, 0.5],
                           velocity_min=[-1, -1, -0.5], velocity_max=[1, 1, 0.5], tube=[0.01] * 9)
    mpc = ShipMpc(pb, "daqp")
    g = 2 * S * 10  # t = 5 s: the surge move under way
    window = sr.window(g, 2 * N + 1, S)
    x = np.array([0.3, -0.2, 0.05, 0.1, 0.0, 0.02, 0.2, -0.1, 0.0])
    plan = mpc.solve(x, window)
    assert plan.status == "ok" and plan.solver_called
    Ad, Bd, _ = mpc.prediction(window)
    lo_x, hi_x, lo_u, hi_u, lo_g, hi_g = mpc.bounds(x, window)
    nx, nu = 9, 3
    nv = nx * (N + 1) + nu * N
    ix = [k * (nx + nu) for k in range(N + 1)]
    H = np.zeros((nv, nv))
    A = np.zeros((nx * N + nu * N, nv))
    lbx, ubx = np.zeros(nv), np.zeros(nv)
    F = np.eye(nx)
    F[0:2, 0:2] = [[np.cos(window[0, -1]), np.sin(window[0, -1])], [-np.sin(window[0, -1]), np.cos(window[0, -1])]]
    for k in range(N + 1):
        sx = slice(ix[k], ix[k] + nx)
        H[sx, sx] = 2 * dt * np.diag(pb.Q) if k < N else 2 * F.T @ mpc.P0 @ F
        lbx[sx], ubx[sx] = lo_x[k], hi_x[k]
        if k < N:
            su = slice(ix[k] + nx, ix[k] + nx + nu)
            H[su, su] = 2 * dt * np.diag(pb.R)
            lbx[su], ubx[su] = lo_u[k], hi_u[k]
            A[k * nx:(k + 1) * nx, sx], A[k * nx:(k + 1) * nx, su] = Ad[k], Bd[k]
            A[k * nx:(k + 1) * nx, ix[k + 1]:ix[k + 1] + nx] = -np.eye(nx)
            r = nx * N + k * nu
            A[r:r + nu, su], A[r:r + nu, ix[k] + 6:ix[k] + 9] = np.eye(nu), -np.eye(nu)
    lba = np.concatenate([np.zeros(nx * N), lo_g.ravel()])
    uba = np.concatenate([np.zeros(nx * N), hi_g.ravel()])
    qp = ca.conic("sparse", "osqp", {"h": ca.DM(H).sparsity(), "a": ca.DM(A).sparsity()},
                  {"osqp": {"verbose": False, "eps_abs": 1e-12, "eps_rel": 1e-12, "polish": True, "max_iter": 200000}})
    z = np.asarray(qp(h=H, a=A, lbx=lbx, ubx=ubx, lba=lba, uba=uba)["x"]).ravel()
    xs = np.array([z[i:i + nx] for i in ix])
    us = np.array([z[i + nx:i + nx + nu] for i in ix[:-1]])
    assert np.max(np.abs(xs - plan.x) / np.maximum(1.0, np.abs(xs))) < 1e-4
    assert np.max(np.abs(us - plan.u)) < 1e-4 * np.max(MODEL.force_max)


@pytest.mark.parametrize("T,rate,amp", [(1.0, 4000.0, 2.0e5), (0.5, 2.0, 1.5), (3.0, 1.0e3, 500.0)])
def test_the_actuator_fit_recovers_a_rate_limited_lag(T, rate, amp):
    """usvx identify's actuator fit against scipy's solution of T tau_dot = tau_c - tau, |tau_dot| <= rate,
    sampled every 0.2 s after a step of the demand."""
    from usvx.control.identify import fit_actuator, rate_reached

    t = np.arange(0.0, 20 * T + amp / rate, 0.2)
    rhs = lambda _, x: np.clip((amp - x) / T, -rate, rate)  # noqa: E731
    realised = solve_ivp(rhs, (0, t[-1]), [0.0], t_eval=t, rtol=1e-11, atol=1e-9 * amp, max_step=0.01).y[0]
    T_fit, rate_fit, err = fit_actuator(t, np.full(len(t) - 1, amp), realised)
    assert abs(T_fit - T) < 0.02 * T and err < 1e-3
    if amp > T * rate:  # the step ramps at the limit: the limit is measured
        assert rate_reached(amp, T_fit, rate_fit) and abs(rate_fit - rate) < 0.01 * rate
    else:  # a pure lag: the limit is not seen, the fit says so and gives the steepest slope, below it
        assert not rate_reached(amp, T_fit, rate_fit) and rate_fit < rate
