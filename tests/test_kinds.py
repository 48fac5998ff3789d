"""The table of controller kinds (usvx.control.kinds, docs/method.md sections 5.5-5.7 and 7.2) is the only
place that says what a kind is made of:

- the schema allows exactly its keys, in its order;
- build and run follow each row (tube, ancillary law, observer, MPC class).
"""
from __future__ import annotations

import typing

import pytest

from conftest import variant
from usvx import experiment
from usvx.control.kinds import KINDS, Kind, described
from usvx.spec.scenario import Controller, Scenario


def test_the_schema_allows_exactly_the_tables_kinds():
    assert typing.get_args(Controller.model_fields["kind"].annotation) == tuple(KINDS)
    prop = Scenario.model_json_schema()["$defs"]["Controller"]["properties"]["kind"]
    assert prop["enum"] == list(KINDS)
    assert prop["description"] == described() and all(f"'{name}': " in prop["description"] for name in KINDS)
    assert Controller().kind == next(iter(KINDS))  # the default is the table's first row, the paper's tube MPC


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


def test_a_kind_that_cannot_be_exported_says_why():
    with pytest.raises(ValueError):
        Kind("x", tube=False, ancillary=True, observer=False, mpc=None, exportable=False)
    with pytest.raises(ValueError):
        Kind("x", tube=False, ancillary=True, observer=False, mpc=None, exportable=True, not_exported="why")
