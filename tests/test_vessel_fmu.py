"""The CyberShip II vessel FMU (fmu/vessel3dof.py, built with fmu/build.py) loaded with fmpy:
interface and validation, rest, velocity steps, thrust saturation against an independent
integration of the equations, drift with a current, and the circle of radius u/r."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import need_module

ROOT = Path(__file__).resolve().parents[1]


need_module("pythonfmu", "pip install -e '.[test]'")
fmpy = need_module("fmpy", "pip install -e '.[test]'")
from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

# CyberShip II, as in fmu/README.md (written out here on purpose, not imported from the model)
M_RB = 23.8
IZ = 1.76
XG = 0.046
XUD, YVD, NRD = -2.0, -10.0, -1.0
D = np.array([[0.7225, 0.0, 0.0], [0.0, 0.8612, 0.1079], [0.0, -0.1052, 1.9]])
MASS = np.array([[M_RB - XUD, 0.0, 0.0], [0.0, M_RB - YVD, M_RB * XG], [0.0, M_RB * XG, IZ - NRD]])
TAU_MAX = np.array([2.0, 1.5, 1.0])
OUTPUTS = ["x", "y", "psi", "u", "v", "r", "u_r", "v_r", "tau_X", "tau_Y", "tau_N"]


@pytest.fixture(scope="module")
def fmu_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmu")
    res = subprocess.run([sys.executable, str(ROOT / "fmu" / "build.py"), str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    path = out / "Vessel3DOF.fmu"
    assert path.is_file() and res.stdout.strip() == str(path)
    return path


@pytest.fixture(scope="module")
def fmu(fmu_file, tmp_path_factory):
    md = read_model_description(str(fmu_file))
    return md, extract(str(fmu_file), unzipdir=str(tmp_path_factory.mktemp("unzipped")))


def simulate(fmu, t_end: float, dt: float = 0.05, **values) -> dict:
    """Run the FMU with constant parameters/inputs `values`; outputs sampled every dt (row 0: t = 0)."""
    md, unzipped = fmu
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="vessel")
    slave.instantiate()
    try:
        slave.setupExperiment(startTime=0.0)
        booleans = {k: v for k, v in values.items() if isinstance(v, bool)}
        reals = {k: float(v) for k, v in values.items() if not isinstance(v, bool)}
        if booleans:
            slave.setBoolean([vr[k] for k in booleans], list(booleans.values()))
        if reals:
            slave.setReal([vr[k] for k in reals], list(reals.values()))
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        refs = [vr[k] for k in OUTPUTS]
        n = int(round(t_end / dt))
        rows = [slave.getReal(refs)]
        for i in range(n):
            slave.doStep(currentCommunicationPoint=i * dt, communicationStepSize=dt)  # raises on an error
            rows.append(slave.getReal(refs))
        slave.terminate()
    finally:
        slave.freeInstance()
    data = np.array(rows)
    res = {k: data[:, j] for j, k in enumerate(OUTPUTS)}
    res["t"] = dt * np.arange(n + 1)
    return res


def coriolis_damping(nu):
    """(C_RB(nu) + C_A(nu) + D) nu, Fossen's 3-DOF matrices."""
    u, v, r = nu
    m = M_RB
    c_rb = np.array([[0, 0, -m * (XG * r + v)], [0, 0, m * u], [m * (XG * r + v), -m * u, 0]])
    c_a = np.array([[0, 0, YVD * v], [0, 0, -XUD * u], [-YVD * v, XUD * u, 0]])
    return (c_rb + c_a + D) @ nu


def test_interface_and_validation(fmu_file):
    assert validate_fmu(str(fmu_file)) == []
    md = read_model_description(str(fmu_file))
    assert md.fmiVersion == "2.0" and md.coSimulation.modelIdentifier == "Vessel3DOF"
    var = {v.name: v for v in md.modelVariables}
    expected = {"u_ref": ("input", "m/s"), "v_ref": ("input", "m/s"), "r_ref": ("input", "rad/s"),
                "x": ("output", "m"), "y": ("output", "m"), "psi": ("output", "rad"),
                "u": ("output", "m/s"), "v": ("output", "m/s"), "r": ("output", "rad/s"),
                "u_r": ("output", "m/s"), "v_r": ("output", "m/s"),
                "tau_X": ("output", "N"), "tau_Y": ("output", "N"), "tau_N": ("output", "N.m"),
                "x0": ("parameter", "m"), "psi0": ("parameter", "rad"), "r0": ("parameter", "rad/s"),
                "tau_max_X": ("parameter", "N"), "tau_max_N": ("parameter", "N.m"),
                "Kp_u": ("parameter", "1/s"), "Ki_r": ("parameter", "1/s2"), "K_aw": ("parameter", "1/s"),
                "current_speed": ("parameter", "m/s"), "current_direction": ("parameter", "rad"),
                "max_step": ("parameter", "s"), "m": ("parameter", "kg"), "d33": ("parameter", "kg.m2/s")}
    for name, (causality, unit) in expected.items():
        assert var[name].causality == causality and var[name].unit == unit, name
    assert var["track_ground_velocity"].type == "Boolean"
    assert var["force_input"].type == "Boolean" and var["force_input"].variability == "fixed"
    # the velocity commands, and the forces used with force_input = true
    assert {v.name for v in md.modelVariables if v.causality == "input"} == {"u_ref", "v_ref", "r_ref", "X", "Y", "N"}
    assert [(var[n].unit) for n in ("X", "Y", "N")] == ["N", "N", "N.m"]
    assert {v.name for v in md.modelVariables if v.causality == "output"} == set(OUTPUTS)
    assert all(v.description for v in md.modelVariables)
    assert float(var["m"].start) == 23.8 and float(var["tau_max_Y"].start) == 1.5


def test_rest_stays_at_rest(fmu):
    res = simulate(fmu, 5.0, x0=1.0, y0=-2.0, psi0=0.7)
    assert res["x"][0] == 1.0 and res["y"][0] == -2.0 and res["psi"][0] == 0.7
    assert np.all(res["x"] == 1.0) and np.all(res["y"] == -2.0) and np.all(res["psi"] == 0.7)
    for k in ["u", "v", "r", "tau_X", "tau_Y", "tau_N"]:
        assert np.all(res[k] == 0.0), k


def test_surge_step_tracks_within_limits(fmu):
    res = simulate(fmu, 6.0, u_ref=0.1)
    after = res["t"] >= 3.0
    assert np.all(np.abs(res["u"][after] - 0.1) <= 0.03 * 0.1)
    assert np.max(res["u"]) <= 0.1 * 1.05  # small overshoot after the saturated start
    assert np.max(np.abs(res["v"])) < 1e-12 and np.max(np.abs(res["r"])) < 1e-12
    assert np.all(np.abs(res["tau_X"]) <= TAU_MAX[0] + 1e-12)
    assert res["tau_X"][0] == TAU_MAX[0]  # the step saturates at first
    # steady state: tau = D nu
    assert res["tau_X"][-1] == pytest.approx(D[0, 0] * 0.1, rel=1e-3)


def test_small_steps_settle_in_about_a_second(fmu):
    """Unsaturated steps on a moving vessel: the velocity loop (wn = 6 rad/s, zeta = 1) settles in ~1 s."""
    u0, r0 = 0.2, 0.05
    res = simulate(fmu, 3.0, dt=0.02, u0=u0, r0=r0, u_ref=u0 + 0.004, v_ref=0.0015, r_ref=r0 + 0.008)
    for k in ["tau_X", "tau_Y", "tau_N"]:
        assert np.all(np.abs(res[k]) < TAU_MAX[["tau_X", "tau_Y", "tau_N"].index(k)]), k
    settled = res["t"] >= 1.2
    assert np.all(np.abs(res["u"][settled] - (u0 + 0.004)) <= 0.05 * 0.004)
    assert np.all(np.abs(res["v"][settled] - 0.0015) <= 0.05 * 0.0015)
    assert np.all(np.abs(res["r"][settled] - (r0 + 0.008)) <= 0.05 * 0.008)


def test_saturated_surge_follows_the_saturated_dynamics(fmu):
    res = simulate(fmu, 20.0, dt=0.1, u_ref=5.0)
    assert np.all(res["tau_X"] == TAU_MAX[0])
    # (m - X_udot) u_dot + d11 u = tau_max, from rest
    m11 = MASS[0, 0]
    u = TAU_MAX[0] / D[0, 0] * (1.0 - np.exp(-D[0, 0] / m11 * res["t"]))
    assert np.max(np.abs(res["u"] - u)) < 1e-8
    x = TAU_MAX[0] / D[0, 0] * (res["t"] - m11 / D[0, 0] * (1.0 - np.exp(-D[0, 0] / m11 * res["t"])))
    assert np.max(np.abs(res["x"] - x)) < 1e-8
    # the steady state tau_max = d11 u, reached with a smaller time constant (bigger damping)
    res = simulate(fmu, 20.0, dt=0.1, u_ref=5.0, d11=20.0)
    assert np.all(res["tau_X"] == TAU_MAX[0])
    assert res["u"][-1] == pytest.approx(TAU_MAX[0] / 20.0, rel=1e-6)


def test_all_axes_saturated_with_current_match_an_independent_integration(fmu):
    """Every axis at its limit, a current: the FMU against scipy on the relative-velocity form
    M nu_r_dot + C(nu_r) nu_r + D nu_r = tau, eta_dot = R(psi) nu_r + v_c (earth-frame current)."""
    vc, beta, psi0 = 0.15, 2.0, 0.4
    res = simulate(fmu, 8.0, dt=0.1, u_ref=3.0, v_ref=2.0, r_ref=2.0, psi0=psi0,
                   current_speed=vc, current_direction=beta)
    tau = TAU_MAX
    np.testing.assert_array_equal(np.c_[res["tau_X"], res["tau_Y"], res["tau_N"]], np.tile(tau, (len(res["t"]), 1)))
    minv = np.linalg.inv(MASS)
    vc_earth = vc * np.array([math.cos(beta), math.sin(beta)])

    def rhs(_, s):
        psi, nu_r = s[2], s[3:]
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        return np.r_[rot @ nu_r[:2] + vc_earth, nu_r[2], minv @ (tau - coriolis_damping(nu_r))]

    nu_c0 = vc * np.array([math.cos(beta - psi0), math.sin(beta - psi0)])
    sol = solve_ivp(rhs, (0, 8.0), np.r_[0.0, 0.0, psi0, -nu_c0, 0.0], t_eval=res["t"], rtol=1e-11, atol=1e-12)
    x, y, psi, ur, vr, r = sol.y
    for name, ref in [("x", x), ("y", y), ("psi", psi), ("u_r", ur), ("v_r", vr), ("r", r)]:
        assert np.max(np.abs(res[name] - ref)) < 1e-7, name
    nu_c = vc * np.c_[np.cos(beta - psi), np.sin(beta - psi)]
    assert np.max(np.abs(res["u"] - (ur + nu_c[:, 0]))) < 1e-7
    assert np.max(np.abs(res["v"] - (vr + nu_c[:, 1]))) < 1e-7
    assert abs(res["r"][-1]) > 0.3  # a real manoeuvre: the Coriolis terms matter


def test_current_with_zero_commands_drifts_with_the_current(fmu):
    vc, beta = 0.2, math.radians(60)
    res = simulate(fmu, 25.0, dt=0.1, psi0=0.3, current_speed=vc, current_direction=beta)
    late = res["t"] >= 15.0
    t = res["t"][late]
    vx = np.polyfit(t, res["x"][late], 1)[0]
    vy = np.polyfit(t, res["y"][late], 1)[0]
    assert vx == pytest.approx(vc * math.cos(beta), rel=0.01)
    assert vy == pytest.approx(vc * math.sin(beta), rel=0.01)
    assert np.max(np.abs(res["u_r"][late])) < 2e-3 and np.max(np.abs(res["v_r"][late])) < 2e-3
    assert np.max(np.abs(res["r"][late])) < 1e-3
    for k in ["tau_X", "tau_Y", "tau_N"]:
        assert np.max(np.abs(res[k])) <= TAU_MAX[["tau_X", "tau_Y", "tau_N"].index(k)] + 1e-12
    # over-ground tracking holds station against the same current instead
    res = simulate(fmu, 25.0, dt=0.1, psi0=0.3, current_speed=vc, current_direction=beta, track_ground_velocity=True)
    assert np.max(np.hypot(res["x"], res["y"])) < 0.05
    assert abs(res["u"][-1]) < 1e-4 and abs(res["v"][-1]) < 1e-4


def test_constant_u_and_r_give_a_circle_of_radius_u_over_r(fmu):
    u, r = 0.2, 0.1
    res = simulate(fmu, 20.0 + 2 * math.pi / r, dt=0.1, u_ref=u, r_ref=r, psi0=-0.5, x0=3.0)
    late = res["t"] >= 20.0
    assert np.max(np.abs(res["u"][late] - u)) < 1e-4 and np.max(np.abs(res["r"][late] - r)) < 1e-4
    assert np.max(np.abs(res["v"][late])) < 1e-4
    x, y = res["x"][late], res["y"][late]
    # algebraic circle fit: x^2 + y^2 = 2 a x + 2 b y + c
    A = np.c_[2 * x, 2 * y, np.ones_like(x)]
    a, b, c = np.linalg.lstsq(A, x ** 2 + y ** 2, rcond=None)[0]
    radius = math.sqrt(c + a * a + b * b)
    assert radius == pytest.approx(u / r, rel=1e-3)
    assert np.max(np.abs(np.hypot(x - a, y - b) - radius)) < 1e-3
    assert res["psi"][-1] - res["psi"][0] > 2 * math.pi  # heading is continuous, not wrapped


def test_communication_step_does_not_change_the_result(fmu):
    """RK4 substeps of at most max_step inside each doStep: 0.1 s and 0.01 s steps agree."""
    kw = dict(u_ref=0.3, v_ref=-0.05, r_ref=0.2, current_speed=0.1, current_direction=1.0)
    coarse = simulate(fmu, 4.0, dt=0.1, **kw)
    fine = simulate(fmu, 4.0, dt=0.01, **kw)
    for k in ["x", "y", "psi", "u", "v", "r"]:
        np.testing.assert_allclose(coarse[k], fine[k][::10], atol=1e-9, rtol=0)
    odd = simulate(fmu, 4.0, dt=0.1, max_step=0.0035, **kw)  # 29 substeps of 0.00345 s
    for k in ["x", "y", "psi", "u", "v", "r"]:
        np.testing.assert_allclose(coarse[k], odd[k], atol=1e-6, rtol=0)
