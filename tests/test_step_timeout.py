"""plant.step_timeout is per communication step (docs/method.md section 6.2, usvx/fmi/isolated.py): an
isolated FMU's sampling interval is one round trip of S steps, and the watchdog restarts whenever the
child reports progress (its time, before each step), so a slow interval whose every step answers within
step_timeout is never killed, however long the whole interval takes.

The FMU is usvx's own export of the paper's plant with fmi2DoStep patched to sleep SLEEP_S in each of
the SLOW steps of the interval [1, 1.1) s: each step takes half of STEP_TIMEOUT, the interval
SLOW * SLEEP_S = 2 STEP_TIMEOUT, so a watchdog timed from the interval's start must kill it (and does:
that is what this test is for; each step also spans at least one of the watchdog's polls, which see no
progress). The run must complete and equal, sample by sample, the same run on the unpatched FMU (the
sleep changes no number).
"""
from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, need_module, unavailable

need_module("fmpy", "pip install fmpy (usvx's FMU plant runs FMUs through it)")
if shutil.which("gcc") is None:
    unavailable("gcc is not on PATH: the slow FMU of this test is compiled from usvx's exported C", True)

from usvx import experiment  # noqa: E402
from usvx.export.plant import PLATFORM, c_sources, compile_c, export_fmu, zip_fmu  # noqa: E402
from usvx.spec.loader import load_model  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

ANCHOR = 'if (i->phase != RUNNING) return fail(i, "fmi2DoStep", "call fmi2ExitInitializationMode first");'
STEP_TIMEOUT = 1.6  # s
SLEEP_S = 0.8  # s, in each slow step
SLOW = 4  # slow steps in the interval [1, 1.1) s (of its 10)


def _slow_fmu(good: Path, out: Path) -> Path:
    """The good FMU whose fmi2DoStep sleeps SLEEP_S in the steps from t = 1 s to 1 + SLOW h."""
    root = Path(tempfile.mkdtemp(prefix="usvx-test-slow-"))
    try:
        with zipfile.ZipFile(good) as z:
            z.extractall(root)
        src = root / "sources" / "fmi2.c"
        text = src.read_text()
        assert text.count(ANCHOR) == 1, "fmi2DoStep of usvx/export/c/fmi2.c changed: update ANCHOR"
        ns = int(SLEEP_S * 1e9)
        slow = (f"\n    if (currentCommunicationPoint >= 0.9995 && currentCommunicationPoint < 0.9995 + {SLOW} * 0.01) "
                f"{{ struct timespec ts = {{0, {ns}L}}; nanosleep(&ts, NULL); }}")
        text = text.replace("#include <string.h>", "#include <string.h>\n#include <time.h>", 1)
        src.write_text(text.replace(ANCHOR, ANCHOR + slow))
        (so,) = (root / "binaries" / PLATFORM[2]).glob("*.so")
        compile_c(root / "sources", c_sources(2), so)
        return zip_fmu(root, out)
    finally:
        shutil.rmtree(root)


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
    assert 2 * SLEEP_S <= STEP_TIMEOUT and SLOW * SLEEP_S >= 2 * STEP_TIMEOUT
    sc = load_model(ROOT / "scenarios" / "paper.yaml", Scenario)
    good = export_fmu(sc, tmp_path / "good.fmu", fmi_version=2)
    slow = _slow_fmu(good, tmp_path / "slow.fmu")
    res = _run(slow, tmp_path)
    assert res.error is None, res.error
    ref = _run(good, tmp_path)
    assert ref.error is None, ref.error
    cols = ["t", "x", "y", "psi", "u", "v", "r"]
    assert len(res.timeseries) == len(ref.timeseries) == 14  # t = 0, 0.1, ..., 1.3
    np.testing.assert_array_equal(res.timeseries[cols].to_numpy(), ref.timeseries[cols].to_numpy())
