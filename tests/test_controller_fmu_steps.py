"""The controller FMU at any communication step (docs/method.md section 7.2, "Any step").

usvx's simulator steps on its own grid (dt / substeps) only, so it cannot express the FMU's rule for other
steps. The reference here is a second implementation of that rule, written in this file: a closed loop in
numpy around usvx's Controller (the same QP, DAQP) and the plant FMU through fmpy, with its own interpolation
of the reference and of e_bar*(t) (scipy's CubicHermiteSpline, not the FMU's generated C). The rule:
- the decision of sample k is made at the first communication point t_i >= k dt, from e(t_i) = eta(t_i) -
  eta_bar(t_i), on the QP of sample k (its window at k dt); e_bar*(t) is propagated from k dt on usvx's grid;
- at every point t_i: nu_i = nu_bar(t_i + h'/2) + omega_bar + K(t_i) (e(t_i) - e_bar*(t_i)), h' the last
  step size (dt / substeps before the first), held by the plant over the step.
The FMU in a Gauss-Seidel fmpy loop must equal it to 1e-9 m, with every status 0, at h = 1, 3 and 7 ms and
a variable step; against `usvx run` (0.01 s) the deviation is measured and bounded.
"""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicHermiteSpline

from conftest import ROOT
from test_controller_fmu import POSE, Slave, export_cut, fmpy_master, libcosim_run, scenario_data, structure, usvx

from usvx.control.linearization import A_matrix, K_matrix  # noqa: E402
from usvx.control.velocity_loop import VelocityLoop  # noqa: E402
from usvx.experiment.build import build, velocity_loop_design  # noqa: E402
from usvx.experiment.run import run  # noqa: E402
from usvx.model.vessel import rotation  # noqa: E402
from usvx.plant.builtin import nominal_function  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

DURATION = 2.0  # s of paper.yaml: its fast start (the reference reaches 6 m/s), short enough for the CI


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """`usvx export-system` of paper.yaml cut to DURATION: (folder, scenario data with the exported plant)."""
    folder = tmp_path_factory.mktemp("steps")
    _, data = export_cut(folder, "paper", DURATION)
    data["plant"] = {"kind": "fmu", "fmu": str(folder / "system" / "plant.fmu"), "interface": "cs", "isolation": "none"}
    return folder / "system", data


@pytest.fixture(scope="module")
def usvx_run(paper):
    """`usvx run` with the exported plant FMU: the pose at the samples (its grid of 0.01 s)."""
    _, data = paper
    res = run(build(Scenario.model_validate(data)))
    assert res.error is None
    return res.timeseries[["t", *POSE]].to_numpy()


def steps_of(h, duration=DURATION):
    """The communication steps of a fixed h up to duration (the last one shortened to end there)."""
    n = int(np.floor(duration / h + 1e-9))
    steps = [h] * n
    if duration - n * h > 1e-12:
        steps.append(duration - n * h)
    return steps


def variable_steps(duration=DURATION):
    """A deterministic variable step: cycling 1, 4, 2.5, 7, 3 ms, the last one shortened."""
    cycle, steps, t = (0.001, 0.004, 0.0025, 0.007, 0.003), [], 0.0
    while duration - t > 1e-12:
        h = min(cycle[len(steps) % len(cycle)], duration - t)
        steps.append(h)
        t += h
    return steps


def fmu_loop(folder, steps, record=()):
    """The exported controller and plant in fmpy, Gauss-Seidel (pose in, command out, both step) at the given
    steps: (times, poses at every point, statuses after every step[, the controller outputs `record` at every
    point but the last, read with the command])."""
    to_ctrl, to_plant, values = structure(folder)
    c, p = Slave(folder / "controller.fmu", "controller"), Slave(folder / "plant.fmu", "plant", values=values)
    t, times, poses, status, recorded = 0.0, [0.0], [], [], []
    try:
        poses.append(p.get(*POSE))
        for h in steps:
            c.set([b for _, b in to_ctrl], p.get(*(a for a, _ in to_ctrl)))
            p.set([b for _, b in to_plant], c.get(*(b for b, _ in to_plant)))
            if record:
                recorded.append(c.get(*record))
            c.step(t, h)
            p.step(t, h)
            status.append(c.get("status")[0])
            t += h
            times.append(t)
            poses.append(p.get(*POSE))
    finally:
        c.close()
        p.close()
    if record:
        return np.array(times), np.array(poses), np.array(status), np.array(recorded)
    return np.array(times), np.array(poses), np.array(status)


def second_loop(folder, data, steps):
    """The same closed loop with the hold rule written here (see the module's docstring): (times, poses,
    d_hat at every point, or None without an observer). The command is saturated at the velocity limits as
    the FMU does (docs/method.md 7.2). With offset_free the observer of docs/method.md 5.6 is written here
    too: Q summed over the held steps between two decisions, h [sinc(dpsi / 2) R(psi_mid) (u, v); r] per
    step, and the update over the time T between them; the law subtracts R(psi_bar(t + h'/2))^T d_hat. With
    plant.velocity_loop the force is usvx's VelocityLoop of the saturated command, with nu_c_dot =
    (nu_bar(t + h' + h'/2) - nu_bar(t + h'/2)) / h' (to nu_bar(t + h') when t + h' is a sample) and step h'."""
    vl = getattr(Scenario.model_validate(data).plant, "velocity_loop", None)
    loop = VelocityLoop(velocity_loop_design(vl)) if vl is not None else None
    exp = build(Scenario.model_validate({k: v for k, v in data.items() if k != "plant"}))  # usvx's Controller
    pb, S, ref, obs = exp.problem, exp.substeps, exp.ref, exp.observer
    d_hat, eta_hat, Q, t_dec, d_log = (None if obs is None else np.array(obs.d_hat0, float)), None, np.zeros(3), 0.0, []
    dt, hs = pb.dt, pb.dt / exp.substeps
    eta_bar = CubicHermiteSpline(ref.t, ref.eta_bar, ref.eta_bar_dot)
    eta_bar_dot = eta_bar.derivative()

    def reference(t):  # eta_bar, nu_bar = R(psi_bar)^T eta_bar_dot at any t
        e, ed = eta_bar(t), eta_bar_dot(t)
        return e, rotation(e[2]).T @ ed

    nominal = nominal_function(dt, S)
    to_ctrl, to_plant, values = structure(folder)
    command = {a: b for a, b in to_plant}  # controller output -> plant input
    measured = [a for a, b in to_ctrl if b not in POSE]  # the plant's velocity outputs, in the loop's order
    plant = Slave(folder / "plant.fmu", "plant", values=values)
    t, k, h_last, carried, times, poses = 0.0, -1, hs, None, [0.0], []
    try:
        eta = np.array(plant.get(*POSE))
        poses.append(eta)
        for h in steps:
            due = int(np.floor(t / dt + 1e-9 * (1 + t / dt)))
            if due != k:  # the first point at or after sample `due`
                k = due
                if obs is not None:
                    if eta_hat is None:
                        eta_hat = eta.copy()
                    else:
                        T = t - t_dec
                        T = dt if abs(T - dt) <= 1e-9 * dt else T
                        predicted = eta_hat + Q + T * d_hat
                        eta_hat = predicted + obs.g1 * (eta - predicted)
                        d_hat = d_hat + obs.g2 / T * (eta - predicted)
                    Q, t_dec = np.zeros(3), t
                e = eta - reference(t)[0]
                dec = exp.controller.decide(e, exp.window(k), carried)
                traj = np.asarray(nominal(dec.e_bar0, dec.omega_bar, exp.nodes(k)), float)  # (3, S + 1)
                ts = k * dt + hs * np.arange(S + 1)
                nodes = exp.nodes(k)[:, 0::2]  # eta_bar, nu_bar at the substeps
                rates = np.array([A_matrix(nodes[2, i], nodes[3, i], nodes[4, i]) @ traj[:, i]
                                  + rotation(nodes[2, i]) @ dec.omega_bar for i in range(S + 1)]).T
                e_bar = CubicHermiteSpline(ts, traj.T, rates.T)
                carried = traj[:, -1]
            eb, nb = reference(t)
            K = K_matrix(pb.Lambda, eb[2], nb[0], nb[1])
            em, nm = reference(t + h_last / 2)
            omega = dec.omega_bar + K @ (eta - eb - e_bar(t))
            if obs is not None:
                omega = omega - rotation(em[2]).T @ d_hat
                d_log.append(d_hat)
            if pb.bounds_on == "absolute":
                nu = np.clip(nm + omega, pb.velocity_min, pb.velocity_max)
            else:
                nu = nm + np.clip(omega, pb.velocity_min, pb.velocity_max)
            if loop is None:
                plant.set([command[n] for n in ("u", "v", "r")], nu)
            else:
                t_next = t + h_last
                sample = abs(t_next / dt - round(t_next / dt)) <= 1e-9 * (1 + t_next / dt)
                nu_dot = (reference(t_next if sample else t_next + h_last / 2)[1] - nm) / h_last
                tau = loop.force(nu, nu_dot, loop.body_velocity(plant.get(*measured), eta[2]), eta[2], h_last)
                plant.set([command[n] for n in ("tau_X", "tau_Y", "tau_N")], tau)
            plant.step(t, h)
            t += h
            h_last = h
            eta_next = np.array(plant.get(*POSE))
            if obs is not None:  # the held step's exact increment for a heading linear over it
                half, mid = (eta_next[2] - eta[2]) / 2, (eta_next[2] + eta[2]) / 2
                sinc = np.sin(half) / half if half != 0 else 1.0
                Q = Q + h * np.array([sinc * (np.cos(mid) * nu[0] - np.sin(mid) * nu[1]),
                                      sinc * (np.sin(mid) * nu[0] + np.cos(mid) * nu[1]), nu[2]])
            eta = eta_next
            times.append(t)
            poses.append(eta)
    finally:
        plant.close()
    return np.array(times), np.array(poses), (np.array(d_log) if obs is not None else None)


CASES = {"1 ms": steps_of(0.001), "3 ms": steps_of(0.003), "7 ms": steps_of(0.007), "variable": variable_steps()}


@pytest.mark.parametrize("case", list(CASES))
def test_any_step_equals_the_hold_rule_written_independently(paper, case):
    folder, data = paper
    steps = CASES[case]
    t, ours, status = fmu_loop(folder, steps)
    t2, theirs, _ = second_loop(folder, data, steps)
    assert np.allclose(t, t2, rtol=0, atol=1e-12)
    print(f"{case}: {len(steps)} steps, largest deviation from the second implementation {np.abs(ours - theirs).max():.3g}")
    assert np.abs(ours - theirs).max() <= 1e-9
    assert set(status) == {0.0}


# the largest deviation from `usvx run` (0.01 s) at the samples common to both, per case: measured, with margin
# (measured: 1 ms 1.06e-3 m, 3 ms 1.74e-3 m, 7 ms 1.51e-3 m; libcosim at 1 ms, with its step of delay, 4.67e-3 m)
USVX_BOUND = {"1 ms": 2e-3, "3 ms": 3e-3, "7 ms": 3e-3, "libcosim 1 ms": 8e-3}


@pytest.mark.parametrize("case", ["1 ms", "3 ms", "7 ms"])
def test_any_step_stays_near_usvx_run(paper, usvx_run, case):
    folder, _ = paper
    t, ours, status = fmu_loop(folder, CASES[case])
    common = [(i, j) for i, ti in enumerate(usvx_run[:, 0]) for j in np.flatnonzero(np.abs(t - ti) <= 1e-9)]
    assert len(common) >= 2
    dev = max(np.abs(ours[j] - usvx_run[i, 1:]).max() for i, j in common)
    print(f"{case}: largest deviation from usvx run at {len(common)} common samples {dev:.3g}")
    assert dev <= USVX_BOUND[case]
    assert set(status) == {0.0}


def test_a_step_longer_than_dt_is_refused_with_a_message(paper):
    folder, _ = paper
    from fmpy.fmi1 import FMICallException

    log = []
    c = Slave(folder / "controller.fmu", "c", log)
    try:
        with pytest.raises(FMICallException):
            c.step(0.0, 0.15)
        c.step(0.0, 0.1)  # dt itself runs
        assert c.get("status") == [0.0]
    finally:
        c.close()
    assert any("longer than the controller's sample time dt" in m for m in log), log


def test_libcosim_at_a_1_ms_base_step(paper, usvx_run):
    """libcosim (a Jacobi master: it steps both FMUs, then exchanges) with the exported structure's base step set
    to 1 ms: equal to an fmpy Jacobi loop at 1 ms to 1e-9 m, every status 0, and near `usvx run` (the one-step
    delay of such a master is now 1 ms)."""
    folder, _ = paper
    xml = (folder / "OspSystemStructure.xml").read_text()
    assert "<BaseStepSize>0.01</BaseStepSize>" in xml
    fast = folder / "OspSystemStructure_1ms.xml"  # beside the original: the FMUs' relative paths hold
    fast.write_text(xml.replace("<BaseStepSize>0.01</BaseStepSize>", "<BaseStepSize>0.001</BaseStepSize>"))
    n = int(round(DURATION / 0.001))
    osp, status = libcosim_run(fast, n)
    ours, _ = fmpy_master(folder, n, 0.001, jacobi=True)
    dev = np.abs(osp - ours[1:]).max()
    assert dev <= 1e-9
    assert set(status) == {0.0}
    off = np.abs(osp[9::10][9::10][:len(usvx_run) - 1] - usvx_run[1:, 1:]).max()  # at t = 0.1, 0.2, ... s
    print(f"libcosim 1 ms: {n} steps, against fmpy Jacobi {dev:.3g}, against usvx run at the samples {off:.3g}")
    assert off <= USVX_BOUND["libcosim 1 ms"]


@pytest.fixture(scope="module")
def current(tmp_path_factory):
    """circle_current.yaml (a 0.2 m/s current at 45 degrees) with controller.kind offset_free, 6 s, exported:
    (folder, scenario data)."""
    folder = tmp_path_factory.mktemp("offset_free_steps")
    data = scenario_data("circle_current")
    data["controller"] = {"kind": "offset_free"}
    data["simulation"]["duration"] = 6.0
    data.pop("output", None)
    path = folder / "offset_free.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", folder / "system")
    assert proc.returncode == 0, proc.stderr
    return folder / "system", data


@pytest.mark.parametrize("case", ["7 ms", "variable"])
def test_the_offset_free_observer_at_any_step(current, case):
    """offset_free at steps that do not divide dt: the FMU equals the second implementation (with its observer)
    to 1e-9 m and its d_hat to 1e-9, every status 0, and the estimate reaches the current (0.2 m/s at 45
    degrees) as on usvx's grid."""
    folder, data = current
    steps = steps_of(0.007, 6.0) if case == "7 ms" else variable_steps(6.0)
    d_names = ("d_hat_x", "d_hat_y", "d_hat_psi")
    t, ours, status, d_ours = fmu_loop(folder, steps, record=d_names)
    _, theirs, d_theirs = second_loop(folder, data, steps)
    print(f"offset_free {case}: {len(steps)} steps, pose {np.abs(ours - theirs).max():.3g}, "
          f"d_hat {np.abs(d_ours - d_theirs).max():.3g}, final d_hat {d_ours[-1]}")
    assert np.abs(ours - theirs).max() <= 1e-9
    assert np.abs(d_ours - d_theirs).max() <= 1e-9
    assert np.abs(d_ours[-1] - 0.2 * np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0])).max() <= 1e-3
    assert set(status) == {0.0}


@pytest.fixture(scope="module")
def forces(vessel_fmu, tmp_path_factory):
    """cosim_vessel_forces.yaml (CyberShip II behind the velocity loop inside the FMU; dt 0.1 s, substeps 5),
    3 s, exported: (folder, scenario data)."""
    folder = tmp_path_factory.mktemp("forces_steps")
    data = scenario_data("cosim_vessel_forces")
    data["plant"].update(fmu=str(vessel_fmu), isolation="none")
    data["simulation"]["duration"] = 3.0
    data.pop("calibration", None)
    data.pop("output", None)
    path = folder / "forces.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", folder / "system")
    assert proc.returncode == 0, proc.stderr
    return folder / "system", data


def test_the_velocity_loop_at_a_step_that_does_not_divide_dt(forces):
    """The force-driven CyberShip II at 7 ms (usvx's grid is 20 ms): the FMU, its loop included, equals the
    second implementation to 1e-9 m, every status 0."""
    folder, data = forces
    steps = steps_of(0.007, 3.0)
    _, ours, status = fmu_loop(folder, steps)
    _, theirs, _ = second_loop(folder, data, steps)
    print(f"velocity loop 7 ms: {len(steps)} steps, pose {np.abs(ours - theirs).max():.3g}")
    assert np.abs(ours - theirs).max() <= 1e-9
    assert set(status) == {0.0}
