"""Golden runs: every shipped single-run scenario that needs no third-party files (and an nmpc run of
paper.yaml, which no shipped single run covers) gives the results recorded in tests/golden/.

tests/golden/record.py says which golden runs which scenario file, which files have none and why, and
which commit recorded which reference: the first eight on main at commit 28117a7 (before issue 7 moved
any code), kept as recorded; the metrics added since and the other goldens at 3280965;
paper_random_offset_free again on branch observer (the observer became the controller's). Every column of
the timeseries and every metric must agree to 1e-10 (absolute, see ATOL; offset_start 1e-6, see
TOLERANCE), except the timings (record.TIMINGS); a column or metric that no reference holds, or one
that the run no longer writes, fails. The FMU scenarios build their FMUs first (usvx's exporter,
pythonfmu for CyberShip II).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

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
# cosim_vessel_dynamic (controller.model: dynamic) condenses its QP with numpy's matrix products, whose sums
# a BLAS may order by the machine's threads and vector width; its forces are in N (up to 20). Recorded and
# rerun on one machine it agrees to 1e-10; 1e-6 leaves room for another BLAS, not for another result.
TOLERANCE = {"offset_start": 1e-6, "cosim_vessel_dynamic": 1e-6}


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
    golden, old = record.reference(name)
    fresh = record.comparable_metrics(out)
    hint = "record it: python tests/golden/record.py"
    assert not fresh.keys() - golden.keys(), f"{name}: metrics no reference holds: {sorted(fresh.keys() - golden.keys())}; {hint}"
    assert not golden.keys() - fresh.keys(), f"{name}: metrics gone: {sorted(golden.keys() - fresh.keys())}"
    atol = TOLERANCE.get(name, ATOL)
    _assert_close(fresh, golden, name, atol)
    new = record.comparable_timeseries(out)
    assert not set(new.columns) - set(old.columns), \
        f"{name}: columns no reference holds: {[c for c in new.columns if c not in old.columns]}; {hint}"
    assert not set(old.columns) - set(new.columns), f"{name}: columns gone: {[c for c in old.columns if c not in new.columns]}"
    first = [c for c in pd.read_parquet(GOLDEN / name / record.FIRST[0]).columns if c not in record.TIMINGS]
    assert [c for c in new.columns if c in first] == first, f"{name}: the recorded columns in another order"
    assert len(new) == len(old), f"{name}: {len(new)} rows, recorded {len(old)}"
    for col in old.columns:
        if not pd.api.types.is_numeric_dtype(old[col]):
            assert new[col].tolist() == old[col].tolist(), f"{name}: column {col}"
        else:
            a, b = new[col].to_numpy(float), old[col].to_numpy(float)
            assert np.array_equal(np.isnan(a), np.isnan(b)), f"{name}: NaNs in column {col}"
            diff = np.nanmax(np.abs(a - b), initial=0.0)
            assert diff <= atol, f"{name}: column {col} differs by {diff:.3g}"


def test_every_scenario_file_has_a_golden_or_a_reason():
    """A file added to scenarios/ fails here until it gets a golden (record.GOLDENS) or a reason to have
    none (record.EXCLUDED); neither list names a file that is not there, and every golden has its files."""
    files = {p.name for p in record.SCENARIO_DIR.iterdir() if p.is_file()}
    goldens = {g.scenario for g in record.GOLDENS.values()}
    assert not goldens & record.EXCLUDED.keys(), f"both a golden and excluded: {sorted(goldens & record.EXCLUDED.keys())}"
    assert not files - goldens - record.EXCLUDED.keys(), \
        f"scenarios without a golden (add one in tests/golden/record.py, or a reason in its EXCLUDED): " \
        f"{sorted(files - goldens - record.EXCLUDED.keys())}"
    assert not (goldens | record.EXCLUDED.keys()) - files, f"not in scenarios/: {sorted((goldens | record.EXCLUDED.keys()) - files)}"
    assert all(reason.strip() for reason in record.EXCLUDED.values())
    for name, g in record.GOLDENS.items():
        assert bool(g.overrides) == bool(g.why.strip()), f"{name}: overrides need a reason, and a reason overrides"
    folders = {p.name for p in record.HERE.iterdir() if p.is_dir() and not p.name.startswith((".", "__"))}
    assert folders == record.GOLDENS.keys(), f"folders {sorted(folders ^ record.GOLDENS.keys())}: not matching GOLDENS"
    for name in record.GOLDENS:
        assert all((record.HERE / name / f).exists() for f in record.FIRST), f"{name}: not recorded"
    # the reason given for the sweeps: each base scenario has a golden
    for sweep, reason in record.EXCLUDED.items():
        if reason == record._SWEEP:
            base = yaml.safe_load((record.SCENARIO_DIR / sweep).read_text())["base"]
            for b in [base] if isinstance(base, str) else base:
                assert Path(b).name in goldens, f"{sweep}: its base {b} has no golden"
