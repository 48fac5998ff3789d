"""plant.step_timeout is per communication step (docs/method.md section 6.2, usvx/fmi/isolated.py): an
isolated FMU's sampling interval is one round trip of S steps, and the watchdog restarts whenever the
child reports progress (its time, before each step), so a slow interval whose every step answers within
step_timeout is never killed, however long the whole interval takes.

The FMU is usvx's own export of the paper's plant with fmi2DoStep patched (tests/fmu_builders.py) to
sleep SLEEP_S in each of the SLOW steps of the interval [1, 1.1) s: each step takes a fifth of
STEP_TIMEOUT (so that a step slowed by a loaded machine still answers in time), the interval
SLOW * SLEEP_S = 2 STEP_TIMEOUT, so a watchdog timed from the interval's start must kill it (and does:
that is what this test is for; each step also spans at least one of the watchdog's polls, which see no
progress). The run must complete and equal, sample by sample, the same run on the unpatched FMU (the
sleep changes no number).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, need_module, unavailable

need_module("fmpy", "pip install fmpy (usvx's FMU plant runs FMUs through it)")
if shutil.which("gcc") is None:
    unavailable("gcc is not on PATH: the slow FMU of this test is compiled from usvx's exported C", True)

from fmu_builders import build_fmu, good_fmu  # noqa: E402
from usvx import experiment  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

STEP_TIMEOUT = 3.0  # s
SLEEP_S = 0.6  # s, in each slow step: 2.4 s to spare per step (0.8 s once, with 0.8 s in a 1.6 s timeout)
SLOW = 10  # slow steps in the interval [1, 1.1) s (of its 10)


def _slow_fmu(good: Path, out: Path) -> Path:
    """The good FMU whose fmi2DoStep sleeps SLEEP_S in the steps from t = 1 s to 1 + SLOW h."""
    ns = int(SLEEP_S * 1e9)
    slow = (f"if (currentCommunicationPoint < 0.9995 + {SLOW} * 0.01) "
            f"{{ struct timespec ts = {{0, {ns}L}}; nanosleep(&ts, NULL); }}")
    return build_fmu(good, slow, out, from_t=1.0)


def _run(fmu: Path, tmp: Path):
    data = yaml.safe_load((ROOT / "scenarios" / "paper_fmu.yaml").read_text())
    data["simulation"] = {"duration": 1.3}
    data["plant"].update(fmu=str(fmu), step_timeout=STEP_TIMEOUT, isolation="process")
    data["output"] = {"dir": str(tmp / "unused"), "plots": False}
    sc = Scenario.model_validate(data)
    exp = experiment.build(sc)
    try:
        return experiment.run(exp)
    finally:
        exp.close()


def test_a_slow_interval_whose_steps_each_answer_in_time_is_not_killed(tmp_path):
    assert 5 * SLEEP_S <= STEP_TIMEOUT and SLOW * SLEEP_S >= 2 * STEP_TIMEOUT and SLOW <= 10
    assert SLEEP_S >= min(STEP_TIMEOUT / 4, 0.5)  # each step spans a poll of the watchdog (IsolatedSession._wait)
    good = good_fmu(tmp_path / "good.fmu")
    slow = _slow_fmu(good, tmp_path / "slow.fmu")
    res = _run(slow, tmp_path)
    assert res.error is None, res.error
    ref = _run(good, tmp_path)
    assert ref.error is None, ref.error
    cols = ["t", "x", "y", "psi", "u", "v", "r"]
    assert len(res.timeseries) == len(ref.timeseries) == 14  # t = 0, 0.1, ..., 1.3
    np.testing.assert_array_equal(res.timeseries[cols].to_numpy(), ref.timeseries[cols].to_numpy())
