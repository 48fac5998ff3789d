"""The table of controller kinds (usvx.control.kinds, docs/method.md sections 5.5-5.7 and 7.2) is the only
place that says what a kind is made of:

- the schema allows exactly its keys, in its order;
- build, run and the exporter follow each row (tube, ancillary law, observer, MPC class, export);
- the controller FMU's C takes the kind's flags and plan_status's tolerances from a header generated
  from the Python constants, and holds no copy of them.
"""
from __future__ import annotations

import re
import typing

import pytest

from conftest import variant
from usvx import experiment
from usvx.control.kinds import KINDS, Kind, described
from usvx.control.mpc import EMPTY_TOL, VIOLATION_TOL
from usvx.control.nmpc import COLD_ROUNDS, DEFECT_TOL, Nmpc
from usvx.errors import FieldError
from usvx.export.controller import check_exportable, kind_header
from usvx.export.plant import TEMPLATES
from usvx.spec.scenario import ControllerSpec, Scenario


def test_the_schema_allows_exactly_the_tables_kinds():
    assert typing.get_args(ControllerSpec.model_fields["kind"].annotation) == tuple(KINDS)
    prop = Scenario.model_json_schema()["$defs"]["ControllerSpec"]["properties"]["kind"]
    assert prop["enum"] == list(KINDS)
    assert prop["description"] == described() and all(f"'{name}': " in prop["description"] for name in KINDS)
    assert ControllerSpec().kind == next(iter(KINDS))  # the default is the table's first row, the paper's tube MPC


def _short(paper, kind: str) -> Scenario:
    return variant(paper, controller={"kind": kind}, simulation={"duration": 0.5})


@pytest.mark.parametrize("name", list(KINDS))
def test_build_and_run_follow_the_kinds_row(paper, name):
    row = KINDS[name]
    exp = experiment.build(_short(paper, name))
    mpc = exp.controller.mpc
    assert (mpc is None) == (row.mpc is None) and (row.mpc is None or type(mpc) is row.mpc)
    assert (exp.problem.tube is not None) == row.tube
    assert (exp.observer is not None) == row.observer
    res = experiment.run(exp)
    assert res.error is None
    omega, omega_bar = res.timeseries[["omega_u", "omega_v", "omega_r"]], res.timeseries[["omegabar_u", "omegabar_v",
                                                                                          "omegabar_r"]]
    held = (omega.to_numpy()[:-1] == omega_bar.to_numpy()[:-1]).all()
    assert held != row.ancillary  # without the ancillary law omega is omega_bar at every sample


@pytest.mark.parametrize("name", list(KINDS))
def test_what_the_fmu_holds_follows_the_kinds_row(paper, name):
    if KINDS[name].exportable:
        check_exportable(_short(paper, name))
    else:
        with pytest.raises(FieldError, match=f"'{name}' cannot be exported .*{name} {KINDS[name].not_exported}"):
            check_exportable(_short(paper, name))


def test_a_kind_that_cannot_be_exported_says_why():
    with pytest.raises(ValueError):
        Kind("x", tube=False, ancillary=True, observer=False, mpc=None, exportable=False)
    with pytest.raises(ValueError):
        Kind("x", tube=False, ancillary=True, observer=False, mpc=None, exportable=True, not_exported="why")


def _defines(text: str) -> dict[str, str]:
    return dict(re.findall(r"^#define (UC_\w+) (\S+)$", text, flags=re.M))


@pytest.mark.parametrize("name", [n for n, k in KINDS.items() if k.exportable])
def test_the_generated_header_holds_the_python_constants(name):
    row, defines = KINDS[name], _defines(kind_header(name))
    assert float(defines["UC_EMPTY_TOL"]) == EMPTY_TOL
    assert float(defines["UC_VIOLATION_TOL"]) == VIOLATION_TOL
    assert float(defines["UC_DEFECT_TOL"]) == DEFECT_TOL
    assert int(defines["UC_COLD_ROUNDS"]) == COLD_ROUNDS
    assert int(defines["UC_TUBE"]) == row.tube
    assert float(defines["UC_ANCILLARY"]) == float(row.ancillary)
    assert int(defines["UC_NMPC"]) == (row.mpc is Nmpc)


def test_the_controller_c_uses_the_generated_header_and_copies_none_of_it():
    source = "\n".join((TEMPLATES / f).read_text() for f in ("usvx_controller.c", "usvx_controller.h"))
    source = re.sub(r"/\*.*?\*/|//[^\n]*", "", source, flags=re.S)  # the code, without its comments
    assert '#include "usvx_kind.h"' in source
    for macro in _defines(kind_header("tube")):
        assert re.search(rf"\b{macro}\b", source), f"the C does not use {macro}"
        assert not re.search(rf"#define {macro}\b", source), f"the C defines {macro} itself"
