"""The scenario schema against the runtime it builds (docs/method.md sections 2, 3 and 6): for every command,
disturbance and plant kind, the schema model's fields are the runtime constructor's parameters, or the fields
of the options object the plant takes. A field added, renamed or dropped on one side only fails here, not as
a TypeError mid-build or a setting silently ignored."""
from __future__ import annotations

import dataclasses
import inspect
from typing import Literal, get_args

import pytest

from usvx.experiment.build import COMMANDS, DISTURBANCES, fmu_options, system_options
from usvx.model import disturbances as dm
from usvx.plant.builtin import BuiltinPlant
from usvx.plant.fmu import FmuOptions, FmuPlant
from usvx.plant.system import SystemOptions, SystemPlant
from usvx.spec.scenario import FmuPlantSpec, Scenario, SystemPlantSpec

# The intended differences, and why:
DISCRIMINATOR = {"kind"}  # chooses the runtime class; never passed to it
# constructor parameters that come from other sections of the scenario, not from the plant section
FROM_OTHER_SECTIONS = {
    "Lambda",  # gains.Lambda
    "dt",  # mpc.dt
    "substeps",  # simulation.substeps
    "initial_pose",  # vessel.initial_pose (FmuPlant, SystemPlant)
    "compensated",  # controller.kind: offset_free, whose law cancels the controller's d_hat (BuiltinPlant)
}
SCHEMA_ONLY = {
    # true_pose: columns that are logged through extra_outputs; read by the plots (io.metrics.plot_info)
    "fmu": {"true_pose"},
    "system": {"interface", "true_pose"},  # interface: 'auto' or 'cs' only (libcosim runs Co-Simulation)
}

# kind -> (runtime class, options class or None); the plants make_plant builds
PLANTS = {"builtin": (BuiltinPlant, None), "fmu": (FmuPlant, FmuOptions), "system": (SystemPlant, SystemOptions)}


def _kinds(section: str) -> dict:
    """kind -> schema model of the union in Scenario.<section>."""
    members = get_args(Scenario.model_fields[section].annotation)
    out = {}
    for model in members:
        kind = model.model_fields["kind"].annotation
        assert getattr(kind, "__origin__", None) is Literal, model
        (value,) = get_args(kind)
        out[value] = model
    return out


def _spec_fields(model) -> set[str]:
    return set(model.model_fields) - DISCRIMINATOR


def _parameters(cls) -> set[str]:
    """What a runtime class takes: a dataclass's fields, else its __init__'s parameters."""
    if dataclasses.is_dataclass(cls):
        return {f.name for f in dataclasses.fields(cls)}
    return set(inspect.signature(cls.__init__).parameters) - {"self"}


def _cases():
    runtime = {"command": COMMANDS, "disturbance": {**DISTURBANCES, "sum": dm.SumOf}}
    for section, table in runtime.items():
        kinds = _kinds(section)
        assert set(kinds) == set(table), f"{section}: schema kinds {sorted(kinds)} vs runtime {sorted(table)}"
        for kind, model in kinds.items():
            yield pytest.param(model, table[kind], set(), id=f"{section}-{kind}")


@pytest.mark.parametrize("model,runtime,schema_only", list(_cases()))
def test_every_command_and_disturbance_has_the_schema_fields(model, runtime, schema_only):
    assert _spec_fields(model) - schema_only == _parameters(runtime)


def test_the_plant_kinds_are_the_schema_kinds():
    assert set(_kinds("plant")) == set(PLANTS)


@pytest.mark.parametrize("kind", sorted(PLANTS))
def test_every_plant_kind_takes_the_schema_fields(kind):
    model = _kinds("plant")[kind]
    plant, options = PLANTS[kind]
    spec = _spec_fields(model) - SCHEMA_ONLY.get(kind, set())
    params = _parameters(plant) - FROM_OTHER_SECTIONS
    if options is None:  # the built-in plant: nothing from the plant section
        assert spec == params == set()
    else:  # the whole plant section as one options object
        assert params == {"options"}
        assert spec == _parameters(options)


@pytest.mark.parametrize("spec,convert,kind", [
    (FmuPlantSpec(kind="fmu", fmu="a.fmu", interface="me", me_solver="rk4", me_rtol=1e-5, me_substeps=7,
                  fmi_version="2", inputs={"u": "a", "v": "b", "r": "c"}, outputs={"x": "d", "y": "e", "psi": "f"},
                  extra_outputs=["g"], parameters={"h": 1.0}, pose_parameters={"x": "i", "y": "j", "psi": "k"},
                  isolation="none", step_timeout=5.0), fmu_options, "fmu"),
    (SystemPlantSpec(kind="system", structure="s.xml", fmu_dir="fmus", fmi_version="2",
                     inputs={"u": "m.a", "v": "m.b", "r": "m.c"}, outputs={"x": "m.d", "y": "m.e", "psi": "m.f"},
                     extra_outputs=["m.g"], parameters={"m.h": 2.0}, pose_parameters={"x": "m.i", "y": "m.j",
                                                                                      "psi": "m.k"},
                     isolation="none", step_timeout=6.0), system_options, "system"),
])
def test_make_plant_passes_every_field_its_own_value(spec, convert, kind):
    """fmu_options / system_options copy each schema field into the options field of the same name."""
    options = convert(spec)
    for name in _spec_fields(type(spec)) - SCHEMA_ONLY.get(kind, set()) - {"velocity_loop"}:
        got, want = getattr(options, name), getattr(spec, name)
        assert (list(got) if isinstance(got, tuple) else got) == want, name
    assert options.velocity_loop is None
