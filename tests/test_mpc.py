"""The tube MPC's QP (docs/method.md sections 4.3, 5.1, 5.4): solvers agree, constraints are those of
eq. 16-18/24 (recomputed here), the upper input tightening binds where it should, the fallback of
Theorem 1 works."""
from pathlib import Path

import numpy as np
import pytest

from usvx import experiment
from usvx.errors import FieldError
from usvx.io import metrics
from usvx.control.linearization import K_matrix
from usvx.control.mpc import Plan, TubeMpc

from conftest import variant
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exp(paper):
    return experiment.build(paper)


def _errors(rng, n):
    return rng.uniform(-0.15, 0.15, (n, 3))


@pytest.mark.parametrize("solver", ["hpipm", "osqp", "qpoases"])
def test_qp_solvers_agree(exp, solver):
    """Four algorithms (dual active set, interior point, ADMM, primal active set) give one optimum."""
    other = TubeMpc(exp.problem, solver)
    rng = np.random.default_rng(1)
    for k, e in zip((0, 3, 10, 50), _errors(rng, 4)):
        a = exp.controller.mpc.solve(e, exp.window(k))
        b = other.solve(e, exp.window(k))
        assert a.status == b.status == "ok"
        # the optimal cost agrees tightly; the minimizer to the solvers' tolerances (the QP
        # is poorly conditioned along e_bar_0, so a 1e-7 cost gap allows ~1e-4 in x)
        assert b.cost == pytest.approx(a.cost, rel=1e-6, abs=1e-10)
        assert np.allclose(a.omega_bar, b.omega_bar, atol=2e-4)
        assert np.allclose(a.e_bar, b.e_bar, atol=2e-4)


def test_plan_satisfies_dynamics_and_tightened_constraints(exp):
    pb, tube = exp.problem, exp.tube
    e = np.array([0.1, -0.05, 0.03])
    k = 2
    plan = exp.controller.mpc.solve(e, exp.window(k))
    assert plan.status == "ok"
    # eq. 24: e - e_bar_0 inside the polytope used for Omega (inscribed box of the ball)
    assert np.all(np.abs(e - plan.e_bar[0]) <= tube.initial_box + 1e-9)
    assert tube.ratio(e - plan.e_bar[0]) <= 1.0
    # eq. 16 and 18
    assert np.all(np.abs(plan.e_bar) <= pb.error_max - tube.halfwidth + 1e-9)
    assert np.all(np.abs(plan.e_bar[-1]) <= pb.terminal_box + 1e-9)
    # eq. 17, recomputed here at every node of every interval
    S = exp.substeps
    for j in range(pb.horizon):
        for node in (2 * j, 2 * j + 1, 2 * j + 2):
            g = k * 2 * S + node * S
            K = K_matrix(pb.Lambda, exp.ref.eta_bar[g, 2], exp.ref.nu_bar[g, 0], exp.ref.nu_bar[g, 1])
            s = tube.support_K(K)
            assert np.all(plan.omega_bar[j] >= pb.velocity_min + s - 1e-8)
            assert np.all(plan.omega_bar[j] <= pb.velocity_max - s + 1e-8)


# ------------------------------------------------- the tightened input set, written out here


def _R(psi):
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _A(psi, u, v):
    A = np.zeros((3, 3))
    A[0, 2] = -u * np.sin(psi) - v * np.cos(psi)
    A[1, 2] = u * np.cos(psi) - v * np.sin(psi)
    return A


def tightened_input_bounds(exp, k):
    """Bounds on omega_bar_j (N, 3) from docs/method.md section 4.3, recomputed from the reference:
    K(t) = R(psi_bar)^T (Lambda - A(t)); support s_j = rho ||K_j|| (ball) or sum_i |K_ji| h_i (box),
    h_i = w_i / |a_ii|; with absolute limits nu_bar(t) is subtracted; the tightest of the three nodes
    t_j, t_j + dt/2, t_j+1 of each interval."""
    pb, tube, S = exp.problem, exp.tube, exp.substeps
    Lam = np.diag(pb.Lambda)
    lo, hi = np.full((pb.horizon, 3), -np.inf), np.full((pb.horizon, 3), np.inf)
    for j in range(pb.horizon):
        for node in (2 * j, 2 * j + 1, 2 * j + 2):
            g = k * 2 * S + node * S  # the fine grid has 2 S points per sample
            psi, u, v = exp.ref.eta_bar[g, 2], exp.ref.nu_bar[g, 0], exp.ref.nu_bar[g, 1]
            K = _R(psi).T @ (Lam - _A(psi, u, v))
            if tube.shape == "ball":  # Lemma 1: rho = w_max / sqrt(eps (2 lambda - eps))
                lam = np.abs(pb.Lambda).min()
                eps = exp.scenario.tube.epsilon or lam
                s = tube.w_norm / np.sqrt(eps * (2 * lam - eps)) * np.sqrt((K**2).sum(axis=1))
            else:
                s = np.abs(K) @ (tube.w_axes / np.abs(pb.Lambda))
            nb = exp.ref.nu_bar[g] if pb.bounds_on == "absolute" else np.zeros(3)
            lo[j] = np.maximum(lo[j], pb.velocity_min - nb + s)
            hi[j] = np.minimum(hi[j], pb.velocity_max - nb - s)
    return lo, hi


def _offset_start():
    sc = load_model(ROOT / "scenarios" / "offset_start.yaml", Scenario)
    return sc, 0, None  # e = the initial offset


UPPER_BOUND_CASES = {
    # box tube, fixed set point, 2 m and 0.1 rad off: omega_bar_u, _v at 1 - s = 0.611 m/s
    "offset_start_box": _offset_start,
    # ball tube during the reference's fast transient (K(t) varies): the sway input binds
    "paper_ball_transient": lambda: (load_model(ROOT / "scenarios" / "paper.yaml", Scenario), 3, [-0.5, -1.2, -0.3]),
    # absolute limits: the bound is v_max - nu_bar(t) - s(t)
    "paper_absolute_limits": lambda: (variant(load_model(ROOT / "scenarios" / "paper.yaml", Scenario),
                                              constraints={"velocity_max": [7.0, 7.0, 2.0], "velocity_bounds_on": "absolute"}),
                                      0, [-0.5, -1.2, -0.3]),
}


@pytest.mark.parametrize("case", list(UPPER_BOUND_CASES))
def test_upper_input_tightening_is_active_and_respected(case):
    """omega_bar <= v_max (- nu_bar) - s(t) in the returned plan, with equality somewhere (so a QP
    built without the tightening, or with a wrong support, would put omega_bar above it)."""
    sc, k, e = UPPER_BOUND_CASES[case]()
    exp = experiment.build(sc)
    e = np.asarray(sc.vessel.initial_pose) - exp.ref.eta_bar[0] if e is None else np.asarray(e)
    plan = exp.controller.mpc.solve(e, exp.window(k))
    assert plan.status == "ok"
    lo, hi = tightened_input_bounds(exp, k)
    assert np.all(plan.omega_bar <= hi + 1e-8), (plan.omega_bar - hi).max()
    assert np.all(plan.omega_bar >= lo - 1e-8), (lo - plan.omega_bar).max()
    active = np.abs(plan.omega_bar - hi) <= 1e-6
    assert active.any(), (hi - plan.omega_bar).min()


def test_prediction_matches_the_continuous_nominal(exp):
    """The QP's e_bar_1 equals the nominal e_bar_dot = A e_bar + B omega_bar integrated by the simulator."""
    e = np.array([0.1, -0.05, 0.03])
    for k in (0, 2, 5, 30):
        plan = exp.controller.mpc.solve(e, exp.window(k))
        eta = exp.ref.eta_bar[k * 2 * exp.substeps] + e
        out = exp.plant.step(eta, plan.e_bar[0], plan.omega_bar[0], 1.0, exp.nodes(k))
        carried = out.e_bar[:, -1]
        assert np.allclose(carried, plan.e_bar[1], atol=1e-6)


def test_euler_discretization_is_less_accurate(paper):
    exp_e = experiment.build(variant(paper, mpc={"discretization": "euler"}))
    e = np.array([0.1, -0.05, 0.03])
    k = 2  # during the fast transient of the reference
    plan = exp_e.controller.mpc.solve(e, exp_e.window(k))
    eta = exp_e.ref.eta_bar[k * 2 * exp_e.substeps] + e
    out = exp_e.plant.step(eta, plan.e_bar[0], plan.omega_bar[0], 1.0, exp_e.nodes(k))
    assert np.abs(out.e_bar[:, -1] - plan.e_bar[1]).max() > 1e-4


def test_failed_qp_falls_back_to_the_shifted_plan(paper, monkeypatch):
    exp = experiment.build(paper)
    mpc = exp.controller.mpc
    real = mpc.solve
    calls = {"n": 0}
    plans = []

    def flaky(e, window):
        calls["n"] += 1
        if 20 <= calls["n"] < 24:  # four failures in a row mid-run
            return Plan(np.full((21, 3), np.nan), np.full((20, 3), np.nan), np.nan, "failed", 1.0)
        p = real(e, window)
        plans.append((calls["n"], p))
        return p

    monkeypatch.setattr(mpc, "solve", flaky)
    res = experiment.run(exp)
    m = metrics.compute(exp, res)
    ts = res.timeseries
    assert res.error is None and m["completed"]
    assert list(ts.qp_status[19:23]) == ["fallback:failed"] * 4
    assert m["infeasible_steps"] == 4
    last_ok = [p for n, p in plans if n == 19][0]
    applied = ts[["omegabar_u", "omegabar_v", "omegabar_r"]].to_numpy()[19:23]
    assert np.allclose(applied, last_ok.omega_bar[1:5])
    assert m["constraint_violations"] == 0
    assert m["tube_max_ratio"] <= 1 + 1e-9


def test_infeasible_first_step_is_a_design_error(paper):
    sc = variant(paper, vessel={"initial_pose": [4.4, 2.0, 0.78]}, filter={"start": "command"})
    exp = experiment.build(sc)
    with pytest.raises(FieldError) as err:
        experiment.first_step(exp)
    assert err.value.field == "vessel.initial_pose"


@pytest.mark.parametrize("name", ["paper", "offset_start", "circle_current"])
def test_the_zero_solution_shortcut_agrees_with_daqp(name):
    """Where the bounds admit x = 0, TubeMpc.solve returns x = 0 without a solver: at every sample of the
    run DAQP (an active-set solver, exact here; offset_start itself runs HPIPM, whose interior-point
    answer is within 2e-8 of it) then returns 0 to 1e-12, and where they do not, the shortcut is not taken."""
    sc = load_model(Path(__file__).parents[1] / "scenarios" / f"{name}.yaml", Scenario)
    exp = experiment.build(sc)
    mpc, taken, solved = exp.controller.mpc, 0, 0
    daqp = TubeMpc(exp.problem, "daqp")
    original = mpc.solve

    def solve(e, window):
        plan = original(e, window)
        x = np.asarray(daqp.step(e, window.T)[0]).ravel()
        if float(mpc.zero_feasible(e, window.T)):
            nonlocal taken
            taken += 1
            assert np.abs(x).max() <= 1e-12 and np.all(plan.e_bar == 0) and np.all(plan.omega_bar == 0)
        else:
            nonlocal solved
            solved += 1
            A, lb, ub, _ = (np.asarray(v).ravel() for v in mpc.data(e, window.T))
            assert np.any(lb > 0) or np.any(ub < 0)  # x = 0 is infeasible: the solver ran
        return plan

    mpc.solve = solve
    assert experiment.run(exp).error is None
    assert taken > 0 and (solved > 0 or name == "circle_current")


@pytest.mark.parametrize("full", [False, True])
def test_the_hessian_is_the_block_diagonal_of_the_cost(paper, full):
    """H against scipy's block_diag of dt Q, dt R, ..., P: the same values, and exactly its nonzeros."""
    import dataclasses

    from scipy.linalg import block_diag

    from usvx.control.mpc import hessian

    pb = experiment.build(paper).problem
    if full:  # full weights, with an exact zero inside a block
        pb = dataclasses.replace(pb, Q=np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.5]]),
                                 P=np.array([[4.0, -1.0, 0.2], [-1.0, 3.0, 0.0], [0.2, 0.0, 2.0]]))
    dense = block_diag(*([pb.dt * pb.Q, pb.dt * pb.R] * pb.horizon), pb.P)
    H = hessian(pb)
    np.testing.assert_array_equal(np.array(H.full()), dense)
    rows, cols = H.sparsity().get_triplet()
    assert sorted(zip(rows, cols)) == sorted(zip(*np.nonzero(dense)))
