"""What an FMU offers and whether a plant mapping fits it (docs/method.md section 6.2).

`interfaces` and `describe` (for `usvx inspect`), and `check_mapping`, which validates a mapping
of usvx's signals onto FMU variables (names, causality, type, unit, binary for this platform)
before anything runs, raising FieldError with the scenario field at fault.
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
        raise FieldError("plant.interface", f"{path}: the FMU has no {'Co-Simulation' if interface == 'cs' else 'Model Exchange'} "
                       f"interface (it has: {', '.join(have) or 'none'})")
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

    def need(sig, name, field, causalities, real=True):
        if name not in by_name:
            close = [n for n in by_name if n.lower() == str(name).lower()]
            hint = f" (did you mean {close[0]!r}?)" if close else f" (it has: {', '.join(list(by_name)[:12])}{', ...' if len(by_name) > 12 else ''})"
            raise FieldError(field, f"{path}: no variable {name!r} in the FMU{hint}")
        v = by_name[name]
        if v.causality not in causalities:
            raise FieldError(field, f"{path}: {name!r} has causality {v.causality!r}; usvx needs {' or '.join(causalities)} here")
        if real and v.type not in REAL_TYPES:
            raise FieldError(field, f"{path}: {name!r} is of type {v.type}; usvx needs a real (Float64) variable")
        unit = _unit(v)
        if sig in UNITS and unit and unit != UNITS[sig]:
            raise FieldError(field, f"{path}: {name!r} has unit {unit!r} but is mapped to {sig}, which is in {UNITS[sig]!r}")

    if forces is None:
        for sig in ("u", "v", "r"):
            need(sig, inputs[sig], f"plant.inputs.{sig}", ("input",))
    else:
        for sig in ("X", "Y", "N"):
            field = f"plant.velocity_loop.forces.{sig}"
            need(sig, forces[sig], field, ("input",))
            unit = _unit(by_name[forces[sig]])
            if unit in VELOCITY_UNITS:
                raise FieldError(field, f"{path}: {forces[sig]!r} is a velocity input (unit {unit!r}): this plant "
                                 "takes velocities, so it needs no velocity loop; remove plant.velocity_loop and map "
                                 "plant.inputs")
        for sig in ("u", "v", "r"):
            need(sig, velocity[sig], f"plant.velocity_loop.velocity.{sig}", ("output", "local"))
    for sig in ("x", "y", "psi"):
        need(sig, outputs[sig], f"plant.outputs.{sig}", ("output",))
    for name in extra:
        need(name, name, "plant.extra_outputs", ("output", "local"))
    for name in values:
        if name not in by_name:
            raise FieldError(f"plant.parameters.{name}", f"{path}: no variable {name!r} in the FMU")
        if by_name[name].causality not in ("parameter", "input") and by_name[name].initial not in ("exact", "approx"):
            raise FieldError(f"plant.parameters.{name}", f"{path}: {name!r} (causality {by_name[name].causality}) "
                           "cannot be set before initialization")
    return interface
