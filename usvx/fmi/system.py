"""A system of FMUs on libcosim (docs/method.md section 6.5): OSP's own co-simulation engine, through
libcosimpy, as the plant.

`load_structure` reads an OspSystemStructure.xml or an SSP 1.0 archive (.ssp, unpacked into a temporary
folder the structure owns) and checks it before anything runs: the file, its base step (BaseStepSize, or
the SSP's osp:FixedStepAlgorithm annotation), each FMU's source (relative sources resolve against
plant.fmu_dir, else the structure's folder; an SSP's own FMUs inside the archive) and model
description, and the inputs its connections drive: VariableConnection, VariableGroupConnection (the
groups of each FMU's <modelName>_OspModelDescription.xml, expanded as libcosim expands them),
SignalConnection and SignalGroupConnection (inputs fed by an OSP function), an SSP's Connection.
`check_system_mapping` checks usvx's mapping onto 'instance.variable' names with the single-FMU
checks of usvx.fmi.variables (name, causality, type, unit), plus: an input usvx sets must not be
driven by a connection of the structure.

`SystemSession` is a usvx.fmi.interval.Session like usvx.fmi.session.FmuSession (the same
`interval` and velocity loop, IntervalRunner's) over a libcosim execution: values are set through
an override manipulator (before the start: as initial values), read through a last-value
observer, and `step(h)` takes h / BaseStepSize base steps of the structure's fixed-step
algorithm (h must be a whole number of base steps). libcosim loads the FMUs from a resolved copy of
the structure (absolute sources; for an SSP a folder with its files and SystemStructure.ssd) written into a temporary folder the session owns and removes at
close() (or when it is garbage-collected); libcosim's own unpacked FMUs are put there too (TMPDIR
points there while libcosim loads). libcosim initializes a system inside its first step and offers
no values before it: the values at t = 0 are read from a throw-away execution of the same structure
and initial values, initialized by one step and observed by a time-series observer at step 0.
usvx.fmi.isolated can host a SystemSession in its child process.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import weakref
import zipfile
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np

from ..errors import FieldError
from .interval import IntervalRunner
from .session import extract, read
from .variables import check_force_input, check_parameter, check_variable

NS = 1_000_000_000  # libcosim's time unit: integer nanoseconds
OSP_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"


@dataclass
class SystemStructure:
    """What usvx knows of a system before libcosim loads it."""

    path: Path  # the structure file (an OspSystemStructure.xml or an .ssp)
    base_ns: int  # the base step in ns (BaseStepSize, or the SSP's osp:FixedStepAlgorithm baseStepSize)
    instances: dict  # instance name -> resolved FMU path
    mds: dict  # instance name -> fmpy model description
    driven: dict  # (instance, variable) of an input -> (instance, variable) of the output driving it
    tree: object = dc_field(repr=False)  # the parsed structure (lxml): the OSP file, or the SSP's SystemStructure.ssd
    kind: str = "osp"  # "osp" (OspSystemStructure.xml) or "ssp" (an SSP 1.0 archive)
    connections: list = dc_field(default_factory=list)  # (from inst, var, to inst, var): every variable connection,
    # groups expanded (an OSP function's ends are in `driven` only)
    functions: list = dc_field(default_factory=list)  # the OSP structure's function names (no SSP equivalent)
    step_sizes: dict = dc_field(default_factory=dict)  # instance -> its own step in s (OSP stepSize, SSP StepSizeHint)
    initial: dict = dc_field(default_factory=dict)  # instance -> {variable: (FMI type element, value text)}
    unpacked: Path | None = None  # an .ssp's unpacked copy (removed with the structure)
    _owner: object = dc_field(default=None, repr=False)

    @property
    def base_step(self) -> float:
        return self.base_ns / NS

    @property
    def label(self) -> str:
        return f"the system {self.path}"


def _quiet() -> None:
    """libcosim logs every FMU call at debug level to stderr: keep errors only."""
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(CosimLogLevel.ERROR)


def _parse_xml(path: Path, field: str, what: str = "the OspSystemStructure.xml file"):
    """The file's XML tree, parsed safely (no entities, no DTD, no network); FieldError if it is not XML."""
    from lxml import etree

    if path.is_dir():
        raise FieldError(field, f"{path}: is a directory; give {what}")
    if not path.is_file():
        raise FieldError(field, f"{path}: file not found")
    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False, huge_tree=False)
    try:
        return etree.parse(str(path), parser)
    except (OSError, etree.XMLSyntaxError) as err:
        raise FieldError(field, f"{path}: not a readable XML file ({type(err).__name__}: {err})") from None


def _source(source: str, folder: Path) -> Path:
    """A Simulator's source (a path or a file: URI, relative or absolute) -> the FMU path."""
    if source.startswith("file:"):
        p = Path(unquote(urlparse(source).path))
        return p if p.is_absolute() else folder / p
    p = Path(source)
    return p if p.is_absolute() else folder / p


def _local(elem) -> str:
    """An element's name without its namespace ('' for comments and processing instructions)."""
    return elem.tag.split("}")[-1] if isinstance(elem.tag, str) else ""


def _children(elem, name: str) -> list:
    return [e for e in elem if _local(e) == name]


def _step(text, path: Path, what: str) -> int:
    """A step size in s (text) -> ns; FieldError unless it is a positive number."""
    try:
        step = float((text or "").strip())
    except ValueError:
        step = float("nan")
    if not (0 < step < 1e6):
        raise FieldError("plant.structure", f"{path}: {what} is {text!r}: it must be a positive number of seconds")
    return round(step * NS)


def _fmu(path: Path, name: str, source: str, folder: Path, fmu_dir) -> tuple[Path, object]:
    """A simulator's (component's) FMU and its model description, checked (FieldError)."""
    src_field = "plant.fmu_dir" if fmu_dir else "plant.structure"
    fmu = _source(source, folder)
    if not fmu.is_file():
        where = f"plant.fmu_dir {fmu_dir}" if fmu_dir else "the structure's folder"
        raise FieldError(src_field, f"{path}: the FMU of simulator {name!r} (source {source!r}) is not found: "
                         f"{fmu} does not exist (relative sources are found in {where})")
    md = read(fmu, src_field, runnable=False)
    if md.coSimulation is None:
        raise FieldError("plant.structure", f"{path}: simulator {name!r}: {fmu} has no Co-Simulation interface; "
                         "libcosim runs Co-Simulation FMUs only")
    return fmu, md


def _variable(path: Path, line, mds: dict, instances: dict, inst: str, var: str):
    """The model variable inst.var of a connection at `line` (FieldError naming what is missing)."""
    if inst not in instances:
        raise FieldError("plant.structure", f"{path}: line {line}: a connection names simulator {inst!r}, which is "
                         f"not in the structure ({', '.join(instances)})")
    v = next((x for x in mds[inst].modelVariables if x.name == var), None)
    if v is None:
        raise FieldError("plant.structure", f"{path}: line {line}: a connection names {inst}.{var}, but "
                         f"{instances[inst].name} has no variable {var!r}")
    return v


def _connect(st: SystemStructure, line, a: tuple, b: tuple) -> None:
    """Record the connection between the variables a and b, (instance, variable): the input is driven by the
    other end (the direction from the causalities, else a -> b)."""
    causes = [_variable(st.path, line, st.mds, st.instances, *end).causality for end in (a, b)]
    src, dst = (b, a) if causes[0] == "input" else (a, b)
    st.driven[dst] = src
    st.connections.append((*src, *dst))


def _initial_values(sim) -> dict:
    """{variable: (type element, value text)} of an OSP Simulator's <InitialValues>."""
    out = {}
    for group in _children(sim, "InitialValues"):
        for iv in _children(group, "InitialValue"):
            typed = [e for e in iv if _local(e)]
            if iv.get("variable") and typed:
                out[iv.get("variable")] = (_local(typed[0]), typed[0].get("value"))
    return out


def _osp_groups(path: Path, md_file: Path) -> dict:
    """An OspModelDescription.xml's variable groups: {name: (variables, [nested group names])}, every level;
    a name found at two levels is the outer group's (libcosim looks at the top level first)."""
    tree = _parse_xml(md_file, "plant.structure", "an OspModelDescription.xml file")
    groups: dict = {}
    level = [g for top in _children(tree.getroot(), "VariableGroups") for g in top if _local(g)]
    while level:  # breadth first
        nested_level = []
        for g in level:
            if _local(g) == "Variable":
                continue
            nested = [n for n in g if _local(n) and _local(n) != "Variable"]
            if g.get("name") is not None and g.get("name") not in groups:
                groups[g.get("name")] = ([v.get("ref") for v in _children(g, "Variable")], [n.get("name") for n in nested])
            nested_level += nested
        level = nested_level
    return groups


def _osp_model_description(st: SystemStructure, inst: str) -> Path | None:
    """Where libcosim finds the OspModelDescription.xml of instance inst: <modelName>_OspModelDescription.xml
    beside its FMU, else in the structure's folder (None: neither exists)."""
    name = f"{st.mds[inst].modelName}_OspModelDescription.xml"
    for folder in (st.instances[inst].parent, st.path.parent):
        if (folder / name).is_file():
            return folder / name
    return None


def _group(st: SystemStructure, line, inst: str, name: str, groups: dict) -> tuple[list, list]:
    """The variable group inst.name of an OSP connection: (its variables, its nested groups' names); groups
    caches each instance's OspModelDescription.xml (FieldError if the group is not found)."""
    if inst not in st.instances:
        raise FieldError("plant.structure", f"{st.path}: line {line}: a connection names simulator {inst!r}, "
                         f"which is not in <Simulators> ({', '.join(st.instances)})")
    if inst not in groups:
        md_file = _osp_model_description(st, inst)
        groups[inst] = _osp_groups(st.path, md_file) if md_file is not None else {}
    if name not in groups[inst]:
        known = ", ".join(groups[inst]) or "none: no OspModelDescription.xml found beside its FMU or the structure"
        raise FieldError("plant.structure", f"{st.path}: line {line}: a connection names the variable group "
                         f"{inst}.{name}, which {inst}'s OspModelDescription.xml does not define (its groups: {known})")
    return groups[inst][name]


def _connect_groups(st: SystemStructure, line, a: tuple, b: tuple, groups: dict) -> None:
    """A VariableGroupConnection between the groups a and b, (instance, group), expanded as libcosim does: their
    nested groups pairwise, then their variables pairwise."""
    (va, na), (vb, nb) = _group(st, line, *a, groups), _group(st, line, *b, groups)
    if len(va) != len(vb) or len(na) != len(nb):
        raise FieldError("plant.structure", f"{st.path}: line {line}: the variable groups {a[0]}.{a[1]} and "
                         f"{b[0]}.{b[1]} differ in size ({len(va)} and {len(vb)} variables, {len(na)} and "
                         f"{len(nb)} nested groups): a group connection joins groups of one shape")
    for ga, gb in zip(na, nb):
        _connect_groups(st, line, (a[0], ga), (b[0], gb), groups)
    for x, y in zip(va, vb):
        _connect(st, line, (a[0], x), (b[0], y))


def load_structure(path, fmu_dir=None) -> SystemStructure:
    """Read and check an OspSystemStructure.xml or an SSP 1.0 archive (.ssp) (FieldError naming
    plant.structure or plant.fmu_dir)."""
    path = Path(path)
    if path.suffix.lower() == ".ssp":
        return _load_ssp(path, fmu_dir)
    if path.suffix.lower() == ".ssd":
        raise FieldError("plant.structure", f"{path}: give the SSP archive (.ssp) that holds this SystemStructure.ssd, "
                         "or an OspSystemStructure.xml")
    tree = _parse_xml(path, "plant.structure")
    root = tree.getroot()
    if _local(root) != "OspSystemStructure":
        raise FieldError("plant.structure", f"{path}: the root element is <{root.tag}>, not <OspSystemStructure>: "
                         "give an OSP system structure file or an SSP archive (.ssp)")
    step = _children(root, "BaseStepSize")
    if not step:
        raise FieldError("plant.structure", f"{path}: no <BaseStepSize>: usvx steps the system with libcosim's "
                         "fixed-step algorithm, which needs it (e.g. <BaseStepSize>0.04</BaseStepSize> and "
                         "<Algorithm>fixedStep</Algorithm>)")
    base_ns = _step(step[0].text, path, "<BaseStepSize>")
    sims = [s for group in _children(root, "Simulators") for s in _children(group, "Simulator")]
    if not sims:
        raise FieldError("plant.structure", f"{path}: no <Simulator> in <Simulators>: the system has no FMU")
    folder = Path(fmu_dir) if fmu_dir else path.parent
    st = SystemStructure(path, base_ns, {}, {}, {}, tree)
    for s in sims:
        name, source = s.get("name"), s.get("source")
        if not name or not source:
            raise FieldError("plant.structure", f"{path}: a <Simulator> needs a name and a source attribute "
                             f"(line {s.sourceline})")
        if name in st.instances:
            raise FieldError("plant.structure", f"{path}: two simulators are named {name!r}")
        st.instances[name], st.mds[name] = _fmu(path, name, source, folder, fmu_dir)
        if s.get("stepSize"):
            st.step_sizes[name] = _step(s.get("stepSize"), path, f"the stepSize of simulator {name!r}") / NS
        st.initial[name] = _initial_values(s)
    st.functions = [f.get("name") for group in _children(root, "Functions") for f in group if _local(f)]
    groups: dict = {}
    for group in _children(root, "Connections"):
        for c in group:
            kind = _local(c)
            if kind in ("VariableConnection", "VariableGroupConnection"):
                tag = "Variable" if kind == "VariableConnection" else "VariableGroup"
                ends = [(v.get("simulator"), v.get("name")) for v in _children(c, tag)]
                if len(ends) != 2 or not all(a and b for a, b in ends):
                    raise FieldError("plant.structure", f"{path}: line {c.sourceline}: a <{kind}> needs two "
                                     f"<{tag} simulator=... name=...>")
                if kind == "VariableConnection":
                    _connect(st, c.sourceline, *ends)
                else:
                    _connect_groups(st, c.sourceline, *ends, groups)
            elif kind in ("SignalConnection", "SignalGroupConnection"):
                tag = "Variable" if kind == "SignalConnection" else "VariableGroup"
                ends, signals = _children(c, tag), _children(c, tag.replace("Variable", "Signal"))
                if len(ends) != 1 or len(signals) != 1 or not ends[0].get("simulator") or not ends[0].get("name"):
                    raise FieldError("plant.structure", f"{path}: line {c.sourceline}: a <{kind}> needs one <{tag} "
                                     f"simulator=... name=...> and one <{tag.replace('Variable', 'Signal')} function=... "
                                     "name=...>")
                inst, name = ends[0].get("simulator"), ends[0].get("name")
                fn = (f"function {signals[0].get('function')}", signals[0].get("name"))
                names = [name] if kind == "SignalConnection" else _group(st, c.sourceline, inst, name, groups)[0]
                for var in names:
                    if _variable(path, c.sourceline, st.mds, st.instances, inst, var).causality == "input":
                        st.driven[(inst, var)] = fn
    return st


def _load_ssp(path: Path, fmu_dir) -> SystemStructure:
    """An SSP 1.0 archive: its SystemStructure.ssd (one system of FMU components, no nested systems), the
    base step of its osp:FixedStepAlgorithm annotation, its connections and parameter bindings. The archive
    is unpacked into a temporary folder owned by the structure; sources inside the archive resolve there,
    others against plant.fmu_dir (else the .ssp's folder)."""
    if path.is_dir():
        raise FieldError("plant.structure", f"{path}: is a directory; give the .ssp archive")
    if not path.is_file():
        raise FieldError("plant.structure", f"{path}: file not found")
    if not zipfile.is_zipfile(path):
        raise FieldError("plant.structure", f"{path}: not an SSP archive (not a zip archive)")
    unpacked = Path(tempfile.mkdtemp(prefix="usvx-ssp-"))
    try:
        extract(path, unpacked, "plant.structure")
        ssd_file = unpacked / "SystemStructure.ssd"
        if not ssd_file.is_file():
            raise FieldError("plant.structure", f"{path}: no SystemStructure.ssd at the root of the archive: not an "
                             "SSP 1.0 file")
        tree = _parse_xml(ssd_file, "plant.structure", "an SSP archive")
        root = tree.getroot()
        if _local(root) != "SystemStructureDescription":
            raise FieldError("plant.structure", f"{path}: SystemStructure.ssd's root element is <{root.tag}>, not "
                             "<ssd:SystemStructureDescription>")
        base = None
        for exp in _children(root, "DefaultExperiment"):
            for note in (n for a in _children(exp, "Annotations") for n in _children(a, "Annotation")):
                for algo in (x for a in _children(note, "Algorithm") for x in _children(a, "FixedStepAlgorithm")):
                    base = algo.get("baseStepSize")
        if base is None:
            raise FieldError("plant.structure", f"{path}: no base step: usvx steps the system with libcosim's "
                             "fixed-step algorithm, given in SystemStructure.ssd as <ssd:DefaultExperiment><ssd:"
                             "Annotations><ssc:Annotation type=\"com.opensimulationplatform\"><osp:Algorithm>"
                             "<osp:FixedStepAlgorithm baseStepSize=\"0.04\"/>")
        systems = _children(root, "System")
        if len(systems) != 1:
            raise FieldError("plant.structure", f"{path}: SystemStructure.ssd has {len(systems)} <ssd:System>, not one")
        system = systems[0]
        st = SystemStructure(path, _step(base, path, "baseStepSize"), {}, {}, {}, tree, kind="ssp")
        st.unpacked, st._owner = unpacked, weakref.finalize(st, _remove, str(unpacked))
        folder = Path(fmu_dir) if fmu_dir else path.parent
        for comp in (c for e in _children(system, "Elements") for c in e if _local(c)):
            name, source = comp.get("name"), comp.get("source")
            if _local(comp) != "Component" or comp.get("type", "application/x-fmu-sharedlibrary") != \
                    "application/x-fmu-sharedlibrary":
                raise FieldError("plant.structure", f"{path}: line {comp.sourceline}: <{_local(comp)}> {name!r}: usvx "
                                 "runs SSPs whose elements are FMU components (no nested systems, no other types)")
            if not name or not source:
                raise FieldError("plant.structure", f"{path}: line {comp.sourceline}: a <ssd:Component> needs a name "
                                 "and a source attribute")
            if name in st.instances:
                raise FieldError("plant.structure", f"{path}: two components are named {name!r}")
            inside = unpacked / source
            if not source.startswith("file:") and not Path(source).is_absolute() and inside.is_file():
                st.instances[name], st.mds[name] = _fmu(path, name, str(inside), unpacked, None)
            else:
                st.instances[name], st.mds[name] = _fmu(path, name, source, folder, fmu_dir)
            for hint in (h for a in _children(comp, "Annotations") for n in _children(a, "Annotation")
                         for h in _children(n, "StepSizeHint")):
                st.step_sizes[name] = _step(hint.get("value"), path, f"the StepSizeHint of component {name!r}") / NS
            st.initial[name] = {p.get("name"): (_local(t), t.get("value"))
                                for p in comp.iter() if _local(p) == "Parameter"
                                for t in p if _local(t) in ("Real", "Integer", "Boolean", "String")}
        for group in _children(system, "Connections"):
            for c in _children(group, "Connection"):
                ends = [(c.get(f"{k}Element"), c.get(f"{k}Connector")) for k in ("start", "end")]
                if not all(a and b for a, b in ends):
                    raise FieldError("plant.structure", f"{path}: line {c.sourceline}: a <ssd:Connection> needs "
                                     "startElement, startConnector, endElement and endConnector (connections to the "
                                     "system's own connectors are not supported)")
                _connect(st, c.sourceline, *ends)
        return st
    except BaseException:
        _remove(str(unpacked))
        raise


def write_resolved(structure: SystemStructure, folder: Path) -> Path:
    """A copy of the structure in folder with every Simulator (Component) source an absolute file: URI: an
    OspSystemStructure.xml, or for an SSP a folder holding its SystemStructure.ssd (what libcosim loads)."""
    import copy

    tree = copy.deepcopy(structure.tree)
    tag = "Component" if structure.kind == "ssp" else "Simulator"
    inside = structure.unpacked.resolve() if structure.unpacked is not None else None
    for s in tree.getroot().iter():
        if _local(s) == tag and s.get("name") in structure.instances:
            fmu = structure.instances[s.get("name")].resolve()
            if inside is None or inside not in fmu.parents:  # the archive's own FMUs keep their relative source
                s.set("source", fmu.as_uri())
    if structure.kind == "ssp":
        out = Path(folder) / "ssp"
        shutil.copytree(inside, out, dirs_exist_ok=True)  # the archive's files, its FMUs among them
        tree.write(str(out / "SystemStructure.ssd"), xml_declaration=True, encoding="utf-8")
        return out
    out = Path(folder) / "OspSystemStructure.xml"
    tree.write(str(out), xml_declaration=True, encoding="utf-8")
    return out


def split_name(structure: SystemStructure, name: str, field: str) -> tuple[str, str]:
    """'instance.variable' -> (instance, variable), the instance one of the structure's."""
    name = str(name)
    match = [i for i in structure.instances if name.startswith(i + ".") and len(name) > len(i) + 1]
    if match:
        inst = max(match, key=len)
        return inst, name[len(inst) + 1:]
    head = name.split(".", 1)[0]
    close = [i for i in structure.instances if i.lower() == head.lower()]
    if "." in name and close:
        hint = f" (did you mean {close[0] + '.' + name.split('.', 1)[1]!r}?)"
    else:
        hint = f" (its instances: {', '.join(structure.instances)})"
    what = "is not of the form 'instance.variable'" if "." not in name else "names no instance of the structure"
    raise FieldError(field, f"{structure.path}: {name!r} {what}: a system's variables are named "
                     f"'instance.variable'{hint}")


def check_system_mapping(structure: SystemStructure, inputs: dict, outputs: dict, extra, values: dict,
                         forces: dict | None = None, velocity: dict | None = None) -> None:
    """usvx's mapping onto the system's 'instance.variable' names, with check_mapping's checks per
    variable; inputs usvx sets must not be driven by a connection. FieldError naming the field."""
    def where(inst: str) -> str:
        return f"{structure.path}: instance {inst!r} ({structure.instances[inst].name})"

    def need(sig, name, field, causalities, force=False):
        inst, var = split_name(structure, name, field)
        by_name = {v.name: v for v in structure.mds[inst].modelVariables}
        if force:
            check_force_input(by_name, where(inst), sig, var, field)
        else:
            check_variable(by_name, where(inst), sig, var, field, causalities)
        if causalities == ("input",) and (inst, var) in structure.driven:
            src = ".".join(structure.driven[(inst, var)])
            raise FieldError(field, f"{structure.path}: {name!r} is already driven by the structure's connection "
                             f"from {src!r}: usvx may set only inputs that no connection drives (remove that "
                             "connection, or map another input)")

    if forces is None:
        for sig in ("u", "v", "r"):
            need(sig, inputs[sig], f"plant.inputs.{sig}", ("input",))
    else:
        for sig in ("X", "Y", "N"):
            need(sig, forces[sig], f"plant.velocity_loop.forces.{sig}", ("input",), force=True)
        for sig in ("u", "v", "r"):
            need(sig, velocity[sig], f"plant.velocity_loop.velocity.{sig}", ("output", "local"))
    for sig in ("x", "y", "psi"):
        need(sig, outputs[sig], f"plant.outputs.{sig}", ("output",))
    for name in extra:
        inst, _ = split_name(structure, name, "plant.extra_outputs")
        fmi1 = structure.mds[inst].fmiVersion == "1.0"
        need(name, name, "plant.extra_outputs", ("output", "local", "none") if fmi1 else ("output", "local"))
    for name in values:
        field = f"plant.parameters.{name}"
        inst, var = split_name(structure, name, field)
        md = structure.mds[inst]
        check_parameter({v.name: v for v in md.modelVariables}, where(inst), var, field, md.fmiVersion == "1.0")


def check_step(structure: SystemStructure, h: float, dt: float, substeps: int) -> int:
    """The number of base steps per communication step h = dt / substeps (FieldError naming
    simulation.substeps unless h is a whole number of BaseStepSize)."""
    h_ns = h * NS
    n = round(h_ns / structure.base_ns)
    if n < 1 or abs(n * structure.base_ns - h_ns) > 1e-6 * structure.base_ns:
        base = structure.base_step
        k = dt / base
        allowed = (f"a divisor of mpc.dt / BaseStepSize = {round(k)}" if abs(k - round(k)) < 1e-9 * max(1, k)
                   else f"none: mpc.dt ({dt:g} s) is not a whole number of BaseStepSize either")
        raise FieldError("simulation.substeps", f"the communication step mpc.dt / simulation.substeps = {dt:g} s / "
                         f"{substeps} = {h:.6g} s is not a whole number of the system's BaseStepSize ({base:g} s, "
                         f"{structure.path}); allowed simulation.substeps: {allowed}")
    return n


def _remove(folder: str) -> None:
    shutil.rmtree(folder, ignore_errors=True)


def _load_execution(config: Path, tmp: Path | None, label: str):
    """A libcosim execution of the structure file config (TMPDIR = tmp while it loads, so that its
    unpacked FMUs land there). RuntimeError with libcosim's message if it refuses the file."""
    from libcosimpy._internal import get_last_error_message
    from libcosimpy.CosimExecution import CosimExecution

    _quiet()
    old = os.environ.get("TMPDIR")
    if tmp is not None:
        os.environ["TMPDIR"] = str(tmp)  # read by libcosim (C getenv) when it unpacks the FMUs
    try:
        try:
            ssp = Path(config).is_dir() or Path(config).suffix.lower() == ".ssp"  # write_resolved's SSP folder
            ex = (CosimExecution.from_ssp_file if ssp else CosimExecution.from_osp_config_file)(str(config))
        except AssertionError as err:
            msg = str(err).replace("Unable to create execution from path: ", "")
            raise RuntimeError(f"libcosim refused {label}: {msg or get_last_error_message() or 'no reason given'}") from None
        if ex is None:
            raise RuntimeError(f"libcosim refused {label}: {get_last_error_message() or 'no reason given'}")
        return ex
    finally:
        if tmp is not None:
            if old is None:
                os.environ.pop("TMPDIR", None)
            else:
                os.environ["TMPDIR"] = old


class SystemSession(IntervalRunner):
    """One libcosim execution of an OSP system, stepped from t = 0 (a usvx.fmi.interval.Session). Values
    by 'instance.variable'."""

    def __init__(self, structure, fmu_dir=None, *, resolved: str | Path | None = None):
        """structure: a SystemStructure or the structure file (checked by load_structure); resolved: a
        resolved copy of it in a folder its owner removes (usvx.fmi.isolated), loaded as it is."""
        self._cleanup = None
        self.t = 0.0
        self._closed = False
        if resolved is None:
            if not isinstance(structure, SystemStructure):
                structure = load_structure(structure, fmu_dir)
            self.label = structure.label
            self._dir = tempfile.mkdtemp(prefix="usvx-system-")
            self._cleanup = weakref.finalize(self, _remove, self._dir)
            tmp = Path(self._dir) / "tmp"
            try:
                tmp.mkdir()
                self._config = write_resolved(structure, Path(self._dir))
                self._tmp = tmp
                self._open()
            except BaseException:
                self._cleanup()
                raise
        else:
            self.label = f"the system {structure}"
            self._config, self._tmp = Path(resolved), None
            self._open()

    def _open(self) -> None:
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver

        self._ex = _load_execution(self._config, self._tmp, self.label)
        self._slaves = {(i.name.decode() if isinstance(i.name, bytes) else i.name): i.index
                        for i in self._ex.slave_infos()}
        self._vars = {}  # 'instance.variable' -> (slave index, value reference, type)
        for inst, idx in self._slaves.items():
            for v in self._ex.slave_variables(idx):
                name = v.name.decode() if isinstance(v.name, bytes) else v.name
                self._vars[f"{inst}.{name}"] = (idx, int(v.reference), int(v.type))
        self._base_ns = self._read_base_ns()
        self._man = CosimManipulator.create_override()
        self._obs = CosimObserver.create_last_value()
        self._ex.add_manipulator(self._man)
        self._ex.add_observer(self._obs)
        self._table: list[tuple[int, int]] = []  # opaque ref -> (slave, value reference)
        self._ids: dict[str, int] = {}
        self._groups: dict[tuple, list] = {}
        self._initial: dict[str, object] = {}  # values set before the start
        self._at0: dict[tuple[int, int], float] | None = None
        self._steps = 0

    def _read_base_ns(self) -> int:
        """The base step (ns) of the loaded file: BaseStepSize, or the SSP's osp:FixedStepAlgorithm."""
        from lxml import etree

        parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
        config = self._config / "SystemStructure.ssd" if self._config.is_dir() else self._config
        root = etree.parse(str(config), parser).getroot()
        if config.suffix == ".ssd":
            step = next(e.get("baseStepSize") for e in root.iter() if _local(e) == "FixedStepAlgorithm")
        else:
            step = next(e for e in root if _local(e) == "BaseStepSize").text
        return round(float(step.strip()) * NS)

    # ------------------------------------------------------------------ values
    def _var(self, name: str):
        try:
            return self._vars[name]
        except KeyError:
            raise KeyError(f"{self.label} has no variable {name!r} (names are 'instance.variable')") from None

    def set(self, values: dict) -> None:
        """Set variables by 'instance.variable': before the first step as initial values, later through
        the override manipulator."""
        for name, value in values.items():
            idx, vr, typ = self._var(name)
            if self._steps == 0:
                setter = (self._ex.real_initial_value, self._ex.integer_initial_value, self._ex.string_initial_value,
                          self._ex.boolean_initial_value)[typ]
                value = (float, int, str, bool)[typ](value)
                if not setter(idx, vr, value):
                    raise RuntimeError(f"libcosim refused the initial value {name} = {value!r}: {_last_error()}")
                self._initial[name] = value
            else:
                setter = (self._man.slave_real_values, self._man.slave_integer_values, None,
                          self._man.slave_boolean_values)[typ]
                if setter is None:
                    setter, value = self._man.slave_string_values, str(value).encode()
                if not setter(idx, [vr], [(float, int, bytes, bool)[typ](value)]):
                    raise RuntimeError(f"libcosim refused {name} = {value!r}: {_last_error()}")

    def refs(self, names: list[str]) -> list[int]:
        """Opaque integer references of the named variables (indices into this session's table)."""
        out = []
        for n in names:
            if n not in self._ids:
                idx, vr, _ = self._var(n)
                self._ids[n] = len(self._table)
                self._table.append((idx, vr))
            out.append(self._ids[n])
        return out

    def _grouped(self, refs) -> list:
        """refs -> [(slave, [value refs], [positions])], cached per tuple of refs."""
        key = tuple(refs)
        g = self._groups.get(key)
        if g is None:
            by: dict[int, tuple[list, list]] = {}
            for pos, r in enumerate(key):
                idx, vr = self._table[r]
                by.setdefault(idx, ([], []))
                by[idx][0].append(vr)
                by[idx][1].append(pos)
            g = self._groups[key] = [(idx, vrs, pos) for idx, (vrs, pos) in by.items()]
        return g

    def set_reals(self, refs: list[int], values) -> None:
        values = [float(x) for x in values]
        for idx, vrs, pos in self._grouped(refs):
            if not self._man.slave_real_values(idx, vrs, [values[p] for p in pos]):
                raise RuntimeError(f"libcosim refused setting inputs: {_last_error()}")

    def get_real(self, names) -> np.ndarray:
        """Real values by names or opaque refs; before the first step, the values after initialization."""
        refs = [n if isinstance(n, (int, np.integer)) else self.refs([n])[0] for n in names]
        out = np.zeros(len(refs))
        if self._steps == 0:
            at0 = self._values_at_0()
            for k, r in enumerate(refs):
                out[k] = at0[self._table[r]]
            return out
        for idx, vrs, pos in self._grouped(refs):
            out[pos] = self._obs.last_real_values(idx, vrs)
        return out

    def _values_at_0(self) -> dict:
        """The real variables at t = 0 after initialization: a throw-away execution with the same
        initial values, initialized by one step, observed at step 0 by a time-series observer."""
        if self._at0 is not None and set(self._table) <= set(self._at0):
            return self._at0
        from libcosimpy.CosimEnums import CosimVariableType
        from libcosimpy.CosimObserver import CosimObserver

        probe = _load_execution(self._config, self._tmp, self.label)
        try:
            for name, value in self._initial.items():
                idx, vr, typ = self._vars[name]
                (probe.real_initial_value, probe.integer_initial_value, probe.string_initial_value,
                 probe.boolean_initial_value)[typ](idx, vr, value)
            ts = CosimObserver.create_time_series()
            probe.add_observer(ts)
            wanted = list(dict.fromkeys(self._table))
            for idx, vr in wanted:
                ts.start_time_series(idx, vr, CosimVariableType.REAL)
            if not probe.step(1):
                raise RuntimeError(f"libcosim failed to initialize {self.label}: {_last_error()}")
            at0 = {}
            for idx, vr in wanted:
                times, steps, values = ts.time_series_real_samples(idx, vr, 0, 2)
                if not times or times[0] != 0:
                    raise RuntimeError(f"libcosim recorded no value at t = 0 of variable {vr} of slave {idx}")
                at0[(idx, vr)] = float(values[0])
            self._at0 = at0
            del ts
        finally:
            del probe
        return self._at0

    def advance(self, in_refs: list[int], values, h: float, out_refs: list[int]) -> np.ndarray:
        """One communication step: set the real inputs, step by h, read the reals out_refs."""
        self.set_reals(in_refs, values)
        self.step(h)
        return self.get_real(out_refs)

    # --------------------------------------------------------------- lifecycle
    def initialize(self) -> None:
        """Nothing to do: libcosim initializes the system in its first step, with the initial values set."""

    def step(self, h: float) -> None:
        """Advance by h seconds: h / BaseStepSize base steps (a whole number, else ValueError)."""
        n = round(h * NS / self._base_ns)
        if n < 1 or abs(n * self._base_ns - h * NS) > 1e-6 * self._base_ns:
            raise ValueError(f"the step {h:g} s is not a whole number of the base step {self._base_ns / NS:g} s")
        if not self._ex.step(n):
            raise RuntimeError(f"libcosim: {_last_error() or 'the step failed'}")
        self._steps += n
        self.t = self._steps * self._base_ns / NS

    def close(self) -> None:
        """Destroy the execution (its FMUs are freed) and remove the session's folder (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for attr in ("_obs", "_man", "_ex"):
            if hasattr(self, attr):
                delattr(self, attr)
        if self._cleanup is not None:
            self._cleanup()


def _last_error() -> str:
    from libcosimpy._internal import get_last_error_message

    try:
        return get_last_error_message()
    except Exception:  # noqa: BLE001
        return ""
