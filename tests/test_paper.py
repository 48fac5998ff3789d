"""The paper's experiment end to end, and the claims of Theorem 1 / Proposition 1 on it."""
import numpy as np
import pytest

from usvx import experiment
from usvx.io import metrics
from usvx.control.terminal import check, lyapunov_P

from conftest import variant


def _run(sc):
    exp = experiment.build(sc)
    res = experiment.run(exp)
    return exp, res, metrics.compute(exp, res)


@pytest.fixture(scope="module")
def paper_run(paper):
    return _run(paper)


def test_paper_scenario_is_safe_and_ends_in_the_tube(paper_run):
    exp, res, m = paper_run
    assert res.error is None and m["completed"]
    assert m["steps"] == 200
    assert m["constraint_violations"] == 0
    assert m["infeasible_steps"] == 0
    # Proposition 1: the deviation from the nominal never leaves the tube
    assert m["tube_max_ratio"] <= 1.0 + 1e-9
    # the error ends inside the tube Omega around the reference
    assert m["final_error_in_tube"]
    assert np.linalg.norm(m["final_error"]) <= exp.tube.radius
    # the paper's w is the only disturbance and the linearization error stays tiny:
    assert not m["w_bound_exceeded"]
    assert m["w_norm_max_seen"] == pytest.approx(0.15, abs=2e-3)


def test_every_applied_input_respects_the_input_set(paper_run):
    exp, res, _ = paper_run
    ts = res.timeseries[res.timeseries.qp_status != "end"]
    om = ts[["omega_u", "omega_v", "omega_r"]].to_numpy()
    c = exp.scenario.constraints
    assert np.all(om >= np.asarray(c.velocity_min) - 1e-9)
    assert np.all(om <= np.asarray(c.velocity_max) + 1e-9)
    # the nominal input lies in the tightened set V (-) K Omega, hence strictly inside V
    ob = ts[["omegabar_u", "omegabar_v", "omegabar_r"]].to_numpy()
    assert np.all(ob > np.asarray(c.velocity_min)) and np.all(ob < np.asarray(c.velocity_max))


def test_lumped_w_log_matches_its_definition(paper_run):
    """w = e_dot - A e - B omega, with e_dot from finite differences of the logged error."""
    exp, res, _ = paper_run
    ts = res.timeseries
    # in the psi channel A has no entry and B is the identity: w_psi = e_psi_dot - omega_r = d_psi
    t = ts.t.to_numpy()
    d_psi = 0.05 * np.sin(0.1 * t[:-1])
    assert np.allclose(ts.w_psi.to_numpy()[:-1], d_psi, atol=1e-9)


def _conditions(sc):
    exp = experiment.build(sc)
    return {c.id: c for c in exp.checks}, exp


def test_paper_P_violates_condition_22_and_lyapunov_P_satisfies_it(paper):
    conds, _ = _conditions(paper)
    assert not conds["22"].holds and conds["22"].worst > 1.0
    assert conds["21"].holds
    conds, exp = _conditions(variant(paper, gains={"P": "lyapunov"}))
    assert conds["22"].holds and conds["22-sampled"].holds
    # independent re-check of eq. 22 at a dense set of reference points
    Lam = np.diag(exp.problem.Lambda)
    from usvx.control.linearization import K_matrix

    ref = exp.ref
    K = K_matrix(exp.problem.Lambda, ref.eta_bar[:, 2], ref.nu_bar[:, 0], ref.nu_bar[:, 1])
    M = exp.P @ Lam + Lam.T @ exp.P + exp.problem.Q + np.einsum("nji,jk,nkl->nil", K, exp.problem.R, K)
    assert np.linalg.eigvalsh(M).max() <= 1e-9


def test_theorem1_cost_decrease_with_lyapunov_P(paper):
    """J*(k+1) <= J*(k) - dt l(e_bar_0, omega_bar_0) at every step (box tube: exact polytope)."""
    sc = variant(paper, gains={"P": "lyapunov"}, tube={"shape": "box", "w_max": 0.15})
    exp, res, m = _run(sc)
    assert m["infeasible_steps"] == 0
    costs = np.array([p[1] for p in res.plans])
    stage = np.array([p[2] for p in res.plans])
    decrease = np.diff(costs) + stage[:-1]
    assert len(costs) == 200
    assert decrease.max() <= 1e-8
    assert m["cost_decrease_violations"] == 0
    # and the cost does go down: the nominal error converges
    assert costs[-1] < 1e-3 * costs[0]


def test_theorem1_recursive_feasibility_under_a_disturbance_at_the_bound(paper):
    """A random disturbance that uses the whole bound: feasible at every step, tube held."""
    sc = variant(paper, tube={"shape": "box", "w_max": 0.12},
                 disturbance={"kind": "random", "amplitude": [0.1, 0.1, 0.05], "interval": 0.3, "seed": 3})
    exp, res, m = _run(sc)
    assert m["infeasible_steps"] == 0
    assert m["constraint_violations"] == 0
    assert not m["w_bound_exceeded"]
    assert m["tube_max_ratio"] <= 1 + 1e-9


def test_tube_is_left_when_w_exceeds_its_bound(paper):
    """The a-posteriori check is not vacuous: a tube sized for less than the real w is left and flagged."""
    sc = variant(paper, tube={"shape": "box", "w_max": 0.02})
    _, _, m = _run(sc)
    assert m["w_bound_exceeded"]
    assert m["tube_max_ratio"] > 1.0


def test_baselines_run_and_differ(paper):
    results = {}
    for kind in ("tube", "nominal", "feedback"):
        _, res, m = _run(variant(paper, controller={"kind": kind}))
        assert m["completed"]
        results[kind] = m
    assert results["feedback"]["solve_time_us"]["median"] == 0.0
    assert results["nominal"]["rms_error"] != results["tube"]["rms_error"]
    # the nominal MPC re-plans from e itself: its e_bar_0 equals e at every sample
    exp = experiment.build(variant(paper, controller={"kind": "nominal"}))
    res = experiment.run(exp)
    ts = res.timeseries[res.timeseries.qp_status == "ok"]
    assert np.allclose(ts[["e_x", "e_y", "e_psi"]].to_numpy(), ts[["ebar_x", "ebar_y", "ebar_psi"]].to_numpy(), atol=1e-9)
