"""usvx's velocity loop for force-driven plants (docs/method.md section 6.4), against analytic references
on a linear plant, and end to end on the force-driven CyberShip II FMU."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.linalg import expm

from conftest import console_script
from usvx.control.velocity_loop import VelocityLoop, VelocityLoopDesign

ROOT = Path(__file__).resolve().parents[1]
M_DIAG = np.array([25.8, 33.8, 2.76])
D_DIAG = np.array([0.7225, 0.8612, 1.9])
M_FULL = np.array([[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]])
D_FULL = np.array([[0.7225, 0.0, 0.0], [0.0, 0.8612, 0.1079], [0.0, -0.1052, 1.9]])


def _zoh(M, D, h):
    """Exact one-step map of M nu_dot + D nu = f with f held over h: nu+ = Phi nu + Gamma f."""
    A, Minv = -np.linalg.solve(M, D), np.linalg.inv(M)
    E = expm(np.block([[A * h, Minv * h], [np.zeros((3, 6))]]))
    return E[:3, :3], E[:3, 3:]


def _run(design, M, D, nu_c, T, h, disturbance=np.zeros(3), nu0=np.zeros(3), loop=None):
    """The loop on the linear plant M nu_dot + D nu = tau + disturbance, constant command nu_c."""
    Phi, Gamma = _zoh(np.asarray(M, float), np.asarray(D, float), h)
    loop = loop or VelocityLoop(design)
    nu = np.asarray(nu0, float)
    out, forces, integrals = [nu], [], []
    for _ in range(int(round(T / h))):
        tau = loop.force(nu_c, np.zeros(3), nu, 0.0, h)
        nu = Phi @ nu + Gamma @ (tau + disturbance)
        out.append(nu)
        forces.append(tau)
        integrals.append(loop.integral.copy())
    return np.array(out), np.array(forces), np.array(integrals)


def test_p_loop_gives_the_analytic_first_order_error_response():
    """With exact M, D, a constant command (nu_c_dot = 0) and no disturbance, tau = D nu_c + Kp e, so
    M nu_dot = D nu_c + Kp e - D nu, i.e. M e_dot = -(D + Kp) e: e(t) = expm(-M^-1 (D + Kp) t) e(0), per
    axis e^{-(D_ii + Kp_i) t / M_ii} for diagonal M, D. With the force held over h the exact sampled
    response per axis is e_{k+1} = (e^{-a h} - (Kp / D)(1 - e^{-a h})) e_k, a = D / M."""
    wb, h = 0.5, 0.01
    nu_c = np.array([0.3, -0.1, 0.05])
    design = VelocityLoopDesign.from_bandwidth(M_DIAG, D_DIAG, wb, None, 0.0, [1e6] * 3)
    kp = M_DIAG * wb
    nu, _, _ = _run(design, np.diag(M_DIAG), np.diag(D_DIAG), nu_c, 10.0, h)
    e = nu_c - nu
    k = np.arange(len(e))[:, None]
    a = D_DIAG / M_DIAG
    sampled = (np.exp(-a * h) - kp / D_DIAG * (1 - np.exp(-a * h))) ** k * nu_c
    np.testing.assert_allclose(e, sampled, rtol=1e-9, atol=1e-13)
    continuous = np.exp(-(D_DIAG + kp) / M_DIAG * k * h) * nu_c  # the limit h -> 0
    np.testing.assert_allclose(e, continuous, atol=0.01 * np.abs(nu_c).max())

    # full M and D: the matrix exponential, rate -M^-1 (D + Kp)
    design = VelocityLoopDesign.from_bandwidth(M_FULL, D_FULL, wb, None, 0.0, [1e6] * 3)
    nu, _, _ = _run(design, M_FULL, D_FULL, nu_c, 10.0, 1e-3)
    rate = -np.linalg.solve(M_FULL, D_FULL + np.diag(np.diag(M_FULL) * wb))
    for i in (1000, 5000, 10000):
        np.testing.assert_allclose(nu_c - nu[i], expm(rate * i * 1e-3) @ nu_c, atol=2e-4 * np.abs(nu_c).max())


def test_pi_loop_removes_a_constant_force_disturbance():
    h, f = 0.02, np.array([0.5, -0.3, 0.1])
    nu_c = np.array([0.2, 0.05, 0.0])
    p_only = VelocityLoopDesign.from_bandwidth(M_FULL, D_FULL, 2.0, None, 0.0, [1e6] * 3)
    nu, _, _ = _run(p_only, M_FULL, D_FULL, nu_c, 60.0, h, disturbance=f)
    # P: steady state (D + Kp) e = -f  (from M nu_dot = D nu_c + Kp e - D nu + f = 0)
    e_ss = -np.linalg.solve(D_FULL + np.diag(p_only.kp), f)
    np.testing.assert_allclose(nu_c - nu[-1], e_ss, rtol=1e-6)
    assert np.abs(e_ss).max() > 1e-3
    pi = VelocityLoopDesign.from_bandwidth(M_FULL, D_FULL, 2.0, 2.0, 0.0, [1e6] * 3)
    nu, _, integ = _run(pi, M_FULL, D_FULL, nu_c, 60.0, h, disturbance=f)
    assert np.abs(nu_c - nu[-1]).max() < 1e-8
    # at rest the integrator supplies the disturbance: Ki int e = -f
    np.testing.assert_allclose(pi.ki * integ[-1], -f, rtol=1e-6)


class _NoAntiWindup(VelocityLoop):
    """The same law integrating always (no conditional integration), written out independently."""

    def force(self, nu_c, nu_c_dot, nu, psi, h):
        d = self.design
        e = np.asarray(nu_c, float) - np.asarray(nu, float)
        tau = d.M @ nu_c_dot + d.D @ nu_c + d.kp * e + d.ki * self.integral
        self.integral = self.integral + e * h
        return np.clip(tau, -d.force_max, d.force_max)


def test_anti_windup_freezes_the_integrator_in_saturation():
    h = 0.02
    fmax = np.array([2.0, 1.5, 1.0])
    design = VelocityLoopDesign.from_bandwidth(M_DIAG, D_DIAG, 2.0, 1.0, 0.0, fmax)
    nu_c = np.array([1.0, 0.8, 0.5])  # needs D nu_c = 0.72, 0.69, 0.95 at rest: reachable, but saturates on the way
    nu, tau, integ = _run(design, np.diag(M_DIAG), np.diag(D_DIAG), nu_c, 300.0, h)
    saturated = np.abs(tau) >= fmax - 1e-12
    assert saturated[0].all()  # the step saturates every axis
    e = nu_c - nu[:-1]
    frozen = saturated & (np.sign(tau) == np.sign(e))
    # while the force is cut and the error pushes further into the limit, the integrator stays put
    step = np.diff(np.vstack([np.zeros(3), integ]), axis=0)
    assert np.all(step[frozen] == 0.0) and frozen.sum() > 100
    np.testing.assert_allclose(step[~frozen], (e * h)[~frozen], rtol=1e-12, atol=1e-20)
    wind, _, integ_w = _run(design, np.diag(M_DIAG), np.diag(D_DIAG), nu_c, 300.0, h, loop=_NoAntiWindup(design))
    overshoot = (nu - nu_c).max(axis=0) / nu_c
    overshoot_w = (wind - nu_c).max(axis=0) / nu_c
    assert np.all(overshoot_w > overshoot + 0.05)  # windup overshoots more
    assert np.all(np.abs(integ_w).max(axis=0) > 2 * np.abs(integ).max(axis=0))
    np.testing.assert_allclose(nu[-1], nu_c, atol=1e-6)  # both end at the command
    np.testing.assert_allclose(wind[-1], nu_c, atol=1e-3)


@pytest.mark.parametrize("psi", [0.7, -2.4])
def test_earth_frame_is_the_rotated_body_frame(psi):
    c, s = np.cos(psi), np.sin(psi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    kw = dict(M=M_FULL, D=D_FULL, bandwidth=[1.0, 2.0, 3.0], integral_time=[2.0, 1.0, 0.5],
              derivative_time=0.1, force_max=[1e6] * 3)
    body = VelocityLoop(VelocityLoopDesign.from_bandwidth(**kw))
    earth = VelocityLoop(VelocityLoopDesign.from_bandwidth(**kw, force_frame="earth", velocity_frame="earth"))
    rng = np.random.default_rng(3)
    for _ in range(5):
        nu_c, nu_c_dot, nu = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        eta_dot = R @ nu  # what an earth-frame velocity output reports
        np.testing.assert_allclose(earth.body_velocity(eta_dot, psi), nu, atol=1e-14)
        f_body = body.force(nu_c, nu_c_dot, body.body_velocity(nu, psi), psi, 0.05)
        f_earth = earth.force(nu_c, nu_c_dot, earth.body_velocity(eta_dot, psi), psi, 0.05)
        np.testing.assert_allclose(f_earth, R @ f_body, atol=1e-12)
        np.testing.assert_allclose(earth.integral, body.integral, atol=1e-14)
    # the saturation acts on the earth components
    sat = VelocityLoop(VelocityLoopDesign.from_bandwidth(**{**kw, "force_max": [0.1, 0.1, 0.1]}, force_frame="earth"))
    f = sat.force([2.0, 0.0, 0.0], np.zeros(3), np.zeros(3), psi, 0.05)
    assert np.all(np.abs(f) <= 0.1 + 1e-15) and np.abs(f[:2]).max() == pytest.approx(0.1)


# --------------------------------------------------------------- end to end on the CyberShip II FMU


def _usvx(*args):
    exe = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])
    return subprocess.run(exe + [str(a) for a in args], capture_output=True, text=True, timeout=300)


def _forces_scenario(tmp_path: Path, fmu: Path, edit=None) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / "cosim_vessel_forces.yaml").read_text())
    data["plant"]["fmu"] = str(fmu)
    data["simulation"]["duration"] = 8.0
    data["output"] = {"dir": str(tmp_path / "run"), "plots": False}
    if edit:
        edit(data)
    path = tmp_path / "forces.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_run_force_driven_cybership(vessel_fmu, tmp_path):
    p = _usvx("run", _forces_scenario(tmp_path, vessel_fmu), "--quiet")
    assert p.returncode == 0, p.stderr
    ts = pd.read_parquet(tmp_path / "run" / "timeseries.parquet")
    cols = ["tau_X", "tau_Y", "tau_N", "nu_meas_u", "nu_meas_v", "nu_meas_r"]
    assert set(cols) <= set(ts.columns)
    body = ts.iloc[:-1]  # the last row is the final state (no force decided there)
    assert np.all(np.isfinite(body[cols].to_numpy()))
    # the forces stay within force_max
    force_max = np.array([20.0, 15.0, 5.0])
    assert np.all(np.abs(body[["tau_X", "tau_Y", "tau_N"]].to_numpy()) <= force_max + 1e-12)
    # the measured velocity tracks the commanded one (u, v, r: the command held from each sample)
    cmd = ts[["u", "v", "r"]].to_numpy()[:-1]
    meas = ts[["nu_meas_u", "nu_meas_v", "nu_meas_r"]].to_numpy()[:-1]
    after = ts.t.to_numpy()[:-1] >= 1.0  # after the first second (the start saturates: 0.5 m/s^2 asked)
    err = np.abs(cmd - meas)[after]
    assert np.all(err.max(axis=0) < [0.01, 0.01, 0.025])  # seen: 0.0045, 0.0035, 0.012
    rms_cmd = np.sqrt((cmd[after] ** 2).mean(axis=0))
    assert np.all(rms_cmd > 0.05)  # it did move on every axis
    assert np.all(np.sqrt((err ** 2).mean(axis=0)) < 0.05 * rms_cmd)  # seen: 0.5 %, 0.9 %, 2.3 %
    # nu_meas is the FMU's own body velocity at each sample (body frame outputs, read as they are)
    np.testing.assert_allclose(meas, ts[["fmu_u", "fmu_v", "fmu_r"]].to_numpy()[:-1], atol=1e-12)


def test_velocity_loop_without_M_exits_2(vessel_fmu, tmp_path):
    path = _forces_scenario(tmp_path, vessel_fmu, lambda d: d["plant"]["velocity_loop"].pop("M"))
    p = _usvx("run", path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "plant.velocity_loop.M: missing" in p.stderr and "usvx identify" in p.stderr
    assert not (tmp_path / "run").exists()


def test_velocity_loop_on_the_velocity_input_fmu_exits_2(vessel_fmu, tmp_path):
    def velocity_fmu(d):
        d["plant"]["parameters"]["force_input"] = False
        d["plant"]["velocity_loop"]["forces"] = {"X": "u_ref", "Y": "v_ref", "N": "r_ref"}

    p = _usvx("run", _forces_scenario(tmp_path, vessel_fmu, velocity_fmu))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "plant.velocity_loop.forces.X" in p.stderr and "m/s" in p.stderr
    assert not (tmp_path / "run").exists()


def test_the_slew_limit_bounds_each_change_and_freezes_the_integrator():
    """force_rate_max: every step's force differs from the last by at most rate h (force frame); while
    the limit cuts, the integrator does not integrate (conditional integration, as for saturation)."""
    M, D = np.diag([10.0, 20.0, 2.0]), np.diag([1.0, 2.0, 0.5])
    rate, h = np.array([5.0, 5.0, 1.0]), 0.05
    design = VelocityLoopDesign.from_bandwidth(M, D, 2.0, 1.0, 0.0, [1e3, 1e3, 1e3], force_rate_max=rate)
    loop = VelocityLoop(design)
    prev = np.zeros(3)
    for k in range(40):  # a step command far beyond what the slew limit allows within these 2 s
        tau = loop.force(np.array([1.0, -1.0, 0.5]), np.zeros(3), np.zeros(3), 0.0, h)
        assert np.all(np.abs(tau - prev) <= rate * h * (1 + 1e-12))
        prev = tau
    assert np.allclose(np.abs(prev), rate * h * 40)  # it slewed at the limit all along
    assert np.allclose(loop.integral, 0.0)  # and never integrated: the error pushed into the limit throughout


@pytest.mark.parametrize("frames", [("body", "body"), ("earth", "earth")])
def test_the_casadi_loop_of_the_controller_fmu_equals_the_numpy_loop(frames):
    """loop_function (what the controller FMU compiles) against VelocityLoop, step by step, through
    saturation, the slew limit and frozen integration: the same formula, two evaluators."""
    from usvx.control.velocity_loop import loop_function

    design = VelocityLoopDesign.from_bandwidth(M_FULL, D_FULL, [5.0, 5.0, 10.0], [0.8, 0.8, 0.4], [0.02, 0.0, 0.01],
                                               [2.0, 1.5, 0.5], *frames, force_rate_max=[20.0, 15.0, 10.0])
    f, loop = loop_function(design), VelocityLoop(design)
    rng = np.random.default_rng(7)
    state, h = np.zeros(9), 0.02
    saturated = 0
    for k in range(300):
        nu_c, nu_c_dot = rng.normal(0, 0.3, 3), rng.normal(0, 0.5, 3)
        meas, psi = rng.normal(0, 0.3, 3), rng.uniform(-np.pi, np.pi)
        expected = loop.force(nu_c, nu_c_dot, loop.body_velocity(meas, psi), psi, h)
        force, state = (np.asarray(x).ravel() for x in f(nu_c, nu_c_dot, meas, psi, h, float(k == 0), state))
        assert np.allclose(force, expected, rtol=0, atol=1e-12)
        assert np.allclose(state, np.concatenate([loop.integral, loop.e_prev, loop.tau_prev]), rtol=0, atol=1e-12)
        saturated += int(np.any(np.abs(expected) >= design.force_max - 1e-12))
    assert saturated > 20  # the limits were exercised
