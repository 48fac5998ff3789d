"""The controller FMU's tunable parameters (docs/method.md section 7.2, "Tunable parameters").

One export of paper.yaml (2 s, started off the reference so that the weights and the state limits act) with
Q and error_max set from fmpy must equal, to 1e-12, a fresh export of the scenario with those values in it: the
same closed loop (Gauss-Seidel, with the exported plant FMU) gives the same poses, commands and statuses, in
FMI 2.0 and 3.0. The reference is `usvx export-controller` itself, run on the changed scenario: its QP's
numbers and Hessian are compiled in as constants, where the tuned FMU computes them from its parameters.
Values that break the tube's conditions (the tube outside error_max, an empty input set, a terminal set
outside the tightened set, a weight <= 0, a fixed parameter after initialization) are refused with a logged
message naming the parameter, and the previous values are kept: the run then equals the untouched one.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from fmpy.fmi1 import FMICallException

from test_controller_fmu import POSE, Slave, scenario_data, structure

from usvx.experiment.build import build  # noqa: E402
from usvx.export.controller import export_controller  # noqa: E402
from usvx.export.system import export_system  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

DURATION = 2.0
# (Q, error_max): five pairs, each a fresh export; the radius of paper's ball tube is 0.3 m and E_f's extent
# 0.346 m, so error_max stays above 0.65 m
VALUES = [([2.0, 1.0, 1.0], [0.8, 0.8, 0.8]), ([0.5, 0.5, 0.5], [0.7, 2.5, 1.2]), ([10.0, 10.0, 1.0], [2.5, 0.66, 0.9]),
          ([1.0, 3.0, 0.2], [1.0, 1.0, 0.7]), ([0.1, 0.1, 0.1], [3.0, 3.0, 1.5])]
AX = ("x", "y", "psi")


def data_with(Q=None, error_max=None):
    data = scenario_data("paper")
    data["simulation"]["duration"] = DURATION
    data["vessel"]["initial_pose"] = [0.45, -0.35, 0.25]  # e(0) well off 0: the QP's bounds and weights act
    data.pop("output", None)
    if Q is not None:
        data["gains"]["Q"] = Q
    if error_max is not None:
        data["constraints"]["error_max"] = error_max
    return data


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The base system (plant and FMI 2.0 controller), the base FMI 3.0 controller and a fresh FMI 2.0 export
    per pair of VALUES: (folder, fmi3 path, [fresh paths])."""
    root = tmp_path_factory.mktemp("params")
    export_system(build(Scenario.model_validate(data_with())), root / "system")
    fmi3 = export_controller(build(Scenario.model_validate(data_with())), root / "c3.fmu", fmi_version=3)
    fresh = [export_controller(build(Scenario.model_validate(data_with(Q, em))), root / f"fresh{i}.fmu")
             for i, (Q, em) in enumerate(VALUES)]
    return root / "system", fmi3, fresh


def loop(folder, controller, values=None, log=None, midway=None):
    """controller (path) and the exported plant in fmpy, Gauss-Seidel at 0.01 s: (poses, commands, statuses);
    values: parameters set in initialization mode; midway: (step index, {name: value}) set between two steps,
    each expected to be refused."""
    to_ctrl, to_plant, plant_values = structure(folder)
    c = Slave(controller, "controller", log, values=values)
    p = Slave(folder / "plant.fmu", "plant", values=plant_values)
    poses, commands, status = [], [], []
    try:
        for i in range(int(round(DURATION / 0.01))):
            if midway is not None and i == midway[0]:
                for name, v in midway[1].items():
                    before = c.get(name)
                    with pytest.raises(FMICallException):
                        c.set([name], [v])
                    assert c.get(name) == before  # the previous value kept
            c.set([b for _, b in to_ctrl], p.get(*(a for a, _ in to_ctrl)))
            cmd = c.get(*(b for b, _ in to_plant))
            p.set([b for _, b in to_plant], cmd)
            commands.append(cmd)
            c.step(i * 0.01, 0.01)
            p.step(i * 0.01, 0.01)
            status.append(c.get("status")[0])
            poses.append(p.get(*POSE))
    finally:
        c.close()
        p.close()
    return np.array(poses), np.array(commands), np.array(status)


def named(Q, em):
    return {**{f"Q_{a}": q for a, q in zip(AX, Q)}, **{f"error_max_{a}": v for a, v in zip(AX, em)}}


@pytest.mark.parametrize("fmi", [2, 3])
def test_one_export_with_q_and_error_max_set_equals_fresh_exports(exported, fmi):
    folder, fmi3, fresh = exported
    tuned = folder / "controller.fmu" if fmi == 2 else fmi3
    base, _, _ = loop(folder, tuned)
    for (Q, em), path in zip(VALUES, fresh):
        ours = loop(folder, tuned, values=named(Q, em))
        theirs = loop(folder, path)
        for a, b in zip(ours, theirs):
            assert np.abs(a - b).max() <= 1e-12, (Q, em)
        assert np.abs(ours[0] - base).max() > 1e-6, (Q, em)  # the values act on the loop
    print(f"FMI {fmi}: {len(VALUES)} (Q, error_max) pairs equal to fresh exports to 1e-12")


# (parameter, value, what the message must say)
BAD = [("error_max_x", 0.25, "does not fit inside error_max"),            # below the tube's radius 0.3
       ("error_max_y", 0.6, "leaves the tightened state set"),            # 0.3 left, E_f reaches 0.346
       ("P_x", 0.01, "leaves the tightened state set"),                   # E_f's extent sqrt(0.06 / 0.01) = 2.45
       ("velocity_min_u", 5.9, "input set V (-) K Omega is empty for u"),  # above velocity_max - 2 K Omega
       ("velocity_max_r", -0.95, "input set V (-) K Omega is empty for r"),
       ("Q_psi", 0.0, "must be > 0"), ("R_v", -1.0, "must be > 0"), ("error_max_psi", float("nan"), "not finite")]


@pytest.mark.parametrize("fmi", [2, 3])
def test_bad_values_are_refused_logged_and_the_previous_kept(exported, fmi):
    folder, fmi3, _ = exported
    tuned = folder / "controller.fmu" if fmi == 2 else fmi3
    base = loop(folder, tuned)
    log = []
    ours = loop(folder, tuned, log=log, midway=(50, {name: v for name, v, _ in BAD}))
    for a, b in zip(ours, base):
        assert np.array_equal(a, b)  # every value refused: the run is the untouched one, bit for bit
    for name, v, why in BAD:
        assert any(f"{name} = {v:g} refused" in m and why in m and f"keeping {name} =" in m for m in log), (name, log)


def test_the_tube_radius_set_before_initialization_equals_a_fresh_export(exported, tmp_path):
    """tube_radius 0.29 m (fixed: set in initialization mode) against a fresh export with tube.w_max = 0.145,
    whose ball has that radius (w / sqrt(eps (2 lambda - eps)) = 0.145 / 0.5): the tightening of the input set
    and the QP's initial box follow it."""
    folder, _, _ = exported
    data = data_with()
    data["tube"]["w_max"] = 0.145
    exp = build(Scenario.model_validate(data))
    assert exp.problem.tube.halfwidth.tolist() == [0.29] * 3
    fresh = export_controller(exp, tmp_path / "radius.fmu")
    ours, theirs = loop(folder, folder / "controller.fmu", values={"tube_radius": 0.29}), loop(folder, fresh)
    for a, b in zip(ours, theirs):
        assert np.abs(a - b).max() <= 1e-12
    assert np.abs(ours[1] - loop(folder, folder / "controller.fmu")[1]).max() > 0  # the radius acts on the command


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_tube_radius_is_fixed(exported, fmi):
    folder, fmi3, _ = exported
    tuned = folder / "controller.fmu" if fmi == 2 else fmi3
    log = []
    c = Slave(tuned, "c", log, values={"tube_radius": 0.29})  # in initialization mode: taken
    try:
        assert c.get("tube_radius") == [0.29]
        with pytest.raises(FMICallException):
            c.set(["tube_radius"], [0.28])
        assert c.get("tube_radius") == [0.29]
    finally:
        c.close()
    assert any("tube_radius is a fixed parameter" in m for m in log), log
