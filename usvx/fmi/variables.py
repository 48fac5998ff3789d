"""What an FMU offers and whether a plant mapping fits it (docs/method.md section 6.2).

`interfaces` and `describe` (for `usvx inspect`), and `check_mapping`, which validates a mapping
of usvx's signals onto FMU variables (names, causality, type, unit, binary for this platform)
before anything runs, raising FieldError with the scenario field at fault.

FMI 1.0 as fmpy reads it: causality "internal" becomes "local", a variable of variability
"parameter" gets causality "parameter" (variability "fixed"), and there is no `initial` attribute;
a Co-Simulation and a Model Exchange FMU are separate archives (md.coSimulation is set when
modelDescription.xml has <Implementation>, md.modelExchange otherwise), with binaries in
binaries/linux64 etc. as for FMI 2.0. Before initialization FMI 1.0 sets inputs, parameters and the
start values of non-constant variables (those with a `start` attribute).
"""
from __future__ import annotations

import platform
import zipfile
from pathlib import Path

from ..errors import FieldError
from ..model.vessel import UNITS

REAL_TYPES = ("Real", "Float64", "Float32")
VELOCITY_UNITS = ("m/s", "rad/s", "deg/s", "knot")  # a force input with one of these is a velocity input


def _platform_dirs(version: str) -> list[str]:
    """The binaries/ folders for this machine: <arch>-<os> for FMI 3, <os><bits> for FMI 1.0 and 2.0."""
    machine = platform.machine().lower()
    if version.startswith("3"):
        arch = {"amd64": "x86_64", "arm64": "aarch64"}.get(machine, machine)
        return [f"{arch}-{ {'linux': 'linux', 'darwin': 'darwin', 'windows': 'windows'}[platform.system().lower()]}"]
    bits = "64" if "64" in machine else "32"
    return [f"{ {'linux': 'linux', 'darwin': 'darwin', 'windows': 'win'}[platform.system().lower()]}{bits}"]


def describe(md) -> list[dict]:
    """Variables as rows: name, causality, variability, type, unit, start, description."""
    rows = []
    for v in md.modelVariables:
        rows.append({"name": v.name, "causality": v.causality, "variability": v.variability, "type": v.type,
                     "unit": _unit(v) or "", "start": v.start if v.start is not None else "", "description": v.description or ""})
    return rows


def _unit(v) -> str | None:
    if v.unit:
        return v.unit
    dt = v.declaredType
    return getattr(dt, "unit", None) if dt is not None else None


def interfaces(md) -> list[str]:
    """'cs' and/or 'me' (an FMI 1.0 FMU has exactly one of them: they are separate archives)."""
    return [k for k, attr in (("cs", "coSimulation"), ("me", "modelExchange")) if getattr(md, attr) is not None]


def check_mapping(md, path: Path, interface: str, inputs: dict, outputs: dict, extra: list, values: dict,
                  forces: dict | None = None, velocity: dict | None = None) -> str:
    """Validate the mapping against the model description; return the interface to use ('cs'/'me').
    forces {X, Y, N} and velocity {u, v, r}: a force-driven plant's inputs and velocity outputs (then
    inputs is not used)."""
    have = interfaces(md)
    if interface == "auto":
        if not have:
            raise FieldError("plant.interface", f"{path}: the FMU has neither Co-Simulation nor Model Exchange")
        interface = "cs" if "cs" in have else "me"
    elif interface not in have:
        note = (" (FMI 1.0 Co-Simulation and Model Exchange are separate FMUs: give the "
                f"{'Co-Simulation' if interface == 'cs' else 'Model Exchange'} archive, or set plant.interface: "
                f"{have[0] if have else 'auto'})") if md.fmiVersion == "1.0" else ""
        raise FieldError("plant.interface", f"{path}: the FMU has no {'Co-Simulation' if interface == 'cs' else 'Model Exchange'} "
                       f"interface (it has: {', '.join(have) or 'none'}){note}")
    ident = (md.coSimulation if interface == "cs" else md.modelExchange).modelIdentifier
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    dirs = _platform_dirs(md.fmiVersion)
    if not any(n.startswith(f"binaries/{d}/{ident}.") for d in dirs for n in names):
        found = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        raise FieldError("plant.fmu", f"{path}: no binary for this platform ({', '.join(dirs)}; the FMU has: "
                       f"{', '.join(found) or 'none'}) for FMI {md.fmiVersion}")
    if interface == "me" and md.numberOfEventIndicators:
        raise FieldError("plant.interface", f"{path}: Model Exchange with event indicators is not supported "
                       "(usvx integrates ME FMUs without event handling); use a Co-Simulation FMU")
    by_name = {v.name: v for v in md.modelVariables}
    fmi1 = md.fmiVersion == "1.0"

    def need(sig, name, field, causalities, real=True):
        check_variable(by_name, path, sig, name, field, causalities, real)

    if forces is None:
        for sig in ("u", "v", "r"):
            need(sig, inputs[sig], f"plant.inputs.{sig}", ("input",))
    else:
        for sig in ("X", "Y", "N"):
            check_force_input(by_name, path, sig, forces[sig], f"plant.velocity_loop.forces.{sig}")
        for sig in ("u", "v", "r"):
            need(sig, velocity[sig], f"plant.velocity_loop.velocity.{sig}", ("output", "local"))
    for sig in ("x", "y", "psi"):
        need(sig, outputs[sig], f"plant.outputs.{sig}", ("output",))
    for name in extra:
        need(name, name, "plant.extra_outputs", ("output", "local", "none") if fmi1 else ("output", "local"))
    for name in values:
        check_parameter(by_name, path, name, f"plant.parameters.{name}", fmi1)
    return interface


def check_variable(by_name: dict, where, sig: str, name: str, field: str, causalities, real: bool = True) -> None:
    """One mapped variable: present in by_name (the FMU's variables by name), of the causality, real,
    in usvx's unit for sig (usvx.model.vessel.UNITS); where: the message's prefix (the FMU's path)."""
    if name not in by_name:
        close = [n for n in by_name if n.lower() == str(name).lower()]
        hint = f" (did you mean {close[0]!r}?)" if close else f" (it has: {', '.join(list(by_name)[:12])}{', ...' if len(by_name) > 12 else ''})"
        raise FieldError(field, f"{where}: no variable {name!r} in the FMU{hint}")
    v = by_name[name]
    if v.causality not in causalities:
        raise FieldError(field, f"{where}: {name!r} has causality {v.causality!r}; usvx needs {' or '.join(causalities)} here")
    if real and v.type not in REAL_TYPES:
        raise FieldError(field, f"{where}: {name!r} is of type {v.type}; usvx needs a real (Float64) variable")
    unit = _unit(v)
    if sig in UNITS and unit and unit != UNITS[sig]:
        raise FieldError(field, f"{where}: {name!r} has unit {unit!r} but is mapped to {sig}, which is in {UNITS[sig]!r}")


def check_force_input(by_name: dict, where, sig: str, name: str, field: str) -> None:
    """A force input of a velocity loop: an input (check_variable) whose unit is not a velocity's."""
    check_variable(by_name, where, sig, name, field, ("input",))
    unit = _unit(by_name[name])
    if unit in VELOCITY_UNITS:
        raise FieldError(field, f"{where}: {name!r} is a velocity input (unit {unit!r}): this plant "
                         "takes velocities, so it needs no velocity loop; remove plant.velocity_loop and map "
                         "plant.inputs")


def check_parameter(by_name: dict, where, name: str, field: str, fmi1: bool) -> None:
    """A variable set before initialization (plant.parameters): present and settable then."""
    if name not in by_name:
        raise FieldError(field, f"{where}: no variable {name!r} in the FMU")
    v = by_name[name]
    if fmi1:  # no `initial` in FMI 1.0: inputs, parameters and start values are set before fmiInitialize
        if v.causality not in ("parameter", "input") and (v.variability == "constant" or v.start is None):
            why = "a constant" if v.variability == "constant" else "no start value"
            raise FieldError(field, f"{where}: {name!r} (causality {v.causality}, {why}) "
                             "cannot be set before initialization: FMI 1.0 sets inputs, parameters and "
                             "non-constant variables with a start value")
    elif v.causality not in ("parameter", "input") and v.initial not in ("exact", "approx"):
        raise FieldError(field, f"{where}: {name!r} (causality {v.causality}) "
                         "cannot be set before initialization")
