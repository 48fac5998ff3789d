"""The controller as an FMU (docs/method.md sections 7.2-7.3): `usvx export-controller` and `usvx export-system`.

References the FMU is checked against:
- usvx's own closed loop: `usvx run` of the same scenario with the exported plant FMU (the same QP solver,
  DAQP, and the same hold rule). fmpy stepping both FMUs Gauss-Seidel (pose to the controller, its command to
  the plant, then both step) must reproduce it to 1e-9 m.
- three independent masters that step all FMUs before exchanging values (Jacobi): libcosimpy (from the
  OspSystemStructure.xml and from the SSP), ecospy (its API and its `ecos` program, from the SSP) and an
  fmpy Jacobi loop written here. They agree with each other to 1e-9 m (the `ecos` CSV to its 6 decimals). Such
  a master applies each command one communication step later than usvx does, so it differs from `usvx run` by
  that delay: the difference is bounded here, and measured in the README.
"""
from __future__ import annotations

import contextlib
import ctypes
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from conftest import ROOT, console_script, dp_ship_folder, ecos_program, import_ecospy, need_module, unavailable

fmpy = need_module("fmpy", "pip install -e '.[test]'")

from usvx.experiment.build import build  # noqa: E402
from usvx.experiment.run import run  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

SCENARIOS = ("paper", "circle_current")
POSE, COMMAND = ("x", "y", "psi"), ("u", "v", "r")


def usvx(*args, cwd=ROOT):
    return subprocess.run([*console_script("usvx", [sys.executable, "-m", "usvx"]), *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def scenario_data(name: str) -> dict:
    return yaml.safe_load((ROOT / "scenarios" / f"{name}.yaml").read_text())


def export_cut(folder: Path, name: str, duration: float) -> tuple[Path, dict]:
    """`usvx export-system` of scenario `name` cut to `duration` s, into folder/system: (the cut scenario's file
    folder/<name>.yaml, its data)."""
    data = scenario_data(name)
    data["simulation"]["duration"] = duration
    data.pop("output", None)
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", folder / "system")
    assert proc.returncode == 0, proc.stderr
    return path, data


@pytest.fixture(scope="module")
def systems(tmp_path_factory) -> dict[str, Path]:
    """`usvx export-system` of each scenario: {name: folder}."""
    out = {}
    for name in SCENARIOS:
        folder = tmp_path_factory.mktemp(f"system_{name}")
        proc = usvx("export-system", ROOT / "scenarios" / f"{name}.yaml", "--out", folder)
        assert proc.returncode == 0, proc.stderr
        out[name] = folder
    return out


@pytest.fixture(scope="module")
def fmu3(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fmu3") / "paper_controller.fmu"
    proc = usvx("export-controller", ROOT / "scenarios" / "paper.yaml", "--out", path, "--fmi", "3")
    assert proc.returncode == 0, proc.stderr
    assert "FMI 3.0 Co-Simulation FMU of paper's tube controller" in proc.stdout
    return path


@pytest.fixture(scope="module")
def usvx_runs(systems) -> dict[str, np.ndarray]:
    """`usvx run` of each scenario with its exported plant FMU (in process): the pose at the samples."""
    out = {}
    for name, folder in systems.items():
        data = scenario_data(name)
        data["plant"] = {"kind": "fmu", "fmu": str(folder / "plant.fmu"), "interface": "cs", "isolation": "none"}
        res = run(build(Scenario.model_validate(data)))
        assert res.error is None
        out[name] = res.timeseries[list(POSE)].to_numpy()
    return out


def scenario_steps(name: str) -> tuple[int, int, float]:
    """(substeps S, communication steps of the run, h = dt / S)."""
    sc = Scenario.model_validate(scenario_data(name))
    S = sc.simulation.substeps
    n = int(round(sc.simulation.duration / sc.mpc.dt)) * S
    return S, n, sc.mpc.dt / S


# ------------------------------------------------------------------------------ an fmpy master
class Slave:
    """An FMU instantiated for Co-Simulation through fmpy (FMI 2.0 or 3.0), values by name."""

    def __init__(self, path: Path, name: str, log: list | None = None, values: dict | None = None):
        md = fmpy.read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmi3 = md.fmiVersion.startswith("3")
        self.unzipped = unzipped = fmpy.extract(str(path))  # a temporary folder, removed by close()
        kw = dict(unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        if self.fmi3:
            from fmpy.fmi3 import FMU3Slave

            self.s = FMU3Slave(guid=md.guid, **kw)
            logger = None
            if log is not None:
                from fmpy.fmi3 import fmi3LogMessageCallback

                logger = fmi3LogMessageCallback(lambda env, status, cat, msg: log.append(msg.decode()))
            self.s.instantiate(loggingOn=log is not None, logMessage=logger)
            self.s.enterInitializationMode(startTime=0.0)
        else:
            from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, calloc, free

            self.s = FMU2Slave(guid=md.guid, **kw)
            callbacks = None
            if log is not None:
                callbacks = fmi2CallbackFunctions()
                callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, inst, status, cat, msg: log.append(msg.decode()))
                callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                self._callbacks = callbacks
            self.s.instantiate(callbacks=callbacks, loggingOn=log is not None)
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
        for k, v in (values or {}).items():
            if isinstance(v, bool):
                self.s.setBoolean([self.vr[k]], [v])
            else:
                self.set([k], [v])
        self.s.exitInitializationMode()

    def get(self, *names) -> list[float]:
        refs = [self.vr[n] for n in names]
        return list(self.s.getFloat64(refs) if self.fmi3 else self.s.getReal(refs))

    def set(self, names, values) -> None:
        refs = [self.vr[n] for n in names]
        (self.s.setFloat64 if self.fmi3 else self.s.setReal)(refs, [float(v) for v in values])

    def step(self, t: float, h: float) -> None:
        self.s.doStep(t, h)

    def close(self) -> None:
        self.s.terminate()
        self.s.freeInstance()
        shutil.rmtree(self.unzipped, ignore_errors=True)


def structure(folder: Path) -> tuple[list, list, dict]:
    """From the exported OspSystemStructure.xml: (plant -> controller), (controller -> plant) variable
    pairs and the plant's initial values."""
    from xml.etree import ElementTree as ET

    ns = {"o": "http://opensimulationplatform.com/MSMI/OSPSystemStructure"}
    root = ET.parse(folder / "OspSystemStructure.xml").getroot()
    to_ctrl, to_plant = [], []
    for c in root.iterfind("o:Connections/o:VariableConnection", ns):
        (a, av), (b, bv) = ((v.get("simulator"), v.get("name")) for v in c.iterfind("o:Variable", ns))
        (to_ctrl if a == "plant" else to_plant).append((av, bv))
    values = {}
    for v in root.iterfind("o:Simulators/o:Simulator[@name='plant']/o:InitialValues/o:InitialValue", ns):
        (typed,) = list(v)
        text = typed.get("value")
        values[v.get("variable")] = text == "true" if typed.tag.endswith("Boolean") else float(text)
    return to_ctrl, to_plant, values


def fmpy_master(folder: Path, n: int, h: float, jacobi: bool, every: int = 1, controller: Path | None = None,
                record: tuple = ()):
    """Step the exported controller and plant of `folder` n times, wired as its OspSystemStructure.xml says;
    the plant's pose every `every` steps and the controller's status after each step; with `record` (names of
    controller outputs, Gauss-Seidel only) also those outputs every `every` steps, read with the command."""
    to_ctrl, to_plant, values = structure(folder)
    c, p = Slave(controller or folder / "controller.fmu", "controller"), Slave(folder / "plant.fmu", "plant", values=values)
    traj, status, recorded = [], [], []
    command = c.get(*(b for b, _ in to_plant))
    try:
        for i in range(n + 1):
            meas = p.get(*(a for a, _ in to_ctrl))
            if i % every == 0:
                traj.append(p.get(*POSE))
            if i == n:
                break
            c.set([b for _, b in to_ctrl], meas)
            if not jacobi:
                command = c.get(*(b for b, _ in to_plant))
                if record and i % every == 0:
                    recorded.append(c.get(*record))
            p.set([b for _, b in to_plant], command)
            c.step(i * h, h)
            p.step(i * h, h)
            status.append(c.get("status")[0])
            if jacobi:
                command = c.get(*(b for b, _ in to_plant))
    finally:
        c.close()
        p.close()
    if record:
        return np.array(traj), np.array(status), np.array(recorded)
    return np.array(traj), np.array(status)


# ------------------------------------------------------------------------------ validity
def fmutool_log(path: Path) -> str:
    exe = Path(sys.executable).with_name("fmutool")
    exe = str(exe) if exe.exists() else shutil.which("fmutool")
    if not exe:
        unavailable("fmutool (fmu-manipulation-toolbox) is not installed; pip install -e '.[test]'")
    proc = subprocess.run([exe, "-input", str(path), "-check"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return re.sub(r"\x1b\[[0-9;]*m", "", proc.stdout + proc.stderr)


@pytest.mark.parametrize("version", [2, 3])
def test_controller_fmu_passes_both_checkers(systems, fmu3, version):
    from fmpy.validation import validate_fmu

    path = systems["paper"] / "controller.fmu" if version == 2 else fmu3
    assert validate_fmu(str(path)) == []
    log = fmutool_log(path)
    levels = [line.split("|")[0].strip() for line in log.splitlines() if "|" in line]
    assert "ERROR" not in levels and "CRITICAL" not in levels and "WARNING" not in levels, log
    assert f"This FMU seems to be compliant with FMI-{version}.0." in log, log
    assert f"No semantic error against the FMI-{version} standard." in log, log
    md = fmpy.read_model_description(str(path))
    assert md.modelExchange is None and md.coSimulation is not None
    names = {v.name: v for v in md.modelVariables}
    assert [n for n in POSE if names[n].causality == "input"] == list(POSE)
    assert {"u", "v", "r", "ebar_x", "ebar_y", "ebar_psi", "status", "solve_time"} <= {
        n for n, v in names.items() if v.causality == "output"}
    with zipfile.ZipFile(path) as zf:
        files = set(zf.namelist())
        platform = "linux64" if version == 2 else "x86_64-linux"
        binary = zf.read(f"binaries/{platform}/{md.coSimulation.modelIdentifier}.so")
    assert "documentation/licenses/DAQP-LICENSE.txt" in files
    assert md.guid.encode() in binary


def test_the_binary_needs_no_python_and_no_casadi(systems, tmp_path):
    with zipfile.ZipFile(systems["paper"] / "controller.fmu") as zf:
        zf.extractall(tmp_path)
    so = next((tmp_path / "binaries" / "linux64").glob("*.so"))
    out = subprocess.run(["ldd", str(so)], capture_output=True, text=True).stdout
    assert "not found" not in out
    assert not re.search(r"python|casadi|daqp", out, re.I), out
    ctypes.CDLL(str(so))  # loads on its own


# ------------------------------------------------------------------------------ usvx's own loop
@pytest.mark.parametrize("name", SCENARIOS)
def test_gauss_seidel_master_reproduces_usvx_run(systems, usvx_runs, name):
    S, n, h = scenario_steps(name)
    folder = systems[name]
    traj, status = fmpy_master(folder, n, h, jacobi=False, every=S)
    ref = usvx_runs[name]
    assert traj.shape == ref.shape
    assert np.abs(traj - ref).max() <= 1e-9
    assert set(status) == {0.0}


def test_fmi3_controller_reproduces_usvx_run(systems, usvx_runs, fmu3):
    S, n, h = scenario_steps("paper")
    traj, _ = fmpy_master(systems["paper"], n, h, jacobi=False, every=S, controller=fmu3)
    assert np.abs(traj - usvx_runs["paper"]).max() <= 1e-9


@pytest.mark.parametrize("kind", ["nominal", "nmpc"])
def test_the_baseline_controllers_reproduce_usvx_run(kind, tmp_path):
    """The nominal MPC (no tube, omega_bar held) and the NMPC (SQP warm-started from the shifted plan)."""
    data = scenario_data("paper")
    data["controller"] = {"kind": kind}
    data["simulation"]["duration"] = 5.0
    path = tmp_path / f"{kind}.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", tmp_path / "system")
    assert proc.returncode == 0, proc.stderr
    data["plant"] = {"kind": "fmu", "fmu": str(tmp_path / "system" / "plant.fmu"), "interface": "cs", "isolation": "none"}
    sc = Scenario.model_validate(data)
    res = run(build(sc))
    assert res.error is None
    S = sc.simulation.substeps
    traj, status = fmpy_master(tmp_path / "system", 50 * S, sc.mpc.dt / S, jacobi=False, every=S)
    assert np.abs(traj - res.timeseries[list(POSE)].to_numpy()).max() <= 1e-9
    assert set(status) == {0.0}


def test_the_offset_free_controller_reproduces_usvx_run_with_its_observer(tmp_path):
    """controller.kind offset_free (docs/method.md section 5.6) on circle_current (a 0.2 m/s current at 45
    degrees), 10 s: the FMU's observer (Q_k from the poses at its communication points and the command it held,
    the update at each sample, R(psi_bar)^T d_hat cancelled before the saturation) against usvx's Estimator in
    `usvx run` with the exported plant FMU: the pose to 1e-9 m (measured 1.8e-15 m) and d_hat at every sample
    to 1e-12; the estimate has reached the current."""
    data = scenario_data("circle_current")
    data["controller"] = {"kind": "offset_free"}
    data["simulation"]["duration"] = 10.0
    path = tmp_path / "offset_free.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", tmp_path / "system")
    assert proc.returncode == 0, proc.stderr
    data["plant"] = {"kind": "fmu", "fmu": str(tmp_path / "system" / "plant.fmu"), "interface": "cs", "isolation": "none"}
    sc = Scenario.model_validate(data)
    res = run(build(sc))
    assert res.error is None
    S = sc.simulation.substeps
    d_hat = ("d_hat_x", "d_hat_y", "d_hat_psi")
    traj, status, est = fmpy_master(tmp_path / "system", 100 * S, sc.mpc.dt / S, jacobi=False, every=S, record=d_hat)
    assert np.abs(traj - res.timeseries[list(POSE)].to_numpy()).max() <= 1e-9
    ours = res.timeseries[["dhat_x", "dhat_y", "dhat_psi"]].to_numpy()[:-1]  # the last row: the end, no decision
    assert np.abs(est - ours).max() <= 1e-12
    assert np.abs(est[-1] - 0.2 * np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0])).max() <= 1e-3
    assert set(status) == {0.0}
    from fmpy.validation import validate_fmu  # its extra outputs d_hat_* pass both checkers

    assert validate_fmu(str(tmp_path / "system" / "controller.fmu")) == []
    log = fmutool_log(tmp_path / "system" / "controller.fmu")
    levels = [line.split("|")[0].strip() for line in log.splitlines() if "|" in line]
    assert "ERROR" not in levels and "CRITICAL" not in levels and "WARNING" not in levels, log


# ------------------------------------------------------------------------------ third-party masters
@contextlib.contextmanager
def libcosim(path: Path):
    """A libcosimpy execution of an OspSystemStructure.xml (or .ssp) with a last-value observer and an
    override manipulator: yields a namespace (execution, observer, manipulator, index {instance: index},
    refs {instance: {variable: reference}}). On exit the observer and the manipulator are destroyed before
    the execution (the other order corrupts the heap, found at interpreter exit): use them through the
    namespace only, so that no other reference outlives the block."""
    need_module("libcosimpy", "pip install -e .")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    path = str(path)
    execution = (CosimExecution.from_ssp_file(path) if path.endswith(".ssp")
                 else CosimExecution.from_osp_config_file(path))
    sim = SimpleNamespace(observer=CosimObserver.create_last_value(), manipulator=CosimManipulator.create_override(),
                          execution=execution)
    del execution
    try:
        sim.execution.add_observer(sim.observer)
        sim.execution.add_manipulator(sim.manipulator)
        sim.index = {s.name.decode(): s.index for s in sim.execution.slave_infos()}
        sim.refs = {k: {v.name.decode(): v.reference for v in sim.execution.slave_variables(i)}
                    for k, i in sim.index.items()}
        yield sim
    finally:
        sim.observer = sim.manipulator = None
        sim.execution = None


def libcosim_run(path: Path, n: int):
    """Step the system of `path` n times in libcosim; the plant's pose and the controller's status after
    each step (the observer has no values before the first)."""
    traj, status = [], []
    with libcosim(path) as sim:
        for _ in range(n):
            assert sim.execution.step()
            traj.append(sim.observer.last_real_values(sim.index["plant"], [sim.refs["plant"][a] for a in POSE]))
            status.append(sim.observer.last_real_values(sim.index["controller"], [sim.refs["controller"]["status"]])[0])
    return np.array(traj), np.array(status)


@pytest.mark.parametrize("name", SCENARIOS)
def test_jacobi_masters_agree_and_differ_from_usvx_by_the_step_delay(systems, usvx_runs, name, tmp_path, monkeypatch):
    S, n, h = scenario_steps(name)
    folder = systems[name]
    ours, _ = fmpy_master(folder, n, h, jacobi=True)
    osp, osp_status = libcosim_run(folder / "OspSystemStructure.xml", n)
    ssp, _ = libcosim_run(folder / "system.ssp", n)
    ours = ours[1:]
    assert np.abs(osp - ours).max() <= 1e-9
    assert np.abs(ssp - osp).max() <= 1e-12
    assert set(osp_status) == {0.0}

    ecospy = import_ecospy()
    from ecospy.lib import EcosLib

    EcosLib.set_log_level("err")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # ecos unpacks an SSP into TMPDIR and leaves it there
    with ecospy.EcosSimulation(step_size=h, ssp_path=str(folder / "system.ssp")) as sim:
        sim.init()
        traj = []
        for i in range(n + 1):
            if i:
                sim.step()
            traj.append([sim.get_real(f"plant::{a}") for a in POSE])
        sim.terminate()
    assert np.abs(np.array(traj)[1:] - osp).max() <= 1e-9

    proc = subprocess.run([str(ecos_program(tmp_path)), "simulate", "--path", str(folder / "system.ssp"), "--stepSize",
                           repr(h), "--stopTime", repr(n * h), "--noParallel", "-l", "warn"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import pandas as pd

    csv = pd.read_csv(tmp_path / "system.csv", skipinitialspace=True)
    steps = np.rint(csv["time"].to_numpy() / h).astype(int)
    assert np.array_equal(np.sort(steps), np.arange(len(steps))) and len(steps) >= n  # it stops before t_end's row
    program = csv[[f"plant::{a}[REAL]" for a in POSE]].to_numpy()[np.argsort(steps)]
    assert np.abs(program[1:] - osp[:len(program) - 1]).max() <= 1e-6  # the CSV holds 6 decimals

    # the command lags one communication step behind usvx's loop: a difference of order h, not of 1e-9
    delay_gap = np.abs(osp[S - 1::S] - usvx_runs[name][1:]).max()
    assert 1e-6 < delay_gap <= 0.1


# ------------------------------------------------------------------------------ bad inputs
def test_nan_and_far_off_poses_in_libcosim_keep_the_run_going(systems):
    """NaN from mid-interval over two samples (status 2: the shifted plan, no feedback), the measured pose again
    (status 0: the QP is feasible again), then a pose 50 m off (status 1: infeasible, the shifted plan)."""
    need_module("libcosimpy", "pip install -e .")
    from libcosimpy.CosimEnums import CosimVariableType

    status, commands = [], []
    with libcosim(systems["paper"] / "OspSystemStructure.xml") as sim:
        ctrl, cref = sim.index["controller"], sim.refs["controller"]
        for i in range(200):
            if i == 45:
                sim.manipulator.slave_real_values(ctrl, [cref["x"]], [float("nan")])
            if i == 75:  # the connection drives the input again
                assert sim.manipulator.reset_variables(ctrl, CosimVariableType.REAL, [cref["x"]])
            if i == 150:
                sim.manipulator.slave_real_values(ctrl, [cref["x"]], [50.0])
            assert sim.execution.step()
            status.append(sim.observer.last_real_values(ctrl, [cref["status"]])[0])
            commands.append(sim.observer.last_real_values(ctrl, [cref[c] for c in COMMAND]))
    status = np.array(status)
    assert np.all(np.isfinite(commands))
    assert set(status[:45]) == {0.0}
    assert set(status[46:75]) == {2.0}
    assert set(status[90:150]) == {0.0}
    assert 1.0 in set(status[151:])


def test_nan_pose_is_logged_and_the_plan_shifts(systems):
    S, n, h = scenario_steps("paper")
    log = []
    c = Slave(systems["paper"] / "controller.fmu", "c", log)
    try:
        c.set(POSE, [0.0, 0.0, 0.0])
        first = c.get(*COMMAND)
        for i in range(S):
            c.step(i * h, h)
        c.set(POSE, [float("nan"), 0.0, 0.0])  # at the sample t = dt
        command = c.get(*COMMAND, "status", "ebar_x")
        c.step(S * h, h)
        c.set(POSE, [0.0, float("inf"), 0.0])
        between = c.get(*COMMAND, "status")
    finally:
        c.close()
    assert np.all(np.isfinite(first)) and np.all(np.isfinite(command)) and np.all(np.isfinite(between))
    assert command[3] == 2.0 and between[3] == 2.0
    assert any("the pose input is not finite" in m and "shifted previous plan" in m for m in log), log
    assert any("holding omega_bar without feedback" in m for m in log), log


def test_steps_longer_than_dt_or_not_positive_are_refused_with_a_message(systems):
    """Any step up to dt runs (tests/test_controller_fmu_steps.py); longer ones, zero and negative ones do not."""
    S, n, h = scenario_steps("paper")
    from fmpy.fmi1 import FMICallException

    for bad, expected in (((S + 1) * h, "longer than the controller's sample time dt"),
                          (0.0, "must be a positive finite number"), (-h, "must be a positive finite number")):
        log = []
        c = Slave(systems["paper"] / "controller.fmu", "c", log)
        try:
            with pytest.raises(FMICallException):
                c.step(0.0, bad)
        finally:
            c.close()
        assert any(expected in m for m in log), log
    log = []
    c = Slave(systems["paper"] / "controller.fmu", "c", log)
    try:
        for i in range(n // 5):  # a coarser step that divides dt runs
            c.step(i * 5 * h, 5 * h)
        assert c.get("status") == [0.0]
        with pytest.raises(FMICallException):
            c.step(n * h, 5 * h)  # past the end of the exported reference
    finally:
        c.close()
    assert any("past the end of the exported reference" in m for m in log), log


def test_fmu_state_restores_the_controller_exactly(systems):
    S, n, h = scenario_steps("paper")
    c = Slave(systems["paper"] / "controller.fmu", "c")
    try:
        for i in range(3 * S + 4):
            c.set(POSE, [0.01 * i, -0.02 * i, 0.001 * i])
            c.step(i * h, h)
        state = c.s.getFMUstate()
        runs = []
        for _ in range(2):
            c.s.setFMUstate(state)
            out = []
            for i in range(3 * S + 4, 5 * S):
                c.set(POSE, [0.3, 0.1, 0.2])
                out.append(c.get(*COMMAND, "ebar_x"))
                c.step(i * h, h)
            runs.append(np.array(out))
        c.s.freeFMUstate(state)
    finally:
        c.close()
    assert np.array_equal(runs[0], runs[1])


# ------------------------------------------------------------------------------ the commands
def test_what_cannot_be_exported_exits_2_naming_the_field(tmp_path):
    data = scenario_data("paper")
    data["controller"] = {"kind": "feedback"}
    bad = tmp_path / "in" / "feedback.yaml"
    bad.parent.mkdir()
    bad.write_text(yaml.safe_dump(data))
    proc = usvx("export-controller", bad, "--out", tmp_path / "c.fmu")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "controller.kind" in proc.stderr and "allowed: tube, offset_free, nominal, nmpc" in proc.stderr
    proc = usvx("export-system", bad, "--out", tmp_path / "sys")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert re.search(r"feedback\.yaml:\d+: controller\.kind: 'feedback' cannot be exported", proc.stderr), proc.stderr
    proc = usvx("export-controller", ROOT / "scenarios" / "paper.yaml", "--out", tmp_path / "c.fmu", "--fmi", "4")
    assert proc.returncode == 2 and "allowed: 2, 3" in proc.stderr
    proc = usvx("export-system", ROOT / "scenarios" / "paper.yaml", "--out", bad)
    assert proc.returncode == 2 and "exists and is not a folder" in proc.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["feedback.yaml", "in"]


# ------------------------------------------------------------------------------ force-driven plants
@pytest.fixture(scope="module")
def forces_system(vessel_fmu, tmp_path_factory) -> tuple[Path, dict]:
    """scenarios/cosim_vessel_forces.yaml (CyberShip II behind the velocity loop), 10 s, on the session's
    vessel FMU: the scenario data and its `usvx export-system` folder."""
    folder = tmp_path_factory.mktemp("forces")
    data = scenario_data("cosim_vessel_forces")
    data["plant"].update(fmu=str(vessel_fmu), isolation="none")
    data["simulation"]["duration"] = 10.0
    data.pop("calibration", None)
    path = folder / "forces.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = usvx("export-system", path, "--out", folder / "system")
    assert proc.returncode == 0, proc.stderr
    return folder / "system", data


def test_the_velocity_loop_inside_the_fmu_reproduces_usvx_run_on_cybership(forces_system):
    folder, data = forces_system
    sc = Scenario.model_validate(data)
    res = run(build(sc))
    assert res.error is None
    S = sc.simulation.substeps
    h, n = sc.mpc.dt / S, int(round(sc.simulation.duration / sc.mpc.dt)) * S
    md = fmpy.read_model_description(str(folder / "controller.fmu"))
    names = {v.name for v in md.modelVariables}
    assert {"u_meas", "v_meas", "r_meas", "tau_X", "tau_Y", "tau_N"} <= names
    to_ctrl, to_plant, values = structure(folder)
    assert ("u", "u_meas") in to_ctrl and ("tau_X", "X") in to_plant and values["force_input"] is True
    traj, status = fmpy_master(folder, n, h, jacobi=False, every=S)
    assert np.abs(traj - res.timeseries[list(POSE)].to_numpy()).max() <= 1e-9
    assert set(status) == {0.0}


def test_dp_ship_drop_in_runs_in_libcosim_and_holds_like_usvx(tmp_path):
    """The OSP DP-ship demonstrator with usvx's controller FMU (velocity loop inside) in place of its DP
    controller, run by libcosim alone, against `usvx run scenarios/dp_ship_hold.yaml` for 60 s."""
    dp_ship_folder()
    from usvx.spec.scenario import load_scenario

    proc = usvx("export-system", ROOT / "scenarios" / "dp_ship_hold.yaml", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "system.ssp").exists() and not (tmp_path / "plant.fmu").exists()  # the SSP references the FMUs
    sc, _ = load_scenario(ROOT / "scenarios" / "dp_ship_hold.yaml")
    sc.simulation.duration = 60.0
    sc.plant.isolation = "none"
    ref = run(build(sc)).timeseries[list(POSE)].to_numpy()  # NLPobserver.y_hat at the samples

    base, per_sample = 0.04, int(round(sc.mpc.dt / 0.04))
    traj, status = [], []
    with libcosim(tmp_path / "OspSystemStructure.xml") as sim:
        obs_refs, ctrl_refs = sim.refs["NLPobserver"], sim.refs["controller"]
        for i in range(1, int(round(60.0 / base)) + 1):
            assert sim.execution.step()
            if i % per_sample == 0:
                traj.append(sim.observer.last_real_values(sim.index["NLPobserver"],
                                                          [obs_refs[f"y_hat[{k}]"] for k in (1, 2, 3)]))
                status.append(sim.observer.last_real_values(sim.index["controller"], [ctrl_refs["status"]])[0])
    traj = np.array(traj)
    assert set(status) == {0.0}
    gap = np.abs(traj - ref[1:len(traj) + 1]).max(axis=0)
    # libcosim applies each force demand one controller step (0.2 s) later than usvx does
    assert np.all(gap <= [0.02, 0.005, 1e-4]), gap
    assert np.abs(traj[:, :2]).max() <= 0.5  # it holds position (usvx's own run: 0.27 m)
