"""Tests of the `usvx` command line, run as a user runs it (a subprocess of the console script).

Exit codes: 0 success, 1 a run that failed part-way (partial results are written), 2 bad input
(one short message on stderr naming file, line and field; nothing is run or written).

The paper run (~5 s) is done once per module and shared; the bad-input cases run in this process
(typer's CliRunner, conftest.usvx_in_process), one after the other.
The exit-1 path is tested in-process (typer's CliRunner) with a failure injected into the
experiment's plant interval function.
"""
from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import console_script, usvx_in_process

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.yaml"
BAD = Path(__file__).resolve().parent / "data" / "bad"

PLOTS = ("fig1_error", "fig2_tracking", "fig3_control", "path_xy")
E_COLS = ["e_x", "e_y", "e_psi"]
COLUMNS = (
    ["t", "x", "y", "psi", "x_bar", "y_bar", "psi_bar", "e_x", "e_y", "e_psi", "ebar_x", "ebar_y", "ebar_psi",
     "u", "v", "r", "u_bar", "v_bar", "r_bar", "omega_u", "omega_v", "omega_r",
     "omegabar_u", "omegabar_v", "omegabar_r", "w_x", "w_y", "w_psi", "qp_status", "solve_time_us"]
)
# columns that do not depend on timing (compared between runs)
STATE_COLS = ["t", "x", "y", "psi", "x_bar", "y_bar", "psi_bar", "e_x", "e_y", "e_psi",
              "ebar_x", "ebar_y", "ebar_psi", "u", "v", "r", "omega_u", "omega_v", "omega_r",
              "omegabar_u", "omegabar_v", "omegabar_r", "w_x", "w_y", "w_psi"]
METRIC_KEYS = ("rms_error", "max_abs_error", "iae", "constraint_violations", "max_constraint_violation",
               "tube_max_ratio", "w_bound_exceeded", "infeasible_steps", "solve_time_us", "tube_size")
TIMING_KEYS = {"wall_time_s", "solve_time_us"} | {"provenance"}  # provenance: the date and command line differ by design


# ------------------------------------------------------------------------ helpers


def _usvx() -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


@dataclass
class Out:
    rc: int
    stdout: str
    stderr: str


def cli(*args, cwd: Path | None = None, timeout: float = 300) -> Out:
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run(_usvx() + [str(a) for a in args], capture_output=True, text=True,
                       cwd=cwd, env=env, timeout=timeout)
    return Out(p.returncode, p.stdout, p.stderr)


def _paper_data() -> dict:
    return yaml.safe_load(PAPER.read_text())


def _without_timing(m: dict) -> dict:
    return {k: v for k, v in m.items() if k not in TIMING_KEYS}


# ----------------------------------------------------------------- shared runs


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A scratch working directory (so a default output dir could never land in the repo)."""
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def paper_run(work):
    out_dir = work / "paper"
    res = cli("run", PAPER, "--out", out_dir, "--csv", "--quiet", cwd=work)
    assert res.rc == 0, res.stderr
    return res, out_dir


@pytest.fixture(scope="module")
def paper_ts(paper_run) -> pd.DataFrame:
    return pd.read_parquet(paper_run[1] / "timeseries.parquet")


@pytest.fixture(scope="module")
def paper_metrics(paper_run) -> dict:
    return json.loads((paper_run[1] / "metrics.json").read_text())


@pytest.fixture(scope="module")
def paper_validate(work) -> Out:
    return cli("validate", PAPER, cwd=work)


# --------------------------------------------------------------------- run: outputs


def test_run_exits_0_and_writes_all_files(paper_run):
    res, out = paper_run
    assert res.rc == 0
    for name in ("timeseries.parquet", "timeseries.csv", "metrics.json", "scenario.resolved.yaml"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in PLOTS:
        png = out / "plots" / f"{name}.png"
        assert png.is_file(), png
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    # no temporary files left behind by the atomic writes
    assert not list(out.glob(".*.tmp"))


def test_run_quiet_prints_nothing_on_stdout(paper_run):
    res, _ = paper_run
    assert res.stdout == ""
    assert "Traceback" not in res.stderr


def test_timeseries_rows_and_columns(paper_ts):
    ts = paper_ts
    assert len(ts) == 201  # 20 s / 0.1 s samples + the final state
    missing = [c for c in COLUMNS if c not in ts.columns]
    assert not missing, missing
    assert np.allclose(ts["t"], np.arange(201) * 0.1)
    assert list(ts["qp_status"].iloc[:-1].unique()) == ["ok"]
    assert ts["qp_status"].iloc[-1] == "end"
    # the final row holds the state and error, no input
    assert np.isfinite(ts[["x", "y", "psi"] + E_COLS].iloc[-1]).all()
    assert ts[["u", "v", "r", "omega_u", "omegabar_u", "w_x"]].iloc[-1].isna().all()
    assert np.isfinite(ts[STATE_COLS].iloc[:-1].to_numpy()).all()
    # e = eta - eta_bar
    eta = ts[["x", "y", "psi"]].to_numpy()
    eta_bar = ts[["x_bar", "y_bar", "psi_bar"]].to_numpy()
    assert np.allclose(ts[E_COLS].to_numpy(), eta - eta_bar, atol=1e-12)
    # the paper's set point is reached
    assert ts[["x_bar", "y_bar", "psi_bar"]].iloc[-1].to_numpy() == pytest.approx([2.0, 2.0, math.pi / 4], abs=1e-6)


def test_csv_matches_parquet(paper_run, paper_ts):
    csv = pd.read_csv(paper_run[1] / "timeseries.csv")
    assert list(csv.columns) == list(paper_ts.columns)
    assert len(csv) == len(paper_ts)
    assert np.allclose(csv[STATE_COLS].to_numpy(), paper_ts[STATE_COLS].to_numpy(), equal_nan=True, rtol=1e-12, atol=1e-12)
    assert list(csv["qp_status"]) == list(paper_ts["qp_status"])


def test_metrics_keys_and_types(paper_metrics):
    m = paper_metrics
    missing = [k for k in METRIC_KEYS if k not in m]
    assert not missing, missing
    for k in ("rms_error", "max_abs_error"):
        assert isinstance(m[k], list) and len(m[k]) == 3
        assert all(isinstance(v, float) for v in m[k])
    assert isinstance(m["iae"], float)
    assert isinstance(m["constraint_violations"], int)
    assert isinstance(m["w_bound_exceeded"], bool)
    assert isinstance(m["infeasible_steps"], int)
    assert set(m["solve_time_us"]) >= {"median", "p95", "max"}
    assert isinstance(m["tube_size"], dict)
    assert m["tube_size"]["shape"] == "ball"
    assert m["tube_size"]["halfwidth"] == pytest.approx([0.3, 0.3, 0.3])  # 0.15 / 0.5 (Lemma 1)


def test_metrics_consistent_with_timeseries(paper_metrics, paper_ts):
    m, ts = paper_metrics, paper_ts
    e = ts[E_COLS].to_numpy()
    assert m["rms_error"] == pytest.approx(np.sqrt(np.mean(e**2, axis=0)).tolist(), rel=1e-9)
    assert m["max_abs_error"] == pytest.approx(np.abs(e).max(axis=0).tolist(), rel=1e-9)
    assert m["iae"] == pytest.approx(float(np.abs(e[:-1]).sum() * 0.1), rel=1e-9)
    assert m["steps"] == 200 and m["completed"] is True and m["error"] is None

    # constraints: none violated, and the data agree
    sc = _paper_data()["constraints"]
    assert m["constraint_violations"] == 0
    assert m["max_constraint_violation"] == 0.0
    assert np.all(np.abs(e) <= np.asarray(sc["error_max"]))
    om = ts[["omega_u", "omega_v", "omega_r"]].iloc[:-1].to_numpy()
    assert np.all(om >= np.asarray(sc["velocity_min"])) and np.all(om <= np.asarray(sc["velocity_max"]))

    # the tube holds: e - e_bar inside Omega at every substep; the samples are a subset
    assert 0.0 < m["tube_max_ratio"] <= 1.0
    assert ts["z_ratio"].max() <= m["tube_max_ratio"] + 1e-9
    z = e - ts[["ebar_x", "ebar_y", "ebar_psi"]].to_numpy()
    assert np.linalg.norm(z, axis=1).max() / m["tube_size"]["radius"] <= m["tube_max_ratio"] + 1e-9

    # w bound: the paper's w has norm 0.15 exactly at its peak
    assert m["w_bound_exceeded"] is False
    w_norm = np.linalg.norm(ts[["w_x", "w_y", "w_psi"]].iloc[:-1].to_numpy(), axis=1)
    assert w_norm.max() <= m["tube_size"]["w_bound"] * (1 + 1e-9)
    assert w_norm.max() <= m["w_norm_max_seen"] + 1e-12

    assert m["infeasible_steps"] == int(ts["qp_status"].str.startswith("fallback").sum()) == 0

    st = ts["solve_time_us"].iloc[:-1].to_numpy()
    st = st[np.isfinite(st) & (st > 0)]
    s = m["solve_time_us"]
    assert 0 < s["median"] <= s["p95"] <= s["max"]
    assert s["median"] == pytest.approx(float(np.median(st)))
    assert s["max"] == pytest.approx(float(st.max()))


def test_resolved_scenario_is_complete(paper_run):
    from usvx.spec.scenario import Scenario

    resolved = yaml.safe_load((paper_run[1] / "scenario.resolved.yaml").read_text())
    assert resolved == Scenario.model_validate(_paper_data()).model_dump(mode="json")


@pytest.fixture(scope="module")
def rerun(paper_run, work):
    """Run the resolved scenario again, without --quiet."""
    out_dir = work / "rerun"
    return cli("run", paper_run[1] / "scenario.resolved.yaml", "--out", out_dir, "--no-plots", cwd=work), out_dir


def test_resolved_scenario_validates(paper_run, work):
    path = paper_run[1] / "scenario.resolved.yaml"
    res = cli("validate", path, cwd=work)
    assert res.rc == 0, res.stderr
    assert f"{path}: ok" in res.stdout


def test_resolved_scenario_reproduces_the_run(rerun, paper_metrics, paper_ts):
    res, out = rerun
    assert res.rc == 0, res.stderr
    m2 = json.loads((out / "metrics.json").read_text())
    a, b = _without_timing(m2), _without_timing(paper_metrics)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float):
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), k
        elif isinstance(a[k], list) and a[k] and isinstance(a[k][0], float):
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), k
        else:
            assert a[k] == b[k], k
    ts2 = pd.read_parquet(out / "timeseries.parquet")
    assert np.allclose(ts2[STATE_COLS].to_numpy(), paper_ts[STATE_COLS].to_numpy(),
                       rtol=1e-9, atol=1e-12, equal_nan=True)
    assert not (out / "plots").exists()  # --no-plots


def test_run_without_quiet_prints_summary(rerun):
    res, out = rerun
    assert res.stdout.startswith(f"paper: 200 steps, controller tube -> {out}")
    for label in ("rms error", "max |error|", "IAE", "constraint violations", "tube max ratio",
                  "infeasible steps", "solve time us"):
        assert label in res.stdout, label
    # and the terminal-condition warnings go to stderr
    assert "warning: terminal condition 22" in res.stderr
    assert "warning" not in res.stdout


# ------------------------------------------------------------------------- validate


def test_validate_paper_ok_with_condition_22_warning(paper_validate):
    res = paper_validate
    assert res.rc == 0, res.stderr
    assert f"{PAPER}: ok" in res.stdout
    assert "200 steps" in res.stdout and "ball tube" in res.stdout
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning: terminal condition 22")]
    assert warnings, res.stderr
    assert all("fails" in ln for ln in warnings)
    assert "Traceback" not in res.stderr


def test_validate_prints_plain_numbers(paper_validate):
    # regression: numpy 2 reprs leaked into the message ('half-widths [np.float64(0.3), ...]')
    assert "np.float64" not in paper_validate.stdout
    assert "half-widths [0.3, 0.3, 0.3]" in paper_validate.stdout


def test_validate_lyapunov_P_removes_condition_22_warnings(work):
    data = _paper_data()
    data["gains"]["P"] = "lyapunov"
    path = work / "lyapunov.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    res = cli("validate", path, cwd=work)
    assert res.rc == 0, res.stderr
    assert f"{path}: ok" in res.stdout
    assert not [ln for ln in res.stderr.splitlines() if "condition 22" in ln], res.stderr


def test_schema_is_json_schema():
    res = cli("schema")
    assert res.rc == 0, res.stderr
    schema = json.loads(res.stdout)
    assert schema.get("type") == "object"
    props = set(schema["properties"])
    assert props >= {"vessel", "constraints", "disturbance", "command", "filter", "gains", "tube", "mpc",
                     "controller", "simulation", "output"}


# ---------------------------------------------------------------------- bad input


@dataclass(frozen=True)
class Bad:
    id: str
    args: tuple  # CLI arguments; "{f}" is the file under test
    file: str | None  # fixture in tests/data/bad, or a missing file name
    where: tuple[str, ...]  # acceptable "file:line: field: " / "file:line:col: " prefixes ({f} = path)
    fragments: tuple[str, ...] = ()  # more text the message must contain


VALIDATE_CASES = [
    Bad("yaml_syntax", ("validate", "{f}"), "syntax_error.yaml", ("{f}:5:6: invalid YAML: ",),
        ("mapping values are not allowed",)),
    Bad("wrong_type", ("validate", "{f}"), "wrong_type.yaml", ("{f}:5: mpc.horizon: ",),
        ("integer", "'twenty'")),
    Bad("unknown_top_key", ("validate", "{f}"), "unknown_top_key.yaml", ("{f}:3: vesel: ",),
        ("unknown field", "allowed: ", "vessel", "constraints", "gains", "mpc")),
    Bad("unknown_nested_key", ("validate", "{f}"), "unknown_nested_key.yaml", ("{f}:6: gains.lamda: ",),
        ("unknown field", "allowed: ", "Lambda", "terminal_level")),
    Bad("positive_lambda", ("validate", "{f}"), "positive_lambda.yaml", ("{f}:5: gains.Lambda.1: ",),
        ("less than 0", "(got 0.3)")),
    Bad("unknown_disturbance", ("validate", "{f}"), "unknown_disturbance.yaml", ("{f}:6: disturbance.kind: ",),
        ("'gust'", "sinusoid", "current")),
    Bad("velocity_min_above_max", ("validate", "{f}"), "velocity_min_above_max.yaml",
        ("{f}:6: constraints.velocity_max: ",), ("velocity_min[1]", "on v")),
    Bad("tube_too_large", ("validate", "{f}"), "tube_too_large.yaml", ("{f}:7: tube.w_max: ",),
        ("error_max",)),
    Bad("terminal_outside", ("validate", "{f}"), "terminal_outside.yaml", ("{f}:5: gains.terminal_level: ",),
        ("terminal set",)),
    Bad("infeasible_start", ("validate", "{f}"), "infeasible_start.yaml", ("{f}:5: vessel.initial_pose: ",),
        ("infeasible",)),
    Bad("missing_file_validate", ("validate", "{f}"), "does_not_exist.yaml", ("{f}: file not found",)),
]
# `run` stops at the same checks, before writing anything: every bad file again, with --out pointing
# into the case's own empty working folder (a good file would have written there)
RUN_CASES = [
    Bad("run_" + c.id.removesuffix("_validate"), ("run", "{f}", "--out", "{out}"), c.file, c.where, c.fragments)
    for c in VALIDATE_CASES
] + [
    Bad("unknown_solver", ("run", str(PAPER), "--out", "{out}", "--solver", "foo"), None,
        ("--solver: ",), ("'foo'", "daqp", "hpipm", "osqp", "qpoases")),
    # without --out the run would write its default output.dir, runs/{name}, in the working folder
    Bad("run_default_out_tube_too_large", ("run", "{f}"), "tube_too_large.yaml", ("{f}:7: tube.w_max: ",)),
    Bad("run_default_out_infeasible_start", ("run", "{f}"), "infeasible_start.yaml", ("{f}:5: vessel.initial_pose: ",)),
    Bad("run_default_out_unknown_solver", ("run", str(PAPER), "--solver", "foo"), None, ("--solver: ",)),
]
BAD_CASES = VALIDATE_CASES + RUN_CASES


def _bad_path(case: Bad) -> str:
    return str(BAD / case.file) if case.file else ""


@pytest.fixture(scope="module")
def bad_results(work) -> dict[str, tuple[Out, Path]]:
    """Run every bad-input case once, in this process (usvx_in_process), each in its own empty
    working folder (`{out}` is the folder `out` inside it); returns the result and that folder."""

    def one(case: Bad):
        cwd = work / f"bad_{case.id}"
        cwd.mkdir()
        args = [a.replace("{f}", _bad_path(case)).replace("{out}", str(cwd / "out")) for a in case.args]
        p = usvx_in_process(*args, cwd=cwd, env={"MPLBACKEND": "Agg"})
        return case.id, (Out(p.returncode, p.stdout, p.stderr), cwd)

    return dict(one(case) for case in BAD_CASES)


def test_bad_fixtures_exist():
    for case in BAD_CASES:
        if case.file and not case.id.startswith(("missing", "run_missing")):
            assert (BAD / case.file).is_file(), case.file
    assert not (BAD / "does_not_exist.yaml").exists()


@pytest.mark.parametrize("case", BAD_CASES, ids=[c.id for c in BAD_CASES])
def test_bad_input_exits_2_with_short_messages(case, bad_results):
    res, cwd = bad_results[case.id]
    f = _bad_path(case)
    assert res.rc == 2, (res.rc, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    if case.args[0] != "validate":  # validate reports every problem of the file, one line each
        assert len(lines) == 1, res.stderr
    assert all(line.startswith("error: ") and len(line) < 400 for line in lines), res.stderr
    prefixes = [w.replace("{f}", f) for w in case.where]
    msg = next((line for line in lines if any(line.startswith("error: " + p) for p in prefixes)), None)
    assert msg is not None, (res.stderr, prefixes)
    if f:
        assert f in msg
    for frag in case.fragments:
        assert frag in msg, (frag, msg)
    if case.args[0] == "run":
        # nothing was run, nothing written: neither the --out folder nor the default runs/{name}
        assert sorted(p.name for p in cwd.iterdir()) == [], sorted(cwd.rglob("*"))


def test_velocity_limits_message_points_at_the_limit_line(bad_results):
    res, _ = bad_results["velocity_min_above_max"]
    assert f"{BAD / 'velocity_min_above_max.yaml'}:6: constraints.velocity_max: the limit on v (3)" in res.stderr


def test_no_output_in_working_directory(bad_results):
    """Bad input never falls back to the scenario's default output dir (runs/{name}, relative to the
    working folder); the control run below shows that a good file run the same way writes there."""
    default_out = [c.id for c in RUN_CASES if "{out}" not in c.args]
    assert len(default_out) == 3
    for case_id in default_out:
        assert not (bad_results[case_id][1] / "runs").exists(), case_id


def test_run_without_out_writes_the_default_output_dir(work):
    """The control for the checks above: a valid scenario run without --out writes runs/{name}."""
    data = _paper_data()
    data["name"] = "short"
    data["simulation"]["duration"] = 0.2
    data.pop("output", None)
    cwd = work / "default_out"
    cwd.mkdir()
    (cwd / "short.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    res = cli("run", "short.yaml", "--no-plots", "--quiet", cwd=cwd)
    assert res.rc == 0, res.stderr
    assert (cwd / "runs" / "short" / "metrics.json").is_file()
    assert len(pd.read_parquet(cwd / "runs" / "short" / "timeseries.parquet")) == 3


# ------------------------------------------------------- exit 1: failure mid-run


def _inject(monkeypatch, fail_at: int, mode: str = "raise"):
    """Make the experiment's plant fail on its step number `fail_at` (0-based)."""
    import dataclasses

    from usvx import experiment

    real_build = experiment.build

    def build(*args, **kwargs):
        exp = real_build(*args, **kwargs)
        real_step = exp.plant.step
        calls = [0]

        def step(*a):
            if calls[0] == fail_at:
                if mode == "raise":
                    raise RuntimeError("injected plant failure")
                out = real_step(*a)
                return dataclasses.replace(out, eta=np.full_like(out.eta, np.nan))  # the plant state at the substeps
            calls[0] += 1
            return real_step(*a)

        exp.plant.step = step
        return exp

    monkeypatch.setattr(experiment, "build", build)


def _invoke(args):
    from typer.testing import CliRunner

    from usvx.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("fail_at, plots", [(7, False), (0, True)], ids=["after_7_steps", "at_first_step"])
def test_run_failure_mid_run_exits_1_with_partial_results(monkeypatch, tmp_path, paper_ts, fail_at, plots):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    _inject(monkeypatch, fail_at)
    out = tmp_path / "partial"
    res = _invoke(["run", PAPER, "--out", out, "--quiet", "--plots" if plots else "--no-plots"])
    assert res.exit_code == 1, (res.exit_code, res.output, res.exception)
    assert isinstance(res.exception, SystemExit)  # a clean exit, not a crash
    assert res.stdout == ""
    assert (f"error: the run stopped early: RuntimeError: injected plant failure "
            f"(partial results in {out})") in res.stderr
    assert "Traceback" not in res.output

    ts = pd.read_parquet(out / "timeseries.parquet")
    assert len(ts) == fail_at + 1  # the completed steps plus the final state
    assert list(ts["qp_status"]) == ["ok"] * fail_at + ["end"]
    # the rows before the failure are those of the full run, and so is the state reached
    cols = ["t", "x", "y", "psi", "e_x", "e_y", "e_psi", "omega_u", "omega_v", "omega_r"]
    assert np.allclose(ts[cols].iloc[:fail_at].to_numpy(), paper_ts[cols].iloc[:fail_at].to_numpy(),
                       rtol=1e-9, atol=1e-12)
    last = ["t", "x", "y", "psi", "e_x", "e_y", "e_psi"]
    assert np.allclose(ts[last].iloc[-1].to_numpy(), paper_ts[last].iloc[fail_at].to_numpy(), rtol=1e-9, atol=1e-12)

    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False
    assert m["error"] == "RuntimeError: injected plant failure"
    assert m["steps"] == fail_at
    e = ts[E_COLS].to_numpy()
    assert m["rms_error"] == pytest.approx(np.sqrt(np.mean(e**2, axis=0)).tolist(), rel=1e-9, abs=1e-15)
    assert (out / "scenario.resolved.yaml").is_file()
    for name in PLOTS:
        assert (out / "plots" / f"{name}.png").is_file() == plots


def test_run_failure_message_without_quiet(monkeypatch, tmp_path):
    _inject(monkeypatch, 3)
    out = tmp_path / "partial"
    res = _invoke(["run", PAPER, "--out", out, "--no-plots"])
    assert res.exit_code == 1
    assert res.stdout.startswith(f"paper: 3 steps, controller tube -> {out}")
    assert re.search(r"^error: the run stopped early: RuntimeError: injected plant failure", res.stderr, re.M)


def test_run_nonfinite_state_exits_1(monkeypatch, tmp_path):
    _inject(monkeypatch, 5, mode="nan")
    out = tmp_path / "partial"
    res = _invoke(["run", PAPER, "--out", out, "--quiet", "--no-plots"])
    assert res.exit_code == 1
    assert "error: the run stopped early: FloatingPointError: the plant state became non-finite" in res.stderr
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert list(ts["qp_status"].iloc[:5]) == ["ok"] * 5
    assert np.isfinite(ts[["x", "y", "psi"]].iloc[:5].to_numpy()).all()
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and "non-finite" in m["error"]


def test_run_nonfinite_state_keeps_last_finite_sample(monkeypatch, tmp_path, paper_ts):
    _inject(monkeypatch, 5, mode="nan")
    out = tmp_path / "partial"
    _invoke(["run", PAPER, "--out", out, "--quiet", "--no-plots"])
    ts = pd.read_parquet(out / "timeseries.parquet")
    row = ts[ts["t"].round(6) == 0.5]
    assert np.allclose(row[["x", "y", "psi"]].to_numpy()[0], paper_ts[["x", "y", "psi"]].iloc[5].to_numpy())
    m = json.loads((out / "metrics.json").read_text())
    assert all(v is not None for v in m["rms_error"])
