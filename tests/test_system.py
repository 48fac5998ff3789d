"""Multi-FMU plants on libcosim (usvx.fmi.system, usvx.plant.system; docs/method.md section 6.5), on the
OSP DP-ship FMUs of $USVX_DP_SHIP and on a system made of usvx's own exported FMU.

The reference for the stepping is the same engine driven directly by libcosimpy's own API (no usvx
code): it checks usvx's mapping of 'instance.variable' names, its stepping and its timing.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, console_script, dp_ship_folder, need_module

need_module("libcosimpy", "pip install libcosimpy (usvx's system plant runs on libcosim)")
need_module("fmpy", "pip install fmpy")

STRUCTURE = ROOT / "fmu" / "dp_ship" / "OspSystemStructure.xml"
FORCES = {"X": "ThMPC.refx", "Y": "ThMPC.refy", "N": "ThMPC.refMz"}
POSE = {"x": "NLPobserver.y_hat[1]", "y": "NLPobserver.y_hat[2]", "psi": "NLPobserver.y_hat[3]"}
RATES = {"u": "NLPobserver.v_hat[1]", "v": "NLPobserver.v_hat[2]", "r": "NLPobserver.v_hat[3]"}


@pytest.fixture(scope="module")
def dp_ship() -> Path:
    return dp_ship_folder()


def _usvx() -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def _cli(args, tmpdir: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    tmpdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmpdir), MPLBACKEND="Agg")
    return subprocess.run(_usvx() + [str(a) for a in args], capture_output=True, text=True, env=env, timeout=timeout)


def _dp_scenario(path: Path, duration: float = 2.0, **changes) -> Path:
    """A DP-ship hold at the origin through usvx's velocity loop (rough M, D: this checks the plant
    runs, not the tuning)."""
    data = {
        "name": path.stem,
        "vessel": {"initial_pose": [0.0, 0.0, 0.0]},
        "constraints": {"error_max": [5.0, 5.0, 0.5], "velocity_min": [-0.5, -0.5, -0.02],
                        "velocity_max": [0.5, 0.5, 0.02], "velocity_bounds_on": "absolute"},
        "disturbance": {"kind": "current", "speed": 0.0, "direction": 0.0},
        "command": {"kind": "setpoint", "pose": [0.0, 0.0, 0.0]},
        "filter": {"zeta": 1.0, "wn": 0.05},
        "gains": {"Lambda": [-0.05, -0.05, -0.05], "P": "lyapunov"},
        "tube": {"shape": "box", "w_max": [0.05, 0.05, 0.002]},
        "mpc": {"horizon": 20, "dt": 1.0},
        "simulation": {"duration": duration, "substeps": 5},
        "plant": {
            "kind": "system", "structure": str(STRUCTURE), "fmu_dir": "${USVX_DP_SHIP}", "outputs": dict(POSE),
            "extra_outputs": ["ThMPC.Fxg", "ThMPC.Fyg", "ThMPC.Mzg"],
            "velocity_loop": {"forces": dict(FORCES), "force_frame": "earth", "velocity": dict(RATES),
                              "velocity_frame": "earth", "M": [3.3e6, 5.5e6, 3.0e9], "D": [5.0e4, 2.0e5, 2.0e8],
                              "bandwidth": 0.2, "integral_time": 20.0, "force_max": [1.5e6, 1.0e6, 5.0e7]},
        },
        "output": {"dir": str(path.parent / f"out_{path.stem}"), "plots": False},
    }
    for dotted, value in changes.items():
        *head, last = dotted.split(".")
        d = data
        for k in head:
            d = d[k]
        d[last] = value
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# ------------------------------------------------------------------ stepping against libcosimpy
def _direct(dp_ship: Path, tmp: Path, forces, steps: int, every: int) -> np.ndarray:
    """The shipped structure run by libcosimpy's own API: sources made absolute by text replacement,
    an override manipulator holding the forces, one base step at a time; y_hat, v_hat every `every`."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    text = STRUCTURE.read_text()
    for n in ("OSOM", "ThMPC", "NLPobserver"):
        text = text.replace(f'source="{n}.fmu"', f'source="{dp_ship / (n + ".fmu")}"')
    (tmp / "direct.xml").write_text(text)
    ex = CosimExecution.from_osp_config_file(str(tmp / "direct.xml"))
    idx = {i.name.decode(): i.index for i in ex.slave_infos()}
    refs = {(k, v.name.decode()): v.reference for k in idx for v in ex.slave_variables(idx[k])}
    man, obs = CosimManipulator.create_override(), CosimObserver.create_last_value()
    ex.add_manipulator(man)
    ex.add_observer(obs)
    th, ob = idx["ThMPC"], idx["NLPobserver"]
    ins = [refs[("ThMPC", n)] for n in ("refx", "refy", "refMz")]
    outs = [refs[("NLPobserver", f"{g}[{i}]")] for g in ("y_hat", "v_hat") for i in (1, 2, 3)]
    rows = []
    for k in range(steps):
        man.slave_real_values(th, ins, list(forces))
        assert ex.step()
        if (k + 1) % every == 0:
            rows.append(obs.last_real_values(ob, outs))
    assert ex.status().current_time == steps * 40_000_000
    del obs, man, ex
    return np.array(rows)


@pytest.mark.parametrize("isolation", ["none", "process"])
def test_session_steps_the_structure_as_libcosimpy_does(dp_ship, tmp_path, isolation):
    """Constant global force demands for 5 s in communication steps of 0.2 s (5 base steps): the same
    y_hat and v_hat as libcosimpy's own API at the same instants; t = 0 values are the observer's start."""
    from usvx.fmi.isolated import IsolatedSession
    from usvx.fmi.system import SystemSession, load_structure

    forces, h, n = [2.0e5, -1.0e5, 3.0e6], 0.2, 25
    s = load_structure(STRUCTURE, dp_ship)
    session = SystemSession(s) if isolation == "none" else IsolatedSession(STRUCTURE, None, "cs", system=s)
    try:
        session.initialize()
        ins = session.refs([FORCES[k] for k in "XYN"])
        outs = session.refs([*POSE.values(), *RATES.values()])
        assert np.array_equal(session.get_real(outs), np.zeros(6))  # NLPobserver starts at rest at 0
        got = np.array([session.advance(ins, forces, h, outs) for _ in range(n)])
        assert session.t == pytest.approx(n * h, abs=1e-12)
    finally:
        session.close()
    want = _direct(dp_ship, tmp_path, forces, n * 5, 5)
    assert np.abs(want[-1, :2]).max() > 0.005  # the forces moved the ship: the comparison is not of zeros
    assert np.array_equal(got, want), np.abs(got - want).max()


# ------------------------------------------------------------------ the closed loop
def test_the_shipped_dp_ship_hold_keeps_its_calibrated_tube_for_100_s(dp_ship, tmp_path):
    """scenarios/dp_ship_hold.yaml (its tube calibrated on other set points, docs/method.md section
    4.5) for its first 100 s: usvx's velocity loop drives ThMPC from NLPobserver's y_hat, v_hat. The
    tube holds (ratio <= 1, no constraint violation), ThMPC realises the demanded global forces (the
    realised Fxg follows the demand tau_X once the drift force is built up), and TMPDIR stays empty."""
    data = yaml.safe_load((ROOT / "scenarios" / "dp_ship_hold.yaml").read_text())
    data["simulation"]["duration"] = 100.0
    data["plant"]["structure"] = str(STRUCTURE)
    data["plant"]["fmu_dir"] = str(dp_ship)
    data["output"] = {"dir": str(tmp_path / "out"), "plots": False}
    path = tmp_path / "hold.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    r = _cli(["run", path, "-q"], tmp_path / "tmp")
    assert r.returncode == 0, r.stderr
    assert list((tmp_path / "tmp").iterdir()) == []  # no resolved structure, no unpacked FMU left
    ts = pd.read_parquet(tmp_path / "out" / "timeseries.parquet")
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["completed"] is True and m["steps"] == 100
    assert m["constraint_violations"] == 0
    assert m["tube_max_ratio"] <= 1.0
    pose = ts[["x", "y", "psi"]].to_numpy()
    assert np.all(np.isfinite(pose)) and np.hypot(pose[:, 0], pose[:, 1]).max() < 1.0
    tau = ts[["tau_X", "tau_Y", "tau_N"]].to_numpy()[:-1]
    force_max = np.asarray(data["plant"]["velocity_loop"]["force_max"], float)
    assert np.all(np.abs(tau) <= force_max + 1e-6) and np.abs(tau[:, 0]).max() > 1e4  # the loop did push
    # ThMPC realises the demand: the realised surge force (sampled at t_k+1's start, so the row
    # after) within 25 % of the demand's RMS over the last 50 s
    late = slice(50, 99)
    demand = tau[late, 0]
    realised = ts["fmu_ThMPC.Fxg"].to_numpy()[1:][late]
    assert np.sqrt(np.mean((realised - demand) ** 2)) < 0.25 * np.sqrt(np.mean(demand ** 2))


# ------------------------------------------------------------------ bad input: exit 2, the field named
def _structure(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / f"{name}.xml"
    p.write_text(text)
    return str(p)


BAD = {  # name -> (changes to the scenario (callable of tmp_path), field, words of the message)
    "missing": (lambda t: {"plant.structure": str(t / "nope.xml")}, "plant.structure", "file not found"),
    "not_xml": (lambda t: {"plant.structure": _structure(t, "x", "hello <")}, "plant.structure",
                "not a readable XML file"),
    "entity": (lambda t: {"plant.structure": _structure(
        t, "e", '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
        '<OspSystemStructure><BaseStepSize>&e;</BaseStepSize></OspSystemStructure>')},
        "plant.structure", "<BaseStepSize> is None"),
    "refused": (lambda t: {"plant.structure": _structure(
        t, "r", STRUCTURE.read_text().replace("<Algorithm>fixedStep</Algorithm>", "")),
        "plant.fmu_dir": "${USVX_DP_SHIP}"}, "plant.structure",
        "libcosim refused the system", "Invalid algorithm choice"),
    "source": (lambda t: {"plant.fmu_dir": str(t)}, "plant.fmu_dir", "the FMU of simulator 'OSOM'",
               "OSOM.fmu does not exist"),
    "instance": (lambda t: {"plant.outputs.x": "NLPobs.y_hat[1]"}, "plant.outputs.x",
                 "names no instance of the structure", "OSOM, ThMPC, NLPobserver"),
    "no_dot": (lambda t: {"plant.extra_outputs": ["Fxg"]}, "plant.extra_outputs",
               "is not of the form 'instance.variable'"),
    "variable": (lambda t: {"plant.velocity_loop.velocity.u": "NLPobserver.V_hat[1]"},
                 "plant.velocity_loop.velocity.u", "no variable 'V_hat[1]'", "did you mean 'v_hat[1]'"),
    "causality": (lambda t: {"plant.outputs.y": "NLPobserver.y[2]"}, "plant.outputs.y",
                  "'y[2]' has causality 'input'; usvx needs output"),
    "driven": (lambda t: {"plant.velocity_loop.forces.X": "NLPobserver.tau[1]"}, "plant.velocity_loop.forces.X",
               "already driven by the structure's connection from 'ThMPC.Fxg'"),
    "parameter": (lambda t: {"plant.parameters": {"ThMPC.Fmaxx": 1.0}}, "plant.parameters.ThMPC.Fmaxx",
                  "no variable 'Fmaxx'"),
    "substeps": (lambda t: {"simulation.substeps": 3}, "simulation.substeps",
                 "not a whole number of the system's BaseStepSize (0.04 s", "a divisor of mpc.dt / BaseStepSize = 25"),
    "pose": (lambda t: {"vessel.initial_pose": [1.0, 0.0, 0.0]}, "vessel.initial_pose",
             "the system starts at [0.0, 0.0, 0.0] but the scenario at [1.0, 0.0, 0.0]"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_system_input_exits_2_naming_the_field(dp_ship, tmp_path, monkeypatch, case):
    """`usvx run` in-process (typer's CliRunner; the plant runs in its child process as usual)."""
    import tempfile

    from typer.testing import CliRunner

    from usvx.cli import app

    make, field, *words = BAD[case]
    path = _dp_scenario(tmp_path / f"{case}.yaml", **make(tmp_path))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    monkeypatch.setattr(tempfile, "tempdir", None)
    r = CliRunner().invoke(app, ["run", str(path), "-q"])
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output
    line = r.output.strip().splitlines()[-1]
    assert f"{path}:" in line and f": {field}: " in line, line
    for w in words:
        assert w in line, line
    assert list((tmp_path / "tmp").iterdir()) == []
    assert not (tmp_path / f"out_{case}").exists()


# ------------------------------------------------------------------ systems of usvx's own FMU
@pytest.fixture(scope="module")
def own(tmp_path_factory):
    """usvx's exported paper plant (velocity inputs u, v, r in m/s, rad/s) and a copy whose fmi2DoStep
    returns fmi2Error from t = 1 s (built by tests/fmu_builders.py, as tests/test_fmu_isolation.py builds its
    bad FMUs)."""
    import shutil

    if shutil.which("gcc") is None:
        pytest.skip("gcc is not on PATH: usvx's exported FMU is compiled from C")
    from fmu_builders import build_fmu, good_fmu
    from test_fmu_isolation import FAULTS

    folder = tmp_path_factory.mktemp("own")
    good = good_fmu(folder / "good.fmu")
    bad = build_fmu(good, FAULTS["error"], folder / "bad.fmu")
    crash = build_fmu(good, FAULTS["segfault"], folder / "crash.fmu")
    for name in ("good", "bad", "crash"):
        (folder / f"{name}.xml").write_text(
            '<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">'
            '<BaseStepSize>0.01</BaseStepSize><Algorithm>fixedStep</Algorithm>'
            f'<Simulators><Simulator name="vessel" source="{name}.fmu"/></Simulators></OspSystemStructure>')
    return folder


def _own_scenario(path: Path, structure: Path, **plant) -> Path:
    """scenarios/paper_fmu.yaml, 3 s, on a one-FMU system of usvx's exported plant."""
    data = yaml.safe_load((ROOT / "scenarios" / "paper_fmu.yaml").read_text())
    data["name"] = path.stem
    data["simulation"] = {"duration": 3.0}
    p = data["plant"]
    p.update(kind="system", structure=str(structure), step_timeout=5.0, **plant)
    p.pop("fmu")
    p.pop("interface")
    p["inputs"] = {k: f"vessel.{k}" for k in ("u", "v", "r")}
    p["outputs"] = {k: f"vessel.{k}" for k in ("x", "y", "psi")}
    p["extra_outputs"] = [f"vessel.{k}" for k in p["extra_outputs"]]
    p["pose_parameters"] = {k: f"vessel.{v}" for k, v in p["pose_parameters"].items()}
    data["output"] = {"dir": str(path.parent / f"out_{path.stem}"), "plots": False}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def own_good(own) -> Path:
    """The good one-FMU system run for 3 s (isolated): its output folder."""
    path = _own_scenario(own / "good_run.yaml", own / "good.xml")
    r = _cli(["run", path, "-q"], own / "tmp_good")
    assert r.returncode == 0, r.stderr
    assert list((own / "tmp_good").iterdir()) == []
    return own / "out_good_run"


def test_a_velocity_plant_given_a_velocity_loop_exits_2(own, tmp_path):
    loop = {"forces": {"X": "vessel.u", "Y": "vessel.v", "N": "vessel.r"},
            "velocity": {"u": "vessel.x", "v": "vessel.y", "r": "vessel.psi"}, "M": [1, 1, 1], "D": [1, 1, 1],
            "force_max": [1, 1, 1]}
    path = _own_scenario(tmp_path / "vel.yaml", own / "good.xml", velocity_loop=loop)
    r = _cli(["run", path, "-q"], tmp_path / "tmp")
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "plant.velocity_loop.forces.X" in line and "'u' is a velocity input (unit 'm/s')" in line, line
    assert "needs no velocity loop" in line


def test_offset_free_on_a_system_plant_estimates_the_fmus_current(own, tmp_path):
    """controller.kind offset_free on the one-FMU system (docs/method.md section 5.6): the controller's observer,
    fed the system's pose outputs and its own commands only, estimates the current inside the exported plant,
    and the run equals the same FMU run as plant.kind fmu."""
    current = {"sin_amplitude_x": 0.0, "sin_amplitude_y": 0.0, "sin_amplitude_psi": 0.0, "current_speed": 0.2,
               "current_direction": float(np.pi / 4)}
    path = _own_scenario(tmp_path / "of_system.yaml", own / "good.xml", isolation="none",
                         parameters={f"vessel.{k}": v for k, v in current.items()})
    data = yaml.safe_load(path.read_text())
    data.update(controller={"kind": "offset_free"}, disturbance={"kind": "current", "speed": 0.2,
                                                               "direction": float(np.pi / 4)},
                tube={"shape": "box", "w_max": "auto"}, gains={"P": "lyapunov"}, simulation={"duration": 10.0})
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    fmu_data = dict(data, name="of_fmu", output={"dir": str(tmp_path / "out_of_fmu"), "plots": False})
    fmu_data["plant"] = {"kind": "fmu", "fmu": str(own / "good.fmu"), "interface": "cs", "isolation": "none",
                         "extra_outputs": ["d_x", "d_y", "d_psi"], "parameters": current,
                         "pose_parameters": {"x": "x0", "y": "y0", "psi": "psi0"}}
    fmu_path = tmp_path / "of_fmu.yaml"
    fmu_path.write_text(yaml.safe_dump(fmu_data, sort_keys=False))
    for p in (path, fmu_path):
        r = _cli(["run", p, "-q"], tmp_path / "tmp")
        assert r.returncode == 0, r.stderr
    ts = pd.read_parquet(tmp_path / "out_of_system" / "timeseries.parquet")
    ts_fmu = pd.read_parquet(tmp_path / "out_of_fmu" / "timeseries.parquet")
    cols = ["x", "y", "psi", "u", "v", "r", "dhat_x", "dhat_y", "dhat_psi"]
    assert np.allclose(ts[cols].to_numpy(), ts_fmu[cols].to_numpy(), rtol=0, atol=1e-12, equal_nan=True)
    d = 0.2 * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])
    last = ts[ts.t >= 5.0].dropna(subset=["dhat_x"])[["dhat_x", "dhat_y", "dhat_psi"]].to_numpy()
    assert np.abs(last - d).max() < 1e-6


@pytest.mark.parametrize("fmu,isolation,marker", [("bad", "none", "fmi2DoStep failed with status 3 (error)"),
                                                   ("crash", "process", "killed by signal SIGSEGV")])
def test_a_system_failing_mid_run_keeps_its_partial_timeseries(own, own_good, tmp_path, fmu, isolation, marker):
    """The exported plant as a one-FMU system agrees with the plain FMU run until its fault at t = 1 s;
    then exit 1, a message naming the system and the step, the rows before it kept, TMPDIR empty."""
    path = _own_scenario(tmp_path / "bad.yaml", own / f"{fmu}.xml", isolation=isolation)
    r = _cli(["run", path, "-q"], tmp_path / "tmp")
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("error: the run stopped early"))
    assert f"the system {own / f'{fmu}.xml'}" in line and "in the step from t = 1 s to 1.01 s" in line, line
    if isolation == "process":
        assert marker in line, line
    ts = pd.read_parquet(tmp_path / "out_bad" / "timeseries.parquet")
    ts_good = pd.read_parquet(own_good / "timeseries.parquet")
    assert np.allclose(ts.t, np.arange(11) * 0.1)
    for col in ("x", "y", "psi", "u", "v", "r"):
        assert np.allclose(ts[col].to_numpy()[:10], ts_good[col].to_numpy()[:10], rtol=0, atol=1e-12), col
    assert list((tmp_path / "tmp").iterdir()) == []


def test_dp_ship_move_north_stopped_by_timeout_keeps_every_sample_it_computed(dp_ship, tmp_path):
    """`timeout -s TERM 30 usvx run scenarios/dp_ship_move_north.yaml` (the shipped file, as a user runs
    it, its compiled Functions cached first by `usvx validate`): a complete run folder marked stopped
    by SIGTERM, and every sample computed before the signal equal to an uninterrupted run
    of the same samples to 1e-12 (every column but the solver's timing)."""
    import shutil

    from usvx import experiment
    from usvx.spec.scenario import load_scenario

    if shutil.which("timeout") is None:
        pytest.skip("coreutils' timeout is not on PATH")
    shipped = ROOT / "scenarios" / "dp_ship_move_north.yaml"
    env_dir = tmp_path / "tmp"
    assert _cli(["validate", shipped], env_dir).returncode == 0
    out = tmp_path / "north"
    r = subprocess.run(["timeout", "-s", "TERM", "30"] + _usvx() + ["run", str(shipped), "--out", str(out), "--no-plots",
                                                                    "-q"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, TMPDIR=str(env_dir),
                                                                              MPLBACKEND="Agg"))
    # timeout's own exit code is 124; it sends SIGTERM to its whole process group (usvx and the
    # system's child process, which leaves the stop to usvx)
    assert r.returncode == 124 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == f"error: interrupted; the partial timeseries and metrics are in {out}", r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["north", "tmp"]  # no hidden folder, no lock left
    assert list(env_dir.iterdir()) == []
    m = json.loads((out / "metrics.json").read_text())
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert m["completed"] is False and m["stopped_by"] == "SIGTERM", m
    assert ts.qp_status.iloc[-1] == "end" and m["steps"] == len(ts) - 1 >= 5, m["steps"]
    sc, _ = load_scenario(shipped)
    sc.simulation.duration = m["steps"] * sc.mpc.dt
    exp = experiment.build(sc)
    try:
        quiet = experiment.run(exp).timeseries
    finally:
        exp.close()
    assert list(quiet.columns) == list(ts.columns) and len(quiet) == len(ts)
    for col in ts.columns:
        if col == "solve_time_us":
            continue
        if not pd.api.types.is_numeric_dtype(ts[col]):
            assert ts[col].tolist() == quiet[col].tolist(), col
        else:
            np.testing.assert_allclose(ts[col].to_numpy(), quiet[col].to_numpy(), rtol=0, atol=1e-12, err_msg=col)
