"""Provenance, `usvx runs` and `usvx compare`, --set overrides and the early checks of issue 23
(README "Commands", "Outputs"), through the CLI run in this process (conftest.usvx_in_process)."""
import inspect
import json
import platform
import re
import shutil
import subprocess
from importlib.metadata import version
from pathlib import Path

import pandas as pd
import pytest
import yaml

from conftest import ROOT, usvx_in_process
from usvx.io import metric_names, provenance
from usvx.sweep import report

PAPER = ROOT / "scenarios" / "paper.yaml"
SHORT = ["--set", "simulation.duration=2", "--no-plots", "-q"]


def usvx(*args, cwd):
    return usvx_in_process(*args, cwd=cwd, env={"MPLBACKEND": "Agg"})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two short runs of paper.yaml: A 2 s long, B 3 s with horizon 10 (both through --set)."""
    root = tmp_path_factory.mktemp("runs")
    a = usvx("run", PAPER, "--out", root / "a", *SHORT, cwd=root)
    assert a.returncode == 0, a.stderr
    b = usvx("run", PAPER, "--out", root / "b", *SHORT, "--set", "simulation.duration=3", "--set", "mpc.horizon=10",
             cwd=root)
    assert b.returncode == 0, b.stderr
    return root


def _header(path: Path) -> dict:
    """The provenance comment block of a scenario.resolved.yaml, read back."""
    rows = [ln[1:].strip() for ln in path.read_text().splitlines() if ln.startswith("#   ")]
    return {k: (None if v == "null" else v) for k, v in (r.split(": ", 1) for r in rows)}


def test_provenance_in_metrics_and_resolved_scenario(runs):
    m = json.loads((runs / "b" / "metrics.json").read_text())
    p = m["provenance"]
    for name in ("usvx", "casadi", "fmpy", "numpy"):
        assert p[name] == version(name), name  # the installed distributions' own metadata
    assert p["python"] == platform.python_version()
    assert p["command"].startswith("usvx run ") and "--set mpc.horizon=10" in p["command"]
    assert p["date"].endswith("+00:00") and p["host"]
    git = shutil.which("git")
    top = subprocess.run([git, "-C", ROOT, "rev-parse", "--show-toplevel"], capture_output=True, text=True) if git else None
    if top is not None and top.returncode == 0 and Path(top.stdout.strip()).resolve() == ROOT:
        head = subprocess.run([git, "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        assert p["git_commit"] == head and isinstance(p["git_dirty"], bool)
    else:
        assert p["git_commit"] is None
    resolved = runs / "b" / "scenario.resolved.yaml"
    head = _header(resolved)
    assert {k: head[k] for k in ("usvx", "casadi", "date", "command", "git_commit")} == \
        {k: (None if p[k] is None else str(p[k])) for k in ("usvx", "casadi", "date", "command", "git_commit")}
    data = yaml.safe_load(resolved.read_text())  # the header is a comment: the scenario reads as before
    assert data["mpc"]["horizon"] == 10 and data["simulation"]["duration"] == 3
    assert m["steps"] == 30


def test_git_commit_is_null_without_git(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no git on PATH
    provenance.git_commit.cache_clear()
    try:
        rec = provenance.collect()
    finally:
        provenance.git_commit.cache_clear()
    assert rec["git_commit"] is None and rec["git_dirty"] is None and rec["usvx"] == version("usvx")


def test_sweep_json_has_provenance(tmp_path):
    from usvx.sweep import grid
    from usvx.sweep.store import Store

    file = ROOT / "scenarios" / "sweep_controllers.yaml"
    sw, points = grid.load(file)
    Store(tmp_path).write_manifest(str(file), sw, points)
    p = json.loads((tmp_path / "sweep.json").read_text())["provenance"]
    assert p["numpy"] == version("numpy") and p["python"] == platform.python_version() and "date" in p


def test_runs_lists_each_run_with_its_metrics(runs, tmp_path):
    (runs / "not_a_run").mkdir(exist_ok=True)
    res = usvx("runs", runs, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].split()[:5] == ["run", "scenario", "controller", "date", "status"]
    for name in ("a", "b"):
        m = json.loads((runs / name / "metrics.json").read_text())
        row = next(ln for ln in lines if ln.startswith(str(runs / name) + " "))
        cells = row.split()
        assert cells[1:3] == ["paper", "tube"] and cells[4] == "ok"
        assert float(cells[5]) == pytest.approx(m["iae"], rel=1e-3)
        assert float(cells[9]) == pytest.approx(m["tube_max_ratio"], rel=1e-2)
    assert not any("not_a_run" in ln for ln in lines)
    empty = tmp_path / "empty"
    empty.mkdir()
    res = usvx("runs", empty, cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == f"no run or sweep folders in {empty}"
    res = usvx("runs", tmp_path / "missing", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip() == f"error: {tmp_path / 'missing'}: no such folder"


def test_compare_puts_runs_side_by_side(runs, tmp_path):
    res = usvx("compare", runs / "a", runs / "b", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    rows = {ln[2:].split("  ")[0].strip(): ln for ln in res.stdout.splitlines()[1:]}
    assert rows["steps"].startswith("* ") and rows["steps"].split()[-2:] == ["20", "30"]
    assert rows["scenario"].startswith("  ") and rows["scenario"].split()[-2:] == ["paper", "paper"]
    iae = [json.loads((runs / n / "metrics.json").read_text())["iae"] for n in "ab"]
    assert [float(x) for x in rows["IAE"].split()[-2:]] == pytest.approx(iae, rel=1e-3)
    assert "--set mpc.horizon=10" in rows["command"]


def test_compare_refuses_what_is_not_a_run(runs, tmp_path):
    res = usvx("compare", runs / "a", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr == "error: compare: give two or more run folders\n"
    res = usvx("compare", runs / "a", tmp_path, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr == \
        f"error: {tmp_path}: not a run folder (needs metrics.json and scenario.resolved.yaml)\n"
    (tmp_path / "sw").mkdir()
    for f in ("sweep.json", "summary.parquet"):
        (tmp_path / "sw" / f).write_text("{}")
    res = usvx("compare", runs / "a", tmp_path / "sw", cwd=tmp_path)
    assert res.returncode == 2 and "a sweep's output folder (see it with `usvx report`)" in res.stderr


@pytest.mark.parametrize("sets, message", [
    (["mpc.horizon=abc"], "--set mpc.horizon: mpc.horizon: Input should be a valid integer"),
    (["gains.Lambda=[-0.3,0.3,-0.3]"], "--set gains.Lambda: gains.Lambda.1: Input should be less than 0 (got 0.3)"),
    (["gains.Lamda=[-1,-1,-1]"], "--set gains.Lamda: gains.Lamda: unknown field (allowed: Lambda, Q, R, P, "
                                 "terminal_level); did you mean 'Lambda'?"),
    (["tube.w_max=5"], "--set tube.w_max: tube.w_max: the tube (half-widths [10.0, 10.0, 10.0]) does not fit"),
    (["mpc.horizon"], "--set mpc.horizon: expected FIELD=VALUE, e.g. --set mpc.horizon=30"),
    (["mpc.horizon=["], "--set mpc.horizon: '[' is not a YAML value"),
    (["command.pose.5=1"], "--set command.pose.5: no item 5 (the list has 3)"),
    (["mpc..x=1"], "--set mpc..x=1: 'mpc..x' is not a dotted field name"),
])
def test_set_is_checked_as_the_file_is(tmp_path, sets, message):
    args = [a for s in sets for a in ("--set", s)]
    res = usvx("validate", PAPER, *args, cwd=tmp_path)
    assert res.returncode == 2, res.stdout
    lines = res.stderr.splitlines()
    assert any(ln.startswith(f"error: {message}") for ln in lines), res.stderr
    assert len(lines) == 1 or sets == ["tube.w_max=5"], res.stderr  # validate lists every problem the tube causes
    assert not list(tmp_path.iterdir())


def test_set_overrides_what_the_run_uses(tmp_path):
    res = usvx("validate", PAPER, "--set", "mpc.horizon=7", "--set", "simulation.duration=1.5", cwd=tmp_path)
    assert res.returncode == 0 and "15 steps" in res.stdout, res.stderr


def _edited(tmp_path, old, new, name="s.yaml"):
    text = PAPER.read_text()
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path, next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if new in ln)


@pytest.mark.parametrize("old, new, message", [
    ("vessel:", "vesel:", "vesel: unknown field (allowed: name, description, vessel,"),
    ("kind: setpoint", "kind: setpiont", "command.kind: unknown kind 'setpiont' (allowed: setpoint, schedule, "
                                         "waypoints, line, circle, lemniscate); did you mean 'setpoint'?"),
    ("  pose: [2.0, 2.0, 0.7853981633974483]", "  pose: [2.0, 2.0]", "command.pose: expected at least 3 values, got 2"),
])
def test_messages_in_the_projects_words(tmp_path, old, new, message):
    path, line = _edited(tmp_path, old, new)
    res = usvx("validate", path, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.startswith(f"error: {path}:{line}: {message}"), res.stderr
    if old == "vessel:":
        assert res.stderr.rstrip().endswith("; did you mean 'vessel'?")
    assert "Input tag" not in res.stderr and "after validation" not in res.stderr


def test_yaml_error_names_the_misindented_line(tmp_path):
    path, line = _edited(tmp_path, "  zeta: 0.5", "    zeta: 0.5")  # the first line of filter: too deep
    res = usvx("validate", path, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.startswith(f"error: {path}:{line}: invalid YAML: this line is indented "
                                                         "unlike the rest of its block"), res.stderr
    path, line = _edited(tmp_path, "  velocity_max:", " velocity_max:", "t.yaml")  # a later line too shallow
    res = usvx("validate", path, cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.startswith(f"error: {path}:{line}:2: invalid YAML: did not find "
                                                         "expected key"), res.stderr


def test_a_file_given_to_the_other_command_says_which(tmp_path):
    sweep = ROOT / "scenarios" / "sweep_controllers.yaml"
    for cmd, file, other in (("sweep", PAPER, "run"), ("run", sweep, "sweep"), ("validate", sweep, "sweep")):
        res = usvx(cmd, file, *(["--dry-run"] if cmd == "sweep" else []), cwd=tmp_path)
        assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
        assert res.stderr.rstrip().endswith(f"run it with `usvx {other} {file}`"), res.stderr


def test_sort_by_checked_before_any_point_runs(tmp_path):
    text = (ROOT / "scenarios" / "sweep_controllers.yaml").read_text()
    for f in (ROOT / "scenarios").glob("*.yaml"):
        shutil.copy(f, tmp_path / f.name)
    bad = tmp_path / "bad.yaml"
    lines = [ln if not ln.startswith("sort_by:") else "sort_by: iea" for ln in text.splitlines()]
    assert "sort_by: iea" in lines
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    for extra in (["--dry-run"], ["--out", out]):
        res = usvx("sweep", bad, *extra, cwd=tmp_path)
        assert res.returncode == 2 and res.stderr == \
            f"error: {bad}:{lines.index('sort_by: iea') + 1}: sort_by: no metric 'iea'; did you mean 'iae'?\n"
        assert not out.exists()
    res = usvx("sweep", tmp_path / "sweep_controllers.yaml", "--dry-run", "--sort-by", "tube_max_ration", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr == "error: --sort-by: no metric 'tube_max_ration'; did you mean " \
                                                 "'tube_max_ratio'?\n"
    res = usvx("sweep", tmp_path / "sweep_controllers.yaml", "--dry-run", "--sort-by", "steady_error_xy", cwd=tmp_path)
    assert res.returncode == 0, res.stderr


def test_metric_names_are_those_a_run_writes(runs):
    """metric_names.SHAPE (what sort_by is checked against) is the shape of a real run's metrics."""
    m = json.loads((runs / "a" / "metrics.json").read_text())
    m.pop("provenance")
    assert set(m) == set(metric_names.SHAPE)
    example = metric_names.example()
    for key, value in m.items():
        if isinstance(value, dict) and key != "terminal_conditions":
            assert set(value) == set(example[key]), key
        if isinstance(value, list) and key != "terminal_P":
            assert metric_names.SHAPE[key] == "axes" and len(value) == 3, key
    known = set(report.known_columns([]))
    flat = {k for k in report.flatten(m) if not k.startswith("terminal_conditions_") and k not in report.SUMMARY_SKIPS}
    assert flat <= known, flat - known


def test_report_columns_suggests_the_close_name(runs, tmp_path):
    """--columns and --sort-by of `usvx report` on a summary of the real runs: exit 2 with the close match."""
    recs = [{"index": i, "id": n, "values": {}, "status": "ok", "metrics": json.loads((runs / n / "metrics.json").read_text())}
            for i, n in enumerate("ab")]
    df = report.summary_frame(recs, [])
    report.write_summary(tmp_path, df)
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "s", "axes": [], "sort_by": "iae", "points": []}))
    res = usvx("report", tmp_path, "--columns", "iae,tube_ratio", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr == (f"error: --columns: no column 'tube_ratio' in "
                                                  f"{tmp_path / 'summary.parquet'}; did you mean 'tube_max_ratio'?\n")
    res = usvx("report", tmp_path, "--columns", "iae,tube_max_ratio", cwd=tmp_path)
    assert res.returncode == 0 and "tube_max_ratio" in res.stdout
    assert pd.read_parquet(tmp_path / "summary.parquet").iae.tolist() == df.iae.tolist()


def test_help_has_plain_metavars_and_unwrapped_text(tmp_path):
    """Every command's help (-h): no typer <type> or {ARG} metavars, and each paragraph of its
    docstring on one line (read at 400 columns: rich wraps only at the terminal's width)."""
    from usvx.cli import app

    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert {"run", "runs", "compare", "report", "sweep"} <= set(names)
    for name in names:
        res = usvx_in_process(name, "-h", cwd=tmp_path, env={"COLUMNS": "400"})
        assert res.returncode == 0, res.stderr
        text = res.stdout
        assert not re.search(r"<(bool|str|text|path|int|float)[^>]*>|\{[A-Z_]+\}", text), (name, text)
        cmd = next(c for c in app.registered_commands if (c.name or c.callback.__name__) == name)
        doc = inspect.cleandoc(cmd.callback.__doc__ or "")
        for para in doc.split("\n\n"):
            line = " ".join(x.strip() for x in para.splitlines())
            if len(line) < 380:  # the whole paragraph on one line of the help
                assert any(line in ln for ln in text.splitlines()), (name, line)
    res = usvx_in_process("sweep", "-h", cwd=tmp_path, env={"COLUMNS": "400"})
    assert re.search(r"--workers\s+N\s", res.stdout) and re.search(r"--dry-run\s+List", res.stdout), res.stdout


def test_version_and_short_help(tmp_path):
    res = usvx_in_process("--version", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout == f"usvx {version('usvx')}\n"
    res = usvx_in_process("-h", cwd=tmp_path)
    assert res.returncode == 0 and "[OPTIONS] COMMAND" in res.stdout and "compare" in res.stdout  # in process: prog "root"
