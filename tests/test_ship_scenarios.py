"""controller.model: dynamic from a scenario file (docs/method.md section 10): the force-driven CyberShip II
FMU under the ship MPC, checked against the FMU's own model (the current's force the bias observer must
find), and every bad input of the dynamic model named in one line with its field."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import usvx_in_process
from usvx import experiment
from usvx.io import metrics
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "cosim_vessel_dynamic.yaml"


def _scenario(fmu) -> Scenario:
    data = load_model(SCENARIO, Scenario).model_dump(mode="json")
    data["plant"]["fmu"] = str(fmu)
    return Scenario.model_validate(data)


@pytest.fixture(scope="module")
def run(vessel_fmu):
    exp = experiment.build(_scenario(vessel_fmu))
    res = experiment.run(exp)
    return exp, res, metrics.compute(exp, res)


def test_the_ship_mpc_holds_every_limit_on_the_force_driven_fmu(run):
    exp, res, m = run
    ts = res.timeseries
    assert res.error is None and m["completed"]
    assert set(ts["qp_status"][:-1]) == {"ok"}  # every QP solved: no fallback
    assert m["constraint_violations"] == 0
    assert m["tube_max_ratio"] <= 1.0  # the measured deviation stayed in the (given) box around the plan
    fmax = np.asarray(exp.scenario.plant.velocity_loop.force_max)
    sent = ts[["tau_X", "tau_Y", "tau_N"]].to_numpy()[:-1]
    assert np.all(np.abs(sent) <= fmax + 1e-9)
    assert np.max(np.abs(m["max_abs_error"])) < 0.02


def test_the_bias_observer_finds_the_force_of_the_fmus_current(run):
    """The FMU's current (0.02 m/s towards +y) acts on the hull as D nu_c - C(nu_c) nu_c in the body frame at
    rest over ground (fmu/vessel3dof.py: the model is written in nu_r = nu - nu_c); at the final heading
    pi/4, nu_c = 0.02 [cos(pi/2 - pi/4), sin(pi/2 - pi/4), 0]."""
    exp, res, _ = run
    ts = res.timeseries
    b_hat = ts[["bhat_X", "bhat_Y", "bhat_N"]].to_numpy()[-2]
    vl = exp.scenario.plant.velocity_loop
    M, D = np.asarray(vl.M), np.asarray(vl.D)
    psi = float(ts["psi"].iloc[-1])
    uc, vc = 0.02 * np.cos(np.pi / 2 - psi), 0.02 * np.sin(np.pi / 2 - psi)
    nu_c = np.array([uc, vc, 0.0])
    a = M[1, 1] * vc
    coriolis = np.array([0.0, 0.0, a * uc - M[0, 0] * uc * vc])
    expected = D @ nu_c - coriolis
    assert np.allclose(b_hat, expected, rtol=0.05, atol=2e-4)


def _bad(tmp_path, change) -> str:
    data = yaml.safe_load(SCENARIO.read_text())
    data["plant"]["fmu"] = str(tmp_path / "absent.fmu")  # every check below comes before the plant is loaded
    change(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    res = usvx_in_process("validate", path, cwd=tmp_path)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def _set(path, value):
    def change(data):
        node = data
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    return change


@pytest.mark.parametrize("path,value,field,words", [
    (("plant", "velocity_loop", "M"), [[25.8, 0, 0], [0, 33.8, 40.0], [0, 40.0, 2.76]], "plant.velocity_loop.M",
     "positive definite"),
    (("plant", "velocity_loop", "D"), [-0.7, 0.9, 1.9], "plant.velocity_loop.D", "not stable at rest"),
    (("filter", "order"), 2, "filter.order", "3 or 4"),
    (("controller", "kind"), "nominal", "controller.kind", "only 'tube' and 'offset_free'"),
    (("dynamics", "observer_bandwidth"), None, "dynamics.observer_bandwidth", "missing"),
    (("constraints", "velocity_bounds_on"), "deviation", "constraints.velocity_bounds_on", "'absolute'"),
    (("filter", "wn"), 5.0, "filter.wn", "on axis"),  # the reference asks more force or rate than the actuators have
    (("dynamics", "tube"), [0.02] * 6 + [50.0, 50.0, 20.0], "dynamics.tube", "is empty (by"),
])
def test_a_bad_dynamic_model_is_refused_naming_its_field(tmp_path, path, value, field, words):
    line = _bad(tmp_path, _set(path, value))
    assert f": {field}: " in line and words in line, line
    assert "bad.yaml:" in line


def test_the_dynamic_model_needs_force_inputs_and_its_section(tmp_path):
    def builtin(data):
        data["plant"] = {"kind": "builtin"}
    line = _bad(tmp_path, builtin)
    assert ": controller.model: " in line and "force inputs" in line, line
    line = _bad(tmp_path, lambda data: data.pop("dynamics"))
    assert ": dynamics: " in line and "missing" in line, line


def test_the_dynamic_model_is_not_exported_as_a_controller_fmu(tmp_path):
    res = usvx_in_process("export-controller", SCENARIO, "--out", tmp_path / "c.fmu", cwd=tmp_path)
    assert res.returncode == 2 and ": controller.model: " in res.stderr and "kinematic" in res.stderr, res.stderr
    assert not (tmp_path / "c.fmu").exists()


# the closed loop of the ship model creates the marker as it starts sample `at` (ShipController.decide wrapped):
# the event the stop test waits for, not a fixed sleep
_SHIP_MARKER = """
import sys
from pathlib import Path
from usvx.control.ship_mpc import ShipController
marker, at = Path(sys.argv.pop(1)), int(sys.argv.pop(1))
decide = ShipController.decide
def marking(self, k, eta, nu):
    if k == at:
        marker.touch()
    return decide(self, k, eta, nu)
ShipController.decide = marking
from usvx.cli import app
app()
"""


def test_a_stopped_ship_run_keeps_every_sample_it_computed(vessel_fmu, tmp_path):
    """SIGTERM in the middle of a controller.model: dynamic run: exit 143, the partial run in place marked
    stopped, each sample (pose and commanded force) equal to an uninterrupted run of that length to 1e-12."""
    import json
    import signal
    import subprocess
    import sys

    import pandas as pd

    from conftest import wait_for

    data = yaml.safe_load(SCENARIO.read_text())
    data["plant"]["fmu"] = str(vessel_fmu)
    data["simulation"]["duration"] = 600.0  # far longer than the test waits
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out, marker = tmp_path / "X", tmp_path / "in-the-loop"
    proc = subprocess.Popen([sys.executable, "-c", _SHIP_MARKER, str(marker), "20", "run", str(path), "--out", str(out),
                             "--no-plots", "-q"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for("the ship run reached sample 20 of its loop", marker.exists, proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143 and "Traceback" not in err, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and m["stopped_by"] == "SIGTERM", m
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert ts.qp_status.iloc[-1] == "end" and 21 < len(ts) < 6001
    data["simulation"]["duration"] = (len(ts) - 1) * data["mpc"]["dt"]
    quiet = experiment.run(experiment.build(Scenario.model_validate(data))).timeseries
    assert len(quiet) == len(ts)
    for col in ("x", "y", "psi", "tauc_X", "tauc_Y", "tauc_N", "bhat_X"):
        np.testing.assert_allclose(ts[col].to_numpy(), quiet[col].to_numpy(), rtol=0, atol=1e-12, err_msg=col)


def test_kind_tube_runs_the_dynamic_model_without_the_bias_observer_and_keeps_the_currents_offset(run, vessel_fmu):
    """controller.kind picks the observer (docs/method.md section 10.7): 'tube' estimates nothing, so the FMU's
    constant current leaves a steady offset; 'offset_free' (the shipped file) cancels its estimate and, the
    bias being constant, removes the offset (the offset-free property of a constant-disturbance estimate)."""
    data = _scenario(vessel_fmu).model_dump(mode="json")
    data["controller"]["kind"] = "tube"
    exp = experiment.build(Scenario.model_validate(data))
    res = experiment.run(exp)
    bhat = res.timeseries[["bhat_X", "bhat_Y", "bhat_N"]].to_numpy()
    assert np.all(bhat[:-1] == 0.0)
    without = np.hypot(*res.timeseries[["e_x", "e_y"]].to_numpy()[-1])
    with_observer = np.hypot(*run[1].timeseries[["e_x", "e_y"]].to_numpy()[-1])
    assert without > 1e-4, without  # the current's force (0.86 kg/s x 0.02 m/s) is not cancelled
    assert with_observer < without / 100, (with_observer, without)


def test_calibrate_sizes_the_dynamic_models_tube_from_the_deviations_it_saw(vessel_fmu, tmp_path):
    """`usvx calibrate` of a controller.model: dynamic scenario writes dynamics.tube: margin times the largest
    deviation from the plan per component, which separate `usvx run`s of the same two points reproduce, and
    with which those runs stay within the tube (ratio <= 1), as the calibration claims."""
    data = yaml.safe_load(SCENARIO.read_text())
    data["plant"]["fmu"] = str(vessel_fmu)
    data["simulation"]["duration"] = 6.0
    poses = [[0.0, 0.0, 0.0], [0.05, -0.04, 0.03]]
    data["calibration"] = {"axes": {"vessel.initial_pose": poses}, "margin": 1.5, "rounds": 3}
    src = tmp_path / "s.yaml"
    src.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "cal.yaml"
    res = usvx_in_process("calibrate", src, "--out", out, "-q", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    tube = yaml.safe_load(out.read_text())["dynamics"]["tube"]
    assert "dynamics.tube = 1.5 x the largest deviation" in out.read_text()
    seen, ratios = np.zeros(9), []
    for i, pose in enumerate(poses):
        one = dict(yaml.safe_load(out.read_text()), vessel={"initial_pose": pose})
        path = tmp_path / f"p{i}.yaml"
        path.write_text(yaml.safe_dump(one, sort_keys=False))
        r = usvx_in_process("run", path, "--out", tmp_path / f"run{i}", "-q", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        m = yaml.safe_load((tmp_path / f"run{i}" / "metrics.json").read_text())
        seen = np.maximum(seen, m["deviation_max_seen"])
        ratios.append(m["tube_max_ratio"])
    assert np.allclose(tube, 1.5 * seen, rtol=1e-3), (tube, seen)  # rounded up to 4 digits
    assert np.all(np.asarray(tube) >= 1.5 * seen * (1 - 1e-12))
    assert max(ratios) <= 1.0, ratios
