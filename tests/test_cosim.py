"""The FMU driver (usvx.fmi, docs/method.md section 6.2) against the Modelica Reference FMUs: FMI 2.0 and 3.0, CS and ME,
and the mapping errors reported before a run starts (exit code 2)."""
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import unavailable
from usvx.errors import FieldError
from usvx.fmi.session import FmuSession, read
from usvx.fmi.variables import check_mapping

ROOT = Path(__file__).resolve().parents[1]


# the Reference FMUs these tests drive (the Van der Pol files differ in case between FMI 2 and 3)
REFERENCE_FMUS = ("Dahlquist_fmi2.fmu", "Dahlquist_fmi3.fmu", "*der_Pol*_fmi2.fmu", "*der_Pol*_fmi3.fmu",
                  "BouncingBall_fmi2.fmu", "BouncingBall_fmi3.fmu", "Feedthrough_fmi3.fmu")
SETUP = "bash fmu/reference_fmus.sh DIR && export USVX_REFERENCE_FMUS=DIR"


@pytest.fixture(scope="session")
def ref_fmus() -> Path:
    """The folder $USVX_REFERENCE_FMUS (.ci/run fetches the FMUs and sets it). Nothing is downloaded
    here: without it the tests skip, naming the set-up command, and under CI they fail."""
    env = os.environ.get("USVX_REFERENCE_FMUS")
    if not env:
        unavailable(f"USVX_REFERENCE_FMUS is not set: {SETUP}")
    missing = [name for name in REFERENCE_FMUS if not any(Path(env).glob(name))]
    if missing:
        unavailable(f"USVX_REFERENCE_FMUS={env} lacks {', '.join(missing)}: {SETUP}")
    return Path(env)


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("interface,solver", [("cs", None), ("me", "rk4"), ("me", "cvode")])
def test_dahlquist_through_the_driver(ref_fmus, version, interface, solver):
    """x' = -k x: ME integrated by RK4 or fmpy's CVode matches exp(-k t); the CS FMU's own solver
    is forward Euler at its 0.1 s step, which it matches to rounding."""
    path = ref_fmus / f"Dahlquist_fmi{version}.fmu"
    md = read(path)
    s = FmuSession(path, md, interface, me_substeps=10, me_solver=solver or "rk4", me_rtol=1e-10)
    s.set({"k": 0.7})
    s.initialize()
    x = [s.get_real(["x"])[0]]
    for _ in range(30):
        s.step(0.1)
        x.append(s.get_real(["x"])[0])
    s.close()
    n = np.arange(31)
    expected = np.exp(-0.7 * 0.1 * n) if interface == "me" else (1 - 0.7 * 0.1) ** n
    assert np.abs(np.array(x) - expected).max() < {None: 1e-12, "rk4": 1e-9, "cvode": 1e-8}[solver]


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("solver", ["rk4", "cvode"])
def test_van_der_pol_me_against_scipy(ref_fmus, version, solver):
    from scipy.integrate import solve_ivp

    path = next(ref_fmus.glob(f"*der_Pol*_fmi{version}.fmu"))
    md = read(path)
    s = FmuSession(path, md, "me", me_substeps=20, me_solver=solver, me_rtol=1e-10)
    s.initialize()
    names = ["x0", "x1"]
    start = s.get_real(names)
    mu = float(next(v.start for v in md.modelVariables if v.name == "mu"))
    traj = [start]
    for _ in range(20):
        s.step(0.1)
        traj.append(s.get_real(names))
    s.close()
    sol = solve_ivp(lambda t, x: [x[1], mu * (1 - x[0] ** 2) * x[1] - x[0]], (0, 2), start,
                    t_eval=np.arange(21) * 0.1, rtol=1e-11, atol=1e-12)
    assert np.abs(np.array(traj) - sol.y.T).max() < 1e-6


def _scenario(tmp_path, fmu, **plant):
    data = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    data["simulation"]["duration"] = 1.0
    data["plant"] = {"kind": "fmu", "fmu": str(fmu), **plant}
    p = tmp_path / "cosim.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _usvx(*args):
    exe = Path(sys.executable).with_name("usvx")
    cmd = [str(exe)] if exe.exists() else [shutil.which("usvx") or "usvx"]
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=120)


def _no_traceback(res):
    assert "Traceback" not in res.stderr + res.stdout


def test_mapping_onto_a_model_without_the_vessel_variables(ref_fmus, tmp_path):
    sc = _scenario(tmp_path, ref_fmus / "BouncingBall_fmi2.fmu")
    res = _usvx("validate", sc)
    assert res.returncode == 2, res.stderr
    _no_traceback(res)
    assert "plant.inputs.u" in res.stderr and "no variable 'u'" in res.stderr
    assert f"{sc}:" in res.stderr


@pytest.mark.parametrize("fmu,plant,field,fragment", [
    ("BouncingBall_fmi3.fmu", {"inputs": {"u": "h", "v": "h", "r": "h"}}, "plant.inputs.u", "causality 'output'"),
    ("Feedthrough_fmi3.fmu", {"inputs": {"u": "Int32_input", "v": "Float64_continuous_input", "r": "Float64_continuous_input"}},
     "plant.inputs.u", "of type Int32"),
    ("BouncingBall_fmi2.fmu", {"interface": "me", "inputs": {"u": "e", "v": "e", "r": "e"}}, "plant.interface", "event indicators"),
])
def test_mapping_errors(ref_fmus, tmp_path, fmu, plant, field, fragment):
    res = _usvx("validate", _scenario(tmp_path, ref_fmus / fmu, **plant))
    assert res.returncode == 2, res.stderr
    _no_traceback(res)
    assert field in res.stderr and fragment in res.stderr, res.stderr


def test_unit_error_is_reported(ref_fmus, tmp_path):
    """psi mapped onto a variable in metres."""
    src = ref_fmus / "Feedthrough_fmi3.fmu"
    # make a copy whose continuous output declares the unit m
    dst = tmp_path / "Feedthrough_units.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                text = text.replace('<Float64 name="Float64_continuous_output"',
                                    '<Float64 name="Float64_continuous_output" unit="m"', 1)
                if "<UnitDefinitions>" not in text:
                    text = text.replace("<ModelVariables>", '<UnitDefinitions><Unit name="m"/></UnitDefinitions>\n<ModelVariables>', 1)
                data = text.encode()
            zout.writestr(item, data)
    md = read(dst)
    assert next(v for v in md.modelVariables if v.name == "Float64_continuous_output").unit == "m"
    io = {"u": "Float64_continuous_input", "v": "Float64_continuous_input", "r": "Float64_continuous_input"}
    with pytest.raises(FieldError) as err:
        check_mapping(md, dst, "cs", io, {"x": "Float64_continuous_output", "y": "Float64_continuous_output",
                                         "psi": "Float64_continuous_output"}, [], {})
    assert err.value.field == "plant.outputs.psi" and "'m'" in str(err.value) and "'rad'" in str(err.value)


def test_platform_the_fmu_lacks(ref_fmus, tmp_path):
    src = ref_fmus / "Dahlquist_fmi2.fmu"
    dst = tmp_path / "no_linux.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if not item.filename.startswith("binaries/linux64"):
                zout.writestr(item, zin.read(item.filename))
    with pytest.raises(FieldError) as err:
        check_mapping(read(dst), dst, "cs", {"u": "x", "v": "x", "r": "x"}, {"x": "x", "y": "x", "psi": "x"}, [], {})
    assert err.value.field == "plant.fmu" and "linux64" in str(err.value) and "darwin64" in str(err.value)


def test_not_an_fmu_and_missing_file(tmp_path):
    bad = tmp_path / "notes.fmu"
    bad.write_text("not a zip")
    for path, fragment in ((bad, "not an FMU"), (tmp_path / "absent.fmu", "file not found")):
        with pytest.raises(FieldError) as err:
            read(path)
        assert fragment in str(err.value)
    res = _usvx("validate", _scenario(tmp_path, tmp_path / "absent.fmu"))
    assert res.returncode == 2 and "plant.fmu" in res.stderr and "file not found" in res.stderr
    _no_traceback(res)


def test_inspect_lists_variables(ref_fmus):
    res = _usvx("inspect", ref_fmus / "BouncingBall_fmi3.fmu")
    assert res.returncode == 0, res.stderr
    assert "FMI 3.0" in res.stdout and "Co-Simulation" in res.stdout and "Model Exchange" in res.stdout
    line = next(l for l in res.stdout.splitlines() if l.startswith("g "))
    assert "parameter" in line and "m/s2" in line and "-9.81" in line
    res = _usvx("inspect", "/nonexistent.fmu")
    assert res.returncode == 2 and "file not found" in res.stderr
