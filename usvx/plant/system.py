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

from pathlib import Path

from ..errors import FieldError
from ..fmi.isolated import FmuError
from ..fmi.system import SystemSession, check_step, check_system_mapping, load_structure
from .fmu import FmuPlant, _pose_values


class SystemPlant(FmuPlant):
    """An OSP system of FMUs on libcosim for one run (a Plant). Raises FieldError before anything runs."""

    label_kind, field = "system", "plant.structure"

    def __init__(self, structure, *, fmu_dir=None, initial_pose, Lambda, dt: float, substeps: int, inputs: dict,
                 outputs: dict, extra_outputs=(), parameters=None, pose_parameters=None, interface: str = "auto",
                 fmi_version: str = "auto", isolation: str = "process", step_timeout: float = 30.0, loop=None,
                 forces=None, velocity=None, **_me_options):
        """structure: the OspSystemStructure.xml; fmu_dir: the folder of its relative FMU sources (None: the
        structure's folder); the mapping's names are 'instance.variable'; the rest as for FmuPlant
        (the me_* options do not apply: libcosim runs Co-Simulation FMUs)."""
        path = Path(structure)
        self.path = path
        s = load_structure(path, fmu_dir)
        if interface == "me":
            raise FieldError("plant.interface", f"{path}: libcosim runs the FMUs of a system as Co-Simulation "
                             "slaves: use plant.interface: auto or cs")
        if fmi_version != "auto":
            for name, md in s.mds.items():
                if not md.fmiVersion.startswith(fmi_version):
                    raise FieldError("plant.fmi_version", f"{path}: instance {name!r} ({s.instances[name]}) "
                                     f"implements FMI {md.fmiVersion}, not FMI {fmi_version}")
        values = {**(parameters or {}), **_pose_values(pose_parameters, initial_pose)}
        check_system_mapping(s, inputs, outputs, extra_outputs, values, forces if loop else None,
                             velocity if loop else None)
        check_step(s, dt / substeps, dt, substeps)
        self._map(Lambda, dt, substeps, inputs, outputs, extra_outputs, loop, forces, velocity)
        try:
            if isolation == "process":
                from ..fmi.isolated import IsolatedSession

                self.session = IsolatedSession(path, None, "cs", step_timeout=step_timeout, system=s)
            else:
                self.session = SystemSession(s)
        except FieldError:
            raise
        except FmuError as err:  # from the child: libcosim's refusal, passed on
            raise FieldError("plant.structure", f"cannot load the system: {_reason(err)}") from None
        except Exception as err:  # libcosim refusing the file, an FMU failing to load
            raise FieldError("plant.structure", f"{path}: cannot load the system ({_reason(err)})") from None
        self._start(values, initial_pose, loop, dt, substeps)


def _reason(err: Exception) -> str:
    return str(err) if isinstance(err, (FmuError, RuntimeError)) else f"{type(err).__name__}: {err}"
