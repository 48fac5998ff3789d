"""The controller FMU's fallback (usvx/export/c/usvx_controller.c, Theorem 1 of docs/method.md section 5.5),
checked by the command it applies.

When the QP at sample k + j fails (a pose 3 m behind the reference, outside error_max: infeasible, status 1)
or cannot be posed (a NaN pose: status 2), the controller applies the last successful plan, shifted: omega_bar*_{k+j} = omega_bar_j of the plan
computed at sample k, from the nominal state it carried over (e_bar*(t_{k+j}), the end of the last interval's
e_bar*). The reference here is that plan solved in Python by usvx's TubeMpc (the same QP, a separate solve)
and the law of eq. 27 written out with usvx's reference and K(t):

    nu(t_i) = nu_bar(t_i + h/2) + omega_bar + on K(t_i) (e(t_i) - e_bar*(t_i))

(on = 1 for the tube; with a NaN pose the FMU drops the feedback: nu = nu_bar + omega_bar). So the command
at each fallback sample must carry omega_bar_j of the plan: j = 1, 2, 3 in turn, not j - 1.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, need_module, unavailable

fmpy = need_module("fmpy", "pip install -e '.[test]'")
if shutil.which("gcc") is None:
    unavailable("gcc is not on PATH: the controller FMU is compiled at export", True)

from usvx import experiment  # noqa: E402
from usvx.control.linearization import K_matrix  # noqa: E402
from usvx.export.controller import export_controller  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

POSE, COMMAND, EBAR = ("x", "y", "psi"), ("u", "v", "r"), ("ebar_x", "ebar_y", "ebar_psi")
OFFSET = np.array([0.3, -0.25, 0.15])  # the pose at t = 0 off the reference: a plan that moves
FALLBACKS = 3  # samples 1..3 fall back on the plan of sample 0
# outside error_max (2.5 m), so the QP is infeasible, and near enough that the command stays within the velocity
# limits, where the FMU would saturate it (a pose 50 m off is: tests/test_controller_fmu_saturation.py)
FAR = np.array([-3.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """The paper's tube controller exported as an FMU (1 s of reference), and its experiment in Python."""
    data = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    data["simulation"]["duration"] = 1.0
    exp = experiment.build(Scenario.model_validate(data))
    fmu = export_controller(exp, tmp_path_factory.mktemp("ctrl") / "controller.fmu", fmi_version=2)
    yield exp, fmu
    exp.close()


class Controller:
    """The FMU through fmpy's FMI 2.0 Co-Simulation API, values by name."""

    def __init__(self, path: Path):
        from fmpy.fmi2 import FMU2Slave

        md = fmpy.read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.unzipped = fmpy.extract(str(path))
        self.s = FMU2Slave(guid=md.guid, unzipDirectory=self.unzipped,
                           modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c")
        self.s.instantiate()
        self.s.setupExperiment(startTime=0.0)
        self.s.enterInitializationMode()
        self.s.exitInitializationMode()

    def get(self, *names) -> np.ndarray:
        return np.array(self.s.getReal([self.vr[n] for n in names]))

    def set_pose(self, pose) -> None:
        self.s.setReal([self.vr[n] for n in POSE], [float(p) for p in pose])

    def close(self) -> None:
        self.s.terminate()
        self.s.freeInstance()
        shutil.rmtree(self.unzipped, ignore_errors=True)


@pytest.mark.parametrize("bad", ["far", "nan"])
def test_the_fallback_applies_the_plan_of_the_last_good_sample_shifted_one_interval_per_sample(paper, bad):
    exp, fmu = paper
    S, h = exp.substeps, exp.problem.dt / exp.substeps
    ref, Lambda = exp.ref, exp.problem.Lambda
    pose0 = ref.eta_bar[0] + OFFSET
    plan = exp.controller.mpc.solve(pose0 - ref.eta_bar[0], exp.window(0))  # the QP of sample 0, in Python
    assert plan.status == "ok"
    assert abs(FAR[0]) > exp.problem.error_max[0]
    # the plan's inputs differ from one interval to the next by far more than the tolerances below
    assert np.abs(np.diff(plan.omega_bar[:FALLBACKS + 1], axis=0)).min(axis=1).max() > 1e-3

    c = Controller(fmu)
    try:
        c.set_pose(pose0)
        assert c.get("status")[0] == 0.0
        for k in range(1, FALLBACKS + 1):
            for i in range((k - 1) * S, k * S):  # the interval before sample k, on the pose at sample k - 1
                c.s.doStep(i * h, h)
            node = 2 * k * S  # sample k on the reference's grid (half-substep spacing)
            pose = ref.eta_bar[node] + (FAR if bad == "far" else [np.nan, 0.0, 0.0])
            c.set_pose(pose)
            status, command, e_bar = c.get("status")[0], c.get(*COMMAND), c.get(*EBAR)
            assert status == (1.0 if bad == "far" else 2.0)
            # Theorem 1: the nominal state carried to sample k is the plan's own prediction
            np.testing.assert_allclose(e_bar, plan.e_bar[k], atol=1e-6)
            nu_bar_mid = ref.nu_bar[node + 1]  # nu_bar(t_k + h/2): the command is held over the step
            if bad == "far":
                K = K_matrix(Lambda, ref.eta_bar[node, 2], ref.nu_bar[node, 0], ref.nu_bar[node, 1])
                applied = command - nu_bar_mid - K @ (pose - ref.eta_bar[node] - e_bar)
            else:
                applied = command - nu_bar_mid
            np.testing.assert_allclose(applied, plan.omega_bar[k], atol=1e-6)
    finally:
        c.close()
