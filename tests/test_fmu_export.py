"""FMU export of the plant (usvx.export.plant, docs/method.md section 7): validity, three independent masters (fmpy, libcosimpy,
ecospy and its `ecos` program), FMU state save/restore, tunable disturbance parameters.

Every master drives the same piecewise-constant input sequence (u, v, r change every 0.5 s, 10 s,
communication step 0.1 s); its x, y, psi must match usvx's own integration of the same plant with
the same held inputs, written here from the equations (eq. 1 and the disturbance formulas) without
usvx's own model code, so a wrong rotation or disturbance in usvx cannot hide in the reference.
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import ecos_program, import_ecospy, need_module, unavailable, variant
from usvx.errors import FieldError
from usvx.export.plant import GCC_FLAGS, ExportError, export_fmu

fmpy = need_module("fmpy", "pip install -e '.[test]'")
from fmpy.fmi1 import FMICallException  # noqa: E402  (fmpy's error for an FMI call that fails)
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.fmi3 import FMU3Slave  # noqa: E402

DT, HOLD, N = 0.1, 5, 100  # communication step, steps per input segment, steps (10 s)
TOL = 1e-6
_seg = np.arange(N // HOLD)  # one row of (u, v, r) per input segment
INPUTS = np.column_stack([1.0 + 0.8 * np.sin(0.9 * _seg), 0.4 * np.cos(1.3 * _seg), 0.5 * np.sin(0.7 * _seg + 0.4)])
NAMES = ("x", "y", "psi")


def nu_at(step: int) -> np.ndarray:
    return INPUTS[min(step, N - 1) // HOLD]


# -------------------------------------------------------------------------------- reference
def kinematics(eta, nu, d) -> np.ndarray:
    """eta_dot = R(psi) nu + d, R the body-to-earth rotation about the vertical axis."""
    c, s = math.cos(eta[2]), math.sin(eta[2])
    return np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]]) + d


def disturbance_of(model):
    """d(t) of a scenario's disturbance section (none, sinusoid, current, sum), from its fields."""
    if model.kind == "none":
        return lambda t: np.zeros(3)
    if model.kind == "sinusoid":
        a, w, ph = (np.asarray(v, float) for v in (model.amplitude, model.frequency, model.phase))
        return lambda t: a * np.sin(w * t + ph)
    if model.kind == "current":
        return lambda t: model.speed * np.array([math.cos(model.direction), math.sin(model.direction), 0.0])
    assert model.kind == "sum"
    terms = [disturbance_of(m) for m in model.terms]
    return lambda t: sum(f(t) for f in terms)


def reference_rk4(d, max_step: float = 0.01) -> np.ndarray:
    """eta at t = 0, DT, ..., N DT: classical RK4 with ceil(DT / max_step) sub-steps, inputs held.
    d(t, step) is the disturbance during communication step `step`."""
    f = kinematics
    n = math.ceil(DT / max_step - 1e-9)
    h = DT / n
    eta, out = np.zeros(3), [np.zeros(3)]
    for step in range(N):
        nu = nu_at(step)
        rhs = lambda e, nu, t: f(e, nu, d(t, step))  # noqa: E731
        for j in range(n):
            t = step * DT + j * h
            k1 = rhs(eta, nu, t)
            k2 = rhs(eta + h / 2 * k1, nu, t + h / 2)
            k3 = rhs(eta + h / 2 * k2, nu, t + h / 2)
            k4 = rhs(eta + h * k3, nu, t + h)
            eta = eta + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(eta)
    return np.array(out)


def reference_ivp(d) -> np.ndarray:
    """eta at t = 0, DT, ..., N DT with solve_ivp (rtol 1e-12), one call per constant-input segment."""
    f = kinematics
    eta, out = np.zeros(3), [np.zeros(3)]
    for seg, nu in enumerate(INPUTS):
        t0 = seg * HOLD * DT
        grid = t0 + DT * np.arange(1, HOLD + 1)
        sol = solve_ivp(lambda t, e: f(e, nu, d(t, seg * HOLD)), (t0, grid[-1]), eta,
                        method="DOP853", t_eval=grid, rtol=1e-12, atol=1e-12)
        out.extend(sol.y.T)
        eta = sol.y[:, -1]
    return np.array(out)


def scenario_d(model):
    d = disturbance_of(model)
    return lambda t, step=0: d(t)


@pytest.fixture(scope="module")
def fmus(tmp_path_factory, paper):
    out = tmp_path_factory.mktemp("fmu")
    return {v: export_fmu(paper, out / f"paper{v}.fmu", fmi_version=v) for v in (2, 3)}


@pytest.fixture(scope="module")
def ref(paper):
    d = scenario_d(paper.disturbance)
    return {"rk4": reference_rk4(d), "ivp": reference_ivp(d)}


def assert_matches(traj, ref, tol=TOL):
    traj = np.asarray(traj)
    assert traj.shape == ref.shape
    err = np.abs(traj - ref).max()
    assert err <= tol, f"max |eta - reference| = {err:.3g}"


def test_reference_agrees_with_itself(ref):
    assert_matches(ref["rk4"], ref["ivp"], 1e-8)
    assert np.abs(ref["rk4"][-1]).max() > 1.0  # the inputs move the vessel


# ------------------------------------------------------------------------------ validity
@pytest.mark.parametrize("version", [2, 3])
def test_fmu_is_valid(fmus, version):
    from fmpy.validation import validate_fmu

    path = fmus[version]
    assert validate_fmu(str(path)) == []

    fmutool = Path(sys.executable).with_name("fmutool")
    exe = str(fmutool) if fmutool.exists() else shutil.which("fmutool")
    assert exe, "fmutool (fmu-manipulation-toolbox) not found"
    proc = subprocess.run([exe, "-input", str(path), "-check"], capture_output=True, text=True, timeout=120)
    log = re.sub(r"\x1b\[[0-9;]*m", "", proc.stdout + proc.stderr)
    levels = [line.split("|")[0].strip() for line in log.splitlines() if "|" in line]
    assert proc.returncode == 0, log
    assert "ERROR" not in levels and "CRITICAL" not in levels, log
    assert f"This FMU seems to be compliant with FMI-{version}.0." in log, log
    assert f"No semantic error against the FMI-{version} standard." in log, log

    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        platform = {2: "linux64", 3: "x86_64-linux"}[version]
        binary = zf.read(f"binaries/{platform}/usvx_paper.so")
    md = fmpy.read_model_description(str(path))
    assert md.guid.encode() in binary  # GUID / instantiationToken compiled in
    assert md.modelExchange is not None and md.coSimulation is not None
    assert {"modelDescription.xml", f"sources/fmi{version}.c", "sources/usvx_model.c", "sources/usvx_plant.c"} <= names
    if version == 3:
        assert "sources/buildDescription.xml" in names
    variables = {v.name: v for v in md.modelVariables}
    assert all(v.unit for v in md.modelVariables) and all(v.description for v in md.modelVariables)
    assert [variables[n].causality for n in ("u", "v", "r", "x", "y", "psi", "d_x")] == ["input"] * 3 + ["output"] * 4
    assert variables["current_speed"].variability == "tunable" and variables["x0"].variability == "fixed"
    assert float(variables["sin_amplitude_x"].start) == 0.1 and float(variables["max_step"].start) == 0.01


@pytest.mark.parametrize("version", [2, 3])
def test_rebuild_from_sources(fmus, version, tmp_path):
    """sources/ is complete: compiling it alone gives a binary that behaves identically."""
    with zipfile.ZipFile(fmus[version]) as zf:
        zf.extractall(tmp_path)
    platform = {2: "linux64", 3: "x86_64-linux"}[version]
    so = tmp_path / "binaries" / platform / "usvx_paper.so"
    so.unlink()
    src = sorted((tmp_path / "sources").glob("*.c"))
    subprocess.run(["gcc", *GCC_FLAGS, "-I", str(tmp_path / "sources"), "-o", str(so), *map(str, src), "-lm"], check=True)
    assert_matches(run_fmpy_cs(tmp_path, version), run_fmpy_cs(fmus[version], version), 0.0)


@pytest.mark.parametrize("version", [2, 3])
def test_every_fmi_function_is_exported(fmus, version, tmp_path):
    """fmpy binds every function of the FMI header when it loads a binary: all must be there."""
    import ctypes

    header = (Path(fmpy.__file__).parent / "c-code" / f"fmi{version}Functions.h").read_text()
    names = re.findall(rf"FMI{version}_Export\s+fmi{version}\w+TYPE\s+(fmi{version}\w+)\s*;", header)
    assert len(names) == {2: 44, 3: 75}[version]
    with zipfile.ZipFile(fmus[version]) as zf:
        zf.extractall(tmp_path)
    lib = ctypes.CDLL(str(next((tmp_path / "binaries").glob("*/usvx_paper.so"))))
    assert [n for n in names if not hasattr(lib, n)] == []


def test_wrong_guid_is_refused(fmus, capfd):
    md = fmpy.read_model_description(str(fmus[2]))
    slave = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=str(unzipped(fmus[2])),
                      modelIdentifier=md.coSimulation.modelIdentifier)
    # fmi2Instantiate returns NULL; fmpy then raises a plain Exception (no FMICallException: no status)
    with pytest.raises(Exception, match=r"^Failed to instantiate model$") as err:
        slave.instantiate()
    assert type(err.value) is Exception
    log = capfd.readouterr()
    assert f"fmi2Instantiate: wrong GUID {{00000000-0000-0000-0000-000000000000}}, expected {md.guid}" in log.out + log.err


# ------------------------------------------------------------------------------- fmpy
def unzipped(path) -> Path:
    """The FMU extracted next to itself (once)."""
    path = Path(path)
    if path.is_dir():
        return path
    folder = path.with_suffix("")
    if not folder.exists():
        fmpy.extract(str(path), unzipdir=str(folder))
    return folder


def slave(path, version, **parameters):
    """An initialized fmpy slave (parameters set before initialization) and get/set of Real variables by name."""
    md = fmpy.read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    cls = FMU2Slave if version == 2 else FMU3Slave
    s = cls(guid=md.guid, unzipDirectory=str(unzipped(path)), modelIdentifier=md.coSimulation.modelIdentifier)
    s.instantiate()
    get, set_ = (s.getReal, s.setReal) if version == 2 else (s.getFloat64, s.setFloat64)
    getter, setter = (lambda *names: get([vr[n] for n in names])), (lambda **kv: set_([vr[n] for n in kv], list(kv.values())))
    if parameters:
        setter(**parameters)
    if version == 2:
        s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    return s, getter, setter


def run_fmpy_cs(path, version, start=0, stop=N, s=None, on_step=None, **parameters):
    """x, y, psi at the communication points start..stop (the slave may be passed in, mid-run)."""
    own = s is None
    if own:
        s, get, set_ = slave(path, version, **parameters)
    else:
        s, get, set_ = s
    traj = [get(*NAMES)]
    for step in range(start, stop):
        if on_step:
            on_step(step, s, get, set_)
        set_(**dict(zip("uvr", nu_at(step))))
        s.doStep(currentCommunicationPoint=step * DT, communicationStepSize=DT)
        traj.append(get(*NAMES))
    if own:
        s.terminate()
        s.freeInstance()
    return np.array(traj)


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_co_simulation(fmus, ref, version):
    traj = run_fmpy_cs(fmus[version], version)
    assert_matches(traj, ref["rk4"], 1e-12)  # the same RK4 sub-steps
    assert_matches(traj, ref["ivp"])


@pytest.mark.parametrize("version", [2, 3])
def test_max_step(fmus, paper, version):
    """doStep takes ceil(h / max_step) equal RK4 sub-steps: 2 of 0.05 s for max_step = 0.07."""
    traj = run_fmpy_cs(fmus[version], version, max_step=0.07)
    assert_matches(traj, reference_rk4(scenario_d(paper.disturbance), max_step=0.07), 1e-12)
    assert np.abs(traj - run_fmpy_cs(fmus[version], version)).max() > 1e-10  # not the default 10 sub-steps


@pytest.mark.parametrize("version", [2, 3])
def test_fixed_parameters_and_outputs_cannot_be_set(fmus, version, capfd):
    s, get, set_ = slave(fmus[version], version, x0=1.5, psi0=-0.5)
    assert get("x", "y", "psi") == [1.5, 0.0, -0.5]
    setter = {2: "fmi2SetReal", 3: "fmi3SetFloat64"}[version]
    capfd.readouterr()
    for bad, why in (({"x0": 2.0}, "are fixed: set them before the end of initialization"),
                     ({"max_step": 0.05}, "are fixed: set them before the end of initialization"),
                     ({"x": 1.0}, "the outputs cannot be set"), ({"d_x": 0.0}, "the outputs cannot be set")):
        with pytest.raises(FMICallException, match=rf"^{setter} failed with status 3 \(error\)\.$") as err:
            set_(**bad)
        assert err.value.function == setter and err.value.status == 3  # fmiError, not a warning or fatal
        log = capfd.readouterr()
        assert f"{setter}: " in log.out + log.err and why in log.out + log.err, (bad, log)
    set_(sin_amplitude_x=0.0, u=1.0)  # tunable parameters and inputs can
    assert get("x0", "max_step", "sin_amplitude_x", "u") == [1.5, 0.01, 0.0, 1.0]
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_model_exchange(fmus, ref, version):
    """fmpy's own integrator (CVode) on the Model Exchange interface, inputs as step signals."""
    times = np.repeat(np.arange(len(INPUTS) + 1) * HOLD * DT, 2)[1:-1]
    values = np.repeat(INPUTS, 2, axis=0)
    signal = np.array([(t, *nu) for t, nu in zip(times, values)], dtype=[("time", float), ("u", float), ("v", float), ("r", float)])
    res = fmpy.simulate_fmu(str(fmus[version]), fmi_type="ModelExchange", stop_time=N * DT, output_interval=DT,
                            input=signal, relative_tolerance=1e-12, output=list(NAMES))
    t = res["time"]
    grid = np.arange(N + 1) * DT
    # at an input switch the result holds the values before and after the event: keep the first
    idx = [int(np.flatnonzero(np.isclose(t, tk, atol=1e-9))[0]) for tk in grid]
    traj = np.column_stack([res[n][idx] for n in NAMES])
    assert_matches(traj, ref["ivp"])


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_state_get_set(fmus, version):
    """Save the state at t = 3, continue, restore (also through serialization), re-run: identical."""
    s3 = slave(fmus[version], version)
    s, get, set_ = s3
    first = run_fmpy_cs(None, version, 0, 30, s=s3)
    get_state, set_state, free_state, serialize, deserialize = (
        (s.getFMUstate, s.setFMUstate, s.freeFMUstate, s.serializeFMUstate, s.deSerializeFMUstate) if version == 2 else
        (s.getFMUState, s.setFMUState, s.freeFMUState, s.serializeFMUState, s.deserializeFMUState))
    state = get_state()
    blob = serialize(state)
    rest = run_fmpy_cs(None, version, 30, N, s=s3)
    set_state(state)
    assert get(*NAMES) == list(first[-1]) and get("time")[0] == pytest.approx(3.0, abs=1e-12)
    again = run_fmpy_cs(None, version, 30, N, s=s3)
    restored = deserialize(blob)
    set_state(restored)
    thrice = run_fmpy_cs(None, version, 30, N, s=s3)
    assert np.array_equal(rest, again) and np.array_equal(rest, thrice)
    free_state(state)
    free_state(restored)
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("version", [2, 3])
def test_tunable_current(fmus, paper, ref, version):
    """current_speed / current_direction set at t = 5 add the drift predicted by the reference."""
    speed, direction = 0.3, 0.8

    def tune(step, s, get, set_):
        if step == N // 2:
            set_(current_speed=speed, current_direction=direction)

    traj = run_fmpy_cs(fmus[version], version, on_step=tune)
    base = scenario_d(paper.disturbance)
    drift = speed * np.array([math.cos(direction), math.sin(direction), 0.0])
    tuned = reference_ivp(lambda t, step: base(t) + (drift if step >= N // 2 else 0.0))
    assert_matches(traj, tuned)
    moved = np.abs(traj[-1] - ref["ivp"][-1])[:2]
    assert moved == pytest.approx(np.abs(drift[:2]) * (N - N // 2) * DT, rel=1e-6)


# ------------------------------------------------------------------------- libcosimpy
def test_libcosimpy(fmus, ref):
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave
    except (ImportError, OSError) as e:
        unavailable(f"libcosimpy cannot be imported ({type(e).__name__}: {e}); pip install -e '.[test]'")
    log_output_level(CosimLogLevel.ERROR)
    md = fmpy.read_model_description(str(fmus[2]))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ex = CosimExecution.from_step_size(step_size=int(round(DT * 1e9)))  # FMI 2.0 only: FMI 3.0 crashes libcosim
    index = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmus[2]), instance_name="plant"))
    override, observer = CosimManipulator.create_override(), CosimObserver.create_last_value()
    ex.add_manipulator(override)
    ex.add_observer(observer)
    traj = []
    for step in range(N + 1):
        if step:
            assert ex.step()
        traj.append(observer.last_real_values(index, [vr[n] for n in NAMES]))
        override.slave_real_values(index, [vr[n] for n in "uvr"], list(nu_at(step)))
    del observer, override, ex  # observer and manipulator before the execution (the other order corrupts the heap)
    assert_matches(traj, ref["ivp"])
    assert_matches(traj, ref["rk4"], 1e-12)


# ----------------------------------------------------------------------------- ecospy
@pytest.mark.parametrize("version", [2, 3])
def test_ecospy(fmus, ref, version):
    ecospy = import_ecospy()
    from ecospy.lib import EcosLib

    EcosLib.set_log_level("err")
    with ecospy.EcosSimulationStructure() as structure:
        structure.add_model("plant", fmus[version])
        with ecospy.EcosSimulation(structure=structure, step_size=DT) as sim:
            sim.init()
            traj = []
            for step in range(N + 1):
                if step:
                    sim.step()
                traj.append([sim.get_real(f"plant::{n}") for n in NAMES])
                for n, value in zip("uvr", nu_at(step)):
                    sim.set_real(f"plant::{n}", float(value))
            sim.terminate()
    assert_matches(traj, ref["ivp"])
    assert_matches(traj, ref["rk4"], 1e-12)


@pytest.mark.parametrize("version", [2, 3])
def test_ecos_command_line(fmus, ref, version, tmp_path):
    """The `ecos simulate` program with a scenario file that switches the inputs."""
    exe = ecos_program(tmp_path)
    actions = "\n".join(
        f'  <ecos:action t="{seg * HOLD * DT!r}">'
        + "".join(f'<ecos:variable id="instance::{n}"><ecos:real value="{v!r}"/></ecos:variable>' for n, v in zip("uvr", nu))
        + "</ecos:action>" for seg, nu in enumerate(INPUTS.tolist()))
    (tmp_path / "inputs.xml").write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<ecos:Scenario xmlns:ecos='
        f'"http://github.com/Ecos-platform/libecos/resources/schema/ScenarioConfig" name="inputs" eps="1e-6">\n{actions}\n</ecos:Scenario>\n')
    proc = subprocess.run([str(exe), "simulate", "--path", str(fmus[version]), "--stepSize", repr(DT), "--stopTime", repr(N * DT),
                           "--scenarioConfig", "inputs.xml", "--noParallel", "-l", "warn"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import pandas as pd

    csv = pd.read_csv(tmp_path / f"{fmus[version].stem}.csv", skipinitialspace=True)
    assert np.allclose(csv["instance::u[REAL]"].iloc[1:], [nu_at(s)[0] for s in range(N)])  # the scenario applied
    steps = np.rint(csv["time"].to_numpy() / DT).astype(int)
    traj = csv[[f"instance::{n}[REAL]" for n in NAMES]].to_numpy()[np.argsort(steps)]
    assert np.array_equal(np.sort(steps), np.arange(N + 1))
    assert_matches(traj, ref["ivp"])  # the CSV holds 6 decimals: rounding <= 5e-7


# ------------------------------------------------------------------------- the request
def test_random_disturbance_is_refused(paper, tmp_path):
    sc = variant(paper, disturbance={"kind": "random", "amplitude": [0.1, 0.1, 0.05]})
    with pytest.raises(FieldError, match="disturbance kind 'random' cannot be exported: ") as err:
        export_fmu(sc, tmp_path / "x.fmu")
    assert err.value.field == "disturbance"
    two = variant(paper, disturbance={"kind": "sum", "terms": [{"kind": "sinusoid"}, {"kind": "sinusoid"}]})
    with pytest.raises(FieldError, match="more than one 'sinusoid'"):
        export_fmu(two, tmp_path / "x.fmu")
    with pytest.raises(ExportError, match="FMI version 4"):
        export_fmu(paper, tmp_path / "x.fmu", fmi_version=4)
    assert not list(tmp_path.iterdir())


def test_several_currents_add_up():
    from usvx.export.plant import disturbance_start
    from usvx.model.disturbances import Current, SumOf

    start = disturbance_start(SumOf((Current(speed=0.3, direction=0.0), Current(speed=0.4, direction=math.pi / 2))))
    assert (start["current_speed"], start["current_direction"]) == pytest.approx((0.5, math.atan2(0.4, 0.3)))
    assert start["sin_amplitude_x"] == 0.0


def test_sum_of_sinusoid_and_current(paper, tmp_path):
    dist = {"kind": "sum", "terms": [{"kind": "sinusoid", "amplitude": [0.2, 0.1, 0.0], "phase": [0.5, 0.0, 0.0]},
                                     {"kind": "current", "speed": 0.25, "direction": -1.0}, {"kind": "none"}]}
    sc = variant(paper, disturbance=dist, vessel={"initial_pose": [1.0, -2.0, 0.3]})
    path = export_fmu(sc, tmp_path, fmi_version=2, model_name="sum plant")
    assert path == tmp_path / "sum_plant.fmu"
    start = {v.name: float(v.start) for v in fmpy.read_model_description(str(path)).modelVariables if v.start is not None}
    assert (start["sin_amplitude_x"], start["sin_phase_x"], start["current_speed"], start["current_direction"]) == (0.2, 0.5, 0.25, -1.0)
    assert (start["x0"], start["y0"], start["psi0"]) == (1.0, -2.0, 0.3)
    s, get, _ = slave(path, 2)
    assert get("x", "y", "psi") == [1.0, -2.0, 0.3]
    d = disturbance_of(sc.disturbance)(0.0)
    assert get("d_x", "d_y", "d_psi") == pytest.approx(list(d), abs=1e-15)
    s.terminate()
    s.freeInstance()
