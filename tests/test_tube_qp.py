"""The tube QP with its structure (usvx/control/c/tube_qp.c, mpc.StructuredQp; docs/method.md section 5.1)
against the solver it replaces, DAQP's CasADi plugin, on every QP that the golden runs solve.

The golden runs that need no third-party files, run the tube MPC and solve QPs are run again here
with qp_solver daqp (offset_start's HPIPM replaced); at every sample where a QP is solved, the same QP
(the same e and reference window) is solved by both paths: x must agree to 1e-9 and the cost to
1e-12 (relative). Also: the structured path is what solves those samples (no silent fallback), a QP
that is infeasible without crossed bounds falls back to the plugin and is reported failed as by
the plugin alone, and a solver name outside qp.STRUCTURED keeps the plugin.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from usvx.control import compiled, qp as qp_factory
from usvx.control.mpc import StructuredQp, TubeMpc
from usvx.experiment.build import build
from usvx.spec.scenario import Scenario

sys.path.insert(0, str(Path(__file__).parent / "golden"))
sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import qp_floor  # noqa: E402  (its record_qps: the run's solved QPs)
import record  # noqa: E402

# the goldens of the tube MPC that need no FMU and solve QPs (record.GOLDENS names each one's scenario):
# 88, 16 and 8 of them; circle_current, lemniscate_current and paper_random stay at x = 0 throughout (seen
# when this test was written), their runs are left out to keep this file's time down
TUBE_GOLDENS = ("paper", "offset_start", "paper_random_offset_free")
X_TOL = 1e-9


def _scenario(name: str) -> Scenario:
    g = record.GOLDENS[name]
    data = record._merge(yaml.safe_load((record.SCENARIO_DIR / g.scenario).read_text()), g.overrides)
    data["mpc"]["qp_solver"] = "daqp"
    return Scenario.model_validate(data)


def _solved_qps(name: str):
    """The golden's run with DAQP: its TubeMpc and the (e, window) of every QP it solved."""
    sc = _scenario(name)
    return qp_floor.record_qps(sc, sc.mpc.horizon)


@pytest.fixture(scope="module")
def have_c():
    if compiled.c_library(Path(qp_factory.__file__).parent / "c" / "tube_qp.c") is None:
        pytest.skip("no C compiler here: the structured path is not built (the plugin runs)")


def test_structured_qp_is_the_plugins_on_every_golden_qp(have_c):
    counts = {}
    for name in TUBE_GOLDENS:
        mpc, qps = _solved_qps(name)
        assert mpc.structured is not None, name
        structured, before = mpc.structured, mpc.structured.fallbacks
        worst = 0.0
        for e, w in qps:
            a = mpc.solve(e, w)
            mpc.structured = None  # the plugin path, as before issue 22
            b = mpc.solve(e, w)
            mpc.structured = structured
            assert a.status == b.status == "ok", (name, a.status, b.status)
            worst = max(worst, float(np.max(np.abs(a.e_bar - b.e_bar))),
                        float(np.max(np.abs(a.omega_bar - b.omega_bar))))
            assert a.cost == pytest.approx(b.cost, rel=1e-12, abs=1e-15)
        assert worst <= X_TOL, f"{name}: x differs by {worst:.3g}"
        assert structured.fallbacks == before, f"{name}: the structured path gave up on {structured.fallbacks - before} QPs"
        counts[name] = len(qps)
    assert min(counts.values()) > 0 and sum(counts.values()) >= 100, counts


def test_an_infeasible_qp_falls_back_to_the_plugin_and_fails_as_it(have_c):
    """Bounds that do not cross but admit no trajectory (an error beyond what the inputs can steer back
    into the terminal box in N steps): the dual active set cannot finish, the plugin is asked, and the
    plan is 'failed' as the plugin's alone."""
    mpc, qps = _solved_qps("paper")
    e, w = qps[0]
    pb = mpc.problem
    far = TubeMpc(pb.__class__(**{**pb.__dict__, "horizon": 2}), "daqp")
    window = w[:5]
    e = np.array(pb.state_bound) * 0.999 + (pb.tube.initial_box if pb.tube else 0)
    a = far.solve(e, window)
    far_plugin = TubeMpc(far.problem, "daqp")
    far_plugin.structured = None
    b = far_plugin.solve(e, window)
    assert b.status != "ok"
    assert a.status == b.status
    assert far.structured.fallbacks == 1


def test_other_solvers_keep_the_plugin():
    assert not qp_factory.structured("osqp") and not qp_factory.structured("proxqp")
    assert qp_factory.structured("daqp")
    sc = _scenario("paper")
    sc.mpc.qp_solver = "osqp"
    assert build(sc).controller.mpc.structured is None


def test_structured_qp_is_built_from_h_blocks(have_c):
    """H's 3 x 3 diagonal blocks, in the order e_0, omega_0, ..., e_N, are what the C receives."""
    mpc, _ = _solved_qps("paper")
    H = np.asarray(mpc.H.full())
    N = mpc.problem.horizon
    h = mpc.structured.h.reshape(2 * N + 1, 3, 3).transpose(0, 2, 1)
    assert isinstance(mpc.structured, StructuredQp)
    for b in range(2 * N + 1):
        assert np.array_equal(h[b], H[3 * b:3 * b + 3, 3 * b:3 * b + 3])
    off = H.copy()
    for b in range(2 * N + 1):
        off[3 * b:3 * b + 3, 3 * b:3 * b + 3] = 0
    assert not off.any()  # block diagonal: nothing else to hand over


def test_without_compiling_the_plugin_solves(monkeypatch):
    """USVX_COMPILE=0 (or no compiler): no structured path, DAQP's plugin solves every QP, as before."""
    monkeypatch.setenv("USVX_COMPILE", "0")
    mpc, qps = _solved_qps("paper")
    assert mpc.structured is None and len(qps) == 88
