"""Driving an FMU through fmpy (docs/method.md section 6.2): FMI 2.0 and 3.0, Co-Simulation or
Model Exchange.

`read` loads a model description; `FmuSession` is a small uniform interface over the four cases:
set values, initialize, step by h, read values. Model Exchange FMUs are integrated by fmpy's CVode
(BDF, re-initialized at every communication point since the inputs jump there) or by classical RK4
sub-steps on their derivatives; no event handling (check_mapping refuses ME FMUs with event
indicators).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import FieldError
from ..model.integrate import rk4_step


def read(path: Path, field: str = "plant.fmu"):
    """The FMU's model description; FieldError if the file is missing or not an FMU."""
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        raise FieldError(field, f"{path}: file not found")
    if not zipfile.is_zipfile(path):
        raise FieldError(field, f"{path}: not an FMU (not a zip archive)")
    try:
        return read_model_description(str(path), validate=False)
    except Exception as err:  # fmpy raises many kinds for a broken archive
        raise FieldError(field, f"{path}: not a readable FMU ({type(err).__name__}: {err})") from None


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
                self._set_states(t0 + dt, rk4_step(self._deriv, t0, self._states(), dt))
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
