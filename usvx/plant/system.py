"""A system of FMUs as the plant (docs/method.md section 6.5): an OSP system structure run by libcosim.

The same Plant as usvx.plant.fmu.FmuPlant (its step, extra_columns and close: the law of eq. 27 at
every communication point, the lumped w, the optional velocity loop), over a
usvx.fmi.system.SystemSession instead of one FMU: usvx's inputs, outputs, extra outputs and
parameters are 'instance.variable' names of the structure, checked before anything runs
(check_system_mapping), and the communication step dt / substeps must be a whole number of the
structure's BaseStepSize.

Isolation as for an FMU: with `isolation: process` (the default) libcosim and the system's FMUs run
in the child process of usvx.fmi.isolated, so that a crash, an exit() or a hang of any FMU of the
system (or of libcosim) ends the run with its partial result (FmuCrash); `isolation: none` runs
libcosim in usvx's process. Every failure during the run raises an FmuError naming the structure
file, the simulation time and libcosim's message (which names the failing instance).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FieldError
from ..fmi.interval import IntervalRunner
from ..fmi.isolated import FmuError, IsolatedSession
from ..fmi.system import SystemSession, check_step, check_system_mapping, load_structure
from .fmu import FmuPlant, PlantOptions, _pose_values


@dataclass(frozen=True, kw_only=True)
class SystemOptions(PlantOptions):
    """The options of a system of FMUs (plant.kind: system); the mapping's names are 'instance.variable'."""

    structure: str  # the OspSystemStructure.xml file or the .ssp archive
    fmu_dir: str | None  # the folder of its relative FMU sources (None: the structure's folder)
    command_delay: str = "none"  # "one_step": DelayedSession (a Jacobi master's one-step command delay)


class SystemPlant(FmuPlant):
    """An OSP system of FMUs on libcosim for one run (a Plant). Raises FieldError before anything runs."""

    label_kind, field = "system", "plant.structure"

    def __init__(self, options: SystemOptions, *, initial_pose, Lambda, dt: float, substeps: int):
        """options: the plant section; the rest as for FmuPlant (libcosim runs Co-Simulation FMUs: no
        interface or Model Exchange options)."""
        o = options
        path = Path(o.structure)
        self.path = path
        s = load_structure(path, o.fmu_dir)
        if o.fmi_version != "auto":
            for name, md in s.mds.items():
                if not md.fmiVersion.startswith(o.fmi_version):
                    raise FieldError("plant.fmi_version", f"{path}: instance {name!r} ({s.instances[name]}) "
                                     f"implements FMI {md.fmiVersion}, not FMI {o.fmi_version}")
        values = {**o.parameters, **_pose_values(o.pose_parameters, initial_pose)}
        vl = o.velocity_loop
        check_system_mapping(s, o.inputs, o.outputs, o.extra_outputs, values, vl.forces if vl else None,
                             vl.velocity if vl else None)
        check_step(s, dt / substeps, dt, substeps)
        self._map(Lambda, dt, substeps, o.inputs, o.outputs, o.extra_outputs, vl.design if vl else None,
                  vl.forces if vl else None, vl.velocity if vl else None)
        try:
            if o.isolation == "process":
                self.session = IsolatedSession(path, None, "cs", step_timeout=o.step_timeout, system=s)
            else:
                self.session = SystemSession(s)
        except FieldError:
            raise
        except FmuError as err:  # from the child: libcosim's refusal, passed on
            raise FieldError("plant.structure", f"cannot load the system: {_reason(err)}") from None
        except Exception as err:  # libcosim refusing the file, an FMU failing to load
            raise FieldError("plant.structure", f"{path}: cannot load the system ({_reason(err)})") from None
        if o.command_delay == "one_step":
            self.session = DelayedSession(self.session)
        self._start(values, initial_pose, self.loop, dt, substeps)


class DelayedSession(IntervalRunner):
    """A session that applies each command one communication step late, as a Jacobi master (libcosim,
    ecos) does with usvx's exported controller FMU (docs/method.md section 7.3): the command computed at
    t_i (eq. 27, or the velocity loop's force) is set at t_i+1, the first one at t_0 and t_1 both. The
    intervals run here (run_interval over this session's `advance`; the velocity loop's state with it),
    each step one `advance` of the wrapped session; the trace's nu, omega (and the loop's force) are what
    was computed, so w holds the delay's effect. Everything else is the wrapped session's."""

    def __init__(self, session):
        self._session = session
        self._pending = None  # the command computed at the last step, set at the next one

    def __getattr__(self, name):
        return getattr(self._session, name)

    def advance(self, in_refs, values, h: float, out_refs):
        """Set the command computed one step before (this one at the first step), step by h, read out_refs."""
        applied = values if self._pending is None else self._pending
        self._pending = np.array(values, float)
        return self._session.advance(in_refs, applied, h, out_refs)

    def close(self) -> None:
        self._session.close()


def _reason(err: Exception) -> str:
    return str(err) if isinstance(err, (FmuError, RuntimeError)) else f"{type(err).__name__}: {err}"
