"""Export a scenario's closed loop (docs/method.md section 7.3): the controller FMU, the plant FMU and the
files that connect them, for co-simulation masters that own time.

    DIR/controller.fmu         usvx.export.controller: pose in, velocity command out
    DIR/<model>_OspModelDescription.xml  the controller's OSP variable groups (pose and velocity in, demand out)
    DIR/<plant>.fmu            the built-in plant exported by usvx.export.plant, or a copy of the scenario's FMU
    DIR/OspSystemStructure.xml libcosim (OSP): both FMUs, the connections, the base step dt / substeps and the
                               plant's initial values (plant.parameters, plant.pose_parameters)
    DIR/system.ssp             SSP 1.0 (SystemStructure.ssd and the FMUs in resources/): libcosim, ecos

FMI 2.0 Co-Simulation, the version that libcosim, ecos and fmpy all run. For `plant.kind: system` (a
structure of FMUs, e.g. the OSP DP-ship demonstrator without its DP controller) the written
OspSystemStructure.xml is the scenario's, with the controller FMU added in the place usvx took (its
pose and velocity inputs from the mapped outputs, its forces into the mapped inputs, stepped every
dt / substeps), plant.parameters added to its initial values and the other FMUs' sources made absolute;
those FMUs are not copied. Its system.ssp holds the controller FMU and references the others by absolute
path (written unless the structure has OSP functions, which SSP 1.0 cannot express).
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
from ..fmi.system import SystemStructure, load_structure, split_name
from ..fmi.variables import interfaces
from .plant import export_fmu

__all__ = ["export_system", "structure_ssd", "OSP_NS", "OSP_MD_NS", "SSD_NS", "SSC_NS", "SSV_NS"]

OSP_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP_SSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
OSP_MD_NS = "https://open-simulation-platform.com/OspModelDescription/1.0.1"  # OSP-IS 1.0.1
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
    values = {k: typed(types.get(k, "Real"), v) for k, v in _parameters(sc).items()}
    return path, outputs, inputs, values


def _parameters(sc) -> dict:
    """The plant's values set before initialization: plant.parameters and the pose parameters (the initial pose)."""
    raw = dict(sc.plant.parameters or {})
    for i, a in enumerate(("x", "y", "psi")):
        if sc.plant.pose_parameters and a in sc.plant.pose_parameters:
            raw[sc.plant.pose_parameters[a]] = float(sc.vessel.initial_pose[i])
    return raw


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


def ssd(name: str, components: list, conns, values: dict, stop: float, step: float,
        types: dict | None = None) -> ET.Element:
    """SystemStructure.ssd (SSP 1.0): components [(instance, source, own step s or None)], their connectors
    and connections (types: {(instance, variable): 'Integer' | 'Boolean' | 'String'}, else Real), their
    initial values {instance: {variable: (type, text)}} as inline parameter bindings, and libcosim's
    fixed-step algorithm at `step` s (OSP annotations; a component's own step as its StepSizeHint)."""
    for prefix, uri in (("ssd", SSD_NS), ("ssc", SSC_NS), ("ssv", SSV_NS), ("osp", OSP_SSP_NS)):
        ET.register_namespace(prefix, uri)  # libcosim reads these prefixes as they are
    d, c, v, o = (f"{{{uri}}}" for uri in (SSD_NS, SSC_NS, SSV_NS, OSP_SSP_NS))
    types = types or {}
    root = ET.Element(d + "SystemStructureDescription", {"name": name, "version": "1.0"})
    system = ET.SubElement(root, d + "System", name=name)
    elements = ET.SubElement(system, d + "Elements")
    kinds: dict = {}
    for a, av, b, bv in conns:
        kinds.setdefault(a, {}).setdefault(av, "output")
        kinds.setdefault(b, {})[bv] = "input"
    for inst, src, own_step in components:
        comp = ET.SubElement(elements, d + "Component", {"name": inst, "source": src,
                                                          "type": "application/x-fmu-sharedlibrary"})
        if kinds.get(inst):
            connectors = ET.SubElement(comp, d + "Connectors")
            for var, kind in kinds[inst].items():
                ET.SubElement(ET.SubElement(connectors, d + "Connector", name=var, kind=kind),
                              c + types.get((inst, var), "Real"))
        if values.get(inst):
            binding = ET.SubElement(ET.SubElement(comp, d + "ParameterBindings"), d + "ParameterBinding")
            pset = ET.SubElement(ET.SubElement(binding, d + "ParameterValues"), v + "ParameterSet", version="1.0",
                                 name="initial")
            params = ET.SubElement(pset, v + "Parameters")
            for var, (kind, text) in values[inst].items():
                ET.SubElement(ET.SubElement(params, v + "Parameter", name=var), v + kind, value=text)
        if own_step is not None:
            note = ET.SubElement(ET.SubElement(comp, d + "Annotations"), c + "Annotation", type="com.opensimulationplatform")
            ET.SubElement(note, o + "StepSizeHint", value=repr(own_step))
    connections = ET.SubElement(system, d + "Connections")
    for a, av, b, bv in conns:
        ET.SubElement(connections, d + "Connection", startElement=a, startConnector=av, endElement=b, endConnector=bv)
    experiment = ET.SubElement(root, d + "DefaultExperiment", startTime="0", stopTime=repr(stop))
    note = ET.SubElement(ET.SubElement(experiment, d + "Annotations"), c + "Annotation", type="com.opensimulationplatform")
    ET.SubElement(ET.SubElement(note, o + "Algorithm"), o + "FixedStepAlgorithm", baseStepSize=repr(step))
    ET.indent(root)
    return root


def structure_ssd(st: SystemStructure, name: str, stop: float, added: tuple = (), conns: list = (),
                  values: dict | None = None) -> ET.Element:
    """The SystemStructure.ssd of an OSP system (usvx.fmi.system.load_structure), its FMUs referenced by
    absolute path (libcosim and ecos resolve it; ecos does not resolve file: URIs), its initial values and own step sizes kept; added: further components (instance,
    source, own step) with their connections conns; values: further initial values {instance: {var: (type,
    text)}} (over the structure's). FieldError if the structure has OSP functions (none in SSP 1.0)."""
    if st.functions:
        raise FieldError("plant.structure", f"{st.path}: its functions ({', '.join(st.functions)}) have no SSP 1.0 "
                         "form: no .ssp is written for it")
    components = [(inst, str(fmu.resolve()), st.step_sizes.get(inst)) for inst, fmu in st.instances.items()]
    merged = {inst: dict(st.initial.get(inst, {})) for inst in st.instances}
    for inst, vals in (values or {}).items():
        merged.setdefault(inst, {}).update(vals)
    kind = {"Integer": "Integer", "Enumeration": "Integer", "Boolean": "Boolean", "String": "String"}
    types = {(inst, v.name): kind[v.type] for inst, md in st.mds.items() for v in md.modelVariables if v.type in kind}
    return ssd(name, components + list(added), list(st.connections) + list(conns), merged, stop, st.base_step, types)


def osp_model_description(sc) -> ET.Element:
    """The controller FMU's OspModelDescription.xml (OSP-IS 1.0.1, the form of the DP-ship FMUs'): its
    variable groups, each a Generic of a linear and an angular part: `pose` in (x, y; psi), with a velocity
    loop `velocity` in (the measured velocity), and the demand out, `velocityDemand` (u, v; r) or
    `forceDemand` (tau_X, tau_Y; tau_N)."""
    root = ET.Element("OspModelDescription", {"xmlns": OSP_MD_NS, "version": "1.0"})
    groups = ET.SubElement(root, "VariableGroups")

    def generic(name: str, linear: str, angular: str, refs) -> None:
        g = ET.SubElement(groups, "Generic", name=name)
        for kind, part, names in ((linear, "linear", refs[:2]), (angular, "angular", refs[2:])):
            sub = ET.SubElement(g, kind, name=f"{part}{name[0].upper()}{name[1:]}")
            for ref in names:
                ET.SubElement(sub, "Variable", ref=ref)

    generic("pose", "LinearDisplacement", "AngularDisplacement", ("x", "y", "psi"))
    vl = getattr(sc.plant, "velocity_loop", None)  # the built-in plant has none
    if vl is None:
        generic("velocityDemand", "LinearVelocity", "AngularVelocity", ("u", "v", "r"))
    else:
        generic("velocity", "LinearVelocity", "AngularVelocity", velocity_inputs(vl))
        generic("forceDemand", "Force", "Torque", ("tau_X", "tau_Y", "tau_N"))
    ET.indent(root)
    return root


def _write_xml(path: Path, root: ET.Element) -> Path:
    return atomic_write(path, lambda tmp: ET.ElementTree(root).write(tmp, encoding="UTF-8", xml_declaration=True))


def _osp_of(st: SystemStructure) -> ET.Element:
    """An OspSystemStructure of a system read from an SSP: its components, base step, initial values, own
    step sizes and connections."""
    root = ET.Element(f"{{{OSP_NS}}}OspSystemStructure", {"version": "0.1"})
    ET.SubElement(root, f"{{{OSP_NS}}}BaseStepSize").text = repr(st.base_step)
    ET.SubElement(root, f"{{{OSP_NS}}}Algorithm").text = "fixedStep"
    sims = ET.SubElement(root, f"{{{OSP_NS}}}Simulators")
    for inst in st.instances:
        sim = ET.SubElement(sims, f"{{{OSP_NS}}}Simulator", name=inst, source="")
        if inst in st.step_sizes:
            sim.set("stepSize", repr(st.step_sizes[inst]))
    _set_initial(root, f"{{{OSP_NS}}}", st.initial)
    _add_connections(ET.SubElement(root, f"{{{OSP_NS}}}Connections"), st.connections, f"{{{OSP_NS}}}")
    return root


def _set_initial(root: ET.Element, ns: str, values: dict) -> None:
    """Set {instance: {variable: (type, text)}} as the Simulators' <InitialValue>s (replacing one of the same
    variable)."""
    for sim in root.find(f"{ns}Simulators").findall(f"{ns}Simulator"):
        vals = values.get(sim.get("name"))
        if not vals:
            continue
        init = sim.find(f"{ns}InitialValues")
        if init is None:
            init = ET.Element(f"{ns}InitialValues")
            sim.insert(0, init)  # the schema's only child of a Simulator
        for var, (kind, text) in vals.items():
            for old in [iv for iv in init.findall(f"{ns}InitialValue") if iv.get("variable") == var]:
                init.remove(old)
            ET.SubElement(ET.SubElement(init, f"{ns}InitialValue", variable=var), ns + kind, value=text)


def _system_values(sc, st: SystemStructure) -> dict:
    """plant.parameters and the pose parameters of a system plant: {instance: {variable: (type, text)}}."""
    out: dict = {}
    for name, value in _parameters(sc).items():
        inst, var = split_name(st, name, f"plant.parameters.{name}")
        fmi_type = next((v.type for v in st.mds[inst].modelVariables if v.name == var), "Real")
        out.setdefault(inst, {})[var] = typed(fmi_type, value)
    return out


def system_structure(sc, st: SystemStructure, controller: Path, step: float) -> ET.Element:
    """The scenario's system structure with the controller FMU in usvx's place (plant.kind: system) and
    plant.parameters in its initial values; an SSP's system is written as an OspSystemStructure."""
    if st.kind == "ssp":
        root = _osp_of(st)
    else:
        root = ET.fromstring(lxml_etree.tostring(st.tree.getroot()))  # the file is read by lxml (comments and all)
    ns = root.tag.split("}")[0] + "}" if root.tag.startswith("{") else ""
    ET.register_namespace("", ns.strip("{}"))
    sims = root.find(f"{ns}Simulators")
    for sim in sims.findall(f"{ns}Simulator"):
        sim.set("source", str(Path(st.instances[sim.get("name")]).resolve()))
    if CONTROLLER in st.instances:
        raise FieldError("plant.structure", f"{st.path}: it has an instance named {CONTROLLER!r} already")
    _set_initial(root, ns, _system_values(sc, st))
    ET.SubElement(sims, f"{ns}Simulator", name=CONTROLLER, source=controller.name, stepSize=repr(step))
    cons = root.find(f"{ns}Connections")
    if cons is None:
        cons = ET.SubElement(root, f"{ns}Connections")
    _add_connections(cons, _connections(*_mapping(sc), plant=None), ns)
    root.insert(0, ET.Comment(f" written by usvx export-system from {st.path}: the controller FMU (tube MPC and "
                              "velocity loop) in the place usvx took "))
    ET.indent(root)
    return root


def _write_ssp(path: Path, ssd_root: ET.Element, fmus: list[Path]) -> Path:
    """An .ssp archive: SystemStructure.ssd and the FMUs under resources/."""
    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("SystemStructure.ssd", ET.tostring(ssd_root, encoding="UTF-8", xml_declaration=True))
            for fmu in fmus:
                zf.write(fmu, f"resources/{fmu.name}")

    return atomic_write(path, write)


def export_system(exp, out_dir: Path) -> dict[str, Path | None]:
    """Write the closed loop of a built experiment into out_dir (created if missing); return the paths
    {'controller', 'model_description', 'plant', 'structure', 'ssp'} (plant None for a system plant; ssp
    None for a system with OSP functions)."""
    sc = exp.scenario
    check_exportable(sc)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    controller = export_controller(exp, out_dir / f"{CONTROLLER}.fmu", fmi_version=2)
    model_description = _write_xml(out_dir / f"{read(controller).modelName}_OspModelDescription.xml",
                                   osp_model_description(sc))
    step = sc.mpc.dt / sc.simulation.substeps
    name = f"usvx_{sc.name}"
    if sc.plant.kind == "system":
        st = load_structure(sc.plant.structure, sc.plant.fmu_dir)
        structure = _write_xml(out_dir / "OspSystemStructure.xml", system_structure(sc, st, controller, step))
        ssp = None
        if not st.functions:
            ssd_root = structure_ssd(st, name, sc.simulation.duration, [(CONTROLLER, f"resources/{controller.name}",
                                                                         step)],
                                     _connections(*_mapping(sc), plant=None), _system_values(sc, st))
            ssp = _write_ssp(out_dir / "system.ssp", ssd_root, [controller])
        return {"controller": controller, "model_description": model_description, "plant": None,
                "structure": structure, "ssp": ssp}
    plant, outputs, inputs, values = _plant(sc, out_dir)
    conns = _connections(outputs, inputs)
    structure = _write_xml(out_dir / "OspSystemStructure.xml", osp_structure(plant.name, conns, values, step))
    ssd_root = ssd(name, [(CONTROLLER, f"resources/{controller.name}", None), (PLANT, f"resources/{plant.name}", None)],
                   conns, {PLANT: values}, sc.simulation.duration, step)
    ssp = _write_ssp(out_dir / "system.ssp", ssd_root, [controller, plant])
    return {"controller": controller, "model_description": model_description, "plant": plant,
            "structure": structure, "ssp": ssp}
