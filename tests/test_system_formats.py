"""Systems in every format (docs/method.md section 6.5, README "Systems of FMUs"): `plant.structure` as an
OspSystemStructure.xml or an SSP 1.0 archive, the connections that drive inputs (variable, variable-group
and signal connections), and the files `usvx export-system` writes.

References: libcosim itself (the .ssp run against the OspSystemStructure.xml run of the same DP-ship
system, and libcosim's own wiring of group and signal connections read through libcosimpy's API), an SSP
written here by hand (not by usvx), and the published XSDs: OspSystemStructure.xsd, OspModelDescription.xsd
and OSPAnnotations.xsd of libcosim (tests/data/xsd, MPL-2.0) and the SSP 1.0 schemas that fmpy ships.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, dp_ship_folder, import_ecospy, need_module
from test_system import FORCES, POSE, STRUCTURE, _cli, _dp_scenario

need_module("libcosimpy", "pip install libcosimpy (usvx's system plant runs on libcosim)")
fmpy = need_module("fmpy", "pip install fmpy")
xmlschema = need_module("xmlschema", "pip install -e '.[test]'")

from usvx.errors import FieldError  # noqa: E402
from usvx.fmi.system import check_system_mapping, load_structure, write_resolved  # noqa: E402

XSD = ROOT / "tests" / "data" / "xsd"  # libcosim/ and osp-validator/, MPL-2.0 (their LICENSE beside them)
SSP_XSD = Path(fmpy.__file__).parent / "ssp" / "schema"
OSP = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
SSD, SSC = "http://ssp-standard.org/SSP1/SystemStructureDescription", "http://ssp-standard.org/SSP1/SystemStructureCommon"
OSP_SSP = "http://opensimulationplatform.com/SSP/OSPAnnotations"


@pytest.fixture(scope="module")
def dp_ship() -> Path:
    return dp_ship_folder()


@pytest.fixture(scope="module")
def schemas() -> dict:
    """The published XSDs: libcosim's OSP system structure, OSP-IS 1.0.1's model description (osp-validator's,
    the DP-ship FMUs' form); SSP 1.0 with libcosim's OSP annotations (XSD 1.1: OSPAnnotations.xsd's <xs:any> beside FixedStepAlgorithm is not deterministic in XSD 1.0)."""
    return {"osp": xmlschema.XMLSchema(str(XSD / "libcosim" / "OspSystemStructure.xsd")),
            "md": xmlschema.XMLSchema(str(XSD / "osp-validator" / "OspModelDescription-1.0.1.xsd")),
            "ssd": xmlschema.XMLSchema11([str(SSP_XSD / "SystemStructureDescription.xsd"),
                                          str(XSD / "libcosim" / "OSPAnnotations.xsd")])}


def _errors(schema, source) -> list[str]:
    return [f"{e.reason} at {e.path}" for e in schema.iter_errors(source)]


def _ssd_text(ssp: Path) -> str:
    with zipfile.ZipFile(ssp) as z:
        return z.read("SystemStructure.ssd").decode()


def hand_written_ssp(path: Path, structure: Path = STRUCTURE) -> Path:
    """An .ssp of an OspSystemStructure.xml, written here without usvx: its components with the same
    (relative) sources, connectors, connections and base step (as an osp:FixedStepAlgorithm annotation)."""
    o = {"o": OSP}
    root = ET.parse(structure).getroot()
    ET.register_namespace("ssd", SSD)
    ET.register_namespace("ssc", SSC)
    ET.register_namespace("osp", OSP_SSP)
    d, c = f"{{{SSD}}}", f"{{{SSC}}}"
    ssd = ET.Element(d + "SystemStructureDescription", name="dp_ship", version="1.0")
    system = ET.SubElement(ssd, d + "System", name="dp_ship")
    elements = ET.SubElement(system, d + "Elements")
    pairs = [[(v.get("simulator"), v.get("name")) for v in vc.iterfind("o:Variable", o)]
             for vc in root.iterfind("o:Connections/o:VariableConnection", o)]
    for sim in root.iterfind("o:Simulators/o:Simulator", o):
        comp = ET.SubElement(elements, d + "Component", name=sim.get("name"), source=sim.get("source"))
        conns = ET.SubElement(comp, d + "Connectors")
        for (a, av), (b, bv) in pairs:
            for inst, var, kind in ((a, av, "output"), (b, bv, "input")):
                if inst == sim.get("name"):
                    ET.SubElement(ET.SubElement(conns, d + "Connector", name=var, kind=kind), c + "Real")
    links = ET.SubElement(system, d + "Connections")
    for (a, av), (b, bv) in pairs:
        ET.SubElement(links, d + "Connection", startElement=a, startConnector=av, endElement=b, endConnector=bv)
    exp = ET.SubElement(ssd, d + "DefaultExperiment", startTime="0")
    note = ET.SubElement(ET.SubElement(exp, d + "Annotations"), c + "Annotation", type="com.opensimulationplatform")
    ET.SubElement(ET.SubElement(note, f"{{{OSP_SSP}}}Algorithm"), f"{{{OSP_SSP}}}FixedStepAlgorithm",
                  baseStepSize=root.find("o:BaseStepSize", o).text)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure.ssd", ET.tostring(ssd, encoding="UTF-8", xml_declaration=True))
    return path


# ------------------------------------------------------------------ an .ssp as plant.structure
def test_a_dp_ship_ssp_runs_exactly_as_its_osp_structure(dp_ship, tmp_path, schemas):
    """`usvx run` of the DP-ship hold with plant.structure an .ssp (written here from the shipped
    OspSystemStructure.xml; the FMUs stay in $USVX_DP_SHIP) equals the run of the OspSystemStructure.xml
    to 1e-12 in every column (but the solver's wall time), and leaves TMPDIR empty (its unpacked copy removed)."""
    ssp = hand_written_ssp(tmp_path / "dp_ship.ssp")
    assert _errors(schemas["ssd"], _ssd_text(ssp)) == []
    runs = {}
    for kind, structure in (("osp", STRUCTURE), ("ssp", ssp)):
        path = _dp_scenario(tmp_path / f"{kind}.yaml", duration=6.0, **{"plant.structure": str(structure)})
        r = _cli(["run", path, "-q"], tmp_path / f"tmp_{kind}")
        assert r.returncode == 0, r.stderr
        assert list((tmp_path / f"tmp_{kind}").iterdir()) == []
        runs[kind] = pd.read_parquet(tmp_path / f"out_{kind}" / "timeseries.parquet")
    a, b = runs["osp"], runs["ssp"]
    assert list(a.columns) == list(b.columns) and len(a) == len(b) == 7
    numeric = [col for col in a.columns if pd.api.types.is_numeric_dtype(a[col]) and col != "solve_time_us"]
    diff = np.nanmax(np.abs(a[numeric].to_numpy(float) - b[numeric].to_numpy(float)))
    print(f"DP-ship hold, 6 s: .ssp against OspSystemStructure.xml: {diff:.3g}")
    assert diff <= 1e-12
    assert np.abs(a[["tau_X", "tau_Y", "tau_N"]].to_numpy()[:-1]).max() > 1.0  # the loop did push


SSD_HEAD = f'<ssd:SystemStructureDescription xmlns:ssd="{SSD}" xmlns:ssc="{SSC}" xmlns:osp="{OSP_SSP}" ' \
           'name="s" version="1.0">'
ALGORITHM = ('<ssd:DefaultExperiment><ssd:Annotations><ssc:Annotation type="com.opensimulationplatform">'
             '<osp:Algorithm><osp:FixedStepAlgorithm baseStepSize="0.04"/></osp:Algorithm></ssc:Annotation>'
             '</ssd:Annotations></ssd:DefaultExperiment>')
OSOM = '<ssd:Component name="OSOM" source="OSOM.fmu"/>'
BAD_SSP = {  # name -> (SystemStructure.ssd, or None for no such entry; words of the message)
    "no_ssd": (None, "no SystemStructure.ssd at the root of the archive"),
    "no_step": (f'{SSD_HEAD}<ssd:System name="s"><ssd:Elements>{OSOM}</ssd:Elements></ssd:System>'
                '</ssd:SystemStructureDescription>', "no base step", "osp:FixedStepAlgorithm"),
    "nested": (f'{SSD_HEAD}<ssd:System name="s"><ssd:Elements>{OSOM}<ssd:System name="inner"/></ssd:Elements>'
               f'</ssd:System>{ALGORITHM}</ssd:SystemStructureDescription>', "<System> 'inner'", "no nested systems"),
    "system_connector": (f'{SSD_HEAD}<ssd:System name="s"><ssd:Elements>{OSOM}</ssd:Elements><ssd:Connections>'
                         '<ssd:Connection startConnector="a" endElement="OSOM" endConnector="input[1]"/>'
                         f'</ssd:Connections></ssd:System>{ALGORITHM}</ssd:SystemStructureDescription>',
                         "needs startElement", "system's own connectors"),
    "variable": (f'{SSD_HEAD}<ssd:System name="s"><ssd:Elements>{OSOM}</ssd:Elements><ssd:Connections>'
                 '<ssd:Connection startElement="OSOM" startConnector="q[1]" endElement="OSOM" endConnector="nope"/>'
                 f'</ssd:Connections></ssd:System>{ALGORITHM}</ssd:SystemStructureDescription>',
                 "OSOM.nope", "has no variable 'nope'"),
}


@pytest.mark.parametrize("case", list(BAD_SSP))
def test_a_bad_ssp_is_refused_naming_plant_structure(dp_ship, tmp_path, case):
    text, *words = BAD_SSP[case]
    path = tmp_path / f"{case}.ssp"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure.ssd" if text is not None else "other.xml", text or "<x/>")
    with pytest.raises(FieldError) as err:
        load_structure(path, dp_ship)
    assert err.value.field == "plant.structure"
    for w in words:
        assert w in str(err.value), str(err.value)


def test_an_ssp_in_usvx_run_that_libcosim_refuses_exits_2(dp_ship, tmp_path):
    """Not a zip archive: one line naming plant.structure, exit 2, nothing written."""
    bad = tmp_path / "bad.ssp"
    bad.write_text("not a zip")
    path = _dp_scenario(tmp_path / "bad.yaml", **{"plant.structure": str(bad)})
    r = _cli(["run", path, "-q"], tmp_path / "tmp")
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "plant.structure" in line and "not an SSP archive" in line and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out_bad").exists()


# ------------------------------------------------------------------ what connections drive
GROUPED = """<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">
  <BaseStepSize>0.04</BaseStepSize>
  <Algorithm>fixedStep</Algorithm>
  <Simulators>
    <Simulator name="OSOM" source="{d}/OSOM.fmu"/>
    <Simulator name="ThMPC" source="{d}/ThMPC.fmu"/>
    <Simulator name="NLPobserver" source="{d}/NLPobserver.fmu"/>
  </Simulators>
  <Functions><LinearTransformation name="scale" factor="2.0" offset="1.0"/></Functions>
  <Connections>
    <SignalConnection><Variable simulator="ThMPC" name="F1c"/><Signal function="scale" name="in"/></SignalConnection>
    <SignalConnection><Variable simulator="OSOM" name="Thrust_d[1]"/><Signal function="scale" name="out"/></SignalConnection>
    <VariableConnection><Variable simulator="ThMPC" name="F2c"/><Variable simulator="OSOM" name="Thrust_d[2]"/></VariableConnection>
    <VariableConnection><Variable simulator="ThMPC" name="F3c"/><Variable simulator="OSOM" name="Thrust_d[3]"/></VariableConnection>
    <VariableConnection><Variable simulator="ThMPC" name="alpha1"/><Variable simulator="OSOM" name="input[1]"/></VariableConnection>
    <VariableConnection><Variable simulator="ThMPC" name="alpha2"/><Variable simulator="OSOM" name="input[2]"/></VariableConnection>
    <VariableGroupConnection><VariableGroup simulator="OSOM" name="position"/><VariableGroup simulator="NLPobserver" name="vesselPosition"/></VariableGroupConnection>
    <VariableGroupConnection><VariableGroup simulator="ThMPC" name="thrustGlobalCommand"/><VariableGroup simulator="NLPobserver" name="thrustForce"/></VariableGroupConnection>
  </Connections>
</OspSystemStructure>
"""
SOURCES = {("NLPobserver", f"y[{i}]"): ("OSOM", f"q[{i}]") for i in (1, 2, 3)} | {
    ("NLPobserver", "tau[1]"): ("ThMPC", "Fxg"), ("NLPobserver", "tau[2]"): ("ThMPC", "Fyg"),
    ("NLPobserver", "tau[3]"): ("ThMPC", "Mzg"), ("OSOM", "Thrust_d[2]"): ("ThMPC", "F2c"),
    ("OSOM", "Thrust_d[3]"): ("ThMPC", "F3c"), ("OSOM", "input[1]"): ("ThMPC", "alpha1"),
    ("OSOM", "input[2]"): ("ThMPC", "alpha2")}


def test_group_and_signal_connections_drive_what_libcosim_drives(dp_ship, tmp_path, schemas):
    """The shipped DP-ship wiring with the pose and the thrust feedback as VariableGroupConnections (the
    DP-ship's own OspModelDescription.xml groups, nested) and one thrust through a LinearTransformation:
    usvx finds every driven input and its source, libcosim (run through libcosimpy, forces held by an
    override) shows each of them equal to that source one base step before (the transformed one to 2 x + 1),
    and usvx refuses to set any of them."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    path = tmp_path / "OspSystemStructure.xml"
    path.write_text(GROUPED.format(d=dp_ship))
    assert _errors(schemas["osp"], str(path)) == []
    st = load_structure(path)
    assert st.functions == ["scale"]
    assert st.driven == {**SOURCES, ("OSOM", "Thrust_d[1]"): ("function scale", "out")}

    resolved = write_resolved(st, tmp_path)  # the copy libcosim loads (absolute sources): valid too
    assert _errors(schemas["osp"], str(resolved)) == []
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_osp_config_file(str(resolved))
    idx = {i.name.decode(): i.index for i in ex.slave_infos()}
    refs = {(k, v.name.decode()): v.reference for k in idx for v in ex.slave_variables(idx[k])}
    man, obs = CosimManipulator.create_override(), CosimObserver.create_last_value()
    ex.add_manipulator(man)
    ex.add_observer(obs)
    man.slave_real_values(idx["ThMPC"], [refs[("ThMPC", n)] for n in ("refx", "refy", "refMz")], [3e5, -2e5, 4e6])
    def value(inst, var):
        return obs.last_real_values(idx[inst], [refs[(inst, var)]])[0]

    assert ex.step(10)
    before = {src: value(*src) for src in [*SOURCES.values(), ("ThMPC", "F1c")]}
    assert ex.step(1)  # a Jacobi master: the inputs of a step are the outputs of the step before
    for (inst, var), src in SOURCES.items():
        assert value(inst, var) == before[src], (inst, var, src)
    assert before[("ThMPC", "F1c")] != 0.0
    assert value("OSOM", "Thrust_d[1]") == 2.0 * before[("ThMPC", "F1c")] + 1.0
    del obs, man, ex

    poses = {"x": "NLPobserver.y_hat[1]", "y": "NLPobserver.y_hat[2]", "psi": "NLPobserver.y_hat[3]"}
    for name, words in (("NLPobserver.tau[2]", "from 'ThMPC.Fyg'"), ("OSOM.Thrust_d[1]", "from 'function scale.out'")):
        with pytest.raises(FieldError) as err:
            check_system_mapping(st, {}, poses, [], {}, {**FORCES, "Y": name}, {"u": "NLPobserver.v_hat[1]",
                                 "v": "NLPobserver.v_hat[2]", "r": "NLPobserver.v_hat[3]"})
        assert err.value.field == "plant.velocity_loop.forces.Y" and words in str(err.value), str(err.value)


def test_an_unknown_variable_group_is_named(dp_ship, tmp_path):
    path = tmp_path / "OspSystemStructure.xml"
    path.write_text(GROUPED.format(d=dp_ship).replace('name="thrustForce"', 'name="thrust"'))
    with pytest.raises(FieldError) as err:
        load_structure(path)
    assert "variable group NLPobserver.thrust" in str(err.value) and "thrustForce" in str(err.value), str(err.value)


# ------------------------------------------------------------------ what export-system writes
def _validate_export(folder: Path, schemas) -> ET.Element:
    """Every written OSP file and SSP against its XSD; the controller's OspModelDescription.xml names its
    variables with their causalities (pose in, demand out). Returns the OSP structure's root."""
    assert _errors(schemas["osp"], str(folder / "OspSystemStructure.xml")) == []
    assert _errors(schemas["ssd"], _ssd_text(folder / "system.ssp")) == []
    md = fmpy.read_model_description(str(folder / "controller.fmu"))
    (osp_md,) = folder.glob("*_OspModelDescription.xml")
    assert osp_md.name == f"{md.modelName}_OspModelDescription.xml"  # where libcosim looks for it
    assert _errors(schemas["md"], str(osp_md)) == []
    causality = {v.name: v.causality for v in md.modelVariables}
    ns = {"m": "https://open-simulation-platform.com/OspModelDescription/1.0.1"}
    root = ET.parse(osp_md).getroot()
    (pose,) = root.iterfind("m:VariableGroups/m:Generic[@name='pose']", ns)
    pose = [v.get("ref") for v in pose.iter(f"{{{ns['m']}}}Variable")]
    assert pose == ["x", "y", "psi"] and {causality[n] for n in pose} == {"input"}
    demand = [v.get("ref") for g in root.iterfind("m:VariableGroups/m:Generic", ns)
              if g.get("name") in ("velocityDemand", "forceDemand") for v in g.iter(f"{{{ns['m']}}}Variable")]
    assert len(demand) == 3 and {causality[n] for n in demand} == {"output"}
    return ET.parse(folder / "OspSystemStructure.xml").getroot()


def test_export_of_a_builtin_plant_validates(tmp_path, schemas):
    r = _cli(["export-system", ROOT / "scenarios" / "paper.yaml", "--out", tmp_path / "paper"], tmp_path / "tmp")
    assert r.returncode == 0, r.stderr
    _validate_export(tmp_path / "paper", schemas)
    md = fmpy.read_model_description(str(tmp_path / "paper" / "controller.fmu"))
    assert f"{md.modelName}_OspModelDescription.xml" in r.stdout


def test_export_of_a_dp_ship_system_writes_its_parameters_and_an_ssp_that_libcosim_runs_alike(dp_ship, tmp_path,
                                                                                              schemas, monkeypatch):
    """`usvx export-system` of a DP-ship hold with plant.parameters OSOM.Current.vcN = -0.5: the OSP file and
    the .ssp (which references the FMUs of $USVX_DP_SHIP, copying none) validate and carry the parameter,
    which libcosim (from the OSP file) and ecos (from the SSP's parameter set) apply; libcosim runs the two
    files alike (the ship's pose to 1e-12 over 100 base steps), and alike again with the controller connected
    by its OspModelDescription.xml's variable groups alone to the DP-ship FMUs' own groups."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    path = _dp_scenario(tmp_path / "hold.yaml", 6.0, **{"plant.parameters": {"OSOM.Current.vcN": -0.5}})
    r = _cli(["export-system", path, "--out", tmp_path / "sys"], tmp_path / "tmp")
    assert r.returncode == 0, r.stderr
    folder = tmp_path / "sys"
    root = _validate_export(folder, schemas)
    o = {"o": OSP}
    (value,) = root.iterfind("o:Simulators/o:Simulator[@name='OSOM']/o:InitialValues/"
                             "o:InitialValue[@variable='Current.vcN']/o:Real", o)
    assert float(value.get("value")) == -0.5
    with zipfile.ZipFile(folder / "system.ssp") as z:
        assert sorted(z.namelist()) == ["SystemStructure.ssd", "resources/controller.fmu"]
    ssd = ET.fromstring(_ssd_text(folder / "system.ssp"))
    sources = {c.get("name"): c.get("source") for c in ssd.iter(f"{{{SSD}}}Component")}
    assert sources == {"OSOM": str((dp_ship / "OSOM.fmu").resolve()), "ThMPC": str((dp_ship / "ThMPC.fmu").resolve()),
                       "NLPobserver": str((dp_ship / "NLPobserver.fmu").resolve()),
                       "controller": "resources/controller.fmu"}
    (binding,) = [p for c in ssd.iter(f"{{{SSD}}}Component") if c.get("name") == "OSOM"
                  for p in c.iter("{http://ssp-standard.org/SSP1/SystemStructureParameterValues}Parameter")]
    assert binding.get("name") == "Current.vcN" and float(binding[0].get("value")) == -0.5

    # ecos applies the SSP's parameter set "initial" when asked to (libcosim 0.0.6 skips bindings of parameters)
    ecospy = import_ecospy()
    from ecospy.lib import EcosLib

    EcosLib.set_log_level("err")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # ecos unpacks an SSP into TMPDIR and leaves it there
    with ecospy.EcosSimulation(step_size=0.2, ssp_path=str(folder / "system.ssp")) as sim:
        sim.init(parameter_set="initial")
        sim.step()
        assert sim.get_real("OSOM::Current.vcN") == -0.5
        sim.terminate()

    log_output_level(CosimLogLevel.ERROR)

    def ship(load, path: Path) -> np.ndarray:
        """OSOM's pose and Current.vcN after each of 100 base steps of libcosim's execution of path."""
        ex, obs = load(str(path)), CosimObserver.create_last_value()
        ex.add_observer(obs)
        idx = ex.slave_index_from_instance_name("OSOM")
        refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
        rows = []
        for _ in range(100):
            assert ex.step()
            rows.append(obs.last_real_values(idx, [refs[n] for n in ("q[1]", "q[2]", "q[3]", "Current.vcN")]))
        del obs, ex
        return np.array(rows)

    traj = {"osp": ship(CosimExecution.from_osp_config_file, folder / "OspSystemStructure.xml"),
            "ssp": ship(CosimExecution.from_ssp_file, folder / "system.ssp")}
    assert np.all(traj["osp"][:, 3] == -0.5)
    assert np.abs(traj["osp"][:, :3] - traj["ssp"][:, :3]).max() <= 1e-12

    # the controller connected by its variable groups alone, to the DP-ship FMUs' groups: the same run
    grouped = ET.parse(folder / "OspSystemStructure.xml")
    cons = grouped.getroot().find("o:Connections", o)
    for c in [c for c in cons if any(v.get("simulator") == "controller" for v in c)]:
        cons.remove(c)
    for (a, ga), (b, gb) in ((("NLPobserver", "filteredPosition"), ("controller", "pose")),
                             (("NLPobserver", "filteredVelocity"), ("controller", "velocity")),
                             (("controller", "forceDemand"), ("ThMPC", "thrust"))):
        c = ET.SubElement(cons, f"{{{OSP}}}VariableGroupConnection")
        ET.SubElement(c, f"{{{OSP}}}VariableGroup", simulator=a, name=ga)
        ET.SubElement(c, f"{{{OSP}}}VariableGroup", simulator=b, name=gb)
    ET.register_namespace("", OSP)
    grouped.write(folder / "Grouped.xml", encoding="UTF-8", xml_declaration=True)
    assert _errors(schemas["osp"], str(folder / "Grouped.xml")) == []
    st = load_structure(folder / "Grouped.xml")
    assert st.driven[("ThMPC", "refMz")] == ("controller", "tau_N") and st.driven[("controller", "psi")] == (
        "NLPobserver", "y_hat[3]")
    assert np.abs(ship(CosimExecution.from_osp_config_file, folder / "Grouped.xml") - traj["osp"]).max() <= 1e-12
    assert np.abs(traj["osp"][-1, :2]).max() > 1e-6  # it moved (the current, the controller)


def test_an_ssp_system_exports_the_structure_of_its_osp_twin(dp_ship, tmp_path, schemas):
    """export-system's OspSystemStructure.xml of a system read from an .ssp (the hand-written DP-ship one)
    has the same simulators, base step, initial values and connections as the one of the OspSystemStructure.xml
    it was written from, and validates."""
    from usvx.export.system import system_structure
    from usvx.spec.scenario import load_scenario

    ssp = hand_written_ssp(tmp_path / "dp_ship.ssp")
    o = {"o": OSP}
    resolved = write_resolved(load_structure(ssp, dp_ship), tmp_path)  # the SSP copy libcosim loads: valid too
    assert _errors(schemas["ssd"], (resolved / "SystemStructure.ssd").read_text()) == []

    def summary(structure: str):
        path = _dp_scenario(tmp_path / "s.yaml", **{"plant.structure": structure,
                                                   "plant.parameters": {"OSOM.Current.vcN": -0.5}})
        sc, _ = load_scenario(path)
        root = system_structure(sc, load_structure(sc.plant.structure, sc.plant.fmu_dir), tmp_path / "controller.fmu",
                                0.2)
        out = tmp_path / "out.xml"
        ET.ElementTree(root).write(out, encoding="UTF-8", xml_declaration=True)
        assert _errors(schemas["osp"], str(out)) == []
        root = ET.parse(out).getroot()
        sims = {s.get("name"): (s.get("source"), s.get("stepSize"),
                                {v.get("variable"): v[0].get("value") for v in s.iterfind("o:InitialValues/o:InitialValue", o)})
                for s in root.iterfind("o:Simulators/o:Simulator", o)}
        conns = sorted(tuple((v.get("simulator"), v.get("name")) for v in c.iterfind("o:Variable", o))
                       for c in root.iterfind("o:Connections/o:VariableConnection", o))
        return root.find("o:BaseStepSize", o).text, sims, conns

    a, b = summary(str(STRUCTURE)), summary(str(ssp))
    assert float(a[0]) == float(b[0]) == 0.04
    assert a[1] == b[1] and a[1]["OSOM"][2] == {"Current.vcN": "-0.5"} and a[1]["controller"][1] == "0.2"
    assert a[2] == b[2] and len(a[2]) == 11 + 9  # the structure's, then the controller's
