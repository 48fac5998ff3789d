"""Driving an FMU through fmpy: FMI 2.0 and 3.0, Co-Simulation or Model Exchange.

`FmuSession` is a small uniform interface over the four cases: set values, initialize, step by h,
read values. Model Exchange FMUs are integrated by fmpy's CVode (BDF, re-initialized at every
communication point since the inputs jump there) or by classical RK4 sub-steps on their
derivatives; no event handling (an FMU with event indicators is refused for ME). `check_mapping` validates a
plant mapping against the model description before anything runs.
"""
from __future__ import annotations

import platform
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REAL_TYPES = ("Real", "Float64", "Float32")
UNITS = {"x": "m", "y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s"}


class FmuError(ValueError):
    """An FMU or a mapping onto it that cannot work; `field` names the scenario field at fault."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def _platform_dirs(version: str) -> list[str]:
    machine = platform.machine().lower()
    if version.startswith("3"):
        arch = {"amd64": "x86_64", "arm64": "aarch64"}.get(machine, machine)
        return [f"{arch}-{ {'linux': 'linux', 'darwin': 'darwin', 'windows': 'windows'}[platform.system().lower()]}"]
    bits = "64" if "64" in machine else "32"
    return [f"{ {'linux': 'linux', 'darwin': 'darwin', 'windows': 'win'}[platform.system().lower()]}{bits}"]


def read(path: Path, field: str = "plant.fmu"):
    """The FMU's model description; FmuError if the file is missing or not an FMU."""
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        raise FmuError(field, f"{path}: file not found")
    if not zipfile.is_zipfile(path):
        raise FmuError(field, f"{path}: not an FMU (not a zip archive)")
    try:
        return read_model_description(str(path), validate=False)
    except Exception as err:  # fmpy raises many kinds for a broken archive
        raise FmuError(field, f"{path}: not a readable FMU ({type(err).__name__}: {err})") from None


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


@dataclass(frozen=True)
class Mapping:
    """usvx signal -> FMU variable names (validated)."""

    inputs: dict  # u, v, r -> name
    outputs: dict  # x, y, psi -> name
    extra: list  # extra FMU outputs to log
    values: dict  # name -> value set before initialization


def check_mapping(md, path: Path, interface: str, inputs: dict, outputs: dict, extra: list, values: dict) -> str:
    """Validate the mapping against the model description; return the interface to use ('cs'/'me')."""
    have = interfaces(md)
    if interface == "auto":
        if not have:
            raise FmuError("plant.interface", f"{path}: the FMU has neither Co-Simulation nor Model Exchange")
        interface = "cs" if "cs" in have else "me"
    elif interface not in have:
        raise FmuError("plant.interface", f"{path}: the FMU has no {'Co-Simulation' if interface == 'cs' else 'Model Exchange'} "
                       f"interface (it has: {', '.join(have) or 'none'})")
    ident = (md.coSimulation if interface == "cs" else md.modelExchange).modelIdentifier
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    dirs = _platform_dirs(md.fmiVersion)
    if not any(n.startswith(f"binaries/{d}/{ident}.") for d in dirs for n in names):
        found = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        raise FmuError("plant.fmu", f"{path}: no binary for this platform ({', '.join(dirs)}; the FMU has: "
                       f"{', '.join(found) or 'none'}) for FMI {md.fmiVersion}")
    if interface == "me" and md.numberOfEventIndicators:
        raise FmuError("plant.interface", f"{path}: Model Exchange with event indicators is not supported "
                       "(usvx integrates ME FMUs without event handling); use a Co-Simulation FMU")
    by_name = {v.name: v for v in md.modelVariables}

    def need(sig, name, field, causalities, real=True):
        if name not in by_name:
            close = [n for n in by_name if n.lower() == str(name).lower()]
            hint = f" (did you mean {close[0]!r}?)" if close else f" (it has: {', '.join(list(by_name)[:12])}{', ...' if len(by_name) > 12 else ''})"
            raise FmuError(field, f"{path}: no variable {name!r} in the FMU{hint}")
        v = by_name[name]
        if v.causality not in causalities:
            raise FmuError(field, f"{path}: {name!r} has causality {v.causality!r}; usvx needs {' or '.join(causalities)} here")
        if real and v.type not in REAL_TYPES:
            raise FmuError(field, f"{path}: {name!r} is of type {v.type}; usvx needs a real (Float64) variable")
        unit = _unit(v)
        if sig in UNITS and unit and unit != UNITS[sig]:
            raise FmuError(field, f"{path}: {name!r} has unit {unit!r} but is mapped to {sig}, which is in {UNITS[sig]!r}")

    for sig in ("u", "v", "r"):
        need(sig, inputs[sig], f"plant.inputs.{sig}", ("input",))
    for sig in ("x", "y", "psi"):
        need(sig, outputs[sig], f"plant.outputs.{sig}", ("output",))
    for name in extra:
        need(name, name, "plant.extra_outputs", ("output", "local"))
    for name in values:
        if name not in by_name:
            raise FmuError(f"plant.parameters.{name}", f"{path}: no variable {name!r} in the FMU")
        if by_name[name].causality not in ("parameter", "input") and by_name[name].initial not in ("exact", "approx"):
            raise FmuError(f"plant.parameters.{name}", f"{path}: {name!r} (causality {by_name[name].causality}) "
                           "cannot be set before initialization")
    return interface


class FmuSession:
    """One instance of an FMU, stepped from t = 0. Values by variable name."""

    def __init__(self, path: Path, md, interface: str, instance: str = "usvx_plant", me_substeps: int = 4,
                 me_solver: str = "cvode", me_rtol: float = 1e-8):
        from fmpy import extract

        self.md, self.interface = md, interface
        self.fmi3 = md.fmiVersion.startswith("3")
        self.vars = {v.name: v for v in md.modelVariables}
        self._dir = extract(str(path))
        ident = (md.coSimulation if interface == "cs" else md.modelExchange).modelIdentifier
        kw = dict(guid=md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName=instance)
        if self.fmi3:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            self.fmu = (FMU3Slave if interface == "cs" else FMU3Model)(**kw)
        else:
            from fmpy.fmi2 import FMU2Model, FMU2Slave

            self.fmu = (FMU2Slave if interface == "cs" else FMU2Model)(**kw)
        self.fmu.instantiate()
        if not self.fmi3:
            self.fmu.setupExperiment(startTime=0.0)
        self.t = 0.0
        self.me_substeps, self.me_solver, self.me_rtol = me_substeps, me_solver, me_rtol
        self._nx = md.numberOfContinuousStates if interface == "me" else 0
        self._cvode = None

    # ------------------------------------------------------------------ values
    def set(self, values: dict) -> None:
        for name, value in values.items():
            v = self.vars[name]
            vr = [v.valueReference]
            t = v.type
            if t in ("Real", "Float64", "Float32"):
                (self.fmu.setFloat64 if self.fmi3 else self.fmu.setReal)(vr, [float(value)])
            elif t in ("Integer", "Int32", "Int64", "Int16", "Int8", "UInt32", "UInt64", "UInt16", "UInt8", "Enumeration"):
                (getattr(self.fmu, "set" + ("Int32" if t == "Integer" or t == "Enumeration" else t)) if self.fmi3
                 else self.fmu.setInteger)(vr, [int(value)])
            elif t == "Boolean":
                self.fmu.setBoolean(vr, [bool(value)])
            else:
                self.fmu.setString(vr, [str(value)])

    def refs(self, names: list[str]) -> list[int]:
        return [self.vars[n].valueReference for n in names]

    def set_reals(self, refs: list[int], values) -> None:
        """Fast path for real inputs by value reference."""
        (self.fmu.setFloat64 if self.fmi3 else self.fmu.setReal)(refs, [float(x) for x in values])

    def get_real(self, names) -> np.ndarray:
        """Real values by names (or by a list of value references)."""
        vrs = [n if isinstance(n, int) else self.vars[n].valueReference for n in names]
        return np.asarray(self.fmu.getFloat64(vrs) if self.fmi3 else self.fmu.getReal(vrs), float)

    # --------------------------------------------------------------- lifecycle
    def initialize(self) -> None:
        if self.fmi3:
            self.fmu.enterInitializationMode(startTime=0.0)
        else:
            self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()
        if self.interface == "me":
            if self.fmi3:
                self.fmu.updateDiscreteStates()
            else:
                self.fmu.newDiscreteStates()
            self.fmu.enterContinuousTimeMode()
            if self.me_solver == "cvode":
                from fmpy.sundials import CVodeSolver

                f = self.fmu
                self._cvode = CVodeSolver(
                    nx=self._nx, nz=0, get_x=f.getContinuousStates, set_x=f.setContinuousStates,
                    get_dx=f.getContinuousStateDerivatives if self.fmi3 else f.getDerivatives,
                    get_z=lambda z, n: None, get_nominals=f.getNominalsOfContinuousStates, set_time=f.setTime,
                    input=None, startTime=0.0, relativeTolerance=self.me_rtol, maxNumSteps=100000)

    def step(self, h: float) -> None:
        """Advance by h seconds (CS: doStep; ME: CVode or RK4 sub-steps on the derivatives)."""
        if self.interface == "cs":
            self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=h)
        elif self._cvode is not None:
            self._cvode.reset(self.t)  # the inputs were just set: restart past the jump
            self._cvode.step(self.t, self.t + h)
            self.fmu.setTime(self.t + h)
        else:
            n = self.me_substeps
            dt = h / n
            for i in range(n):
                t0 = self.t + i * dt
                x0 = self._states()
                k1 = self._deriv(t0, x0)
                k2 = self._deriv(t0 + dt / 2, x0 + dt / 2 * k1)
                k3 = self._deriv(t0 + dt / 2, x0 + dt / 2 * k2)
                k4 = self._deriv(t0 + dt, x0 + dt * k3)
                self._set_states(t0 + dt, x0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        self.t += h

    def _states(self) -> np.ndarray:
        from ctypes import c_double, POINTER, cast

        x = np.zeros(self._nx)
        self.fmu.getContinuousStates(cast(x.ctypes.data, POINTER(c_double)), self._nx)
        return x

    def _set_states(self, t: float, x: np.ndarray) -> None:
        from ctypes import c_double, POINTER, cast

        self.fmu.setTime(t)
        x = np.ascontiguousarray(x, float)
        self.fmu.setContinuousStates(cast(x.ctypes.data, POINTER(c_double)), self._nx)

    def _deriv(self, t: float, x: np.ndarray) -> np.ndarray:
        from ctypes import c_double, POINTER, cast

        self._set_states(t, x)
        dx = np.zeros(self._nx)
        getter = self.fmu.getContinuousStateDerivatives if self.fmi3 else self.fmu.getDerivatives
        getter(cast(dx.ctypes.data, POINTER(c_double)), self._nx)
        return dx

    def close(self) -> None:
        """Terminate and free the instance (once; later calls do nothing)."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        try:
            self.fmu.terminate()
            self.fmu.freeInstance()
        except Exception:  # already broken: nothing more to release
            pass
