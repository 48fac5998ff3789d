"""The NMPC's real-time iteration (usvx/control/nmpc.py, scheme 'rti'; docs/method.md section 5.7).

- Its QP, solved with its structure (usvx/control/c/tube_qp.c with the linearization's affine term),
  against DAQP's plugin on the same QP (the SQP's data Function at the same guess), at every warm
  sample of the paper's run: x to 1e-9.
- Its closed loop against the SQP's on the paper's scenario: the rms error per axis within 5 %
  (issue 22's bound), every sample solved.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from usvx.control import compiled
from usvx.control.mpc import TUBE_QP_C
from usvx.control.nmpc import Nmpc
from usvx.experiment.build import build
from usvx.experiment.run import run
from usvx.io.metrics import compute
from usvx.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _nmpc_run(scheme: str, record: bool = False):
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    sc.controller.kind = "nmpc"
    exp = build(sc)
    base = exp.controller.mpc
    mpc = exp.controller.mpc = Nmpc(base.problem, exp.qp_solver, base.iterations, scheme=scheme)
    samples = []
    if record:
        inner = mpc._rti_step

        def step(e, ref):
            samples.append((np.array(e), np.array(ref), mpc._guess.copy()))
            return inner(e, ref)

        mpc._rti_step = step
    res = run(exp)
    return exp, mpc, res, samples


@pytest.fixture(scope="module")
def rti():
    if compiled.c_library(TUBE_QP_C) is None:
        pytest.skip("no C compiler here: the RTI's QP goes to the plugin")
    return _nmpc_run("rti", record=True)


def test_rti_qp_is_the_plugins_on_every_warm_sample(rti):
    _, mpc, _, samples = rti
    assert len(samples) >= 150 and mpc.fallbacks == 0
    worst = 0.0
    for e, ref, xg in samples:
        mpc._guess = xg.copy()
        x, cost, viol, empty = Nmpc._rti_step(mpc, e, ref)
        A, b, lb, ub, _, _ = mpc.data(e, ref, xg)
        y = np.asarray(mpc.qp(h=mpc.H, a=A, lba=b, uba=b, lbx=lb, ubx=ub)["x"]).ravel()
        worst = max(worst, float(np.max(np.abs(x - y))))
        assert viol <= 1e-9 and empty <= 0
        assert cost == pytest.approx(0.5 * y @ np.asarray(mpc.H.full()) @ y, rel=1e-10, abs=1e-14)
    assert worst <= 1e-9, worst
    assert mpc.fallbacks == 0


def test_rti_tracks_as_the_sqp(rti):
    exp, _, res, _ = rti
    sqp_exp, _, sqp_res, _ = _nmpc_run("sqp")
    a, b = compute(exp, res), compute(sqp_exp, sqp_res)
    assert a["completed"] and b["completed"]
    assert (res.timeseries["qp_status"].iloc[:-1] == "ok").all()
    rms, ref = np.asarray(a["rms_error"]), np.asarray(b["rms_error"])
    assert np.all(np.abs(rms - ref) <= 0.05 * ref), (rms, ref)


def test_unknown_scheme_is_refused():
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    sc.controller.kind = "nmpc"
    exp = build(sc)
    with pytest.raises(ValueError, match="rti"):
        Nmpc(exp.controller.mpc.problem, "daqp", 3, scheme="newton")


def test_the_scenario_selects_the_scheme_and_the_controller_fmu_refuses_rti(tmp_path):
    from conftest import usvx_in_process
    import yaml

    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    sc.controller.kind, sc.mpc.nmpc_scheme = "nmpc", "rti"
    exp = build(sc)
    try:
        assert isinstance(exp.controller.mpc, Nmpc) and exp.controller.mpc.scheme == "rti"
    finally:
        exp.close()
    data = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    data["controller"], data["mpc"]["nmpc_scheme"] = {"kind": "nmpc"}, "rti"
    path = tmp_path / "rti.yaml"
    path.write_text(yaml.safe_dump(data))
    res = usvx_in_process("export-controller", path, "--out", tmp_path / "c.fmu", cwd=tmp_path)
    assert res.returncode == 2 and ": mpc.nmpc_scheme: " in res.stderr, res.stderr
    assert not (tmp_path / "c.fmu").exists()
