"""The offset-free tube MPC and the NMPC baseline in closed loop (docs/method.md sections 5.6-5.7).

- offset_free: the theorem's claims on the shipped scenarios (tube held, no violation, the
  estimation-error bound respected) and its consequence, offset-free tracking of a constant
  current: the estimate converges to the true current (from the scenario) and the error to 0;
- nmpc: its plans against a second, independent implementation of the same NLP (CasADi's IPOPT
  on a transcription written here from the equations), and the baseline target on paper.yaml;
- offset_free on an FMU plant (usvx's exported kinematic plant with a current): the controller's observer,
  fed the FMU's measured poses only, reaches the built-in plant's steady error to 1e-3 m;
- bad input: unstable observer gains, a rate bound whose tube does not fit, a compensation bound
  that empties the input set: exit 2 naming the field.
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

from conftest import ROOT, console_script, variant
from usvx import experiment
from usvx.io import metrics
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario


def _load(name: str, **sections) -> Scenario:
    sc = load_model(ROOT / "scenarios" / f"{name}.yaml", Scenario)
    return variant(sc, **sections) if sections else sc


def _run(sc: Scenario):
    exp = experiment.build(sc)
    experiment.first_step(exp)
    res = experiment.run(exp)
    assert res.error is None
    return exp, res, metrics.compute(exp, res)


# ------------------------------------------------------------------------ offset_free
@pytest.fixture(scope="module")
def circle_of():
    return _run(_load("circle_current", controller={"kind": "offset_free"}))


def test_offset_free_keeps_the_guarantee_on_the_circle(circle_of):
    exp, res, m = circle_of
    assert m["constraint_violations"] == 0
    assert m["tube_max_ratio"] <= 1.0
    assert m["infeasible_steps"] == 0
    assert not m["w_bound_exceeded"]  # |w - d_hat| within the bound the tube was sized for
    assert np.all(np.asarray(m["w_tilde_max_seen"]) <= exp.tube.w_axes * (1 + 1e-9))


def test_offset_free_estimate_converges_to_the_current_and_the_error_to_zero(circle_of):
    exp, res, m = circle_of
    cur = exp.scenario.disturbance  # a constant current: d = Vc [cos b, sin b, 0]
    d = cur.speed * np.array([math.cos(cur.direction), math.sin(cur.direction), 0.0])
    ts = res.timeseries
    last = ts[ts.t >= ts.t.iloc[-1] - 20.0]
    d_hat = last[["dhat_x", "dhat_y", "dhat_psi"]].dropna().to_numpy()
    assert np.abs(d_hat - d).max() < 1e-6
    assert m["steady_error_xy"] < 0.01  # the target; the plain tube MPC leaves 0.40 m
    tube = _run(_load("circle_current"))[2]
    assert tube["steady_error_xy"] > 0.3  # |d| / |lambda| = 0.2 / 0.5 per axis, inside its tube


def test_offset_free_on_the_paper_and_lemniscate():
    for name, target in (("paper", 0.02), ("lemniscate_current", 0.02)):
        exp, res, m = _run(_load(name, controller={"kind": "offset_free"}))
        assert m["constraint_violations"] == 0 and m["tube_max_ratio"] <= 1.0, name
        assert m["steady_error_xy"] <= target, (name, m["steady_error_xy"])


def test_offset_free_tube_is_sized_for_the_estimation_error(circle_of):
    """auto: the tube's bound is the observer's bound W plus the linearization remainder, not |d|."""
    exp, _, _ = circle_of
    W = exp.w_tilde_bound
    assert exp.observer is not None  # a current: d_dot = 0, so W = sup|h| (|d| + |d_hat0|) = |d| (sup|h| = h_0 = 1)
    cur = exp.scenario.disturbance
    d = np.abs(cur.speed * np.array([math.cos(cur.direction), math.sin(cur.direction), 0.0]))
    assert np.allclose(W, d, atol=1e-12)
    assert np.all(exp.tube.w_axes >= 1.1 * W - 1e-12)


def test_offset_free_input_tightening_includes_the_compensation(paper):
    """The QP's input bounds shrink by the support of R(psi_bar)^T d_hat over the compensation box."""
    base = experiment.build(variant(paper, tube={"shape": "box", "w_max": 0.1}))
    of = experiment.build(variant(paper, tube={"shape": "box", "w_max": 0.1}, controller={"kind": "offset_free"},
                                  observer={"compensation_bound": [0.05, 0.02, 0.01]}))
    k = 40  # the reference is at rest: psi_bar = pi/4
    win = base.window(k).T
    lo0, hi0 = (np.asarray(v).ravel() for v in base.controller.mpc.data(np.zeros(3), win)[1:3])
    lo1, hi1 = (np.asarray(v).ravel() for v in of.controller.mpc.data(np.zeros(3), win)[1:3])
    psi = base.ref.eta_bar[k * 2 * base.substeps, 2]
    c, s = abs(math.cos(psi)), abs(math.sin(psi))
    comp = np.array([c * 0.05 + s * 0.02, s * 0.05 + c * 0.02, 0.01])
    w0 = slice(3, 6)  # omega_bar_0
    assert np.allclose(lo1[w0] - lo0[w0], comp, atol=1e-9)
    assert np.allclose(hi0[w0] - hi1[w0], comp, atol=1e-9)


# ------------------------------------------------------------------------------- nmpc
def _ipopt_plan(pb, e0, window):
    """The NMPC's NLP written from the equations and solved by IPOPT: omega_0 and the cost."""
    N, dt = pb.horizon, pb.dt

    def R(psi):
        return ca.vertcat(ca.horzcat(ca.cos(psi), -ca.sin(psi), 0), ca.horzcat(ca.sin(psi), ca.cos(psi), 0),
                          ca.horzcat(0, 0, 1))

    def f(e, w, j):
        psi, nub = window[j, 0], ca.DM(window[j, 1:4])
        return R(psi + e[2]) @ (nub + w) - R(psi) @ nub

    opti = ca.Opti()
    E, W = opti.variable(3, N + 1), opti.variable(3, N)
    J = 0
    for k in range(N):
        e, w = E[:, k], W[:, k]
        k1 = f(e, w, 2 * k)
        k2 = f(e + dt / 2 * k1, w, 2 * k + 1)
        k3 = f(e + dt / 2 * k2, w, 2 * k + 1)
        k4 = f(e + dt * k3, w, 2 * k + 2)
        opti.subject_to(E[:, k + 1] == e + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        J += dt / 2 * (ca.bilin(ca.DM(pb.Q), e, e) + ca.bilin(ca.DM(pb.R), w, w))
        for j in (2 * k, 2 * k + 1, 2 * k + 2):
            nub = window[j, 1:4] if pb.bounds_on == "absolute" else np.zeros(3)
            opti.subject_to(opti.bounded(pb.velocity_min - nub, w, pb.velocity_max - nub))
        if k > 0:
            opti.subject_to(opti.bounded(-pb.error_max, e, pb.error_max))
    J += 0.5 * ca.bilin(ca.DM(pb.P), E[:, N], E[:, N])
    term = np.minimum(pb.error_max, pb.terminal_box)
    opti.subject_to(opti.bounded(-term, E[:, N], term))
    opti.subject_to(E[:, 0] == e0)
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": 1e-12, "acceptable_tol": 1e-12})
    sol = opti.solve()
    return np.asarray(sol.value(W[:, 0])).ravel(), float(sol.value(J))


@pytest.mark.parametrize("scenario", ["paper", "circle_current"])
def test_nmpc_plan_matches_an_independent_ipopt_solution(scenario):
    exp = experiment.build(_load(scenario, controller={"kind": "nmpc"}))
    nmpc = exp.controller.mpc
    for k, e in ((0, np.zeros(3)), (3, np.array([0.2, -0.15, 0.1])), (30, np.array([-0.3, 0.25, -0.2]))):
        nmpc._guess = None  # a cold start at each state
        plan = nmpc.solve(e, exp.window(k))
        assert plan.status == "ok"
        w0, cost = _ipopt_plan(exp.problem, e, exp.window(k))
        assert np.allclose(plan.omega_bar[0], w0, atol=1e-5), (k, plan.omega_bar[0], w0)
        assert plan.cost == pytest.approx(cost, rel=1e-6, abs=1e-9)


def test_nmpc_tracks_the_paper_at_least_as_well_as_the_do_mpc_reference():
    """The issue's do-mpc NMPC (collocation, IPOPT) gave rms [0.049, 0.043, 0.033] on paper.yaml."""
    _, res, m = _run(_load("paper", controller={"kind": "nmpc"}))
    assert np.all(np.asarray(m["rms_error"]) <= 1.1 * np.array([0.049, 0.043, 0.033]))
    assert m["constraint_violations"] == 0 and m["infeasible_steps"] == 0


# ------------------------------------------------------------------------- bad input
def _usvx(args, cwd):
    return subprocess.run(console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"]) + args,
                          cwd=cwd, capture_output=True, text=True)


def _bad(tmp_path, name, **changes) -> tuple[int, str]:
    data = yaml.safe_load((ROOT / "scenarios" / f"{name}.yaml").read_text())
    for key, value in changes.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    res = _usvx(["validate", str(path)], tmp_path)
    return res.returncode, res.stderr


@pytest.mark.parametrize("changes,field", [
    ({"observer": {"gains": {"L1": [4.0, -1.0, 4.0], "L2": [4.0, 4.0, 4.0]}}}, "observer.gains.L1"),
    ({"observer": {"gains": {"L1": [4.0, 4.0, 4.0], "L2": [4.0, 4.0, 0.0]}}}, "observer.gains.L2"),
    ({"observer": {"rate_bound": [5.0, 5.0, 0.0]}}, "observer.rate_bound"),
    ({"observer": {"compensation_bound": [3.0, 3.0, 0.0]}}, "observer.compensation_bound"),
    ({"observer": {"bandwidth": 1e-7}}, "observer.bandwidth"),  # too slow for dt: the sampled bound is not finite
])
def test_bad_offset_free_settings_exit_2_naming_the_field(tmp_path, changes, field):
    code, err = _bad(tmp_path, "circle_current", controller={"kind": "offset_free"}, **changes)
    assert code == 2, err
    assert f": {field}: " in err, err
    assert "Traceback" not in err


def test_a_stable_observer_and_sound_bounds_validate(tmp_path):
    code, err = _bad(tmp_path, "circle_current", controller={"kind": "offset_free"})
    assert code == 0, err


# ------------------------------------------------------------------ offset_free on an FMU plant
CURRENT = {"kind": "current", "speed": 0.2, "direction": math.pi / 4}
FMU_CURRENT = {"sin_amplitude_x": 0.0, "sin_amplitude_y": 0.0, "sin_amplitude_psi": 0.0, "current_speed": 0.2,
               "current_direction": math.pi / 4}  # the exported paper plant's disturbance parameters: that current


@pytest.fixture(scope="module")
def paper_fmu(tmp_path_factory) -> Path:
    """usvx's own plant of paper.yaml exported as an FMI 2.0 FMU (its disturbance is tunable)."""
    out = tmp_path_factory.mktemp("paper_fmu") / "paper_fmi2.fmu"
    res = _usvx(["export-fmu", str(ROOT / "scenarios" / "paper.yaml"), "--out", str(out), "--fmi", "2"], out.parent)
    assert res.returncode == 0, res.stderr
    return out


def _paper_current(**sections) -> Scenario:
    return _load("paper", disturbance=CURRENT, controller={"kind": "offset_free"}, tube={"shape": "box", "w_max": "auto"},
                 gains={"P": "lyapunov"}, simulation={"duration": 30.0, "substeps": 10, "steady_window": 10.0},
                 **sections)


def test_offset_free_on_an_fmu_plant_reaches_the_builtin_steady_error(paper_fmu):
    """The issue's target: offset_free on an FMU plant (paper_fmu.yaml-style, with a current) reaches the built-in
    plant's steady error within 1e-3 m. The observer sees only the FMU's pose outputs and the commands sent."""
    _, res_b, m_b = _run(_paper_current())
    exp_f, res_f, m_f = _run(_paper_current(plant={
        "kind": "fmu", "fmu": str(paper_fmu), "interface": "cs", "extra_outputs": ["d_x", "d_y", "d_psi"],
        "pose_parameters": {"x": "x0", "y": "y0", "psi": "psi0"}, "parameters": FMU_CURRENT}))
    assert abs(m_f["steady_error_xy"] - m_b["steady_error_xy"]) <= 1e-3, (m_f["steady_error_xy"], m_b["steady_error_xy"])
    assert m_f["steady_error_xy"] < 1e-3  # the tube MPC alone leaves |d| / |lambda| ~ 0.28 m per axis
    ts = res_f.timeseries
    last = ts[ts.t >= ts.t.iloc[-1] - 10.0].dropna(subset=["dhat_x"])
    d_fmu = last[["fmu_d_x", "fmu_d_y", "fmu_d_psi"]].to_numpy()  # the FMU's own d, logged, never read by usvx
    assert np.abs(last[["dhat_x", "dhat_y", "dhat_psi"]].to_numpy() - d_fmu).max() < 1e-6
    assert m_f["constraint_violations"] == 0 and m_f["infeasible_steps"] == 0 and m_f["tube_max_ratio"] < 1.0
