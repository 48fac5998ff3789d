"""A finished run or a user's file is never destroyed (README "Reliability"; issue: "Nothing lost").

Each case here destroyed data before: a second Ctrl-C while the results were written, a full disk or
a file-size limit during a rerun, a folder holding a user's notes beside a resolved scenario, two runs
on one destination, two Dask sweeps of the same grid, an export over its own scenario file.
"""
from __future__ import annotations

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import console_script, usvx_marking_loop, wait_for
from test_run_folder import LOOP_SAMPLE, _hidden, _scenario
from usvx.cli import app
from usvx.io import outputs



def _usvx(*args) -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"]) + [str(a) for a in args]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _finished_run(tmp_path: Path, out: Path, sc: Path) -> dict[str, bytes]:
    res = subprocess.run(_usvx("run", sc, "--out", out, "--no-plots", "-q"), cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return _snapshot(out)


def _failing_write(monkeypatch, on: str, error: BaseException):
    """Make RunFolder's write of the file `on` raise `error` (a second signal, a full disk)."""
    real = outputs.write_synced

    def write(path, data):
        if Path(path).name == on:
            raise error
        return real(path, data)

    monkeypatch.setattr(outputs, "write_synced", write)


@pytest.mark.parametrize("error, code, said", [
    (KeyboardInterrupt(), 130, "stopped while writing the results"),
    (OSError(errno.ENOSPC, "No space left on device"), 2, "No space left on device"),
])
def test_a_failure_while_writing_keeps_the_earlier_run_and_the_partial_one_beside_it(tmp_path, monkeypatch, error,
                                                                                     code, said):
    sc = _scenario(tmp_path, duration=1.0)
    out = tmp_path / "X"
    before = _finished_run(tmp_path, out, sc)
    _failing_write(monkeypatch, "metrics.json", error)
    res = CliRunner().invoke(app, ["run", str(sc), "--out", str(out), "--no-plots", "-q"])
    assert res.exit_code == code, res.output
    assert _snapshot(out) == before  # the earlier run, byte for byte
    kept = sorted(tmp_path.glob("X.incomplete-*"))
    assert len(kept) == 1 and said in res.output and str(kept[0]) in res.output and f"{out} is as it was" in res.output
    assert {"scenario.resolved.yaml", "timeseries.parquet"} <= {p.name for p in kept[0].iterdir()}
    assert _hidden(tmp_path) == []


def test_a_failure_before_anything_was_computed_leaves_nothing(tmp_path, monkeypatch):
    sc = _scenario(tmp_path, duration=1.0)
    out = tmp_path / "X"
    before = _finished_run(tmp_path, out, sc)
    _failing_write(monkeypatch, "scenario.resolved.yaml", OSError(errno.ENOSPC, "No space left on device"))
    res = CliRunner().invoke(app, ["run", str(sc), "--out", str(out), "--no-plots", "-q"])
    assert res.exit_code == 2 and "nothing was written" in res.output, res.output
    assert _snapshot(out) == before and not list(tmp_path.glob("X.incomplete-*")) and _hidden(tmp_path) == []


def test_a_file_size_limit_during_a_rerun_keeps_the_earlier_run(tmp_path):
    """A real limit (ulimit -f): the new timeseries cannot be written; the earlier run stays whole."""
    sc = _scenario(tmp_path, duration=1.0)
    out = tmp_path / "X"
    before = _finished_run(tmp_path, out, sc)
    big = _scenario(tmp_path, "big.yaml", duration=60.0)  # its timeseries (600 rows) is above the limit

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (40 * 1024, 40 * 1024))

    env = {**os.environ, "USVX_COMPILE": "0"}  # compiled libraries would exceed the limit too
    res = subprocess.run(_usvx("run", big, "--out", out, "--no-plots", "-q"), cwd=tmp_path, capture_output=True,
                         text=True, preexec_fn=limit, env=env)
    assert _snapshot(out) == before, res.stderr
    assert res.returncode == 2, res.stderr
    assert "File too large" in res.stderr and f"{out} is as it was" in res.stderr and "Traceback" not in res.stderr
    assert _hidden(tmp_path) == []


def test_two_quick_ctrl_c_never_leave_a_destroyed_run(tmp_path):
    """The second SIGINT 150 ms after the first, landing wherever it lands (in the loop, while
    writing, during the swap): the destination holds the earlier run or a complete new one."""
    sc = _scenario(tmp_path, "long.yaml", duration=2000.0)
    out = tmp_path / "X"
    earlier = _finished_run(tmp_path, out, _scenario(tmp_path, duration=1.0))
    for attempt in range(4):
        proc = subprocess.Popen(_usvx("run", sc, "--out", out, "--no-plots", "-q"), cwd=tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for("the loop is about to start", lambda: list(tmp_path.glob(".X.tmp-*/scenario.resolved.yaml")), proc)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.15)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130 and "Traceback" not in err, err
        now = _snapshot(out)
        if now != earlier:  # replaced: then by a complete stopped run
            assert {"metrics.json", "timeseries.parquet", "scenario.resolved.yaml"} <= set(now), sorted(now)
            m = json.loads(now["metrics.json"])
            assert m["completed"] is False and m["error"].startswith("interrupted")
            earlier = now
        assert _hidden(tmp_path) == [], err


def test_a_folder_with_a_resolved_scenario_and_a_users_file_is_refused(tmp_path):
    sc = _scenario(tmp_path, duration=1.0)
    out = tmp_path / "X"
    _finished_run(tmp_path, out, sc)
    (out / "notes.ipynb").write_text("{}")
    (out / "plots").mkdir()
    (out / "plots" / "mine.txt").write_text("keep")
    before = _snapshot(out)
    res = subprocess.run(_usvx("run", sc, "--out", out, "--no-plots", "-q"), cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert "notes.ipynb" in res.stderr and "plots/mine.txt" in res.stderr and "--force" in res.stderr
    assert _snapshot(out) == before


def test_a_second_run_on_the_same_destination_is_refused_naming_the_first(tmp_path):
    out = tmp_path / "X"
    first = subprocess.Popen(_usvx("run", _scenario(tmp_path, "long.yaml", duration=2000.0), "--out", out,
                                   "--no-plots", "-q"), cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        wait_for("the first run holds the destination", lambda: list(tmp_path.glob(".X.tmp-*/scenario.resolved.yaml")),
                 first)
        res = subprocess.run(_usvx("run", _scenario(tmp_path, duration=1.0), "--out", out, "--no-plots", "-q"),
                             cwd=tmp_path, capture_output=True, text=True)
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip() == (f"error: --out: {out}: another usvx run (PID {first.pid}) is writing to it; "
                                      "wait until it ends, or use --wait")
        assert first.poll() is None and not out.exists()
    finally:
        first.kill()  # kill -9: its hidden folder and lock file stay behind ...
        first.wait()
    assert _hidden(tmp_path)
    res = subprocess.run(_usvx("run", _scenario(tmp_path, duration=1.0), "--out", out, "--no-plots", "-q"),
                         cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"left by a stopped run (PID {first.pid})" in res.stderr  # ... and the next run tidies them, saying so
    assert _hidden(tmp_path) == [] and (out / "metrics.json").is_file()


@pytest.mark.parametrize("command", ["export-fmu", "export-controller"])
def test_an_export_never_replaces_its_scenario_file_or_a_file_that_is_not_an_fmu(tmp_path, command):
    sc = _scenario(tmp_path, duration=1.0)
    text = sc.read_text()
    res = subprocess.run(_usvx(command, sc, "--out", sc), cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 2 and "is the scenario file" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert sc.read_text() == text
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    res = subprocess.run(_usvx(command, sc, "--out", notes), cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 2 and "is not an FMU" in res.stderr, res.stderr
    assert notes.read_text() == "mine"


def test_calibrate_and_identify_never_write_over_their_scenario(tmp_path):
    sc = _scenario(tmp_path, duration=1.0)
    text = sc.read_text()
    for args in (["calibrate", sc, "--out", sc], ["identify", sc, "--out", sc]):
        res = subprocess.run(_usvx(*args), cwd=tmp_path, capture_output=True, text=True)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        assert sc.read_text() == text


def test_a_sweep_task_writes_nothing_and_returns_its_run_folder(tmp_path, monkeypatch):
    """Workers never write into OUT (wherever they run, and however late a cancelled one ends):
    the driver alone writes, from what the task returns."""
    from usvx.spec.loader import load_model
    from usvx.spec.scenario import Scenario
    from usvx.sweep.execute import run_point

    monkeypatch.chdir(tmp_path)
    sc = load_model(_scenario(tmp_path, duration=1.0), Scenario)
    before = sorted(tmp_path.rglob("*"))
    result = run_point({"id": "p0", "scenario": sc.model_dump(mode="json"), "keep_runs": True})
    assert result["status"] == "ok" and sorted(tmp_path.rglob("*")) == before
    assert set(result["files"]) == {"scenario.resolved.yaml", "timeseries.parquet", "metrics.json"}
    written = json.loads(result["files"]["metrics.json"])
    assert written.pop("provenance")["usvx"]  # metrics.json adds where it came from (usvx.io.provenance)
    assert written == json.loads(json.dumps(result["metrics"]))


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129), (signal.SIGINT, 130)])
def test_every_stop_signal_keeps_the_partial_run_marked_with_the_signal(tmp_path, sig, code):
    """What timeout, systemd, Slurm and a closed terminal send ends a run the way Ctrl-C does: the
    partial run in place, marked stopped with its signal, and each sample equal to an uninterrupted
    run's (the same samples run without a signal) to 1e-12."""
    from usvx import experiment
    from usvx.spec.loader import load_model
    from usvx.spec.scenario import Scenario

    sc = _scenario(tmp_path, "long.yaml", duration=2000.0)
    out = tmp_path / "X"
    marker = tmp_path / "in-the-loop"
    proc = subprocess.Popen(usvx_marking_loop(marker, LOOP_SAMPLE) + [str(a) for a in ("run", sc, "--out", out,
                                                                                      "--no-plots", "-q")],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # into the loop: the loop creates the marker as it starts sample LOOP_SAMPLE (not a fixed sleep,
        # after which the signal once could land before the loop, leaving nothing to check)
        wait_for(f"the run reached sample {LOOP_SAMPLE} of its loop", marker.exists, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code and "Traceback" not in err, err
    assert _hidden(tmp_path) == []
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and m["stopped_by"] == signal.Signals(sig).name, m
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert ts.qp_status.iloc[-1] == "end" and m["steps"] == len(ts) - 1
    assert LOOP_SAMPLE + 1 < len(ts) < 20001
    short = load_model(sc, Scenario)
    short.simulation.duration = (len(ts) - 1) * short.mpc.dt
    quiet = experiment.run(experiment.build(short)).timeseries
    assert len(quiet) == len(ts)
    for col in ("x", "y", "psi", "u", "v", "r"):  # u, v, r: NaN in the final row of both
        np.testing.assert_allclose(ts[col].to_numpy(), quiet[col].to_numpy(), rtol=0, atol=1e-12, err_msg=col)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_stop_sent_to_the_process_group_leaves_the_isolated_fmu_child_to_usvx(tmp_path, sig, code):
    """`timeout`, systemd, Slurm and a terminal's Ctrl-C signal the whole process group: the isolated
    FMU child (plant.isolation: process) ignores the stop signals and usvx ends the run as for a stop
    sent to it alone: exit 128 + n, the partial run in place marked with the signal, no crash of the
    FMU reported, nothing left in TMPDIR. The signal is sent once the child has stepped past t = 1 s
    (its progress file says so)."""
    import shutil

    import yaml

    from conftest import ROOT
    from usvx.export.plant import export_fmu
    from usvx.spec.loader import load_model
    from usvx.spec.scenario import Scenario

    if shutil.which("gcc") is None:
        pytest.skip("gcc is not on PATH: usvx's exported FMU is compiled from C")
    fmu = export_fmu(load_model(ROOT / "scenarios" / "paper.yaml", Scenario), tmp_path / "plant.fmu", fmi_version=2)
    data = yaml.safe_load((ROOT / "scenarios" / "paper_fmu.yaml").read_text())
    data.update(name="long", simulation={"duration": 2000.0})
    data["plant"]["fmu"] = str(fmu)
    sc = tmp_path / "long.yaml"
    sc.write_text(yaml.safe_dump(data, sort_keys=False))
    scratch, out = tmp_path / "tmp", tmp_path / "X"
    scratch.mkdir()
    proc = subprocess.Popen(_usvx("run", sc, "--out", out, "--no-plots", "-q"), cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, TMPDIR=str(scratch)))
    try:
        wait_for("the FMU's child has stepped past t = 1 s",
                 lambda: any(np.fromfile(p, "<f8", count=1)[0] > 1.0 for p in scratch.glob("usvx-fmu-*/progress")
                             if p.stat().st_size == 8), proc, timeout=180)
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code and "Traceback" not in err and "FmuCrash" not in err, err
    assert err.strip() == f"error: interrupted; the partial timeseries and metrics are in {out}", err
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and m["stopped_by"] == signal.Signals(sig).name and m["steps"] >= 10, m
    assert list(scratch.iterdir()) == [] and _hidden(tmp_path) == []
