"""Fuzz the CLI with mutated shipped scenarios and sweep files (README "Reliability").

Hypothesis (derandomized under the default `ci` profile) mutates one shipped file at a time:
numeric leaves become nan, inf, huge, tiny, negative, zero, a bool or a string; lists are
lengthened, shortened or nested; keys are dropped or added. Each mutated file goes through
`usvx validate` (sweep files: `usvx sweep --dry-run`), and a scenario that validates also through
`usvx run` with a short duration. Every outcome must be exit 0, 1 or 2 with no traceback, a field
named on exit 2, nothing written outside the output folder and no temporary folder left behind.
"""
from __future__ import annotations

import copy
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from conftest import ROOT, left_behind
from usvx.cli import app

SCENARIOS = ["paper", "circle_current", "lemniscate_current", "offset_start", "paper_random",
             "paper_random_offset_free"]
SWEEPS = ["sweep_paper_grid", "sweep_montecarlo", "sweep_controllers", "sweep_bench100"]
ODD_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-300, 0, 0.0, -1, -1e9, True, False, "x", "1e3", None]
# more than the profile's default: each example is cheap (most exit 2 at validation); explore raises it
FUZZ_EXAMPLES = max(300, settings().max_examples)
FIELD = re.compile(r":\d+: [A-Za-z_]\w*(\.\w+)*: |: [A-Za-z_]\w*(\.\w+)+: |--[a-z][\w-]*")  # file:line: field, a.b: or --opt


def _leaves(node, path=()):
    """Paths of every leaf and container in plain YAML data."""
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))


def _set(data, path, value):
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _delete(data, path):
    node = data
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]


@st.composite
def mutated(draw, names):
    name = draw(st.sampled_from(names))
    data = yaml.safe_load((ROOT / "scenarios" / f"{name}.yaml").read_text())
    for _ in range(draw(st.integers(1, 3))):
        places = [(p, v) for p, v in _leaves(data) if p]
        path, value = draw(st.sampled_from(places))
        kind = draw(st.sampled_from(["number", "number", "drop", "add", "longer", "shorter", "nest"]))
        if kind == "number" and (isinstance(value, (int, float)) or draw(st.booleans())):
            _set(data, path, draw(st.sampled_from(ODD_NUMBERS)))
        elif kind == "drop":
            _delete(data, path)
        elif kind == "add":
            parent = data
            for key in path[:-1]:
                parent = parent[key]
            if isinstance(parent, dict):
                parent[draw(st.sampled_from(["extra", "kind", "seed", "w_max", "horizon"]))] = draw(
                    st.sampled_from(ODD_NUMBERS + [[1, 2, 3], {"a": 1}]))
        elif kind == "longer" and isinstance(value, list):
            _set(data, path, value + copy.deepcopy(value[:1] or [0.0]))
        elif kind == "shorter" and isinstance(value, list):
            _set(data, path, value[:-1])
        elif kind == "nest":
            _set(data, path, [copy.deepcopy(value)])
    return name, data


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _check(result, allowed_codes=(0, 1, 2)):
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        f"uncaught {type(result.exception).__name__}: {result.exception}\n{result.output}")
    assert result.exit_code in allowed_codes, result.output
    assert "Traceback" not in result.output, result.output
    if result.exit_code == 2:
        assert FIELD.search(result.output), f"exit 2 without a field or option named:\n{result.output}"


@pytest.fixture()
def sandbox(tmp_path):
    return tmp_path


def _run_case(root: Path, name: str, data, sweep: bool):
    """One example in root: its cwd, its TMPDIR (root/tmp) and its output folder (root/out)."""
    temp = root / "tmp"
    temp.mkdir()
    saved = (os.getcwd(), tempfile.tempdir, os.environ.get("TMPDIR"))
    os.chdir(root)
    tempfile.tempdir, os.environ["TMPDIR"] = str(temp), str(temp)
    try:
        _run_case_inside(root, name, data, sweep)
    finally:
        os.chdir(saved[0])
        tempfile.tempdir = saved[1]
        if saved[2] is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = saved[2]


def _run_case_inside(root: Path, name: str, data, sweep: bool):
    scen = root / "scenarios"
    scen.mkdir(exist_ok=True)
    if sweep:  # the sweep's bases come from the shipped scenarios, copied beside it
        for f in (ROOT / "scenarios").glob("*.yaml"):
            (scen / f.name).write_text(f.read_text())
    path = scen / f"{name}.fuzz.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True))
    before = _files(root)
    runner = CliRunner()
    out = root / "out"
    if sweep:
        result = runner.invoke(app, ["sweep", str(path), "--dry-run", "--out", str(out)], catch_exceptions=True)
        _check(result, (0, 2))
    else:
        result = runner.invoke(app, ["validate", str(path)], catch_exceptions=True)
        _check(result)
        if result.exit_code == 0 and isinstance(data, dict):
            short = copy.deepcopy(data)
            sim = short.setdefault("simulation", {}) if isinstance(short.get("simulation", {}), dict) else {}
            if isinstance(sim, dict):
                dt = (short.get("mpc") or {}).get("dt", 0.1) if isinstance(short.get("mpc"), dict) else 0.1
                sim["duration"] = 10 * dt if isinstance(dt, (int, float)) and not isinstance(dt, bool) else 1.0
            path.write_text(yaml.safe_dump(short, sort_keys=False))
            result = runner.invoke(app, ["run", str(path), "--out", str(out), "--no-plots", "-q"], catch_exceptions=True)
            _check(result)
            if result.exit_code in (0, 1):
                assert (out / "metrics.json").is_file(), result.output
    after = _files(root)
    outside = {f for f in after - before if not (f == "out" or f.startswith("out/") or f.startswith("tmp/"))}
    assert not outside, f"written outside the output folder: {sorted(outside)}"
    assert not list((root / "tmp").iterdir()), f"left in the temp folder: {os.listdir(root / 'tmp')}"
    assert not [p for p in root.iterdir() if p.name.startswith(".out.")], "a hidden run folder was left"
    running = left_behind(root / "tmp")
    assert not running, f"processes left running: {running}"


def _fuzz(sandbox: Path, case, sweep: bool) -> None:
    name, data = case
    root = Path(tempfile.mkdtemp(dir=sandbox, prefix="case-"))
    try:
        _run_case(root, name, data, sweep)
    finally:
        shutil.rmtree(root, ignore_errors=True)


FUZZ = settings(deadline=None, max_examples=FUZZ_EXAMPLES,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@FUZZ
@given(case=mutated(SCENARIOS))
def test_mutated_scenarios_never_crash_the_cli(sandbox, case):
    _fuzz(sandbox, case, sweep=False)


@FUZZ
@given(case=mutated(SWEEPS))
def test_mutated_sweep_files_never_crash_the_cli(sandbox, case):
    _fuzz(sandbox, case, sweep=True)
