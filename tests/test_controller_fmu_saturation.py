"""The controller FMU's saturation and its excursion warning (usvx/export/c/usvx_controller.c, docs/method.md
section 7.2), driven through fmpy with the poses of the reliability issue: 1e8 m (the schema's own position
limit), 1e308, and NaN.

- The command is within the scenario's velocity limits at every communication point, whatever the pose: with
  `velocity_bounds_on: deviation` (paper.yaml) `nu_bar(t_i + h/2) + velocity_min <= nu <= nu_bar(t_i + h/2) +
  velocity_max`, with `absolute` (circle_current.yaml) `velocity_min <= nu <= velocity_max`; the limits are read
  from the scenario. A far pose drives the command onto a limit (the saturation is active there, so these
  checks fail without it: before it, 1e8 m gave 7e7 m/s).
- A tracking error outside `constraints.error_max` is logged once per excursion through the FMI logger (status
  Warning, category logStatusWarning), naming the error and the bound, and the call that logged returns
  Warning (the others OK); a new excursion after a QP succeeded again is logged again.
- The limits reach the C through the generated usvx_config.h only.
- A normal run still reproduces `usvx run` (the saturation is never active there).
"""
from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import need_module
from test_controller_fmu import COMMAND, POSE, Slave, fmpy_master, scenario_data

fmpy = need_module("fmpy", "pip install -e '.[test]'")

from usvx import experiment  # noqa: E402
from usvx.experiment.run import run  # noqa: E402
from usvx.export.controller import controller_variables, export_controller, write_config  # noqa: E402
from usvx.export.plant import TEMPLATES  # noqa: E402
from usvx.export.system import export_system  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

EBAR, REF = ("ebar_x", "ebar_y", "ebar_psi"), ("ref_x", "ref_y", "ref_psi")
OUTPUTS = (*COMMAND, *EBAR, *REF, "status", "solve_time")  # all but cost (NaN when a QP failed, by its definition)
B = 1e308
GOOD_SAMPLES, BAD_SAMPLES = 2, 8  # the reference pose, then the bad one held (a persistent excursion)
EXCURSION = "is outside constraints.error_max"


def built(name: str, duration: float):
    data = scenario_data(name)
    data["simulation"]["duration"] = duration
    return data, experiment.build(Scenario.model_validate(data))


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """paper.yaml (deviation bounds) for 4 s: `export-system` (controller FMI 2.0 and plant) and an FMI 3.0
    controller."""
    data, exp = built("paper", 4.0)
    folder = tmp_path_factory.mktemp("paper_system")
    export_system(exp, folder)
    fmu3 = export_controller(exp, tmp_path_factory.mktemp("paper_fmi3") / "controller.fmu", fmi_version=3)
    yield SimpleNamespace(data=data, exp=exp, folder=folder, fmu2=folder / "controller.fmu", fmu3=fmu3)
    exp.close()


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    """circle_current.yaml (absolute bounds) for 2 s, its controller as an FMI 2.0 FMU."""
    _, exp = built("circle_current", 2.0)
    assert exp.scenario.constraints.velocity_bounds_on == "absolute"
    fmu = export_controller(exp, tmp_path_factory.mktemp("circle") / "controller.fmu", fmi_version=2)
    yield SimpleNamespace(exp=exp, fmu2=fmu)
    exp.close()


class Recorded(Slave):
    """An FMI 2.0 Slave (test_controller_fmu) whose logger keeps (status, category, message) of every call to it,
    and which keeps (function, returned status) of every FMI call (fmpy's fmiCallLogger)."""

    def __init__(self, path: Path):
        from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

        md = fmpy.read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmi3 = False
        self.unzipped = fmpy.extract(str(path))
        self.log, self.calls = [], []
        self.s = FMU2Slave(guid=md.guid, unzipDirectory=self.unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                           instanceName="c", fmiCallLogger=self._call)
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(
            lambda env, inst, status, cat, msg: self.log.append((status, cat.decode(), msg.decode())))
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._callbacks = cb
        self.s.instantiate(callbacks=cb)
        self.s.setupExperiment(startTime=0.0)
        self.s.enterInitializationMode()
        self.s.exitInitializationMode()

    def _call(self, text: str) -> None:
        found = re.match(r"(\w+)\(.*\) -> (\w+)$", text, flags=re.S)
        if found:
            self.calls.append(found.groups())


def watch_returns(slave: Slave) -> list:
    """(function, returned status) of the FMI calls of a Slave from now on."""
    calls = []
    slave.s.fmiCallLogger = lambda text: calls.extend(re.findall(r"^(\w+)\(.*\) -> (\w+)$", text, flags=re.S))
    return calls


def drive(c: Slave, exp, poses) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Seidel from t = 0: at communication point i set poses(i), read the outputs, step h_s. The outputs
    at each point, and nu_bar(t_i + h/2) (the command's feedforward: the held step's midpoint node)."""
    h = exp.problem.dt / exp.substeps
    out, nu_bar_mid = [], []
    for i, pose in enumerate(poses):
        c.set(POSE, pose)
        out.append(c.get(*OUTPUTS))
        nu_bar_mid.append(exp.ref.nu_bar[2 * i + 1])
        c.step(i * h, h)
    return np.array(out), np.array(nu_bar_mid)


def held(exp, bad, good=GOOD_SAMPLES, bad_samples=BAD_SAMPLES, back=0) -> list:
    """The reference pose for `good` samples, then `bad` for `bad_samples`, then the reference for `back`."""
    S = exp.substeps
    kinds = ["ref"] * (good * S) + ["bad"] * (bad_samples * S) + ["ref"] * (back * S)
    return [exp.ref.eta_bar[2 * i] if k == "ref" else np.asarray(bad, float) for i, k in enumerate(kinds)]


def limits(exp, nu_bar_mid) -> tuple[np.ndarray, np.ndarray]:
    """The bounds on the command nu from the scenario's limits: on nu - nu_bar ('deviation') or on nu."""
    c = exp.scenario.constraints
    lo, hi = np.asarray(c.velocity_min, float), np.asarray(c.velocity_max, float)
    if c.velocity_bounds_on == "absolute":
        return np.broadcast_to(lo, nu_bar_mid.shape), np.broadcast_to(hi, nu_bar_mid.shape)
    return nu_bar_mid + lo, nu_bar_mid + hi  # the same double additions as the C's


BAD = {"1e8": [1e8, 1e8, 0.0], "1e308": [B, B, 0.0], "-1e308 psi": [-B, B, B], "nan": [np.nan, 0.0, 0.0]}


def driven_within_limits(exp, fmu, poses):
    """Drive the FMU with the poses; check every output finite and u, v, r within the limits.
    Returns (outputs, nu, lo, hi)."""
    c = Slave(fmu, "c")
    try:
        out, nu_bar_mid = drive(c, exp, poses)
    finally:
        c.close()
    assert np.all(np.isfinite(out))
    nu = out[:, :3]
    lo, hi = limits(exp, nu_bar_mid)
    assert np.all((lo <= nu) & (nu <= hi)), (nu.min(axis=0), nu.max(axis=0))
    return out, nu, lo, hi


@pytest.mark.parametrize("bad", list(BAD))
@pytest.mark.parametrize("fmi", [2, 3])
def test_commands_stay_within_the_scenarios_velocity_limits_whatever_the_pose(paper, bad, fmi):
    exp = paper.exp
    out, nu, lo, hi = driven_within_limits(exp, paper.fmu2 if fmi == 2 else paper.fmu3, held(exp, BAD[bad]))
    status = out[:, OUTPUTS.index("status")]
    first_bad = GOOD_SAMPLES * exp.substeps
    assert set(status[:first_bad]) == {0.0}
    status = status[first_bad:]
    if bad == "nan":  # the shifted plan without feedback
        assert set(status) == {2.0}
        return
    # far off: the QP is infeasible (status 1) and the feedback puts the command on a limit; with psi = 1e308
    # K (e - e_bar) also overflows at some points (status 2 there: omega_bar without feedback)
    assert set(status) == ({1.0} if bad != "-1e308 psi" else {1.0, 2.0})
    assert ((nu == lo) | (nu == hi))[first_bad:][status == 1.0].any(axis=1).all()


@pytest.mark.parametrize("bad", list(BAD))
def test_a_bad_pose_from_the_start_gives_finite_outputs_within_the_limits(paper, bad):
    """No plan to fall back on (status 2): e_bar*(t) starts at e, which for psi = 1e308 overflows; the FMU then
    holds it at e_bar_0 rather than output inf."""
    exp = paper.exp
    out, _, _, _ = driven_within_limits(exp, paper.fmu2, held(exp, BAD[bad], good=0, bad_samples=4))
    assert set(out[:, OUTPUTS.index("status")]) == {2.0}


@pytest.mark.parametrize("bad", ["1e8", "1e308"])
def test_absolute_limits_bound_the_command_itself(circle, bad):
    exp = circle.exp
    out, nu, lo, hi = driven_within_limits(exp, circle.fmu2, held(exp, BAD[bad]))
    first_bad = GOOD_SAMPLES * exp.substeps
    assert ((nu == lo) | (nu == hi))[first_bad:].any(axis=1).all()


def excursion_text(exp, e) -> str:
    """The start of the logged message for a tracking error e (the C's %g)."""
    E = exp.scenario.constraints.error_max
    return (f"the tracking error e = ({e[0]:g} m, {e[1]:g} m, {e[2]:g} rad) {EXCURSION} = "
            f"({E[0]:g}, {E[1]:g}, {E[2]:g})")


@pytest.mark.parametrize("bad", ["1e8", "1e308", "-1e308 psi"])
def test_a_persistent_excursion_is_logged_once_as_a_warning(paper, bad):
    exp = paper.exp
    poses = held(exp, BAD[bad])
    c = Recorded(paper.fmu2)
    try:
        out, _ = drive(c, exp, poses)
    finally:
        c.close()
    first_bad = GOOD_SAMPLES * exp.substeps
    e = poses[first_bad] - exp.ref.eta_bar[2 * first_bad]
    excursions = [m for m in c.log if EXCURSION in m[2]]
    assert len(excursions) == 1, c.log
    status, category, text = excursions[0]
    assert (status, category) == (1, "logStatusWarning")  # fmi2Warning
    assert text.startswith(f"t = {first_bad * exp.problem.dt / exp.substeps:g} s: {excursion_text(exp, e)}"), text
    # the tube's plan existed: the QP falls back (status 1) and nothing else is logged, but for a feedback that
    # overflows (psi = 1e308: K (e - e_bar) is not finite, status 2), once too
    others = [m for m in c.log if EXCURSION not in m[2]]
    if bad == "-1e308 psi":
        assert len(others) == 1 and "the feedback K (e - e_bar) is not finite" in others[0][2], c.log
    else:
        assert others == [], c.log
        assert set(out[first_bad:, OUTPUTS.index("status")]) == {1.0}
    # the call that logged returned fmi2Warning (a valid, saturated command: not an error); every other call OK
    returned = [s for f, s in c.calls if f in ("fmi2GetReal", "fmi2DoStep", "fmi2SetReal")]
    assert returned.count("WARNING") == 1 and set(returned) == {"OK", "WARNING"}, set(returned)
    assert [f for f, s in c.calls if s == "WARNING"] == ["fmi2GetReal"]


def test_each_excursion_is_logged_once_and_a_nan_pose_is_not_one(paper):
    exp = paper.exp
    S = exp.substeps
    poses = held(exp, BAD["1e8"], bad_samples=3, back=3) + held(exp, BAD["1e8"], good=0, bad_samples=3)
    c = Recorded(paper.fmu2)
    try:
        out, _ = drive(c, exp, poses)
    finally:
        c.close()
    status = out[:, OUTPUTS.index("status")]
    assert set(status[5 * S:8 * S]) == {0.0}  # back on the reference: the QP succeeds again, the excursion ends
    starts = [m[2].split(":")[0] for m in c.log if EXCURSION in m[2]]
    h = exp.problem.dt / S
    assert starts == [f"t = {2 * S * h:g} s", f"t = {8 * S * h:g} s"], c.log

    c = Recorded(paper.fmu2)
    try:
        drive(c, exp, held(exp, BAD["nan"]))
    finally:
        c.close()
    assert c.log and not [m for m in c.log if EXCURSION in m[2]], c.log  # the bad input's own messages only
    assert {m[:2] for m in c.log} == {(1, "logStatusWarning")}


def test_fmi3_logs_the_excursion_once_and_returns_a_warning(paper):
    exp = paper.exp
    log = []
    c = Slave(paper.fmu3, "c", log)
    calls = watch_returns(c)
    try:
        drive(c, exp, held(exp, BAD["1e8"]))
    finally:
        c.close()
    assert len([m for m in log if EXCURSION in m]) == 1 and len(log) == 1, log
    assert [f for f, s in calls if s == "WARNING"] == ["fmi3GetFloat64"], calls


def _defines(text: str) -> dict[str, str]:
    return dict(re.findall(r"^#define (UC_\w+) (.+)$", text, flags=re.M))


def _vector(text: str) -> list[float]:
    return [float.fromhex(x.strip()) for x in text.strip("{}").split(",")]


@pytest.mark.parametrize("fixture", ["paper", "circle"])
def test_the_limits_reach_the_c_through_the_generated_header_only(fixture, request, tmp_path):
    exp = request.getfixturevalue(fixture).exp
    c = exp.scenario.constraints
    write_config(exp, exp.controller.mpc, None, controller_variables(exp, exp.controller.mpc), "id", "{token}", tmp_path)
    defines = _defines((tmp_path / "usvx_config.h").read_text())
    par0 = _vector(defines["UC_PAR0"])  # the parameters at export (tunable: the C reads them from par[])
    for name, value in (("VELOCITY_MIN", c.velocity_min), ("VELOCITY_MAX", c.velocity_max), ("ERROR_MAX", c.error_max)):
        i = int(defines[f"UC_PAR_{name}"])
        assert par0[i:i + 3] == list(value)
    assert int(defines["UC_BOUNDS_ABSOLUTE"]) == (c.velocity_bounds_on == "absolute")
    source = "\n".join((TEMPLATES / f).read_text() for f in ("usvx_controller.c", "usvx_controller.h"))
    source = re.sub(r"/\*.*?\*/|//[^\n]*", "", source, flags=re.S)  # the code, without its comments
    for macro in ("UC_PAR0", "UC_PAR_VELOCITY_MIN", "UC_PAR_VELOCITY_MAX", "UC_BOUNDS_ABSOLUTE", "UC_PAR_ERROR_MAX"):
        assert re.search(rf"\b{macro}\b", source), f"the C does not use {macro}"
        assert not re.search(rf"#define {macro}\b", source), f"the C defines {macro} itself"


def test_a_normal_run_still_reproduces_usvx_run(paper):
    """Gauss-Seidel through fmpy against `usvx run` with the exported plant FMU (as test_controller_fmu, on 4 s)."""
    data = dict(paper.data, plant={"kind": "fmu", "fmu": str(paper.folder / "plant.fmu"), "interface": "cs",
                                   "isolation": "none"})
    sc = Scenario.model_validate(data)
    res = run(experiment.build(sc))
    assert res.error is None
    S = sc.simulation.substeps
    n = int(round(sc.simulation.duration / sc.mpc.dt)) * S
    traj, status = fmpy_master(paper.folder, n, sc.mpc.dt / S, jacobi=False, every=S)
    assert np.abs(traj - res.timeseries[list(POSE)].to_numpy()).max() <= 1e-9
    assert set(status) == {0.0}
