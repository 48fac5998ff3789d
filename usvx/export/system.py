"""Export a scenario's closed loop (docs/method.md section 7.3): the controller FMU, the plant FMU and the
files that connect them, for co-simulation masters that own time.

    DIR/controller.fmu         usvx.export.controller: pose in, velocity command out
    DIR/<plant>.fmu            the built-in plant exported by usvx.export.plant, or a copy of the scenario's FMU
    DIR/OspSystemStructure.xml libcosim (OSP): both FMUs, the connections, the base step dt / substeps
    DIR/system.ssp             SSP 1.0 (SystemStructure.ssd and the FMUs in resources/): libcosim, ecos

FMI 2.0 Co-Simulation, the version that libcosim, ecos and fmpy all run. For `plant.kind: system` (a
structure of FMUs, e.g. the OSP DP-ship demonstrator without its DP controller) the written
OspSystemStructure.xml is the scenario's, with the controller FMU added in the place usvx took (its
pose and velocity inputs from the mapped outputs, its forces into the mapped inputs, stepped every
dt / substeps) and the other FMUs' sources made absolute; those FMUs are not copied and no SSP is written.
"""
from __future__ import annotations

import shutil
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

from lxml import etree as lxml_etree

from ..errors import FieldError
from ..io.atomic import atomic_write
from .controller import check_exportable, export_controller, velocity_inputs
from ..fmi.session import read
from ..fmi.system import load_structure
from ..fmi.variables import interfaces
from .plant import export_fmu

__all__ = ["export_system", "OSP_NS", "SSD_NS", "SSC_NS"]

OSP_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
OSP_SSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
CONTROLLER = "controller"
PLANT = "plant"


def _mapping(sc) -> tuple[dict, dict]:
    """The scenario's plant mapping as (outputs, inputs): controller input -> plant output (the pose, and with
    a velocity loop the measured velocity) and controller output -> plant input (the velocity command, or
    the loop's forces)."""
    outputs = {a: sc.plant.outputs[a] for a in ("x", "y", "psi")}
    vl = sc.plant.velocity_loop
    if vl is None:
        return outputs, {n: sc.plant.inputs[n] for n in ("u", "v", "r")}
    outputs.update(zip(velocity_inputs(vl), (vl.velocity[k] for k in ("u", "v", "r"))))
    return outputs, {f"tau_{k}": vl.forces[k] for k in ("X", "Y", "N")}


def _plant(sc, out_dir: Path) -> tuple[Path, dict, dict, dict]:
    """The plant FMU in out_dir, the mapping (_mapping) and the plant's initial values."""
    if sc.plant.kind == "builtin":
        path = export_fmu(sc, out_dir / f"{PLANT}.fmu", fmi_version=2)
        axes = {a: a for a in ("x", "y", "psi")}
        return path, axes, {n: n for n in ("u", "v", "r")}, {}
    src = Path(sc.plant.fmu)
    md = read(src)
    if not md.fmiVersion.startswith(("1.", "2.")) or "cs" not in interfaces(md):
        raise FieldError("plant.fmu", f"{src}: libcosim runs FMI 1.0 and 2.0 Co-Simulation FMUs; this one is FMI "
                         f"{md.fmiVersion} with {', '.join(interfaces(md)) or 'no'} interface")
    path = out_dir / f"{PLANT}.fmu"
    shutil.copyfile(src, path)
    outputs, inputs = _mapping(sc)
    types = {v.name: v.type for v in md.modelVariables}
    raw = dict(sc.plant.parameters or {})
    for i, a in enumerate(("x", "y", "psi")):
        if sc.plant.pose_parameters and a in sc.plant.pose_parameters:
            raw[sc.plant.pose_parameters[a]] = float(sc.vessel.initial_pose[i])
    values = {k: typed(types.get(k, "Real"), v) for k, v in raw.items()}
    return path, outputs, inputs, values


def typed(fmi_type: str, value) -> tuple[str, str]:
    """(element name, value text) of an initial value in OspSystemStructure and SSP terms."""
    if fmi_type == "Boolean":
        return "Boolean", "true" if value else "false"
    if fmi_type in ("Integer", "Enumeration"):
        return "Integer", str(int(value))
    if fmi_type == "String":
        return "String", str(value)
    return "Real", repr(float(value))


def _connections(outputs: dict, inputs: dict, plant: str | None = PLANT) -> list[tuple[str, str, str, str]]:
    """(source instance, variable, sink instance, variable): the pose (and the velocity) to the controller,
    the command (or the force) back; outputs, inputs as _mapping gives them. plant None: the plant's
    variables are 'instance.variable' names of a system."""
    def at(var):
        return (plant, var) if plant else tuple(var.split(".", 1))

    return ([(*at(var), CONTROLLER, name) for name, var in outputs.items()]
            + [(CONTROLLER, name, *at(var)) for name, var in inputs.items()])


def _add_connections(parent: ET.Element, conns, ns: str = "") -> None:
    """<VariableConnection> elements of an OspSystemStructure (ns: its namespace in braces, or '')."""
    for a, av, b, bv in conns:
        c = ET.SubElement(parent, f"{ns}VariableConnection")
        ET.SubElement(c, f"{ns}Variable", simulator=a, name=av)
        ET.SubElement(c, f"{ns}Variable", simulator=b, name=bv)


def osp_structure(plant_file: str, conns, values: dict, step: float) -> ET.Element:
    """OspSystemStructure.xml: fixed-step algorithm at `step` s, sources relative to the file."""
    root = ET.Element("OspSystemStructure", {"xmlns": OSP_NS, "version": "0.1"})
    ET.SubElement(root, "StartTime").text = "0.0"
    ET.SubElement(root, "BaseStepSize").text = repr(step)
    ET.SubElement(root, "Algorithm").text = "fixedStep"
    sims = ET.SubElement(root, "Simulators")
    ET.SubElement(sims, "Simulator", name=CONTROLLER, source=f"{CONTROLLER}.fmu")
    plant = ET.SubElement(sims, "Simulator", name=PLANT, source=plant_file)
    if values:
        init = ET.SubElement(plant, "InitialValues")
        for name, (kind, text) in values.items():
            ET.SubElement(ET.SubElement(init, "InitialValue", variable=name), kind, value=text)
    _add_connections(ET.SubElement(root, "Connections"), conns)
    ET.indent(root)
    return root


def ssd(name: str, plant_file: str, conns, values: dict, stop: float, step: float) -> ET.Element:
    """SystemStructure.ssd (SSP 1.0): the two components, their connectors and connections."""
    ET.register_namespace("ssd", SSD_NS)
    ET.register_namespace("ssc", SSC_NS)
    d, c = f"{{{SSD_NS}}}", f"{{{SSC_NS}}}"
    root = ET.Element(d + "SystemStructureDescription", {"name": name, "version": "1.0"})
    system = ET.SubElement(root, d + "System", name=name)
    elements = ET.SubElement(system, d + "Elements")
    kinds = {}
    for a, av, b, bv in conns:
        kinds.setdefault(a, []).append((av, "output"))
        kinds.setdefault(b, []).append((bv, "input"))
    for inst, src in ((CONTROLLER, f"resources/{CONTROLLER}.fmu"), (PLANT, f"resources/{plant_file}")):
        comp = ET.SubElement(elements, d + "Component", {"name": inst, "source": src,
                                                          "type": "application/x-fmu-sharedlibrary"})
        connectors = ET.SubElement(comp, d + "Connectors")
        for var, kind in kinds[inst]:
            ET.SubElement(ET.SubElement(connectors, d + "Connector", name=var, kind=kind), c + "Real")
        if inst == PLANT and values:
            bindings = ET.SubElement(comp, d + "ParameterBindings")
            binding = ET.SubElement(bindings, d + "ParameterBinding")
            pvalues = ET.SubElement(binding, d + "ParameterValues")
            ns = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
            ET.register_namespace("ssv", ns)
            pset = ET.SubElement(pvalues, f"{{{ns}}}ParameterSet", version="1.0", name="initial")
            params = ET.SubElement(pset, f"{{{ns}}}Parameters")
            for var, (kind, text) in values.items():
                ET.SubElement(ET.SubElement(params, f"{{{ns}}}Parameter", name=var), f"{{{ns}}}{kind}", value=text)
    connections = ET.SubElement(system, d + "Connections")
    for a, av, b, bv in conns:
        ET.SubElement(connections, d + "Connection", startElement=a, startConnector=av, endElement=b, endConnector=bv)
    experiment = ET.SubElement(root, d + "DefaultExperiment", startTime="0", stopTime=repr(stop))
    ET.register_namespace("osp", OSP_SSP_NS)  # libcosim's fixed-step algorithm, read from the annotation
    note = ET.SubElement(ET.SubElement(experiment, d + "Annotations"), c + "Annotation", type="com.opensimulationplatform")
    algorithm = ET.SubElement(note, f"{{{OSP_SSP_NS}}}Algorithm")
    ET.SubElement(algorithm, f"{{{OSP_SSP_NS}}}FixedStepAlgorithm", baseStepSize=repr(step))
    ET.indent(root)
    return root


def _write_xml(path: Path, root: ET.Element) -> Path:
    return atomic_write(path, lambda tmp: ET.ElementTree(root).write(tmp, encoding="UTF-8", xml_declaration=True))


def system_structure(sc, controller: Path, step: float) -> ET.Element:
    """The scenario's system structure with the controller FMU in usvx's place (plant.kind: system)."""
    st = load_structure(sc.plant.structure, sc.plant.fmu_dir)
    root = ET.fromstring(lxml_etree.tostring(st.tree.getroot()))  # the file is read by lxml (comments and all)
    ns = root.tag.split("}")[0] + "}" if root.tag.startswith("{") else ""
    ET.register_namespace("", ns.strip("{}"))
    sims = root.find(f"{ns}Simulators")
    for sim in sims.findall(f"{ns}Simulator"):
        sim.set("source", str(Path(st.instances[sim.get("name")]).resolve()))
    if CONTROLLER in st.instances:
        raise FieldError("plant.structure", f"{st.path}: it has an instance named {CONTROLLER!r} already")
    ET.SubElement(sims, f"{ns}Simulator", name=CONTROLLER, source=controller.name, stepSize=repr(step))
    cons = root.find(f"{ns}Connections")
    if cons is None:
        cons = ET.SubElement(root, f"{ns}Connections")
    _add_connections(cons, _connections(*_mapping(sc), plant=None), ns)
    root.insert(0, ET.Comment(f" written by usvx export-system from {st.path}: the controller FMU (tube MPC and "
                              "velocity loop) in the place usvx took "))
    ET.indent(root)
    return root


def export_system(exp, out_dir: Path) -> dict[str, Path | None]:
    """Write the closed loop of a built experiment into out_dir (created if missing); return the paths
    {'controller', 'plant', 'structure', 'ssp'} (plant and ssp None for a system plant)."""
    sc = exp.scenario
    check_exportable(sc)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    controller = export_controller(exp, out_dir / f"{CONTROLLER}.fmu", fmi_version=2)
    step = sc.mpc.dt / sc.simulation.substeps
    if sc.plant.kind == "system":
        root = system_structure(sc, controller, step)
        structure = _write_xml(out_dir / "OspSystemStructure.xml", root)
        return {"controller": controller, "plant": None, "structure": structure, "ssp": None}
    plant, outputs, inputs, values = _plant(sc, out_dir)
    conns = _connections(outputs, inputs)
    structure = _write_xml(out_dir / "OspSystemStructure.xml", osp_structure(plant.name, conns, values, step))
    ssd_root = ssd(f"usvx_{sc.name}", plant.name, conns, values, sc.simulation.duration, step)

    def write_ssp(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("SystemStructure.ssd", ET.tostring(ssd_root, encoding="UTF-8", xml_declaration=True))
            zf.write(controller, f"resources/{controller.name}")
            zf.write(plant, f"resources/{plant.name}")

    ssp = atomic_write(out_dir / "system.ssp", write_ssp)
    return {"controller": controller, "plant": plant, "structure": structure, "ssp": ssp}
