"""`usvx export-controller --reference inputs` (docs/method.md section 7.2, "A reference from the master").

The command eta_com is then an FMU input (x_com, y_com, psi_com) that the FMU filters itself, with the
scenario's command filter (usvx.control.reference: the same system and discretization as `usvx run`'s), taken
at each sample and held over the horizon; the FMU then has no end time. Against `usvx run` with the exported
plant FMU, in a Gauss-Seidel fmpy loop at usvx's step: paper.yaml's set point, given as the inputs, must give
usvx's loop to 1e-9 m over twice the exported duration (usvx run of the longer scenario), in FMI 2.0 and 3.0;
the tabulated default reproduces usvx's run over its duration too, and refuses a step past it with a message
that names the option.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from conftest import ROOT
from test_controller_fmu import POSE, Slave, export_cut, structure, usvx

from usvx.experiment.build import build  # noqa: E402
from usvx.experiment.run import run  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

DURATION = 2.0  # exported; the inputs FMU runs twice as long
H = 0.01  # usvx's grid of paper.yaml (dt / substeps)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """export-system of paper.yaml cut to DURATION (plant, tabulated controller) and the controller with
    --reference inputs in FMI 2.0 and 3.0: (folder, {2: path, 3: path}, scenario data)."""
    root = tmp_path_factory.mktemp("reference")
    path, data = export_cut(root, "paper", DURATION)
    inputs = {}
    for fmi in (2, 3):
        inputs[fmi] = root / f"inputs{fmi}.fmu"
        proc = usvx("export-controller", path, "--out", inputs[fmi], "--reference", "inputs", "--fmi", fmi)
        assert proc.returncode == 0, proc.stderr
        assert "the command as inputs x_com, y_com, psi_com, any duration" in proc.stdout
    return root / "system", inputs, data


def usvx_poses(folder, data, duration):
    """`usvx run` of data over duration with the exported plant FMU: the pose at its samples (every dt = 0.1 s)."""
    d = {**data, "simulation": {**data["simulation"], "duration": duration},
         "plant": {"kind": "fmu", "fmu": str(folder / "plant.fmu"), "interface": "cs", "isolation": "none"}}
    res = run(build(Scenario.model_validate(d)))
    assert res.error is None
    return res.timeseries[list(POSE)].to_numpy()


def loop(folder, controller, n, command=None):
    """controller and the exported plant, Gauss-Seidel at H for n steps (command: set as x_com, y_com, psi_com
    before each step): the poses at t = 0, H, ..., n H and the statuses."""
    to_ctrl, to_plant, values = structure(folder)
    c, p = Slave(controller, "controller"), Slave(folder / "plant.fmu", "plant", values=values)
    poses, status = [p.get(*POSE)], []
    try:
        for i in range(n):
            if command is not None:
                c.set(["x_com", "y_com", "psi_com"], command)
            c.set([b for _, b in to_ctrl], p.get(*(a for a, _ in to_ctrl)))
            p.set([b for _, b in to_plant], c.get(*(b for b, _ in to_plant)))
            c.step(i * H, H)
            p.step(i * H, H)
            status.append(c.get("status")[0])
            poses.append(p.get(*POSE))
    finally:
        c.close()
        p.close()
    return np.array(poses), np.array(status)


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_command_as_inputs_reproduces_usvx_run_past_the_exported_duration(exported, fmi):
    folder, inputs, data = exported
    n = int(round(2 * DURATION / H))
    ours, status = loop(folder, inputs[fmi], n, command=data["command"]["pose"])
    theirs = usvx_poses(folder, data, 2 * DURATION)
    ours = ours[::10]  # at the samples
    assert ours.shape == theirs.shape
    dev = np.abs(ours - theirs).max()
    print(f"FMI {fmi} --reference inputs, {2 * DURATION:g} s: largest deviation from usvx run {dev:.3g} m")
    assert dev <= 1e-9
    assert set(status) == {0.0}


def test_the_tabulated_reference_reproduces_usvx_run_and_stops_at_its_duration(exported):
    folder, _, data = exported
    n = int(round(DURATION / H))
    ours, status = loop(folder, folder / "controller.fmu", n)
    theirs = usvx_poses(folder, data, DURATION)
    assert ours[::10].shape == theirs.shape
    assert np.abs(ours[::10] - theirs).max() <= 1e-9
    assert set(status) == {0.0}
    log = []
    c = Slave(folder / "controller.fmu", "c", log)
    try:
        for i in range(n):
            c.step(i * H, H)
        with pytest.raises(FMICallException):
            c.step(n * H, H)
    finally:
        c.close()
    assert any("past the end of the exported reference" in m and "--reference inputs" in m for m in log), log


def test_a_new_command_moves_the_reference(exported):
    """The reference output follows the command set: from the set point to another one, the filter's step
    response toward it (ref_x rises toward the new x_com, never past it with zeta = 0.5 only by its overshoot)."""
    folder, inputs, data = exported
    c = Slave(inputs[2], "c")
    try:
        c.set(["x_com", "y_com", "psi_com"], [-3.0, 1.0, 0.0])
        refs = []
        for i in range(300):
            refs.append(c.get("ref_x", "ref_y", "ref_psi"))
            c.step(i * H, H)
    finally:
        c.close()
    refs = np.array(refs)
    assert refs[0].tolist() == [0.0, 0.0, 0.0]  # the vessel's initial pose (filter.start: vessel)
    assert abs(refs[-1, 0] + 3.0) < 0.1 and abs(refs[-1, 1] - 1.0) < 0.05  # 3 s: about settled (4 / (zeta wn) = 2 s)


def test_an_unknown_reference_is_refused_in_one_line(tmp_path):
    out = tmp_path / "c.fmu"
    proc = usvx("export-controller", ROOT / "scenarios" / "paper.yaml", "--out", out, "--reference", "stream")
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: --reference: 'stream' is not allowed (allowed: table, inputs)"
    assert not out.exists()
