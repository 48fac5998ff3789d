"""`usvx identify` (docs/method.md section 6.6): the least-squares fit of M nu_dot + D nu = tau + b on
data from a known linear model, and the step experiments on the force-driven CyberShip II FMU."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from conftest import console_script
from usvx.control.identify import StepRecord, fit, judge
from usvx.errors import FieldError

ROOT = Path(__file__).resolve().parents[1]
FIELD = "plant.velocity_loop.identify"

# a full (non-symmetric) inertia and damping, and a bias, for the synthetic data
M_FULL = np.array([[25.0, 0.8, -0.5], [0.3, 34.0, 1.2], [-0.2, 1.1, 2.8]])
D_FULL = np.array([[0.9, 0.05, -0.1], [0.02, 1.2, 0.15], [0.03, -0.1, 1.9]])
B = np.array([0.01, -0.02, 0.004])
AMP = np.array([0.2, 0.2, 0.05])


def _simulate(M, D, b, force, t, nu0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """nu(t) of M nu_dot + D nu = force + b (constant force) by scipy's solve_ivp (tight tolerances)."""
    Minv = np.linalg.inv(M)
    sol = solve_ivp(lambda _t, nu: Minv @ (force + b - D @ nu), (t[0], t[-1]), np.asarray(nu0, float), t_eval=t,
                    method="DOP853", rtol=1e-12, atol=1e-14)
    assert sol.success
    return sol.y.T


def _records(M, D, b, t, amp=AMP, zero=True) -> list[StepRecord]:
    """The experiments usvx identify runs: zero force, then a step on each body axis."""
    forces = ([np.zeros(3)] if zero else []) + [amp[i] * np.eye(3)[i] for i in range(3)]
    return [StepRecord(t, _simulate(M, D, b, f, t), np.tile(f, (len(t) - 1, 1))) for f in forces]


T = np.linspace(0.0, 60.0, 3001)  # h = 0.02 s


def test_fit_recovers_a_known_full_model_and_bias():
    res = fit(_records(M_FULL, D_FULL, B, T))
    # D and b enter through the exact integral of tau; M through the trapezoidal int nu (error O(h^2))
    np.testing.assert_allclose(res.D, D_FULL, atol=1e-6)
    np.testing.assert_allclose(res.b, B, atol=1e-7)
    np.testing.assert_allclose(res.M, M_FULL, rtol=1e-5, atol=1e-4)
    assert np.all(res.error < 1e-6)
    assert 1 <= res.condition < 100


def test_fit_diagonal_option_on_a_diagonal_model():
    M, D = np.diag([25.8, 33.8, 2.76]), np.diag([0.7225, 0.8612, 1.9])
    diag = fit(_records(M, D, B, T), diagonal=True)
    assert diag.diagonal and np.count_nonzero(diag.M - np.diag(np.diag(diag.M))) == 0
    # the trapezoidal int nu: relative error ~ (h / tau)^2 / 12 = 1.6e-5 for yaw (tau = M_33 / D_33 = 1.45 s)
    np.testing.assert_allclose(np.diag(diag.M), np.diag(M), rtol=1e-4)
    np.testing.assert_allclose(np.diag(diag.D), np.diag(D), rtol=1e-6)
    full = fit(_records(M, D, B, T))  # the full fit finds the zeros off the diagonal
    np.testing.assert_allclose(full.M, M, atol=1e-3)
    np.testing.assert_allclose(full.D, D, atol=1e-6)


def test_noise_is_reported_as_fit_error():
    rng = np.random.default_rng(7)
    clean = _records(M_FULL, D_FULL, B, T)
    errors = []
    for sigma in (1e-4, 1e-3):
        noisy = [StepRecord(r.t, r.nu + rng.normal(0.0, sigma, r.nu.shape), r.tau) for r in clean]
        res = fit(noisy)
        errors.append(res.error)
        assert np.all(res.error > 0)
    assert np.all(errors[1] > errors[0])  # more noise, larger residual
    assert np.all(fit(clean).error < errors[0])


def test_a_constant_velocity_is_a_singular_fit():
    # the plant did not move: the inertia and damping columns are zero
    recs = [StepRecord(T, np.zeros((len(T), 3)), np.tile(AMP[i] * np.eye(3)[i], (len(T) - 1, 1))) for i in range(3)]
    with pytest.raises(FieldError) as err:
        fit(recs)
    assert err.value.field == FIELD and "singular" in str(err.value)


def test_an_axis_not_excited_is_a_singular_fit():
    # the yaw rate never moves (a yaw moment that is not connected): r's columns are zero
    recs = []
    for r in _records(np.diag([25.8, 33.8, 2.76]), np.diag([0.7225, 0.8612, 1.9]), np.zeros(3), T):
        nu = r.nu.copy()
        nu[:, 2] = 0.0
        recs.append(StepRecord(r.t, nu, r.tau))
    with pytest.raises(FieldError, match="ill-conditioned") as err:
        fit(recs)
    assert err.value.field == FIELD


def test_steps_alone_cannot_tell_the_bias_from_the_damping():
    """With one constant force per experiment from rest, nu = (I - e^{At}) D^-1 (f_j + b) and
    int nu = t D^-1 (f_j + b) - D^-1 M (nu - nu_0): every row is a combination of nu - nu_0 and t with a
    per-experiment coefficient, and c_D . D^-1 (f_j + b) = c_b (three equations, four unknowns) always
    has a solution: a null vector of the regressors. The zero-force experiment removes it."""
    with pytest.raises(FieldError):
        fit(_records(M_FULL, D_FULL, B, T, zero=False))
    fit(_records(M_FULL, D_FULL, B, T, zero=True))


# ------------------------------------------------------------------ judging the fit


def test_a_good_fit_draws_no_warning():
    assert judge(fit(_records(M_FULL, D_FULL, B, T))) == []


def test_a_negative_damping_is_named_with_its_axis():
    """Data of a model whose surge damping is negative (it accelerates away): the fit recovers D11 < 0 exactly
    (the data are the model's), and judge names surge and D11, and nothing else."""
    D = D_FULL.copy()
    D[0, 0] = -0.05
    res = fit(_records(M_FULL, D, B, T))
    assert res.D[0, 0] == pytest.approx(-0.05, abs=1e-6)
    (msg,) = judge(res)
    assert msg.startswith("surge (X): the fitted damping D11 = -0.05 is not positive") and "set D there by hand" in msg


def test_a_fit_error_above_the_threshold_names_exactly_the_axes_above_it():
    rng = np.random.default_rng(11)
    noisy = [StepRecord(r.t, r.nu + rng.normal(0.0, [1e-3, 1e-5, 1e-5], r.nu.shape), r.tau)
             for r in _records(M_FULL, D_FULL, B, T)]
    res = fit(noisy)
    threshold = float(np.sort(res.error)[1]) * 0.999  # between the smallest error and the others
    names = ("surge (X)", "sway (Y)", "yaw (N)")
    above = [n for n, e in zip(names, res.error) if e > threshold]
    assert len(above) == 2
    msgs = [m for m in judge(res, max_error=threshold) if "fit error" in m]
    assert [m.split(":")[0] for m in msgs] == above
    assert all(f"is above {threshold:g} (identify.max_fit_error)" in m for m in msgs)
    assert not [m for m in judge(res, max_error=float(res.error.max()) * 1.001) if "fit error" in m]


def test_nearly_dependent_velocities_are_an_ill_conditioned_warning():
    """The yaw rate nearly a multiple of the sway velocity, r = 0.5 v + delta r_true: the scaled regressors'
    condition number grows as 1/delta (1.27e5 at delta = 1e-4); between max_condition and the refusal (1e7)
    the fit is made, with a warning; the same data pass with a higher max_condition."""
    recs = [StepRecord(r.t, np.column_stack([r.nu[:, 0], r.nu[:, 1], 0.5 * r.nu[:, 1] + 1e-4 * r.nu[:, 2]]), r.tau)
            for r in _records(M_FULL, D_FULL, B, T)]
    res = fit(recs)
    assert 1e5 < res.condition < 2e5
    msgs = [m for m in judge(res) if "condition number" in m]
    assert len(msgs) == 1 and msgs[0].startswith("all axes (the full fit's share their regressors): the condition number")
    assert "raise the amplitude or the duration" in msgs[0]
    assert not [m for m in judge(res, max_condition=1e6) if "condition number" in m]


# ------------------------------------------------------------------ on the CyberShip II FMU


def _linear_model(fmu: Path) -> tuple[np.ndarray, np.ndarray]:
    """M = M_RB + M_A and D from the FMU's own parameter start values (Fossen's 3-DOF form)."""
    from fmpy import read_model_description

    p = {v.name: float(v.start) for v in read_model_description(str(fmu)).modelVariables
         if v.causality == "parameter" and v.type == "Real"}
    m, xg = p["m"], p["xg"]
    M = np.array([[m - p["X_udot"], 0, 0], [0, m - p["Y_vdot"], m * xg - p["Y_rdot"]],
                  [0, m * xg - p["N_vdot"], p["Iz"] - p["N_rdot"]]])
    D = np.array([[p["d11"], 0, 0], [0, p["d22"], p["d23"]], [0, p["d32"], p["d33"]]])
    return M, D


def _scenario(tmp_path: Path, fmu: Path, name="s.yaml", **loop) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / "cosim_vessel_forces.yaml").read_text())
    data["plant"]["fmu"] = str(fmu)
    data["plant"]["parameters"]["current_speed"] = 0.0  # the FMU's linear model holds without current
    for key, value in loop.items():
        if value is None:
            data["plant"]["velocity_loop"].pop(key, None)
        else:
            data["plant"]["velocity_loop"][key] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _usvx(*args, cwd=None):
    exe = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])
    return subprocess.run(exe + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=300)


SMALL = [0.02, 0.01, 0.005]


def test_identify_recovers_the_fmu_linear_model(vessel_fmu, tmp_path):
    """The FMU is M nu_dot + C(nu) nu + D nu = tau. C is quadratic in nu, so at the steps' small
    velocities (|u| <= 0.03 m/s, |v| <= 0.012 m/s, |r| <= 0.003 rad/s) it acts like extra linear terms of
    size |C(nu)| ~ (m - Y_vdot) |r| ~ 0.02 kg/s on the damping (the surge row's coefficient of v: the
    force -(m - Y_vdot) v r in the sway step) and correspondingly on M. The tolerances allow those, and
    the second part shows they are C's: halving the amplitudes halves the deviation."""
    scenario = _scenario(tmp_path, vessel_fmu, identify={"amplitude": SMALL, "duration": 60.0})
    out = tmp_path / "md.yaml"
    p = _usvx("identify", scenario, "--out", out, "--strict", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "warning" not in p.stderr and "WARNING" not in out.read_text()  # a good fit: --strict passes
    assert sorted(x.name for x in tmp_path.iterdir()) == ["md.yaml", "s.yaml"]  # nothing else written
    text = out.read_text()
    assert "usvx identify" in text and "fit error" in text and "condition number" in text
    got = yaml.safe_load(text)
    assert set(got) == {"M", "D"}
    M_fit, D_fit = np.asarray(got["M"]), np.asarray(got["D"])
    M, D = _linear_model(vessel_fmu)
    np.testing.assert_allclose(np.diag(M_fit), np.diag(M), rtol=5e-3)
    np.testing.assert_allclose(np.diag(D_fit), np.diag(D), rtol=5e-3)
    assert np.abs(M_fit - M).max() < 0.01 * np.abs(M).max()   # 0.34 kg; seen: 0.14 (M_12)
    assert np.abs(D_fit - D).max() < 0.03                      # seen: 0.013 (D_12)
    errors = re.search(r"fit error .*: X (\S+), Y (\S+), N (\S+)", text).groups()
    assert all(0 < float(e) < 1e-3 for e in errors)

    # in-process, half the amplitudes: the deviation from the linear model halves (it is C's)
    from usvx.studies.identify import identify
    from usvx.spec.scenario import load_scenario

    half = _scenario(tmp_path, vessel_fmu, "half.yaml", identify={"amplitude": [a / 2 for a in SMALL], "duration": 60.0})
    sc, _ = load_scenario(half)
    fit_half = identify(sc).fit
    ratio = np.abs(fit_half.D - D).max() / np.abs(D_fit - D).max()
    assert 0.4 < ratio < 0.6
    ratio = np.abs(fit_half.M - M).max() / np.abs(M_fit - M).max()
    assert 0.4 < ratio < 0.6


def test_identify_diagonal_option_printed_without_out(vessel_fmu, tmp_path):
    scenario = _scenario(tmp_path, vessel_fmu, identify={"amplitude": SMALL, "duration": 30.0})
    p = _usvx("identify", scenario, "--diagonal", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.yaml"]  # printed, nothing written
    got = yaml.safe_load(p.stdout)
    M, D = np.asarray(got["M"]), np.asarray(got["D"])
    assert M.shape == D.shape == (3, 3) and "diagonal" in p.stdout
    assert np.count_nonzero(M - np.diag(np.diag(M))) == 0 and np.count_nonzero(D - np.diag(np.diag(D))) == 0
    # surge is decoupled in the FMU (M_12 = M_13 = 0, D_12 = D_13 = 0): its diagonal fit is the true one
    M_true, D_true = _linear_model(vessel_fmu)
    assert M[0, 0] == pytest.approx(M_true[0, 0], rel=5e-3) and D[0, 0] == pytest.approx(D_true[0, 0], rel=5e-3)


def _line_of(path: Path, key: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), 1) if line.strip().startswith(key))


def test_missing_identify_section_exits_2(vessel_fmu, tmp_path):
    scenario = _scenario(tmp_path, vessel_fmu, identify=None)
    p = _usvx("identify", scenario, "--out", tmp_path / "md.yaml")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert FIELD in p.stderr and "amplitude" in p.stderr
    assert f"{scenario}:{_line_of(scenario, 'velocity_loop:')}" in p.stderr  # its parent's line
    assert not (tmp_path / "md.yaml").exists()


def test_missing_velocity_loop_exits_2(vessel_fmu, tmp_path):
    data = yaml.safe_load((ROOT / "scenarios" / "cosim_vessel_paper.yaml").read_text())
    data["plant"]["fmu"] = str(vessel_fmu)
    path = tmp_path / "paper.yaml"
    path.write_text(yaml.safe_dump(data))
    p = _usvx("identify", path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "plant.velocity_loop: missing" in p.stderr


def test_amplitude_beyond_force_max_exits_2(vessel_fmu, tmp_path):
    scenario = _scenario(tmp_path, vessel_fmu, identify={"amplitude": [30.0, 0.01, 0.01], "duration": 5.0})
    p = _usvx("identify", scenario)
    assert p.returncode == 2 and f"{FIELD}.amplitude" in p.stderr and "force_max" in p.stderr


def test_a_plant_that_ignores_the_forces_is_a_singular_fit(vessel_fmu, tmp_path):
    """force_input left false: the FMU's own controller holds zero velocity and the forces X, Y, N do
    nothing, so the velocity stays constant: exit 2 naming the identify section, no traceback."""
    scenario = _scenario(tmp_path, vessel_fmu, identify={"amplitude": SMALL, "duration": 5.0})
    data = yaml.safe_load(scenario.read_text())
    data["plant"]["parameters"]["force_input"] = False
    scenario.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "md.yaml"
    p = _usvx("identify", scenario, "--out", out)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert f"{FIELD}: the fit of M and D is singular or ill-conditioned" in p.stderr
    assert f"{scenario}:{_line_of(scenario, 'identify:')}" in p.stderr
    assert not out.exists()


def test_a_bad_fit_warns_and_strict_exits_2(vessel_fmu, tmp_path):
    """A plant the linear model cannot describe: a 0.2 m/s current while the yaw step spins the vessel, so the
    current in the body frame (the bias b) changes all the time. The yaw fit error is 0.3 (seen), above
    identify.max_fit_error 0.1: a warning naming yaw, also written above M and D; --strict exits 2 writing
    nothing."""
    scenario = _scenario(tmp_path, vessel_fmu, identify={"amplitude": [0.5, 0.5, 0.02], "duration": 30.0})
    data = yaml.safe_load(scenario.read_text())
    data["plant"]["parameters"]["current_speed"] = 0.2
    scenario.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "md.yaml"
    p = _usvx("identify", scenario, "--out", out, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    warnings = [ln for ln in p.stderr.splitlines() if ln.startswith("warning: ")]
    assert warnings and all("Traceback" not in w for w in warnings)
    yaw = [w for w in warnings if w.startswith("warning: yaw (N): the fit error ")]
    assert len(yaw) == 1 and "is above 0.1 (identify.max_fit_error)" in yaw[0]
    error_n = float(re.search(r"fit error .*: X \S+, Y \S+, N (\S+)", out.read_text())[1])
    assert error_n > 0.1 and f"the fit error {error_n:.3g} is above" in yaw[0]  # the number it judged is the one written
    assert f"#   WARNING: {yaw[0].removeprefix('warning: ')}" in out.read_text().splitlines()
    out.unlink()
    p = _usvx("identify", scenario, "--out", out, "--strict", cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.splitlines()[-1] == (f"error: {scenario}: --strict: the fit drew {len(warnings)} warning(s); "
                                         "nothing was written")
    assert not out.exists()
