"""The paper's experiment end to end (docs/method.md section 9), and the claims of Theorem 1 /
Proposition 1 on it (section 8)."""
import numpy as np
import pytest

from usvx import experiment
from usvx.io import metrics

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


def _R(psi):
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _dR(psi):
    """dR/dpsi."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def _A(psi, u, v):
    A = np.zeros((3, 3))
    A[0, 2] = -u * np.sin(psi) - v * np.cos(psi)
    A[1, 2] = u * np.cos(psi) - v * np.sin(psi)
    return A


def test_lumped_w_log_matches_its_definition(paper_run):
    """w = e_dot - A e - B omega (docs/method.md section 3), on every axis at every sample, with e_dot
    from finite differences of the error along the run's own trajectory, and against the closed form
    w = d + [R(psi) - R(psi_bar) - R'(psi_bar) e_psi] nu_bar + [R(psi) - R(psi_bar)] omega.

    e_dot jumps at the samples (omega_bar does), so it is taken one-sided, inside interval k: the
    interval is re-traced by the plant from the logged state and decision (it reproduces the next
    logged pose exactly) and differenced at its first 5 substeps (h = 0.01 s, error O(h^4))."""
    exp, res, _ = paper_run
    ts = res.timeseries
    S = exp.substeps
    h = exp.problem.dt / S
    col = lambda row, *names: row[list(names)].to_numpy(float)  # noqa: E731
    fd_err, closed_err = np.zeros(3), np.zeros(3)
    for k in range(len(ts) - 1):
        row, nxt = ts.iloc[k], ts.iloc[k + 1]
        eta, e = col(row, "x", "y", "psi"), col(row, "e_x", "e_y", "e_psi")
        out = exp.plant.step(eta, col(row, "ebar_x", "ebar_y", "ebar_psi"),
                             col(row, "omegabar_u", "omegabar_v", "omegabar_r"), 1.0, exp.nodes(k))
        assert np.array_equal(out.eta[:, -1], col(nxt, "x", "y", "psi"))  # the run's own trajectory
        i = k * 2 * S
        e_sub = out.eta[:, :5].T - exp.ref.eta_bar[i:i + 10:2]  # e at t_k + j h, j = 0..4
        e_dot = (-25 * e_sub[0] + 48 * e_sub[1] - 36 * e_sub[2] + 16 * e_sub[3] - 3 * e_sub[4]) / (12 * h)
        psi_bar, nu_bar = row["psi_bar"], col(row, "u_bar", "v_bar", "r_bar")
        omega, w = col(row, "omega_u", "omega_v", "omega_r"), col(row, "w_x", "w_y", "w_psi")
        w_fd = e_dot - _A(psi_bar, nu_bar[0], nu_bar[1]) @ e - _R(psi_bar) @ omega
        fd_err = np.maximum(fd_err, np.abs(w - w_fd))
        d = np.array([0.1, 0.1, 0.05]) * np.sin(0.1 * row["t"])  # the paper's disturbance
        w_closed = (d + (_R(row["psi"]) - _R(psi_bar) - _dR(psi_bar) * e[2]) @ nu_bar
                    + (_R(row["psi"]) - _R(psi_bar)) @ omega)
        closed_err = np.maximum(closed_err, np.abs(w - w_closed))
    assert np.all(fd_err < 2e-6), fd_err  # measured 2.5e-7 (x), 2.0e-7 (y), 2.5e-9 (psi)
    assert np.all(closed_err < 1e-12), closed_err
    # not vacuous: w is of the size of the disturbance on x and y
    assert np.abs(ts.w_x.to_numpy()[:-1]).max() > 0.05 and np.abs(ts.w_y.to_numpy()[:-1]).max() > 0.05
    # in the psi channel A has no entry and B is the identity: w_psi = e_psi_dot - omega_r = d_psi
    t = ts.t.to_numpy()
    assert np.allclose(ts.w_psi.to_numpy()[:-1], 0.05 * np.sin(0.1 * t[:-1]), atol=1e-9)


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
