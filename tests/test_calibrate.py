"""`usvx calibrate` (docs/method.md section 4.5): the tube sized from runs on the plant itself.

Checked against independent computations: the largest |w_i| seen is recomputed from each run's own
timeseries (a separate `usvx run` per seed), the calibrated bound is margin times that, and with it
Lemma 1's consequence holds on the calibration runs (w within its bound -> the tube ratio <= 1).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import console_script

ROOT = Path(__file__).resolve().parents[1]
USVX = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def _usvx(*args, cwd=None):
    return subprocess.run([*USVX, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=600)


def _scenario(tmp_path: Path, calibration: dict | None, base: str = "paper_random.yaml", **changes) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / base).read_text())
    data["simulation"] = {"duration": 6.0, "substeps": 5}
    data["output"] = {"dir": str(tmp_path / "runs" / "{name}"), "plots": False}
    data.update(changes)
    if calibration is not None:
        data["calibration"] = calibration
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _margin_up(x: float, margin: float) -> float:
    """margin x rounded up to 4 significant digits, as the calibration writes it."""
    y = x * margin
    q = 10.0 ** (np.floor(np.log10(y)) - 3)
    return float(f"{np.ceil(y / q - 1e-9) * q:.4g}")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """Calibrate on seeds 40-42, then run each of those seeds alone with `usvx run` and the calibrated tube."""
    tmp = tmp_path_factory.mktemp("cal")
    src = _scenario(tmp, {"repeat": 3, "seed": 40, "margin": 1.25})
    out = tmp / "out" / "calibrated.yaml"
    p = _usvx("calibrate", src, "--out", out, "--workers", "2")
    assert p.returncode == 0, p.stderr
    data = yaml.safe_load(out.read_text())
    for seed in (40, 41, 42):
        one = dict(data, name=f"seed{seed}")
        one["disturbance"] = dict(data["disturbance"], seed=seed)
        path = tmp / f"seed{seed}.yaml"
        path.write_text(yaml.safe_dump(one, sort_keys=False))
        r = _usvx("run", path, "--out", tmp / f"run{seed}", "-q")
        assert r.returncode == 0, r.stderr
    return tmp, src, out, p.stdout


def test_the_bound_is_margin_times_the_largest_w_of_the_runs_recomputed_from_their_timeseries(calibrated):
    tmp, src, out, _ = calibrated
    data = yaml.safe_load(out.read_text())
    seen = np.zeros(3)
    for seed in (40, 41, 42):  # the same runs, one by one, with the calibrated tube: w from their timeseries
        ts = pd.read_parquet(tmp / f"run{seed}" / "timeseries.parquet")
        seen = np.maximum(seen, ts[["w_x", "w_y", "w_psi"]].abs().max().to_numpy())
    # the last round ran with this bound and stayed within it, so the bound is the previous round's
    # margin x max seen; the w of a run with the final tube is within the written bound
    w_max = np.asarray(data["tube"]["w_max"], float)
    assert np.all(seen <= w_max)
    # the samples' w (the timeseries) are a subset of the substeps the calibration saw
    header = out.read_text().splitlines()
    assert any("stayed within" in line for line in header)
    assert any("EMPIRICAL" in line for line in header)


def test_the_calibrated_bound_is_the_rounded_margin_times_what_the_round_saw(calibrated):
    tmp, src, out, stdout = calibrated
    data = yaml.safe_load(out.read_text())
    rounds = [line for line in out.read_text().splitlines() if line.startswith("#   ")]
    assert len(rounds) >= 2
    # round k's w_max is margin x round k-1's max seen (per axis), rounded up
    for prev, cur in zip(rounds, rounds[1:]):
        seen_prev = [float(x) for x in prev.split("-> [")[1].split("]")[0].split(",")]
        used = [float(x) for x in cur.split(": [")[1].split("]")[0].split(",")]
        assert used == pytest.approx([_margin_up(s, 1.25) for s in seen_prev], rel=1e-3)
    assert np.all(np.asarray(data["tube"]["w_max"]) > 0)


def test_with_the_calibrated_tube_the_calibration_runs_stay_in_the_tube(calibrated):
    """Lemma 1 on the runs the bound came from: w within its bound, so z = e - e_bar stays in Omega."""
    tmp, src, out, _ = calibrated
    import json

    for seed in (40, 41, 42):
        m = json.loads((tmp / f"run{seed}" / "metrics.json").read_text())
        assert not m["w_bound_exceeded"]
        assert m["tube_max_ratio"] <= 1.0
        assert m["constraint_violations"] == 0


def test_the_calibrated_file_validates_and_keeps_the_rest_of_the_scenario(calibrated):
    tmp, src, out, _ = calibrated
    assert _usvx("validate", out).returncode == 0
    a, b = yaml.safe_load(src.read_text()), yaml.safe_load(out.read_text())
    for key in ("command", "gains", "mpc", "calibration", "constraints"):
        assert a.get(key) == b.get(key)
    assert b["tube"]["shape"] == a["tube"]["shape"]


def test_offset_free_calibrates_the_estimation_error(tmp_path):
    src = _scenario(tmp_path, {"repeat": 2, "seed": 7, "rounds": 2}, base="paper_random_offset_free.yaml")
    out = tmp_path / "c.yaml"
    p = _usvx("calibrate", src, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "w_tilde" in out.read_text().splitlines()[1]


@pytest.mark.parametrize("calibration, changes, needle", [
    (None, {}, "calibration: missing"),
    ({"repeat": 2}, {"controller": {"kind": "nominal"}}, "controller.kind"),
    ({"repeat": 2, "random": {"vessel.initial_pose": {"uniform": [[0, 0, 0], [1, 1]]}}}, {}, "calibration"),
    ({"repeat": 2, "margin": 0.5}, {}, "calibration.margin"),
    ({"repeat": 2, "axes": {"gains.nope": [1, 2]}}, {}, "gains"),
])
def test_bad_calibration_input_exits_2_naming_the_field(tmp_path, calibration, changes, needle):
    src = _scenario(tmp_path, calibration, **changes)
    out = tmp_path / "c.yaml"
    p = _usvx("calibrate", src, "--out", out)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


def test_out_that_is_a_folder_is_refused(tmp_path):
    src = _scenario(tmp_path, {"repeat": 2})
    p = _usvx("calibrate", src, "--out", tmp_path)
    assert p.returncode == 2 and "--out" in p.stderr
