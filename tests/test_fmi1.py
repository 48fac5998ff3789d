"""FMI 1.0 in usvx's FMU driver (docs/method.md section 6.2): Co-Simulation and Model Exchange,
`usvx inspect`, the mapping checks and `usvx run`.

Two kinds of FMU, both independent of usvx's own code:
- a kinematic vessel (eq. 1, inputs u, v, r; outputs x, y, psi; parameters x0, y0, psi0) written
  here in C against fmpy's FMI 1.0 header and compiled in the test, as a Model Exchange archive and
  as a Co-Simulation archive (the CS one integrates exactly over each step: with u, v, r held, psi
  is linear in t and x, y have a closed form). The ME FMU is checked against that closed form, and
  `usvx run` on each is checked against usvx's built-in plant (a second implementation);
- the OSP DP-ship's OSOM vessel (a 20-sim FMI 1.0 CS FMU, $USVX_DP_SHIP), driven through usvx's
  FmuSession and through libcosim (libcosimpy, OSP's own master) with the same thrust.
"""
from __future__ import annotations

import math
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, dp_ship_folder, need_module, unavailable

need_module("fmpy", "pip install fmpy (usvx's FMU plant runs FMUs through it)")

from usvx import experiment  # noqa: E402
from usvx.errors import FieldError  # noqa: E402
from usvx.fmi.session import FmuSession, read  # noqa: E402
from usvx.fmi.variables import check_mapping, interfaces  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

GUID = "{6f1c2a52-usvx-fmi1-kinematic-vessel}"
IO = {"u": "u", "v": "v", "r": "r"}
POSE = {"x": "x", "y": "y", "psi": "psi"}
POSE_PARAMETERS = {"x": "x0", "y": "y0", "psi": "psi0"}

C_SOURCE = r"""
/* eq. 1 of docs/method.md as an FMI 1.0 FMU: states x, y, psi; inputs u, v, r (body velocities). */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "fmi1Functions.h"

#define PASTE2(a, b) a##_##b
#define PASTE(a, b) PASTE2(a, b)
#define FN(name) PASTE(MODEL_ID, name)
#define STR2(a) #a
#define STR(a) STR2(a)

enum { X, Y, PSI, U, V, R, X0, Y0, PSI0, DX, DY, DPSI, LEN, NV };
typedef struct { double r[NV]; double time; int initialized; } Inst;

static void derivatives(Inst *m) {
    double c = cos(m->r[PSI]), s = sin(m->r[PSI]);
    m->r[DX] = m->r[U] * c - m->r[V] * s;
    m->r[DY] = m->r[U] * s + m->r[V] * c;
    m->r[DPSI] = m->r[R];
}

static Inst *create(fmi1String guid) {
    if (!guid || strcmp(guid, MODEL_GUID) != 0) return NULL;
    Inst *m = (Inst *)calloc(1, sizeof(Inst));
    if (m) m->r[LEN] = 1.0;
    return m;
}

static void start(Inst *m) {
    m->r[X] = m->r[X0]; m->r[Y] = m->r[Y0]; m->r[PSI] = m->r[PSI0];
    m->initialized = 1;
    derivatives(m);
}

const char *FN(fmiGetVersion)(void) { return "1.0"; }
fmi1Status FN(fmiSetDebugLogging)(fmi1Component c, fmi1Boolean on) { (void)c; (void)on; return fmi1OK; }

fmi1Status FN(fmiGetReal)(fmi1Component c, const fmi1ValueReference vr[], size_t n, fmi1Real value[]) {
    Inst *m = (Inst *)c;
    derivatives(m);
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= NV) return fmi1Error;
        value[i] = m->r[vr[i]];
    }
    return fmi1OK;
}

fmi1Status FN(fmiSetReal)(fmi1Component c, const fmi1ValueReference vr[], size_t n, const fmi1Real value[]) {
    Inst *m = (Inst *)c;
    for (size_t i = 0; i < n; i++) {
        fmi1ValueReference k = vr[i];
        int ok = (k == U || k == V || k == R) || (!m->initialized && k <= PSI0);
        if (!ok) return fmi1Error;
        m->r[k] = value[i];
    }
    return fmi1OK;
}

fmi1Status FN(fmiGetInteger)(fmi1Component c, const fmi1ValueReference vr[], size_t n, fmi1Integer v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiGetBoolean)(fmi1Component c, const fmi1ValueReference vr[], size_t n, fmi1Boolean v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiGetString)(fmi1Component c, const fmi1ValueReference vr[], size_t n, fmi1String v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiSetInteger)(fmi1Component c, const fmi1ValueReference vr[], size_t n, const fmi1Integer v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiSetBoolean)(fmi1Component c, const fmi1ValueReference vr[], size_t n, const fmi1Boolean v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiSetString)(fmi1Component c, const fmi1ValueReference vr[], size_t n, const fmi1String v[]) { (void)c; (void)vr; (void)v; return n ? fmi1Error : fmi1OK; }

#ifndef CO_SIMULATION
/* ------------------------------------------------------------------ Model Exchange */
const char *FN(fmiGetModelTypesPlatform)(void) { return "standard32"; }
fmi1Component FN(fmiInstantiateModel)(fmi1String name, fmi1String guid, fmi1CallbackFunctions f, fmi1Boolean log) {
    (void)name; (void)f; (void)log; return create(guid);
}
void FN(fmiFreeModelInstance)(fmi1Component c) { free(c); }
fmi1Status FN(fmiSetTime)(fmi1Component c, fmi1Real t) { ((Inst *)c)->time = t; return fmi1OK; }
fmi1Status FN(fmiSetContinuousStates)(fmi1Component c, const fmi1Real x[], size_t nx) {
    Inst *m = (Inst *)c;
    if (nx != 3) return fmi1Error;
    memcpy(m->r, x, 3 * sizeof(double));
    return fmi1OK;
}
fmi1Status FN(fmiCompletedIntegratorStep)(fmi1Component c, fmi1Boolean *callEventUpdate) {
    (void)c; *callEventUpdate = fmi1False; return fmi1OK;
}
static void no_events(fmi1EventInfo *e) {
    e->iterationConverged = fmi1True; e->stateValueReferencesChanged = fmi1False; e->stateValuesChanged = fmi1False;
    e->terminateSimulation = fmi1False; e->upcomingTimeEvent = fmi1False; e->nextEventTime = 0.0;
}
fmi1Status FN(fmiInitialize)(fmi1Component c, fmi1Boolean tol, fmi1Real rtol, fmi1EventInfo *e) {
    (void)tol; (void)rtol; start((Inst *)c); no_events(e); return fmi1OK;
}
fmi1Status FN(fmiGetDerivatives)(fmi1Component c, fmi1Real dx[], size_t nx) {
    Inst *m = (Inst *)c;
    if (nx != 3) return fmi1Error;
    derivatives(m);
    dx[0] = m->r[DX]; dx[1] = m->r[DY]; dx[2] = m->r[DPSI];
    return fmi1OK;
}
fmi1Status FN(fmiGetEventIndicators)(fmi1Component c, fmi1Real z[], size_t nz) { (void)c; (void)z; return nz ? fmi1Error : fmi1OK; }
fmi1Status FN(fmiEventUpdate)(fmi1Component c, fmi1Boolean inter, fmi1EventInfo *e) { (void)c; (void)inter; no_events(e); return fmi1OK; }
fmi1Status FN(fmiGetContinuousStates)(fmi1Component c, fmi1Real x[], size_t nx) {
    if (nx != 3) return fmi1Error;
    memcpy(x, ((Inst *)c)->r, 3 * sizeof(double));
    return fmi1OK;
}
fmi1Status FN(fmiGetNominalContinuousStates)(fmi1Component c, fmi1Real x[], size_t nx) {
    (void)c; for (size_t i = 0; i < nx; i++) x[i] = 1.0; return fmi1OK;
}
fmi1Status FN(fmiGetStateValueReferences)(fmi1Component c, fmi1ValueReference vr[], size_t nx) {
    (void)c; for (size_t i = 0; i < nx; i++) vr[i] = (fmi1ValueReference)i; return fmi1OK;
}
fmi1Status FN(fmiTerminate)(fmi1Component c) { (void)c; return fmi1OK; }
#else
/* ------------------------------------------------------------------ Co-Simulation */
const char *FN(fmiGetTypesPlatform)(void) { return "standard32"; }
fmi1Component FN(fmiInstantiateSlave)(fmi1String name, fmi1String guid, fmi1String location, fmi1String mime,
                                      fmi1Real timeout, fmi1Boolean visible, fmi1Boolean interactive,
                                      fmi1CallbackFunctions f, fmi1Boolean log) {
    (void)name; (void)location; (void)mime; (void)timeout; (void)visible; (void)interactive; (void)f; (void)log;
    return create(guid);
}
fmi1Status FN(fmiInitializeSlave)(fmi1Component c, fmi1Real t0, fmi1Boolean stopDefined, fmi1Real tStop) {
    (void)stopDefined; (void)tStop; ((Inst *)c)->time = t0; start((Inst *)c); return fmi1OK;
}
fmi1Status FN(fmiTerminateSlave)(fmi1Component c) { (void)c; return fmi1OK; }
fmi1Status FN(fmiResetSlave)(fmi1Component c) { ((Inst *)c)->initialized = 0; return fmi1OK; }
void FN(fmiFreeSlaveInstance)(fmi1Component c) { free(c); }
fmi1Status FN(fmiSetRealInputDerivatives)(fmi1Component c, const fmi1ValueReference vr[], size_t n,
                                          const fmi1Integer o[], const fmi1Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi1Error; }
fmi1Status FN(fmiGetRealOutputDerivatives)(fmi1Component c, const fmi1ValueReference vr[], size_t n,
                                           const fmi1Integer o[], fmi1Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi1Error; }
fmi1Status FN(fmiCancelStep)(fmi1Component c) { (void)c; return fmi1Error; }
/* u, v, r held over [t, t + h]: psi = psi_0 + r s, and the integrals of cos psi and sin psi over the
   step are h sinc(r h / 2) cos(psi_mid) and h sinc(r h / 2) sin(psi_mid), psi_mid = psi_0 + r h / 2. */
fmi1Status FN(fmiDoStep)(fmi1Component c, fmi1Real t, fmi1Real h, fmi1Boolean newStep) {
    Inst *m = (Inst *)c;
    (void)newStep;
    if (!m->initialized || fabs(t - m->time) > 1e-9 * (1.0 + fabs(t)) || h <= 0) return fmi1Error;
    double a = 0.5 * m->r[R] * h, k = (fabs(a) < 1e-8) ? 1.0 - a * a / 6.0 : sin(a) / a;
    double pm = m->r[PSI] + a, c0 = cos(pm), s0 = sin(pm);
    m->r[X] += h * k * (m->r[U] * c0 - m->r[V] * s0);
    m->r[Y] += h * k * (m->r[U] * s0 + m->r[V] * c0);
    m->r[PSI] += m->r[R] * h;
    m->time = t + h;
    return fmi1OK;
}
fmi1Status FN(fmiGetStatus)(fmi1Component c, const fmi1StatusKind s, fmi1Status *v) { (void)c; (void)s; (void)v; return fmi1Discard; }
fmi1Status FN(fmiGetRealStatus)(fmi1Component c, const fmi1StatusKind s, fmi1Real *v) {
    if (s != fmi1LastSuccessfulTime) return fmi1Discard;
    *v = ((Inst *)c)->time; return fmi1OK;
}
fmi1Status FN(fmiGetIntegerStatus)(fmi1Component c, const fmi1StatusKind s, fmi1Integer *v) { (void)c; (void)s; (void)v; return fmi1Discard; }
fmi1Status FN(fmiGetBooleanStatus)(fmi1Component c, const fmi1StatusKind s, fmi1Boolean *v) { (void)c; (void)s; (void)v; return fmi1Discard; }
fmi1Status FN(fmiGetStringStatus)(fmi1Component c, const fmi1StatusKind s, fmi1String *v) { (void)c; (void)s; (void)v; return fmi1Discard; }
#endif
"""


def _variables() -> str:
    def sv(name, vr, unit, causality, variability="continuous", start=None, description=""):
        start_attr = f' start="{start}"' if start is not None else ""
        unit_attr = f' unit="{unit}"' if unit else ""
        return (f'  <ScalarVariable name="{name}" valueReference="{vr}" description="{description}" '
                f'variability="{variability}" causality="{causality}"><Real{unit_attr}{start_attr}/></ScalarVariable>')

    rows = [sv("x", 0, "m", "output", start=0.0, description="north"),
            sv("y", 1, "m", "output", start=0.0, description="east"),
            sv("psi", 2, "rad", "output", start=0.0, description="heading"),
            sv("u", 3, "m/s", "input", start=0.0), sv("v", 4, "m/s", "input", start=0.0),
            sv("r", 5, "rad/s", "input", start=0.0),
            sv("x0", 6, "m", "internal", "parameter", 0.0), sv("y0", 7, "m", "internal", "parameter", 0.0),
            sv("psi0", 8, "rad", "internal", "parameter", 0.0),
            sv("der(x)", 9, "m/s", "internal"), sv("der(y)", 10, "m/s", "internal"),
            sv("der(psi)", 11, "rad/s", "internal"),
            sv("L", 12, "m", "internal", "constant", 1.0, "a constant")]
    return "\n".join(rows)


def _model_description(identifier: str, cs: bool) -> str:
    implementation = ("<Implementation><CoSimulation_StandAlone><Capabilities "
                      'canHandleVariableCommunicationStepSize="true" canHandleEvents="true" canRejectSteps="false" '
                      'canInterpolateInputs="false" maxOutputDerivativeOrder="0" canRunAsynchronuously="false" '
                      'canSignalEvents="false" canBeInstantiatedOnlyOncePerProcess="false" '
                      'canNotUseMemoryManagementFunctions="true"/></CoSimulation_StandAlone></Implementation>\n'
                      if cs else "")
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<fmiModelDescription fmiVersion="1.0" modelName="kinematic_vessel" modelIdentifier="{identifier}" '
            f'guid="{GUID}" numberOfContinuousStates="3" numberOfEventIndicators="0" '
            'variableNamingConvention="flat">\n'
            '<UnitDefinitions><BaseUnit unit="m"/><BaseUnit unit="rad"/><BaseUnit unit="m/s"/>'
            '<BaseUnit unit="rad/s"/></UnitDefinitions>\n'
            '<DefaultExperiment startTime="0" stopTime="10"/>\n'
            f"<ModelVariables>\n{_variables()}\n</ModelVariables>\n{implementation}</fmiModelDescription>\n")


def _header_dir() -> Path:
    import fmpy

    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi1Functions.h").is_file():
        unavailable(f"fmpy {fmpy.__version__} ships no c-code/fmi1Functions.h: the FMI 1.0 test FMUs are built against it")
    return folder


def _build(folder: Path, identifier: str, cs: bool) -> Path:
    gcc = shutil.which("gcc")
    if gcc is None:
        unavailable("gcc is not on PATH: the FMI 1.0 test FMUs are compiled from C in the test")
    root = folder / identifier
    (root / "binaries" / "linux64").mkdir(parents=True)
    (root / "sources").mkdir()
    (root / "sources" / "kinematic_vessel.c").write_text(C_SOURCE)
    (root / "modelDescription.xml").write_text(_model_description(identifier, cs))
    cmd = [gcc, "-shared", "-fPIC", "-O2", "-std=gnu99", "-Wall", "-Werror", "-I", str(_header_dir()),
           f"-DMODEL_ID={identifier}", f"-DMODEL_GUID=\"{GUID}\"", *(["-DCO_SIMULATION"] if cs else []),
           "-o", str(root / "binaries" / "linux64" / f"{identifier}.so"), str(root / "sources" / "kinematic_vessel.c"),
           "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = folder / f"{identifier}.fmu"
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(root.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(root).as_posix())
    return out


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    import platform

    if platform.system() != "Linux" or platform.machine().lower() not in ("x86_64", "amd64"):
        unavailable("the FMI 1.0 test FMUs are built for linux64 only")
    folder = tmp_path_factory.mktemp("fmi1")
    return {"me": _build(folder, "kin1me", cs=False), "cs": _build(folder, "kin1cs", cs=True)}


def dp_ship() -> Path:
    return dp_ship_folder()


def closed_form(pose, nu, t: float) -> np.ndarray:
    """eq. 1 with the body velocity nu held for t seconds, from pose (written from the equations)."""
    x, y, psi = pose
    u, v, r = nu
    if abs(r) < 1e-12:
        ci, si = t * math.cos(psi), t * math.sin(psi)
    else:
        ci = (math.sin(psi + r * t) - math.sin(psi)) / r  # the integral of cos(psi + r s) over [0, t]
        si = (math.cos(psi) - math.cos(psi + r * t)) / r
    return np.array([x + u * ci - v * si, y + u * si + v * ci, psi + r * t])


# ----------------------------------------------------------------------------- the model descriptions
def test_fmpy_reads_the_test_fmus_as_fmi_1(fmus):
    """The hand-written model descriptions are valid FMI 1.0 (fmpy's schema), and the archives carry one
    interface each, as FMI 1.0 prescribes; parameters read as causality 'parameter'."""
    from fmpy import read_model_description

    for kind, path in fmus.items():
        md = read_model_description(str(path), validate=True)
        assert md.fmiVersion == "1.0" and interfaces(md) == [kind]
        by = {v.name: v for v in md.modelVariables}
        assert (by["x0"].causality, by["der(x)"].causality, by["u"].causality) == ("parameter", "local", "input")
        assert read(path).guid == GUID


def test_inspect_lists_fmi_1_interfaces_and_variables(fmus):
    from typer.testing import CliRunner

    from usvx.cli import app

    for kind, name in (("me", "Model Exchange"), ("cs", "Co-Simulation")):
        res = CliRunner().invoke(app, ["inspect", str(fmus[kind])])
        assert res.exit_code == 0, res.output
        head = res.output.splitlines()[0]
        assert "FMI 1.0" in head and f"interfaces: {name}" in head and "warning" not in res.output
        rows = {line.split()[0]: line.split() for line in res.output.splitlines()[2:]}
        assert rows["u"][1:5] == ["input", "continuous", "Real", "m/s"]
        assert rows["x0"][1:3] == ["parameter", "fixed"] and rows["psi"][1] == "output"
        assert rows["L"][2] == "constant"


def test_inspect_lists_the_osp_vessel():
    path = dp_ship() / "OSOM.fmu"
    from typer.testing import CliRunner

    from usvx.cli import app

    res = CliRunner().invoke(app, ["inspect", str(path)])
    assert res.exit_code == 0, res.output
    assert "FMI 1.0" in res.output and "interfaces: Co-Simulation" in res.output
    names = {line.split()[0] for line in res.output.splitlines()[2:] if line.strip()}
    assert {"q[1]", "q[2]", "q[3]", "Thrust_d[1]", "Thrust_d[3]", "input[2]"} <= names


# ----------------------------------------------------------------------------- the mapping checks
def test_mapping_checks_for_fmi_1(fmus):
    """The same checks as for 2.0/3.0; what may be set before initialization follows FMI 1.0 (inputs,
    parameters, start values; not a constant, not a variable without a start value)."""
    md, path = read(fmus["me"]), fmus["me"]
    assert check_mapping(md, path, "auto", IO, POSE, ["der(x)"], {"x0": 1.0, "u": 0.0, "x": 0.0}) == "me"
    cases = [
        (dict(interface="cs"), "plant.interface", "no Co-Simulation interface (it has: me)"),
        (dict(inputs={**IO, "u": "x"}), "plant.inputs.u", "causality 'output'"),
        (dict(inputs={**IO, "r": "U"}), "plant.inputs.r", "did you mean 'u'?"),
        (dict(outputs={**POSE, "psi": "u"}), "plant.outputs.psi", "causality 'input'"),
        (dict(outputs={**POSE, "psi": "x"}), "plant.outputs.psi", "unit 'm'"),
        (dict(values={"der(x)": 1.0}), "plant.parameters.der(x)", "no start value"),
        (dict(values={"L": 2.0}), "plant.parameters.L", "a constant"),
    ]
    for change, field, fragment in cases:
        args = {**dict(interface="auto", inputs=IO, outputs=POSE, extra=[], values={}), **change}
        with pytest.raises(FieldError) as err:
            check_mapping(md, path, args["interface"], args["inputs"], args["outputs"], args["extra"], args["values"])
        assert err.value.field == field and fragment in str(err.value), (change, str(err.value))
    assert "separate FMUs" in _field_error(lambda: check_mapping(md, path, "cs", IO, POSE, [], {}))


def _field_error(fn) -> str:
    with pytest.raises(FieldError) as err:
        fn()
    return str(err.value)


def test_osom_mapping_is_accepted_and_its_parameters_settable():
    path = dp_ship() / "OSOM.fmu"
    md = read(path)
    forces = {"u": "Thrust_d[1]", "v": "Thrust_d[2]", "r": "Thrust_d[3]"}
    q = {"x": "q[1]", "y": "q[2]", "psi": "q[3]"}
    assert check_mapping(md, path, "auto", forces, q, ["reset[1]"], {"m_ship": 2.365e6}) == "cs"
    with pytest.raises(FieldError) as err:
        check_mapping(md, path, "me", forces, q, [], {})
    assert err.value.field == "plant.interface" and "it has: cs" in str(err.value)


def _scenario(tmp_path: Path, fmu: Path, name: str, duration: float = 4.0, **plant) -> tuple[Path, dict]:
    """scenarios/paper.yaml without disturbance (the FMU has none), on `fmu`, from (0.5, -0.3, 0.2)."""
    data = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    data["name"] = name
    data["disturbance"] = {"kind": "none"}
    data["vessel"] = {"initial_pose": [0.5, -0.3, 0.2]}
    data["simulation"]["duration"] = duration
    data["output"] = {"dir": str(tmp_path / f"runs_{name}"), "plots": False}
    data["plant"] = {"kind": "fmu", "fmu": str(fmu), "pose_parameters": POSE_PARAMETERS, **plant}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, data


@pytest.mark.parametrize("kind,plant,field,fragment", [
    ("cs", {"interface": "me"}, "plant.interface", "no Model Exchange interface (it has: cs)"),
    ("me", {"interface": "cs"}, "plant.interface", "no Co-Simulation interface (it has: me)"),
    ("cs", {"fmi_version": "2"}, "plant.fmi_version", "implements FMI 1.0, not FMI 2"),
    ("me", {"fmi_version": "3"}, "plant.fmi_version", "implements FMI 1.0, not FMI 3"),
    ("me", {"parameters": {"der(psi)": 1.0}}, "plant.parameters.der(psi)", "no start value"),
])
def test_bad_fmi_1_plants_exit_2_naming_the_field(fmus, tmp_path, kind, plant, field, fragment):
    from typer.testing import CliRunner

    from usvx.cli import app

    path, _ = _scenario(tmp_path, fmus[kind], "bad", **plant)
    res = CliRunner().invoke(app, ["run", str(path), "--quiet", "--no-plots"])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and field in res.output and fragment in res.output, res.output
    assert f"{path}:" in res.output  # file (and line) of the field


def test_an_fmi_1_fmu_without_a_model_description_body_is_refused(tmp_path):
    """A root element only: fmpy cannot read it (no numberOfContinuousStates): a clear message, exit 2."""
    from typer.testing import CliRunner

    from usvx.cli import app

    path = tmp_path / "empty1.fmu"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("modelDescription.xml", '<?xml version="1.0"?>\n<fmiModelDescription fmiVersion="1.0" '
                   'modelName="m" modelIdentifier="m" guid="{0}"/>\n')
    with pytest.raises(FieldError) as err:
        read(path)
    assert err.value.field == "plant.fmu" and "not a readable FMI 1.0 model description" in str(err.value)
    res = CliRunner().invoke(app, ["inspect", str(path)])
    assert res.exit_code == 2 and "FMI 1.0" in res.output and "Traceback" not in res.output


# ----------------------------------------------------------------------------- FmuSession
SEGMENTS = [((1.5, 0.3, 0.4), 1.0), ((0.8, -0.2, -0.7), 1.2), ((2.0, 0.0, 0.0), 0.5)]  # (nu held, duration)


def _drive(session, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold each SEGMENTS velocity for its duration, step h; the pose at every point and the closed form."""
    pose0 = np.array([0.5, -0.3, 0.2])
    session.set(dict(zip(("x0", "y0", "psi0"), pose0)))
    session.initialize()
    refs = session.refs(["x", "y", "psi"])
    got, want = [session.get_real(refs)], [pose0]
    start = pose0
    for nu, duration in SEGMENTS:
        n = round(duration / h)
        for k in range(1, n + 1):
            got.append(session.advance(session.refs(["u", "v", "r"]), nu, h, refs))
            want.append(closed_form(start, nu, k * h))
        start = want[-1]
    session.close()
    return np.array(got), np.array(want)


@pytest.mark.parametrize("solver,substeps,tol", [("rk4", 4, 1e-10), ("cvode", 4, 5e-8)])
def test_model_exchange_matches_the_closed_form(fmus, solver, substeps, tol):
    """FMI 1.0 ME integrated by usvx (RK4 sub-steps or fmpy's CVode, restarted at each input jump)
    against eq. 1's closed form for piecewise-constant velocities."""
    md = read(fmus["me"])
    s = FmuSession(fmus["me"], md, "me", me_solver=solver, me_substeps=substeps, me_rtol=1e-10)
    got, want = _drive(s, 0.05)
    assert np.abs(got[0] - [0.5, -0.3, 0.2]).max() == 0  # the parameters set before fmiInitialize
    assert np.abs(want[-1] - want[0]).max() > 1.0  # it moved
    assert np.abs(got - want).max() < tol


def test_co_simulation_matches_the_closed_form(fmus):
    md = read(fmus["cs"])
    got, want = _drive(FmuSession(fmus["cs"], md, "cs"), 0.1)
    assert np.abs(got - want).max() < 1e-12


def test_isolated_session_runs_fmi_1(fmus):
    """The child process hosts FMI 1.0 sessions too: the same numbers as in-process."""
    from usvx.fmi.isolated import IsolatedSession

    for kind in ("me", "cs"):
        md = read(fmus[kind])
        a, _ = _drive(FmuSession(fmus[kind], md, kind, me_solver="rk4"), 0.05)
        b, _ = _drive(IsolatedSession(fmus[kind], md, kind, me_solver="rk4"), 0.05)
        assert np.array_equal(a, b)


# ----------------------------------------------------------------------------- the OSP vessel
def test_osom_through_usvx_matches_libcosim():
    """OSOM alone (FMI 1.0 CS, 20-sim), constant thrust for 20 s at OSP's 0.04 s step, through
    usvx's FmuSession and through libcosim: the same binary, the same step and the same inputs, so
    the two masters must give the same q to rounding (about 1e-14 m measured; tolerance 1e-9)."""
    path = dp_ship() / "OSOM.fmu"
    need_module("libcosimpy", "pip install libcosimpy (OSP's libcosim, the reference master)", module_level=False)
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    h, n = 0.04, 500
    thrust = [2.0e4, 2.0e4, 1.0e4]  # N, the local thrusts of the two azimuths and the tunnel thruster
    md = read(path)
    s = FmuSession(path, md, "cs")
    s.initialize()
    ins, outs = s.refs(["Thrust_d[1]", "Thrust_d[2]", "Thrust_d[3]"]), s.refs(["q[1]", "q[2]", "q[3]"])
    ours = np.array([s.advance(ins, thrust, h, outs) for _ in range(n)])
    s.close()

    ex = CosimExecution.from_step_size(round(h * 1e9))
    idx = ex.add_local_slave(CosimLocalSlave(fmu_path=str(path), instance_name="osom"))
    man, obs = CosimManipulator.create_override(), CosimObserver.create_last_value()
    assert ex.add_manipulator(man) and ex.add_observer(obs)
    assert man.slave_real_values(idx, ins, thrust)
    theirs = []
    for _ in range(n):
        assert ex.step()
        theirs.append(obs.last_real_values(idx, outs))
    theirs = np.array(theirs)
    assert ex.status().current_time == round(n * h * 1e9)
    del obs, man, ex  # observer and manipulator before the execution (the other order corrupts the heap)
    moved = np.abs(theirs[-1] - theirs[0])
    assert moved[0] > 0.1 and moved[1] > 0.1  # the thrust (and the sea) moved the ship
    assert np.abs(ours - theirs).max() < 1e-9


# ----------------------------------------------------------------------------- usvx run
@pytest.fixture(scope="module")
def builtin_run(tmp_path_factory):
    """The same scenario on usvx's built-in plant (eq. 1 integrated by usvx, no FMU)."""
    folder = tmp_path_factory.mktemp("builtin")
    _, data = _scenario(folder, Path("unused.fmu"), "builtin")
    data["plant"] = {"kind": "builtin"}
    res = experiment.run(experiment.build(Scenario.model_validate(data)))
    assert res.error is None
    return res.timeseries


@pytest.mark.parametrize("kind,plant", [("me", {"interface": "me", "me_solver": "rk4", "me_substeps": 2}),
                                        ("me", {"interface": "auto", "me_solver": "cvode"}),
                                        ("cs", {"interface": "cs"})])
def test_usvx_run_on_an_fmi_1_fmu_follows_the_builtin_plant(fmus, builtin_run, tmp_path, kind, plant):
    """`usvx run` end to end on the FMI 1.0 FMU (isolated in a child process): exit 0, the timeseries
    written, and the pose within the hold error of the built-in plant (the FMU sees the command held
    over each 0.01 s communication step, the built-in plant applies eq. 27 continuously; usvx's own
    exported FMI 2/3 plant is held to 3e-3 m in tests/test_cosim_export.py)."""
    from typer.testing import CliRunner

    from usvx.cli import app

    path, _ = _scenario(tmp_path, fmus[kind], f"fmi1_{kind}", **plant)
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--quiet", "--no-plots"])
    assert res.exit_code == 0, res.output
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert len(ts) == len(builtin_run) and np.allclose(ts.t, builtin_run.t)
    pose, ref = ts[["x", "y", "psi"]].to_numpy(), builtin_run[["x", "y", "psi"]].to_numpy()
    assert np.abs(pose[0] - [0.5, -0.3, 0.2]).max() < 1e-12
    assert np.abs(pose[-1] - pose[0]).max() > 1.0  # the run moved the vessel towards (2, 2, pi/4)
    assert np.abs(pose - ref).max() < 2e-3  # 8.3e-4 m measured
