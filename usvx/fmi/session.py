"""Driving an FMU through fmpy (docs/method.md section 6.2): FMI 1.0, 2.0 and 3.0, Co-Simulation or
Model Exchange.

`read` checks an FMU archive and loads its model description; `extract` unpacks it into a folder
its caller owns; `FmuSession` is a small uniform interface over the four cases: set values,
initialize, step by h, read values, and run the communication steps of one sampling interval under
the control law (`interval`, usvx.fmi.interval: one call per sample, one round trip for an isolated
FMU). Model Exchange FMUs are integrated by fmpy's CVode (BDF, re-initialized at every
communication point since the inputs jump there) or by classical RK4 sub-steps on their
derivatives; no event handling (check_mapping refuses ME FMUs with event indicators).
usvx.fmi.isolated runs an FmuSession in a child process.

FMI 1.0 (fmpy.fmi1): a Co-Simulation FMU is instantiated with fmiInstantiateSlave, started with
fmiInitializeSlave(0, no stop time) and stepped by fmiDoStep; a Model Exchange FMU (a separate
archive: its modelDescription.xml has no <Implementation>) is instantiated with
fmiInstantiateModel, gets fmiSetTime(0) and fmiInitialize (no tolerance control), and after every
communication step (every RK4 sub-step) fmiCompletedIntegratorStep, with fmiEventUpdate iterated
until it converges when the FMU asks for it. Values set before initialization are inputs,
parameters and start values (FMI 1.0 has no `initial` attribute; see usvx.fmi.variables).

Archives are checked before anything is read or unpacked: no entry with an absolute path, a
backslash or a `..` component, at most MAX_ENTRIES entries and at most MAX_FMU_BYTES (1 GiB; the
environment variable USVX_MAX_FMU_BYTES overrides it) uncompressed.
"""
from __future__ import annotations

import re
import shutil
import stat
import tempfile
import weakref
import zipfile
from pathlib import Path

import numpy as np

from ..errors import FieldError, InputError, env_limit
from ..model.integrate import rk4_step
from .interval import CompiledInterval, IntervalRunner

MAX_FMU_BYTES = 1 << 30  # uncompressed size limit of an FMU archive; USVX_MAX_FMU_BYTES overrides it
MAX_ENTRIES = 100_000  # entries in an FMU archive


def max_fmu_bytes(field: str = "plant.fmu") -> int:
    """The uncompressed size limit of an FMU: USVX_MAX_FMU_BYTES if set (a positive number of bytes)."""
    try:
        return int(env_limit("USVX_MAX_FMU_BYTES", MAX_FMU_BYTES, "bytes"))
    except InputError as err:
        raise FieldError(field, str(err)) from None


def _unsafe(name: str) -> str | None:
    """Why an archive entry name could land outside the extraction folder (None: it cannot)."""
    if "\\" in name:
        return "a backslash"
    if name.startswith("/") or re.match(r"[A-Za-z]:", name):
        return "an absolute path"
    if ".." in name.split("/"):
        return "a '..' component"
    if "\0" in name:
        return "a NUL character"
    return None


def check_archive(path: Path, field: str = "plant.fmu") -> list[zipfile.ZipInfo]:
    """The entries of the FMU archive at path, after the safety checks (FieldError if one fails)."""
    limit = max_fmu_bytes(field)
    try:
        with zipfile.ZipFile(path) as z:
            entries = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise FieldError(field, f"{path}: not a readable FMU (a broken zip archive: {err})") from None
    if len(entries) > MAX_ENTRIES:
        raise FieldError(field, f"{path}: the archive has {len(entries)} entries, more than the {MAX_ENTRIES} usvx "
                         "accepts in an FMU")
    for e in entries:
        why = _unsafe(e.filename)
        if why:
            raise FieldError(field, f"{path}: unsafe entry {e.filename!r} in the archive ({why}): an FMU's entries "
                             "are relative paths with '/' inside the archive; refusing to unpack it")
    total = sum(e.file_size for e in entries)
    if total > limit:
        raise FieldError(field, f"{path}: the archive unpacks to {total} bytes, more than the limit of {limit} bytes "
                         "(set the environment variable USVX_MAX_FMU_BYTES to a larger number of bytes to allow it)")
    return entries


def _fmi_version(path: Path, field: str) -> str:
    """fmiVersion of modelDescription.xml, read from its root element only (no entity is expanded)."""
    from lxml import etree

    try:
        with zipfile.ZipFile(path) as z:
            if "modelDescription.xml" not in z.namelist():
                raise FieldError(field, f"{path}: not an FMU (no modelDescription.xml at the root of the archive)")
            with z.open("modelDescription.xml") as f:
                for _, root in etree.iterparse(f, events=("start",), resolve_entities=False, no_network=True,
                                               load_dtd=False):
                    break
                else:
                    raise FieldError(field, f"{path}: modelDescription.xml is empty")
    except FieldError:
        raise
    except Exception as err:  # broken XML, a broken member
        raise FieldError(field, f"{path}: not a readable FMU (modelDescription.xml: {type(err).__name__}: {err})") from None
    if etree.QName(root).localname != "fmiModelDescription":
        raise FieldError(field, f"{path}: modelDescription.xml has the root element <{root.tag}>, not <fmiModelDescription>")
    version = root.get("fmiVersion")
    if version is None:
        raise FieldError(field, f"{path}: modelDescription.xml has no fmiVersion attribute: an FMU states the FMI "
                         "version it implements there (usvx runs fmiVersion=\"1.0\", \"2.0\" and \"3.0\")")
    return version


def read(path: Path, field: str = "plant.fmu", runnable: bool = True):
    """The FMU's model description; FieldError if the file is missing, unsafe or not an FMU.

    runnable: kept for callers; every FMI version usvx knows (1.0, 2.0, 3.x) is runnable.
    """
    from fmpy import read_model_description

    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise FieldError(field, f"{path}: file not found" + (" (a symbolic link to nothing)" if path.is_symlink()
                                                              else "")) from None
    except OSError as err:  # a symlink loop, a name too long, a folder without permission
        raise FieldError(field, f"{path}: cannot be read ({err.strerror or err})") from None
    if stat.S_ISDIR(mode):
        raise FieldError(field, f"{path}: is a directory; an FMU is a .fmu file (a zip archive), give its path")
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else \
            "not a regular file"
        raise FieldError(field, f"{path}: is {kind}; an FMU is a .fmu file (a zip archive)")
    if not zipfile.is_zipfile(path):
        raise FieldError(field, f"{path}: not an FMU (not a zip archive)")
    check_archive(path, field)
    version = _fmi_version(path, field)
    if version not in ("1.0", "2.0") and not version.startswith("3."):
        raise FieldError(field, f"{path}: fmiVersion {version!r} is not an FMI version usvx knows "
                         "(it runs 1.0, 2.0 and 3.0)")
    try:
        return read_model_description(str(path), validate=False)
    except Exception as err:  # fmpy raises many kinds for a broken archive
        raise FieldError(field, f"{path}: not a readable FMI {version} model description "
                         f"({type(err).__name__}: {err})") from None


def extract(path: Path, dest: Path, field: str = "plant.fmu") -> Path:
    """Unpack the FMU at path into the existing folder dest (its owner removes it), after check_archive."""
    path, dest = Path(path), Path(dest)
    entries = check_archive(path, field)
    root = dest.resolve()
    try:
        with zipfile.ZipFile(path) as z:
            for e in entries:
                target = (root / e.filename).resolve()
                if target != root and root not in target.parents:  # cannot happen after check_archive
                    raise FieldError(field, f"{path}: entry {e.filename!r} would be unpacked outside {dest}")
                z.extract(e, root)
    except FieldError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise FieldError(field, f"{path}: cannot unpack the FMU ({type(err).__name__}: {err})") from None
    return dest


def _remove(folder: str) -> None:
    shutil.rmtree(folder, ignore_errors=True)


class FmuSession(IntervalRunner):
    """One instance of an FMU, stepped from t = 0 (a usvx.fmi.interval.Session). Values by variable name."""

    def __init__(self, path: Path, md, interface: str, instance: str = "usvx_plant", me_substeps: int = 4,
                 me_solver: str = "cvode", me_rtol: float = 1e-8, unzip_dir: str | Path | None = None):
        """unzip_dir: the FMU already unpacked there by its owner (who removes it); None: unpack it into
        a temporary folder this session removes at close() (or when it is garbage-collected)."""
        self.md, self.interface = md, interface
        self.fmi3 = md.fmiVersion.startswith("3")
        self.fmi1 = md.fmiVersion == "1.0"
        self.vars = {v.name: v for v in md.modelVariables}
        self._cleanup = None
        if unzip_dir is None:
            self._dir = tempfile.mkdtemp(prefix="usvx-fmu-")
            self._cleanup = weakref.finalize(self, _remove, self._dir)
            try:
                extract(path, self._dir)
            except BaseException:
                self._cleanup()
                raise
        else:
            self._dir = str(unzip_dir)
        try:
            self._load(md, interface, instance)
        except BaseException:
            if self._cleanup is not None:
                self._cleanup()
            raise
        self.t = 0.0
        self.me_substeps, self.me_solver, self.me_rtol = me_substeps, me_solver, me_rtol
        self._nx = md.numberOfContinuousStates if interface == "me" else 0
        self._cvode = None

    def _load(self, md, interface: str, instance: str) -> None:
        ident = (md.coSimulation if interface == "cs" else md.modelExchange).modelIdentifier
        kw = dict(guid=md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName=instance)
        if self.fmi3:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            self.fmu = (FMU3Slave if interface == "cs" else FMU3Model)(**kw)
        elif self.fmi1:
            from fmpy.fmi1 import FMU1Model, FMU1Slave

            self.fmu = (FMU1Slave if interface == "cs" else FMU1Model)(**kw)
        else:
            from fmpy.fmi2 import FMU2Model, FMU2Slave

            self.fmu = (FMU2Slave if interface == "cs" else FMU2Model)(**kw)
        self.fmu.instantiate()
        if self.fmi1:
            if not self.fmu.component:  # fmpy checks this for fmiInstantiateModel only
                self.fmu.freeLibrary()
                raise RuntimeError(f"fmiInstantiate{'Slave' if interface == 'cs' else 'Model'} returned NULL")
        elif not self.fmi3:
            self.fmu.setupExperiment(startTime=0.0)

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

    def advance(self, in_refs: list[int], values, h: float, out_refs: list[int]) -> np.ndarray:
        """One communication step: set the real inputs, step by h, read the reals out_refs (one round
        trip for usvx.fmi.isolated)."""
        self.set_reals(in_refs, values)
        self.step(h)
        return self.get_real(out_refs)

    # --------------------------------------------------------------- lifecycle
    def initialize(self) -> None:
        if self.fmi1:
            self._initialize_fmi1()
        else:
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
        if self.interface == "cs":  # run_interval's loop in C where it compiles (usvx.fmi.interval)
            version = 3 if self.fmi3 else 1 if self.fmi1 else 2
            self.compiled = CompiledInterval.of(self.fmu, version, self.md.coSimulation.modelIdentifier)
        if self.interface == "me":
            if self.me_solver == "cvode":
                from fmpy.sundials import CVodeSolver

                f = self.fmu
                self._cvode = CVodeSolver(
                    nx=self._nx, nz=0, get_x=f.getContinuousStates, set_x=f.setContinuousStates,
                    get_dx=f.getContinuousStateDerivatives if self.fmi3 else f.getDerivatives,
                    get_z=lambda z, n: None,
                    get_nominals=f.getNominalContinuousStates if self.fmi1 else f.getNominalsOfContinuousStates,
                    set_time=f.setTime,
                    input=None, startTime=0.0, relativeTolerance=self.me_rtol, maxNumSteps=100000)

    def step(self, h: float) -> None:
        """Advance by h seconds (CS: doStep; ME: CVode or RK4 sub-steps on the derivatives)."""
        if self.interface == "cs":
            self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=h)
        elif self._cvode is not None:
            self._cvode.reset(self.t)  # the inputs were just set: restart past the jump
            self._cvode.step(self.t, self.t + h)
            self.fmu.setTime(self.t + h)
            if self.fmi1:
                self._completed_step_fmi1()
        else:
            n = self.me_substeps
            dt = h / n
            for i in range(n):
                t0 = self.t + i * dt
                self._set_states(t0 + dt, rk4_step(self._deriv, t0, self._states(), dt))
                if self.fmi1:
                    self._completed_step_fmi1()
        self.t += h

    def _initialize_fmi1(self) -> None:
        """FMI 1.0: fmiInitializeSlave (CS) or fmiSetTime + fmiInitialize (ME), from t = 0."""
        if self.interface == "cs":
            self.fmu.initialize(tStart=0.0, stopTime=None)
            return
        self.fmu.setTime(0.0)
        self._event_info_fmi1(self.fmu.initialize(), "fmiInitialize")

    def _completed_step_fmi1(self) -> None:
        """FMI 1.0 ME: fmiCompletedIntegratorStep after a step; fmiEventUpdate if the FMU asks for it."""
        if self.fmu.completedIntegratorStep():
            for _ in range(100):
                if self._event_info_fmi1(self.fmu.eventUpdate(), "fmiEventUpdate"):
                    return
            raise RuntimeError(f"fmiEventUpdate did not converge in 100 iterations at t = {self.t:.6g} s")

    def _event_info_fmi1(self, info, call: str) -> bool:
        """fmiEventInfo (as fmpy returns it): raise if the FMU asks to terminate; True if iteration converged."""
        converged, _, _, terminate, _, _ = info
        if terminate:
            raise RuntimeError(f"{call} asked to terminate the simulation at t = {self.t:.6g} s")
        return bool(converged)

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
        finally:
            if self._cleanup is not None:  # the unpacked FMU, when this session owns it
                self._cleanup()
