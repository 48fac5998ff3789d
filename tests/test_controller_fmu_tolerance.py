"""The controller FMU's QP (DAQP's CasADi plugin, the Function usvx.export.controller compiles) accepts the plans
usvx run's QP accepts, on the edge of e_bar_0's bound (docs/method.md section 7.2).

libcosim at a 1 ms base step once found e_y = 0.17320653 m at sample 151 of paper.yaml: 1.45e-6 m outside the
initial box (0.17320508 m) of e - e_bar_0. DAQP's plugin, at its default primal tolerance (measured on bounds
scaled by H's Cholesky factor, sqrt(dt Q) = 0.32), returned e_bar_0 = 0 there, 1.45e-6 outside the bound:
plan_status refused it (VIOLATION_TOL 1e-6) and the FMU applied the fallback (status 1) over that interval.
The reference here is the second QP solver of usvx: the structured active set of usvx/control/c/tube_qp.c
that `usvx run` uses (it stops within 1e-6 m of a bound, unscaled: the two plans agree to that)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import ROOT

from usvx.control.kinds import KINDS
from usvx.control.mpc import plan_status
from usvx.experiment.build import build
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario


@pytest.fixture(scope="module")
def paper_exp():
    return build(load_model(ROOT / "scenarios" / "paper.yaml", Scenario))


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("past", [2e-7, 1e-6, 1.45e-6, 3e-6, 1e-4])
def test_the_fmu_qp_accepts_what_usvx_run_accepts_on_the_initial_bound(paper_exp, axis, past):
    exp = paper_exp
    k = 151
    window = exp.window(k)
    box = exp.problem.tube.initial_box
    e = np.array([0.18354872, 0.17285885, 0.0948154])  # near the libcosim pose of sample 151
    e[axis] = box[axis] + past  # x = 0 is infeasible by `past`: the QP must move e_bar_0 onto the bound
    plugin = KINDS["tube"].make_mpc(exp.problem, "daqp", 1)  # the Function export_controller compiles
    x, cost, viol, empty = (np.asarray(v, float).ravel() for v in plugin.step(e, window.T))
    assert plan_status(x, viol[0], empty[0]) == "ok", f"violation {viol[0]:.3g}"
    theirs = exp.controller.mpc.solve(e, window)  # usvx run's: the structured QP
    assert theirs.status == "ok" and theirs.solver_called
    assert e[axis] - x[axis] <= box[axis] + 1e-12  # e - e_bar_0 inside the initial box, to rounding
    # the structured QP stops within its own primal tolerance (1e-6 m, unscaled) of the bound: the plans agree to it
    assert np.abs(x[exp.controller.mpc.ie] - theirs.e_bar).max() <= 2e-6
    assert np.abs(x[exp.controller.mpc.iw] - theirs.omega_bar).max() <= 2e-6
