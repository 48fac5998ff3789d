"""Closed loop with a third-party-exported FMU plant: CyberShip II (pythonfmu) under the tube MPC."""
from pathlib import Path

import numpy as np
import pytest

from usvx import experiment
from usvx.errors import FieldError
from usvx.io import metrics
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]




def _load(name, fmu: Path, **changes) -> Scenario:
    sc = load_model(ROOT / "scenarios" / f"{name}.yaml", Scenario)
    data = sc.model_dump(mode="json")
    data["plant"]["fmu"] = str(fmu)
    for section, values in changes.items():
        data[section].update(values)
    return Scenario.model_validate(data)


@pytest.mark.parametrize("name", ["cosim_vessel_paper", "cosim_vessel_circle"])
def test_tube_mpc_tracks_with_the_dynamic_vessel(vessel_fmu, name):
    exp = experiment.build(_load(name, vessel_fmu))
    res = experiment.run(exp)
    m = metrics.compute(exp, res)
    ts = res.timeseries
    assert res.error is None and m["completed"]
    assert m["constraint_violations"] == 0
    # the ship follows: the error is dominated by the uncompensated current (0.02 m/s / 0.5 1/s = 0.04 m)
    assert max(m["max_abs_error"][:2]) < 0.05
    # The tube is left on the way (README, 'Co-simulation': max ratio 13.3 on the paper's command,
    # 1.25 on the circle): the ship's velocity lag adds lumped w that 'auto', sized for the current
    # alone, does not allow for...
    assert m["w_bound_exceeded"] is True
    assert m["tube_max_ratio"] > 1.2
    # ...but the run ends inside it: at the end only the uncompensated current acts, so e_y settles
    # at V_c / |a_22| = 0.04 m (no integral action), while the box's y half-width is
    # margin (V_c + linearization bound) / |a_22| >= 1.1 x 0.04 m, a ratio just under 1 / 1.1.
    sc = exp.scenario
    current = sc.plant.parameters["current_speed"]
    assert sc.plant.parameters["current_direction"] == pytest.approx(np.pi / 2)  # the drift is along y
    steady = current / abs(sc.gains.Lambda[1])
    assert m["final_error"][1] == pytest.approx(steady, abs=1e-3)
    assert exp.tube.halfwidth[1] >= sc.tube.auto_margin * steady
    assert exp.tube.ratio(np.asarray(m["final_error"])) == pytest.approx(m["final_error"][1] / exp.tube.halfwidth[1], rel=1e-3)
    assert 0.85 < exp.tube.ratio(np.asarray(m["final_error"])) < 1 / sc.tube.auto_margin + 1e-3
    assert m["final_error_in_tube"] is True
    # the extra outputs are logged, and the thrust stays within the limits set in the scenario
    for col in ("fmu_u", "fmu_v", "fmu_r", "fmu_tau_X", "fmu_tau_Y", "fmu_tau_N"):
        assert col in ts.columns
    assert np.nanmax(np.abs(ts.fmu_tau_X)) <= 20.0 + 1e-9 and np.nanmax(np.abs(ts.fmu_tau_Y)) <= 15.0 + 1e-9
    # the ship's velocity follows the commanded one (its low-level controller), with a lag
    lag = np.abs(ts.fmu_u.to_numpy()[:-1] - ts.u.to_numpy()[:-1])
    assert np.nanmax(lag) < 0.1
    # the lumped w the model mismatch causes: at least the current, and more than 'auto' allowed
    assert m["w_max_seen"][1] >= 0.02 - 1e-3
    assert m["w_bound_exceeded"]


def test_lumped_w_estimate_matches_the_drift_at_steady_state(vessel_fmu):
    """Holding station with a current and through-water velocity control: w_y -> current speed."""
    sc = _load("cosim_vessel_paper", vessel_fmu, command={"kind": "setpoint", "pose": [0.0, 0.0, 0.0]})
    exp = experiment.build(sc)
    res = experiment.run(exp)
    ts = res.timeseries
    tail = ts[ts.t > 20.0]
    assert np.allclose(tail.w_y.to_numpy()[:-1], 0.02, atol=1e-3)
    assert np.allclose(tail.w_x.to_numpy()[:-1], 0.0, atol=1e-3)


def test_initial_pose_mismatch_is_an_error(vessel_fmu):
    sc = _load("cosim_vessel_paper", vessel_fmu)
    data = sc.model_dump(mode="json")
    data["plant"]["pose_parameters"] = None
    data["vessel"]["initial_pose"] = [1.0, 0.0, 0.0]
    with pytest.raises(FieldError) as err:
        experiment.build(Scenario.model_validate(data))
    assert err.value.field == "vessel.initial_pose" and "pose_parameters" in str(err.value)


@pytest.mark.parametrize("pose, direction", [([0.03, -0.02, 0.04], 2.0), ([-0.04, 0.045, -0.03], 5.5)])
def test_the_calibrated_tube_holds_on_the_force_driven_vessel_off_the_calibration_seeds(vessel_fmu, pose, direction):
    """cosim_vessel_forces_calibrated.yaml (tube calibrated on seeds 1000-1009, docs/method.md section
    4.5) from a start and current direction not among its calibration draws: the run's w stays
    within the calibrated bound, so the tube holds (Lemma 1: ratio <= 1) and no constraint is
    violated. An empirical bound: this checks it on two more runs (the README's 50-run sweep on more)."""
    sc = _load("cosim_vessel_forces_calibrated", vessel_fmu, vessel={"initial_pose": pose})
    sc.plant.parameters["current_direction"] = direction
    exp = experiment.build(Scenario.model_validate(sc.model_dump(mode="json")))
    try:
        res = experiment.run(exp)
        m = metrics.compute(exp, res)
    finally:
        exp.close()
    assert res.error is None and m["completed"]
    assert m["w_bound_exceeded"] is False
    assert m["tube_max_ratio"] <= 1.0
    assert m["constraint_violations"] == 0
    # the velocity loop drives the FMU's force inputs: the demanded forces are logged and bounded
    tau = res.timeseries[["tau_X", "tau_Y", "tau_N"]].to_numpy()[:-1]
    assert np.all(np.abs(tau) <= np.asarray(sc.plant.velocity_loop.force_max) + 1e-9)
