"""Atomic run folders (README "Reliability"): a run writes into a fresh hidden folder next to its
destination and renames it into place when it ends, successful, failed or interrupted; an earlier
run folder is replaced as a whole, anything else is refused without --force; Ctrl-C writes the
partial timeseries and exits 130; a killed run leaves the destination as it was.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, console_script, usvx_marking_loop, wait_for
from usvx import experiment
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

PAPER = ROOT / "scenarios" / "paper.yaml"


def _usvx(*args, cwd) -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"]) + list(args)


def _scenario(tmp_path: Path, name: str = "s.yaml", **sim) -> Path:
    data = yaml.safe_load(PAPER.read_text())
    data["simulation"].update(sim)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_failed_run_replaces_an_earlier_run_as_a_whole(tmp_path, monkeypatch):
    """good run with plots into X, then a run failing mid-way into X: X holds only the new run."""
    from typer.testing import CliRunner

    from usvx import experiment
    from usvx.cli import app

    sc = _scenario(tmp_path, duration=2.0)
    out = tmp_path / "X"
    res = CliRunner().invoke(app, ["run", str(sc), "--out", str(out), "--plots", "-q"])
    assert res.exit_code == 0, res.output
    assert (out / "plots").is_dir()

    real_build = experiment.build

    def failing_build(*a, **kw):
        exp = real_build(*a, **kw)
        real_step, calls = exp.plant.step, [0]

        def step(*args):
            calls[0] += 1
            if calls[0] > 5:
                raise RuntimeError("injected plant failure")
            return real_step(*args)

        exp.plant.step = step
        return exp

    monkeypatch.setattr(experiment, "build", failing_build)
    res = CliRunner().invoke(app, ["run", str(sc), "--out", str(out), "--no-plots", "-q"])
    assert res.exit_code == 1
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "report.html", "scenario.resolved.yaml", "timeseries.parquet"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and "injected plant failure" in m["error"]
    assert len(pd.read_parquet(out / "timeseries.parquet")) == 6  # 5 samples and the final state
    assert _hidden(tmp_path) == []


def test_a_folder_that_is_not_a_run_is_refused_without_force(tmp_path):
    sc = _scenario(tmp_path, duration=1.0)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    res = subprocess.run(_usvx("run", str(sc), "--out", str(other), "--no-plots", "-q", cwd=tmp_path),
                         capture_output=True, text=True)
    assert res.returncode == 2 and "--out:" in res.stderr and "--force" in res.stderr, res.stderr
    assert (other / "notes.txt").read_text() == "keep me" and len(list(other.iterdir())) == 1
    res = subprocess.run(_usvx("run", str(sc), "--out", str(other), "--no-plots", "-q", "--force", cwd=tmp_path),
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert not (other / "notes.txt").exists() and (other / "metrics.json").is_file()


def test_an_output_path_that_is_a_file_names_its_source(tmp_path):
    sc = _scenario(tmp_path, duration=1.0)
    (tmp_path / "afile").write_text("x")
    res = subprocess.run(_usvx("run", str(sc), "--out", "afile", "-q", cwd=tmp_path), cwd=tmp_path,
                         capture_output=True, text=True)
    assert res.returncode == 2 and "--out: afile is a file" in res.stderr, res.stderr
    data = yaml.safe_load(sc.read_text())
    data["output"] = {"dir": "afile"}
    sc.write_text(yaml.safe_dump(data, sort_keys=False))
    line = next(i for i, t in enumerate(sc.read_text().splitlines(), 1) if t.strip().startswith("dir:"))
    res = subprocess.run(_usvx("run", str(sc), "-q", cwd=tmp_path), cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert f"{sc}:{line}: output.dir: afile is a file" in res.stderr and "--out" not in res.stderr, res.stderr
    assert (tmp_path / "afile").read_text() == "x"


LOOP_SAMPLE = 10  # a signal is sent once the loop has computed this many of the 20000 samples


def _start_and_wait_for_the_run(tmp_path: Path, out: Path) -> subprocess.Popen:
    """Start a long run; return once its loop has computed LOOP_SAMPLE samples (a marker file the loop
    creates, conftest.usvx_marking_loop: not a fixed sleep, which on a loaded machine can end before)."""
    sc = _scenario(tmp_path, "long.yaml", duration=2000.0)
    marker = tmp_path / "in-the-loop"
    proc = subprocess.Popen(usvx_marking_loop(marker, LOOP_SAMPLE) + ["run", str(sc), "--out", str(out),
                                                                     "--no-plots", "-q"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(f"the run reached sample {LOOP_SAMPLE} of its loop", marker.exists, proc)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc


def test_ctrl_c_writes_the_partial_run_and_exits_130(tmp_path):
    out = tmp_path / "L"
    proc = _start_and_wait_for_the_run(tmp_path, out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and m["error"].startswith("interrupted")
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert LOOP_SAMPLE + 1 < len(ts) < 20001 and ts.qp_status.iloc[-1] == "end"
    assert m["steps"] == len(ts) - 1
    # the signal never reached a solve: every status is the one of the same steps run without it (DAQP
    # itself fails at two samples of this run, t = 329.3 s and 552.8 s, and falls back)
    sc = load_model(tmp_path / "long.yaml", Scenario)
    sc.simulation.duration = (len(ts) - 1) * sc.mpc.dt
    quiet = experiment.run(experiment.build(sc)).timeseries
    assert ts.qp_status.tolist() == quiet.qp_status.tolist()
    assert np.isfinite(ts[["x", "y", "psi"]].to_numpy()).all()
    assert _hidden(tmp_path) == []


def test_a_killed_run_leaves_the_earlier_run_untouched(tmp_path):
    out = tmp_path / "K"
    sc = _scenario(tmp_path, duration=1.0)
    assert subprocess.run(_usvx("run", str(sc), "--out", str(out), "--no-plots", "-q", cwd=tmp_path),
                          cwd=tmp_path, capture_output=True).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = _start_and_wait_for_the_run(tmp_path, out)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_output_folder_that_cannot_be_written_exits_2(tmp_path):
    """A destination inside a pseudo-filesystem (procfs refuses new entries even for root)."""
    if not Path("/proc/self").is_dir():
        pytest.skip("no procfs on this system")
    sc = _scenario(tmp_path, duration=1.0)
    res = subprocess.run(_usvx("run", str(sc), "--out", "/proc/usvx-cannot-write/X", "-q", cwd=tmp_path),
                         cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: --out: cannot write to /proc/usvx-cannot-write/X") and "Traceback" not in res.stderr
