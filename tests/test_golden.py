"""Golden runs: every shipped scenario gives the results recorded before the layout change.

The references in tests/golden/ were recorded by tests/golden/record.py on main at commit 28117a7
(before issue 7 moved any code). Every recorded column of the timeseries and every recorded metric
must agree to 1e-10 (absolute, see ATOL; offset_start 1e-6, see TOLERANCE), except the timings (solve_time_us, wall_time_s); columns and
metrics added later are not compared. The FMU scenarios build their
FMUs first (usvx's exporter, pythonfmu for CyberShip II).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent / "golden"))
import record  # noqa: E402

GOLDEN = Path(__file__).parent / "golden"
# 1e-12 until the reference was computed by a doubling scan (usvx.control.reference._lsim) instead of
# scipy.signal.lsim's loop: the same exact discretization, its sums in another order, 2.5e-13 apart on a
# 22 m ramp (tests/test_filter.py); through the integral metrics and tube ratios that reaches 3.3e-11.
ATOL = 1e-10
# TubeMpc.solve returns the exact solution x = 0 without calling DAQP whenever the bounds admit it
# (docs/method.md section 5.1). At one sample of offset_start its solver, HPIPM, had returned a residue
# of up to 2e-9 there (cost 1.4e-28 instead of 0 at t = 1.7 s); later active-set changes amplify that to 1.4e-8 rad in psi and
# 4.9e-7 in z_ratio. tests/test_mpc.py checks the shortcut against DAQP sample by sample.
TOLERANCE = {"offset_start": 1e-6}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("golden")


def _assert_close(a, b, where: str, atol: float = ATOL):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_close(a[k], b[k], f"{where}.{k}", atol)
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}.{i}", atol)
    elif isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None and abs(a - b) <= atol, f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


@pytest.mark.parametrize("name", record.SCENARIOS)
def test_scenario_reproduces_its_golden_run(name, work):
    out = record.run(name, work)
    golden = json.loads((GOLDEN / name / "metrics.json").read_text())
    fresh = record.comparable_metrics(out)
    # metrics added since the recording are not compared; every recorded one must be unchanged
    atol = TOLERANCE.get(name, ATOL)
    _assert_close({k: fresh[k] for k in golden if k in fresh}, golden, name, atol)
    assert golden.keys() <= fresh.keys(), f"{name}: metrics gone: {sorted(golden.keys() - fresh.keys())}"
    new = pd.read_parquet(out / "timeseries.parquet").drop(columns=list(record.IGNORED & {"solve_time_us"}))
    old = pd.read_parquet(GOLDEN / name / "timeseries.parquet").drop(columns=["solve_time_us"])
    assert list(new.columns[:len(old.columns)]) == list(old.columns)  # new columns may follow the recorded ones
    for col in old.columns:
        if not pd.api.types.is_numeric_dtype(old[col]):
            assert new[col].tolist() == old[col].tolist(), f"{name}: column {col}"
        else:
            a, b = new[col].to_numpy(float), old[col].to_numpy(float)
            assert np.array_equal(np.isnan(a), np.isnan(b)), f"{name}: NaNs in column {col}"
            diff = np.nanmax(np.abs(a - b), initial=0.0)
            assert diff <= atol, f"{name}: column {col} differs by {diff:.3g}"
