"""Tests of `usvx sweep` and `usvx report`: grid expansion, invalid grids, local vs Dask execution,
resume after a real Ctrl-C / SIGKILL, stale results, failing points, the report command and the
Monte-Carlo robustness summary.

Grid expansion is tested in-process (usvx.sweep.grid); everything else runs the console script as a
user does (a subprocess). Sweeps run on short copies of scenarios/paper.yaml and paper_random.yaml
(written into tmp folders; a sweep's base path is relative to the sweep file).

Dask runs on a real cluster: the one at $USVX_DASK_SCHEDULER if set (CI starts `dask scheduler` and
two `dask worker` processes), else one started here on 127.0.0.1 (scheduler + 2 workers) and torn down
at the end of the module.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from usvx import __version__ as USVX_VERSION
import yaml

from usvx.spec.loader import InputError
from usvx.spec.scenario import Scenario
from usvx.sweep import grid, report
from usvx.spec.sweep import Arange, Linspace, SweepFile
from conftest import console_script, need_module

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
PAPER = SCENARIOS / "paper.yaml"
PAPER_RANDOM = SCENARIOS / "paper_random.yaml"

# summary columns that depend on timing only (ignored when comparing two runs of the same sweep)
TIMING = re.compile(r"^(wall_time_s|solve_time_us_.*|worker_pid)$")

LAMBDAS = [[-0.5, -0.5, -0.5], [-1.0, -1.0, -1.0]]
# the 12-point sweep used for resume, stale results and report: 6 Lambdas x 2 tube shapes (two axes only:
# the table's plots take ~1 s per axis, and every non-quiet run draws them)
S12_LAMBDAS = [[lam] * 3 for lam in (-0.5, -0.75, -1.0, -1.25, -1.5, -2.0)]
S12_AXES = {"gains.Lambda": S12_LAMBDAS, "tube.shape": ["ball", "box"]}
S12_DURATION = 10.0  # s: long enough that >= 3 of 12 points are saved well before the last, even on a loaded machine


# ------------------------------------------------------------------------ helpers


def _usvx() -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def _dask() -> list[str]:
    return console_script("dask", [sys.executable, "-m", "dask"])


def usvx(*args, cwd=None, timeout=180) -> subprocess.CompletedProcess:
    return subprocess.run(_usvx() + [str(a) for a in args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def _explain(res: subprocess.CompletedProcess) -> str:
    return f"exit {res.returncode}\n--- stdout\n{res.stdout[-4000:]}\n--- stderr\n{res.stderr[-4000:]}"


def write_yaml(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def write_base(folder: Path, src: Path = PAPER, name: str = "base.yaml", duration: float = 3.0, **sections) -> Path:
    """A copy of a shipped scenario with a short duration (and some sections updated)."""
    data = yaml.safe_load(src.read_text())
    data["simulation"]["duration"] = duration
    for key, value in sections.items():
        data.setdefault(key, {}).update(value)
    return write_yaml(folder / name, data)


def write_sweep(folder: Path, name: str = "sweep", base: str = "base.yaml", file: str = "sweep.yaml", **fields) -> Path:
    return write_yaml(folder / file, {"name": name, "base": base, **fields})


def resolved(path: Path = PAPER, **changes) -> dict:
    """A scenario file resolved as a sweep does (validated, dumped as plain data)."""
    data = yaml.safe_load(path.read_text())
    for key, value in changes.items():
        grid.set_path(data, key, value)
    return Scenario.model_validate(data).model_dump(mode="json")


def sweep(data: dict) -> SweepFile:
    return SweepFile.model_validate({"base": "base.yaml", **data})


def summary(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "summary.parquet")


def comparable(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in df.columns if not TIMING.match(c)]
    return df[cols].sort_values("point").reset_index(drop=True)


def assert_same_results(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Two summaries of the same sweep: identical in every column except the timing ones."""
    assert [c for c in a.columns if not TIMING.match(c)] == [c for c in b.columns if not TIMING.match(c)]
    pd.testing.assert_frame_equal(comparable(a), comparable(b), check_exact=True)


def point_files(out: Path) -> dict[str, tuple[bytes, int]]:
    """OUT/points/<id>.json -> (content, mtime in ns)."""
    return {f.stem: (f.read_bytes(), f.stat().st_mtime_ns) for f in sorted((out / "points").glob("*.json"))}


def dry_run_ids(sweep_file: Path) -> list[str]:
    return [p.id for p in grid.load(sweep_file)[1]]


# ---------------------------------------------------------------- 1. grid expansion


def test_product_order_last_axis_fastest():
    sw = sweep({"axes": {"a": [1, 2], "b": ["x", "y", "z"], "c": [True, False]}})
    got = [(c["a"], c["b"], c["c"]) for c in grid.combinations(sw)]
    expected = [(1, "x", True), (1, "x", False), (1, "y", True), (1, "y", False), (1, "z", True), (1, "z", False),
                (2, "x", True), (2, "x", False), (2, "y", True), (2, "y", False), (2, "z", True), (2, "z", False)]
    assert got == expected
    assert [list(c) for c in grid.combinations(sw)] == [["a", "b", "c"]] * 12  # axis order kept


def test_zip_pairs_values_in_order():
    sw = sweep({"combine": "zip", "axes": {"mpc.horizon": [10, 20, 30], "tube.shape": ["ball", "box", "ball"]}})
    assert grid.combinations(sw) == [{"mpc.horizon": 10, "tube.shape": "ball"}, {"mpc.horizon": 20, "tube.shape": "box"},
                                     {"mpc.horizon": 30, "tube.shape": "ball"}]


def test_linspace_includes_both_ends():
    assert Linspace(linspace=[0.5, 1.0, 3]).values() == [0.5, 0.75, 1.0]
    assert Linspace(linspace=[-2, 2, 5]).values() == [-2.0, -1.0, 0.0, 1.0, 2.0]
    assert Linspace(linspace=[1, 1, 1]).values() == [1.0]
    sw = sweep({"axes": {"tube.w_max": {"linspace": [0.125, 0.25, 3]}, "mpc.horizon": [10, 20]}})
    assert grid.combinations(sw) == [{"tube.w_max": w, "mpc.horizon": h} for w in (0.125, 0.1875, 0.25)
                                     for h in (10, 20)]


def test_arange_excludes_stop_and_keeps_ints():
    vals = Arange(arange=[10, 35, 5]).values()
    assert vals == [10, 15, 20, 25, 30]
    assert all(type(v) is int for v in vals)
    assert Arange(arange=[5, 0, -2]).values() == [5, 3, 1]
    floats = Arange(arange=[0, 1, 0.25]).values()
    assert floats == [0.0, 0.25, 0.5, 0.75] and all(type(v) is float for v in floats)
    # an int axis feeds an int field unchanged: the resolved horizons are the ints themselves
    sw = sweep({"axes": {"mpc.horizon": {"arange": [10, 25, 5]}}})
    pts = grid.expand(sw, resolved(), "s.yaml")
    assert [p.scenario["mpc"]["horizon"] for p in pts] == [10, 15, 20]
    assert [p.values for p in pts] == [{"mpc.horizon": 10}, {"mpc.horizon": 15}, {"mpc.horizon": 20}]


def test_arange_float_step_excludes_stop():
    assert Arange(arange=[0.1, 0.4, 0.1]).values() == pytest.approx([0.1, 0.2, 0.3])


def test_expand_sets_values_into_the_resolved_scenario():
    base = resolved()
    sw = sweep({"axes": {"gains.Lambda": LAMBDAS, "disturbance.amplitude.2": [0.01, 0.02]}})
    pts = grid.expand(sw, base, "s.yaml")
    assert [p.index for p in pts] == [0, 1, 2, 3]
    assert [(p.scenario["gains"]["Lambda"], p.scenario["disturbance"]["amplitude"]) for p in pts] == [
        (LAMBDAS[0], [0.1, 0.1, 0.01]), (LAMBDAS[0], [0.1, 0.1, 0.02]),
        (LAMBDAS[1], [0.1, 0.1, 0.01]), (LAMBDAS[1], [0.1, 0.1, 0.02])]
    # nothing else changes; no seed (the paper's sinusoid has no seed field, repeat 1)
    for p in pts:
        other = copy.deepcopy(p.scenario)
        other["gains"]["Lambda"] = base["gains"]["Lambda"]
        other["disturbance"]["amplitude"] = base["disturbance"]["amplitude"]
        assert other == base
        assert p.seed is None and p.repeat == 0
    assert pts[3].label() == 'gains.Lambda=[-1.0, -1.0, -1.0], disturbance.amplitude.2=0.02'
    assert base["gains"]["Lambda"] == [-0.5, -0.5, -0.5]  # the base is not modified


def test_repeat_writes_seeds_into_every_seed_field():
    base = resolved(PAPER_RANDOM)
    assert base["disturbance"]["seed"] == 0
    sw = sweep({"axes": {"mpc.horizon": [10, 20]}, "repeat": 3, "seed": 5})
    pts = grid.expand(sw, base, "s.yaml")
    assert [(p.index, p.values["mpc.horizon"], p.repeat, p.seed) for p in pts] == [
        (0, 10, 0, 5), (1, 10, 1, 6), (2, 10, 2, 7), (3, 20, 0, 5), (4, 20, 1, 6), (5, 20, 2, 7)]
    assert [p.scenario["disturbance"]["seed"] for p in pts] == [5, 6, 7, 5, 6, 7]
    assert [p.scenario["mpc"]["horizon"] for p in pts] == [10, 10, 10, 20, 20, 20]
    assert len({p.id for p in pts}) == 6
    assert pts[4].label() == "mpc.horizon=20, seed=6"


def test_repeat_writes_seeds_into_the_given_seed_fields_only():
    base = resolved(PAPER_RANDOM)
    sw = sweep({"repeat": 3, "seed": 10, "seed_fields": ["mpc.horizon"]})
    pts = grid.expand(sw, base, "s.yaml")
    assert [p.seed for p in pts] == [10, 11, 12]
    assert [p.scenario["mpc"]["horizon"] for p in pts] == [10, 11, 12]
    assert [p.scenario["disturbance"]["seed"] for p in pts] == [0, 0, 0]  # not a seed field of this sweep


def test_random_draws_are_seeded_reproducible_and_within_bounds():
    base = resolved(PAPER_RANDOM)
    lo, hi = [-0.05, -0.05, -0.02], [0.05, 0.05, 0.02]
    spec = {"axes": {"mpc.horizon": [10, 20]}, "repeat": 4, "seed": 7,
            "random": {"vessel.initial_pose": {"uniform": [lo, hi]},
                       "tube.w_max": {"uniform": [[0.1, 0.1, 0.05], [0.14, 0.14, 0.07]]}}}
    pts = grid.expand(sweep(spec), base, "s.yaml")
    again = grid.expand(sweep(spec), base, "s.yaml")
    assert [p.values for p in pts] == [p.values for p in again] and [p.id for p in pts] == [p.id for p in again]
    for p in pts:
        rng = np.random.default_rng(p.seed)  # the fields are drawn in order from the point's seed
        pose = rng.uniform(lo, hi).tolist()
        w = rng.uniform([0.1, 0.1, 0.05], [0.14, 0.14, 0.07]).tolist()
        assert p.values["vessel.initial_pose"] == pose and p.values["tube.w_max"] == w
        assert p.scenario["vessel"]["initial_pose"] == pose and p.scenario["tube"]["w_max"] == w
        assert np.all(np.asarray(lo) <= pose) and np.all(np.asarray(pose) <= hi)
        assert np.all(np.asarray([0.1, 0.1, 0.05]) <= w) and np.all(np.asarray(w) <= [0.14, 0.14, 0.07])
        assert p.scenario["disturbance"]["seed"] == p.seed
    assert [p.seed for p in pts] == [7, 8, 9, 10, 7, 8, 9, 10]
    # the same seed draws the same values in every combination; different seeds draw different ones
    assert [p.values["vessel.initial_pose"] for p in pts[:4]] == [p.values["vessel.initial_pose"] for p in pts[4:]]
    assert len({json.dumps(p.values["vessel.initial_pose"]) for p in pts[:4]}) == 4
    # another first seed, other draws
    other = grid.expand(sweep({**spec, "seed": 8}), base, "s.yaml")
    assert other[0].values == pts[1].values | {"mpc.horizon": 10}
    assert other[0].id == pts[1].id  # seed 8, horizon 10: the same resolved scenario


def test_random_without_seed_field_uses_the_seed_for_drawing_only():
    lo, hi = [-0.1, -0.1, 0.0], [0.1, 0.1, 0.1]
    pts = grid.expand(sweep({"repeat": 3, "random": {"vessel.initial_pose": {"uniform": [lo, hi]}}}), resolved(),
                      "s.yaml")
    assert [p.seed for p in pts] == [0, 1, 2]
    assert [p.scenario["vessel"]["initial_pose"] for p in pts] == [np.random.default_rng(s).uniform(lo, hi).tolist()
                                                                   for s in (0, 1, 2)]
    assert [p.label() for p in pts][0].endswith(", seed=0")


def test_random_with_scalar_bounds():
    pts = grid.expand(sweep({"repeat": 3, "random": {"tube.w_max": {"uniform": [0.1, 0.2]}}}), resolved(), "s.yaml")
    assert [p.scenario["tube"]["w_max"] for p in pts] == [float(np.random.default_rng(s).uniform(0.1, 0.2))
                                                            for s in (0, 1, 2)]


def test_point_id_is_the_hash_of_the_resolved_scenario(tmp_path):
    base = resolved()
    pts = grid.expand(sweep({"axes": {"mpc.horizon": [10, 20], "tube.shape": ["ball", "box"]}}), base, "s.yaml")
    for p in pts:
        assert p.scenario == Scenario.model_validate(p.scenario).model_dump(mode="json")  # fully resolved
        payload = {"scenario": p.scenario, "usvx": USVX_VERSION}
        assert p.id == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
        assert p.id == grid.scenario_id(p.scenario) and re.fullmatch(r"[0-9a-f]{16}", p.id)
    assert len({p.id for p in pts}) == 4
    # a point equal to the base has the base's id; the same scenario by another route has the same id
    same = grid.expand(sweep({"axes": {"mpc.horizon": [20]}}), base, "s.yaml")
    assert same[0].id == grid.scenario_id(base) == pts[2].id
    zipped = grid.expand(sweep({"combine": "zip", "axes": {"tube.shape": ["box", "ball"], "mpc.horizon": [20, 10]}}),
                         base, "other.yaml")
    assert [p.id for p in zipped] == [pts[3].id, pts[0].id]

    # on files: cosmetic changes of the base (comments, key order) keep the ids, a changed base changes all
    write_sweep(tmp_path, axes={"mpc.horizon": [10, 20], "tube.shape": ["ball", "box"]})
    shutil.copy(PAPER, tmp_path / "base.yaml")
    ids = dry_run_ids(tmp_path / "sweep.yaml")
    assert ids == [p.id for p in pts]
    data = yaml.safe_load(PAPER.read_text())
    write_yaml(tmp_path / "base.yaml", dict(reversed(list(data.items()))))
    assert dry_run_ids(tmp_path / "sweep.yaml") == ids
    data["mpc"]["horizon"] = 30  # overwritten by the axis: the resolved points do not change
    write_yaml(tmp_path / "base.yaml", data)
    assert dry_run_ids(tmp_path / "sweep.yaml") == ids
    data["simulation"]["duration"] = 19.0
    write_yaml(tmp_path / "base.yaml", data)
    changed = dry_run_ids(tmp_path / "sweep.yaml")
    assert len(set(changed)) == 4 and not set(changed) & set(ids)


def test_load_resolves_the_base_relative_to_the_sweep_file(tmp_path, monkeypatch):
    folder = tmp_path / "a" / "b"
    write_base(folder, duration=2.5)
    write_sweep(folder, axes={"mpc.horizon": [10]})
    monkeypatch.chdir(tmp_path)
    sw, pts = grid.load(Path("a/b/sweep.yaml"))
    assert sw.name == "sweep" and pts[0].scenario["simulation"]["duration"] == 2.5


def test_several_bases_run_the_grid_on_each(tmp_path):
    """base: [a, b] gives every axis combination on each base, in order, with a 'base' value."""
    write_base(tmp_path, name="a.yaml", duration=2.0)
    write_base(tmp_path, name="b.yaml", duration=3.0)
    write_sweep(tmp_path, base=["a.yaml", "b.yaml"], axes={"mpc.horizon": [10, 20], "tube.shape": ["ball", "box"]})
    sw, pts = grid.load(tmp_path / "sweep.yaml")
    assert sw.axis_names() == ["base", "mpc.horizon", "tube.shape"]
    assert [p.index for p in pts] == list(range(8))
    assert [(p.values["base"], p.values["mpc.horizon"], p.values["tube.shape"]) for p in pts] == [
        (b, h, t) for b in ("a.yaml", "b.yaml") for h in (10, 20) for t in ("ball", "box")]
    assert [p.scenario["simulation"]["duration"] for p in pts] == [2.0] * 4 + [3.0] * 4
    assert len({p.id for p in pts}) == 8


def test_axis_over_a_seed_field_is_kept():
    pts = grid.expand(sweep({"axes": {"disturbance.seed": [1, 2, 3]}}), resolved(PAPER_RANDOM), "s.yaml")
    assert [p.scenario["disturbance"]["seed"] for p in pts] == [1, 2, 3]
    assert len({p.id for p in pts}) == 3


def test_set_path():
    data = {"a": {"b": [1, 2, {"c": 3}]}, "v": 5}
    grid.set_path(data, "a.b.0", 10)
    grid.set_path(data, "a.b.2.c", 30)
    grid.set_path(data, "a.new", 1)  # unknown leaf keys are left to the scenario's validation
    assert data == {"a": {"b": [10, 2, {"c": 30}], "new": 1}, "v": 5}
    with pytest.raises(KeyError, match=r"x: no such field \(allowed: a, v\)"):
        grid.set_path(data, "x.y", 1)
    with pytest.raises(KeyError, match=r"a\.b\.3: expected a list index below 3"):
        grid.set_path(data, "a.b.3", 1)
    with pytest.raises(KeyError, match=r"a\.b\.z: expected a list index below 3"):
        grid.set_path(data, "a.b.z.c", 1)
    with pytest.raises(KeyError, match=r"v\.w: v is a value, not a section"):
        grid.set_path(data, "v.w", 1)


# ------------------------------------------------------------------- 2. invalid grids


@pytest.mark.parametrize("spec, message", [
    ({}, "a sweep needs axes, repeat > 1 or random fields"),
    ({"axes": {"mpc.horizon": []}}, "axes.mpc.horizon: no values"),
    ({"axes": {"tube.w_max": {"linspace": [0.1, 0.2, 0]}}}, "linspace: num must be >= 1"),
    ({"axes": {"mpc.horizon": {"arange": [10, 20, 0]}}}, "arange: step must be non-zero"),
    ({"axes": {"mpc.horizon": {"arange": [20, 10, 5]}}}, "arange: step must be non-zero and point from start"),
    ({"combine": "zip", "axes": {"mpc.horizon": [10, 20, 30], "tube.shape": ["ball", "box"]}},
     "zip needs axes of equal length, got {'mpc.horizon': 3, 'tube.shape': 2}"),
    ({"axis": {"mpc.horizon": [10]}}, "axis"),  # a misspelt key
])
def test_invalid_sweep_files(spec, message):
    with pytest.raises(Exception, match=re.escape(message)):
        sweep(spec)


def test_cli_lists_every_invalid_point_and_runs_nothing(tmp_path):
    write_base(tmp_path)
    f = write_sweep(tmp_path, axes={"mpc.horizon": [0, 20, -1], "tube.shape": ["ball", "box"]})
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert res.stdout == ""
    err = res.stderr
    assert err.startswith("error: 4 of 6 points are invalid; nothing was run:")
    for i, h, shape in [(0, 0, "ball"), (1, 0, "box"), (4, -1, "ball"), (5, -1, "box")]:
        lines = [ln for ln in err.splitlines() if f'point {i} (mpc.horizon={h}, tube.shape="{shape}")' in ln]
        assert len(lines) == 1, err
        assert lines[0].endswith(f"mpc.horizon: Input should be greater than or equal to 1 (got {h})"), err
        assert str(f) in lines[0]
    for i in (2, 3):  # the valid points are not listed
        assert f"point {i} (" not in err
    assert not out.exists()


def test_cli_reports_every_error_of_every_point(tmp_path):
    """An unknown field and a bad value in the same point: both are listed, for every point."""
    write_base(tmp_path)
    f = write_sweep(tmp_path, axes={"mpc.horizon": [0, 20, -1], "gains.nope": [1]})
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    err = res.stderr.splitlines()
    assert err[0] == "error: 3 of 3 points are invalid; nothing was run:"
    for i, h in [(0, 0), (1, 20), (2, -1)]:
        lines = [ln for ln in err if f"point {i} (mpc.horizon={h}, gains.nope=1)" in ln]
        assert any("gains.nope: unknown field (allowed: Lambda, Q, R, P, terminal_level)" in ln for ln in lines), err
        bad_h = [ln for ln in lines if "mpc.horizon: Input should be greater than or equal to 1" in ln]
        assert len(bad_h) == (0 if h == 20 else 1), err
    assert not out.exists()


def test_cli_unknown_paths(tmp_path):
    write_base(tmp_path)
    f = write_sweep(tmp_path, combine="zip", axes={"nosuch.thing": [1, 2]})
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    lines = res.stderr.splitlines()
    assert lines[0] == "error: 2 of 2 points are invalid; nothing was run:"
    line = _line_of(f, "nosuch.thing")
    assert lines[1].startswith(f"point 0 (nosuch.thing=1): {f}:{line}: nosuch: no such field (allowed: name, description, "
                               "vessel")
    assert lines[2].startswith(f"point 1 (nosuch.thing=2): {f}:{line}: nosuch: no such field")
    f = write_sweep(tmp_path, axes={"disturbance.amplitude.3": [0.1]})
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2 and "point 0 (disturbance.amplitude.3=0.1)" in res.stderr
    assert "disturbance.amplitude.3: expected a list index below 3" in res.stderr
    assert not (tmp_path / "OUT").exists()


def _line_of(path, key: str) -> int:
    """The 1-based line of the sweep file that holds `key:`."""
    return next(i for i, text in enumerate(Path(path).read_text().splitlines(), 1) if text.strip().startswith(f"{key}:")
                or text.strip().startswith(f"'{key}':") or text.strip().startswith(f'"{key}":'))


def test_cli_point_errors_name_the_line_of_the_axis_at_fault(tmp_path):
    """An axis over a field the scenario does not have, at the top level (no dotted path to name it) or
    below: every point's error names the sweep file, the axis's line and the field."""
    write_base(tmp_path)
    f = write_sweep(tmp_path, axes={"mpc.horizon": [10, 20], "extra": [1, 2]})
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    lines = res.stderr.splitlines()
    assert lines[0] == "error: 4 of 4 points are invalid; nothing was run:"
    line = _line_of(f, "extra")
    for text in lines[1:]:
        assert f"{f}:{line}: extra: unknown field (allowed: name, description" in text, res.stderr
    f = write_sweep(tmp_path, axes={"mpc.horizon": [0, 20]})  # a bad value from an axis: that axis's line
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2 and f"{f}:{_line_of(f, 'mpc.horizon')}: mpc.horizon: Input should be" in res.stderr
    assert not (tmp_path / "OUT").exists()


def test_cli_zip_of_unequal_lengths(tmp_path):
    write_base(tmp_path)
    f = write_sweep(tmp_path, combine="zip", axes={"mpc.horizon": [10, 20, 30], "tube.shape": ["ball", "box"]})
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert "combine: zip needs axes of equal length, got {'mpc.horizon': 3, 'tube.shape': 2}" in res.stderr
    assert res.stderr.startswith(f"error: {f}")
    assert not (tmp_path / "OUT").exists()


def test_cli_repeat_without_seed_field_or_random(tmp_path):
    write_base(tmp_path)  # the paper's sinusoid disturbance: no seed field
    f = write_sweep(tmp_path, axes={"mpc.horizon": [10, 20]}, repeat=3)
    res = usvx("sweep", f, "--out", tmp_path / "OUT", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert res.stderr.strip() == (f"error: {f}: repeat: 3 would run identical copies: the base scenario has no "
                                  "'seed' field (e.g. a random disturbance) and the sweep draws no random fields")
    assert not (tmp_path / "OUT").exists()
    # an empty seed_fields list on a seeded base is the same mistake
    write_base(tmp_path, PAPER_RANDOM)
    write_sweep(tmp_path, repeat=2, seed_fields=[])
    with pytest.raises(InputError, match="repeat: 2 would run identical copies"):
        grid.load(f)


def test_cli_dry_run_lists_points_and_runs_nothing(tmp_path):
    write_base(tmp_path, PAPER_RANDOM)
    f = write_sweep(tmp_path, axes={"mpc.horizon": [10, 20], "tube.shape": ["ball", "box"]}, repeat=2, seed=4)
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, "--dry-run", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    ids = dry_run_ids(f)
    labels = [f'mpc.horizon={h}, tube.shape="{s}", seed={seed}'
              for h in (10, 20) for s in ("ball", "box") for seed in (4, 5)]
    assert res.stdout.splitlines() == [f"{i:>5}  {pid}  {lab}" for i, (pid, lab) in enumerate(zip(ids, labels))] + [
        "8 points"]
    assert len(set(ids)) == 8
    assert not out.exists() and not (tmp_path / "runs").exists()


# ----------------------------------------------------------- shared sweep outputs


def s12_folder(folder: Path) -> Path:
    write_base(folder, duration=S12_DURATION)
    return write_sweep(folder, name="s12", axes=S12_AXES)


@pytest.fixture(scope="module")
def s12_reference(tmp_path_factory):
    """The 12-point sweep, run uninterrupted: (sweep file, OUT, stdout)."""
    folder = tmp_path_factory.mktemp("s12_ref")
    f = s12_folder(folder)
    out = folder / "OUT"
    res = usvx("sweep", f, "--out", out, "--workers", "2", cwd=folder)
    assert res.returncode == 0, _explain(res)
    return f, out, res.stdout


def test_uninterrupted_run(s12_reference):
    f, out, stdout = s12_reference
    assert stdout.splitlines()[0] == f"s12: 12 points, 0 already done, 12 to run (2 local workers) -> {out}"
    df = summary(out)
    assert list(df.point) == list(range(12))
    assert list(df.id) == dry_run_ids(f)
    assert set(df.status) == {"ok"} and df.error.isna().all()
    assert list(df["gains.Lambda"]) == [json.dumps(lam) for lam in S12_LAMBDAS for _ in range(2)]
    assert list(df["tube.shape"]) == ["ball", "box"] * 6
    assert list(df.tube_size_shape) == list(df["tube.shape"])
    assert (df.duration_s == S12_DURATION).all() and (df.steps == round(S12_DURATION / 0.1)).all()
    assert np.isfinite(df.iae).all() and (df.iae > 0).all()
    # every point's file, its run folder and the manifest
    assert sorted(point_files(out)) == sorted(df.id)
    rec = json.loads((out / "points" / f"{df.id[5]}.json").read_text())
    assert rec["index"] == 5 and rec["values"] == {"gains.Lambda": [-1.0, -1.0, -1.0], "tube.shape": "box"}
    assert rec["status"] == "ok" and rec["metrics"]["iae"] == df.iae[5] and isinstance(rec["worker_pid"], int)
    assert not (out / "runs").exists()  # each point written once: its record holds its metrics
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["name"] == "s12" and manifest["axes"] == list(S12_AXES) and manifest["sort_by"] == "iae"
    assert manifest["points"] == [{"index": i, "id": pid} for i, pid in enumerate(df.id)]
    # a rerun has nothing to do and keeps every file
    before = point_files(out)
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", cwd=f.parent)
    assert res.returncode == 0 and res.stdout == "", _explain(res)
    assert point_files(out) == before


# ------------------------------------------------------------- 3. local vs Dask


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    """Stop a process started here (it leads its own process group: a nanny's worker goes too)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=15)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=15)


@pytest.fixture(scope="module")
def dask_scheduler(tmp_path_factory):
    """Address of a real Dask cluster: $USVX_DASK_SCHEDULER, else a scheduler and 2 workers on 127.0.0.1."""
    need_module("distributed", "pip install -e . (dask[distributed] is a dependency)", module_level=False)
    from distributed import Client

    address = os.environ.get("USVX_DASK_SCHEDULER")
    if address:
        yield address
        return
    work = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs, logs = [], []

    def start(args, name):
        log = open(work / f"{name}.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen(_dask() + args, cwd=work, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True,  # dask's scratch space under work, not TMPDIR
                                      env={**os.environ, "DASK_TEMPORARY_DIRECTORY": str(work)}))

    try:
        start(["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], "scheduler")
        for i in range(2):
            start(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard",
                   "--local-directory", str(work / f"worker{i}")], f"worker{i}")
        try:
            with Client(address, timeout="60s") as client:
                client.wait_for_workers(2, timeout=60)
        except Exception as err:
            text = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(work.glob("*.log")))
            pytest.fail(f"the Dask cluster at {address} did not start: {err}\n{text}")
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)
        for log in logs:
            log.close()


def test_local_and_dask_give_identical_summaries(tmp_path, dask_scheduler):
    from distributed import Client

    write_base(tmp_path)
    f = write_sweep(tmp_path, name="ld", axes={"mpc.horizon": [10, 20, 30], "tube.shape": ["ball", "box"]})
    local_out, dask_out = tmp_path / "local", tmp_path / "dask"
    local = usvx("sweep", f, "--out", local_out, "--workers", "2", "-q", cwd=tmp_path)
    assert local.returncode == 0, _explain(local)
    dask = usvx("sweep", f, "--out", dask_out, "--scheduler", dask_scheduler, "-q", cwd=tmp_path)
    assert dask.returncode == 0, _explain(dask)

    a, b = summary(local_out), summary(dask_out)
    assert len(a) == len(b) == 6 and set(a.status) == set(b.status) == {"ok"}
    assert list(a.id) == list(b.id) == dry_run_ids(f)
    assert_same_results(a, b)
    assert not a.wall_time_s.isna().any() and not b.wall_time_s.isna().any()

    # the Dask points ran in the cluster's worker processes
    with Client(dask_scheduler, timeout="30s") as client:
        worker_pids = set(client.run(os.getpid).values())
    pids = {json.loads(p.read_text())["worker_pid"] for p in (dask_out / "points").glob("*.json")}
    assert pids and pids <= worker_pids, (pids, worker_pids)
    assert sorted(point_files(dask_out)) == sorted(point_files(local_out))
    assert not (dask_out / "runs").exists() and not (local_out / "runs").exists()  # the records alone


def test_two_dask_sweeps_of_one_grid_at_once_each_keep_their_own_runs(tmp_path, dask_scheduler):
    """Both use the same point ids: each sweep's tasks have keys of their own, and the driver alone
    writes its --keep-runs folders (a shared key once sent one sweep's timeseries into the other's OUT)."""
    write_base(tmp_path)
    f = write_sweep(tmp_path, name="two", axes={"mpc.horizon": [10, 12, 14, 16]})
    outs = [tmp_path / "A", tmp_path / "B"]
    procs = [subprocess.Popen(_usvx() + ["sweep", str(f), "--out", str(o), "--scheduler", dask_scheduler, "-q",
                                         "--keep-runs"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for o in outs]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    ids = dry_run_ids(f)
    for o in outs:
        assert sorted(x.name for x in (o / "runs").iterdir()) == sorted(ids)
        for pid in ids:
            run = o / "runs" / pid
            assert {"timeseries.parquet", "metrics.json", "scenario.resolved.yaml"} <= {x.name for x in run.iterdir()}
            ts = pd.read_parquet(run / "timeseries.parquet")
            assert ts.qp_status.iloc[-1] == "end"
    assert_same_results(summary(outs[0]), summary(outs[1]))


# ------------------------------------------------------------ 4. resume after a signal


def _interrupt(tmp_path: Path, sig: int) -> tuple[Path, Path, list[str], subprocess.Popen, str, str]:
    """Start the 12-point sweep with one worker, wait for >= 3 finished points, send `sig`."""
    f = s12_folder(tmp_path)
    out = tmp_path / "OUT"
    cmd = _usvx() + ["sweep", str(f), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "points").glob("*.json"))) < 3:
            if proc.poll() is not None:
                o, e = proc.communicate()
                pytest.fail(f"the sweep ended before 3 points were saved: exit {proc.returncode}\n{o}\n{e}")
            assert time.monotonic() < deadline, "no 3 points after 120 s"
            time.sleep(0.01)
        os.killpg(proc.pid, sig)  # Ctrl-C (SIGINT) reaches the whole foreground process group, so does kill -9 here
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            _stop(proc)
    return f, out, cmd, proc, stdout, stderr


def _group_gone(pgid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def _resume_and_check(f, out, cmd, s12_reference):
    done = point_files(out)
    assert 3 <= len(done) < 12, f"the interrupt came too late: {len(done)} points done"
    assert all(json.loads(content)["status"] == "ok" for content, _ in done.values())
    old_pids = {pid: json.loads(content)["worker_pid"] for pid, (content, _) in done.items()}
    time.sleep(0.05)  # a rewritten file would have a later mtime

    res = subprocess.run(cmd, cwd=f.parent, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, _explain(res)
    k = len(done)
    assert res.stdout.splitlines()[0] == f"s12: 12 points, {k} already done, {12 - k} to run (1 local workers) -> {out}"
    assert f"{12 - k}/{12 - k} done" in res.stdout

    df = summary(out)
    assert list(df.point) == list(range(12)) and set(df.status) == {"ok"}
    after = point_files(out)
    assert sorted(after) == sorted(df.id)
    for pid, (content, mtime) in done.items():  # finished points were not recomputed
        assert after[pid] == (content, mtime), f"point {pid} was rewritten"
        assert json.loads(after[pid][0])["worker_pid"] == old_pids[pid]
    new_pids = {json.loads(after[pid][0])["worker_pid"] for pid in after if pid not in done}
    assert len(new_pids) == 1 and not new_pids & set(old_pids.values())  # the rerun's single worker

    _, ref_out, _ = s12_reference
    assert_same_results(df, summary(ref_out))


def test_resume_after_ctrl_c(tmp_path, s12_reference):
    f, out, cmd, proc, stdout, stderr = _interrupt(tmp_path, signal.SIGINT)
    assert proc.returncode == 130, f"exit {proc.returncode}\n{stdout}\n{stderr}"
    assert _group_gone(proc.pid), "worker processes survived Ctrl-C"
    k = len(point_files(out))
    assert (f"error: the sweep stopped (interrupted); {k} of 12 points are saved in {out}; "
            "run the same command again to finish it") in stderr
    # the partial summary and table hold the finished points
    part = summary(out)
    assert len(part) == k and set(part.status) == {"ok"} and set(part.id) == set(point_files(out))
    assert f"{k} points: {k} ok, 0 failed" in stdout
    _resume_and_check(f, out, cmd, s12_reference)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_resume_after_sigterm_or_sighup(tmp_path, s12_reference, sig, code):
    """What timeout, a batch system or a closed terminal sends stops a sweep as Ctrl-C does: no more
    points, the workers killed and reaped, the finished points kept, the plots left to `usvx report`."""
    f, out, cmd, proc, stdout, stderr = _interrupt(tmp_path, sig)
    assert proc.returncode == code, f"exit {proc.returncode}\n{stdout}\n{stderr}"
    assert _group_gone(proc.pid), "worker processes survived the signal"
    k = len(point_files(out))
    assert f"error: the sweep stopped (stopped by {signal.Signals(sig).name}); {k} of 12 points are saved" in stderr
    assert not (out / "plots").exists() and len(summary(out)) == k
    _resume_and_check(f, out, cmd, s12_reference)


def test_resume_after_sigkill(tmp_path, s12_reference):
    f, out, cmd, proc, stdout, stderr = _interrupt(tmp_path, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.parquet").exists()  # killed before it was written
    _resume_and_check(f, out, cmd, s12_reference)


# ------------------------------------------------------- 5. a changed base is not stale


def test_changed_base_recomputes_every_point(tmp_path, s12_reference):
    ref_file, ref_out, _ = s12_reference
    f = s12_folder(tmp_path)
    out = tmp_path / "OUT"
    shutil.copytree(ref_out, out)
    old_ids = list(summary(out).id)
    write_base(tmp_path, duration=3.0)

    res = usvx("sweep", f, "--out", out, "--workers", "2", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    assert res.stdout.splitlines()[0] == f"s12: 12 points, 0 already done, 12 to run (2 local workers) -> {out}"
    df = summary(out)
    new_ids = dry_run_ids(f)
    assert list(df.id) == new_ids and len(set(new_ids)) == 12 and not set(new_ids) & set(old_ids)
    assert list(df.point) == list(range(12)) and set(df.status) == {"ok"}
    assert (df.duration_s == 3.0).all() and (df.steps == 30).all()
    assert json.loads((out / "sweep.json").read_text())["points"] == [{"index": i, "id": p} for i, p in enumerate(new_ids)]
    assert "12 points: 12 ok, 0 failed" in res.stdout

    # back to the old base: the old results are found again, nothing runs, the summary is the old one
    write_base(tmp_path, duration=S12_DURATION)
    files = point_files(out)
    assert len(files) == 24  # the old points' files stay (unused while the base differs)
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    assert point_files(out) == files  # nothing ran
    assert_same_results(summary(out), summary(ref_out))
    assert list(summary(out).wall_time_s) == list(summary(ref_out).wall_time_s)  # the very same records


# --------------------------------------------------------------- 6. a failing point


def test_failing_point_is_reported_and_the_others_complete(tmp_path):
    write_base(tmp_path)
    f = write_sweep(tmp_path, name="fail", axes={"tube.w_max": [0.15, 5.0], "mpc.horizon": [10, 20]})
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, "--workers", "2", cwd=tmp_path)
    assert res.returncode == 1, _explain(res)
    assert res.stderr.strip().splitlines()[-1] == f"error: 2 of 4 points failed (points 2, 3); their errors: usvx report {out}"

    df = summary(out)
    assert list(df.point) == [0, 1, 2, 3]
    assert list(df.status) == ["ok", "ok", "failed", "failed"]
    assert list(df["tube.w_max"]) == [0.15, 0.15, 5.0, 5.0]
    assert df.error[:2].isna().all()
    for err in df.error[2:]:
        assert err.startswith("tube.w_max: the tube (half-widths [10.0, 10.0, 10.0]) does not fit inside "
                              "constraints.error_max [2.5, 2.5, 1.2]"), err
    assert np.isfinite(df.iae[:2]).all() and df.iae[2:].isna().all()
    assert (df.steps[:2] == 30).all()
    # the table names the failures; failed points have a point file but no run folder
    assert "4 points: 2 ok, 2 failed" in res.stdout
    assert "failed points:\n  point 2: tube.w_max: the tube" in res.stdout
    assert "\n  point 3: tube.w_max: the tube" in res.stdout
    recs = {json.loads(c)["index"]: json.loads(c) for c, _ in point_files(out).values()}
    assert sorted(recs) == [0, 1, 2, 3]
    assert recs[2]["status"] == "failed" and recs[2]["metrics"] is None
    assert not (out / "runs").exists() and recs[0]["metrics"]["completed"] is True

    # a rerun keeps the failures (exit 1 again, nothing runs); --retry-failed runs only them again
    files = point_files(out)
    time.sleep(0.05)
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", cwd=tmp_path)
    assert res.returncode == 1 and res.stderr.strip() == \
        f"error: 2 of 4 points failed (points 2, 3); their errors: usvx report {out}", _explain(res)
    assert point_files(out) == files
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", "--retry-failed", cwd=tmp_path)
    assert res.returncode == 1, _explain(res)
    after = point_files(out)
    assert [after[pid] == files[pid] for pid in df.id] == [True, True, False, False]
    assert list(summary(out).status) == ["ok", "ok", "failed", "failed"]


# -------------------------------------------------------------------- 7. usvx report


def _best_points(stdout: str, metric: str) -> list[int]:
    lines = stdout.splitlines()
    i = lines.index(f"best by {metric}:")
    rows = []
    for ln in lines[i + 2:]:
        if not ln.startswith("  ") or ln.startswith("worst by"):
            break
        rows.append(int(ln.split()[0]))
    return rows


def test_report_reprints_the_table_and_redraws_the_plots(tmp_path, s12_reference):
    _, ref_out, ref_stdout = s12_reference
    out = tmp_path / "OUT"
    shutil.copytree(ref_out, out)
    shutil.rmtree(out / "plots")
    df = summary(out)

    res = usvx("report", out)
    assert res.returncode == 0, _explain(res)
    *lines, drawn = res.stdout.rstrip("\n").splitlines()
    table = "\n".join(lines)
    assert table == report.table(df, list(S12_AXES), "iae")
    assert drawn.startswith(f"plots: 1 written to {out / 'plots'} (not drawn: ")  # one line naming the folder
    assert ref_stdout.rstrip("\n").splitlines()[-1].startswith(f"plots: 1 written to {ref_out / 'plots'}")
    assert "\n".join(ref_stdout.rstrip("\n").splitlines()[:-1]).endswith(table)  # the sweep printed the same table
    assert table.splitlines()[0].startswith("12 points: 12 ok, 0 failed; tube held in ")
    assert "best by iae:" in table and "worst by iae:" in table
    assert _best_points(table, "iae") == list(df.sort_values("iae", kind="stable").point[:5])
    header = table.splitlines()[table.splitlines().index("best by iae:") + 1].split()
    assert header == ["point", "gains.Lambda", "tube.shape", "iae", "tube_max_ratio", "constraint_violations"]
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert pngs == ["by_gains_Lambda_and_tube_shape.png"]  # two axes: the one chart of both
    for p in (out / "plots").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10000

    # --sort-by ranks by another metric
    res = usvx("report", out, "--sort-by", "tube_max_ratio", "--no-plots")
    assert res.returncode == 0, _explain(res)
    assert "best by tube_max_ratio:" in res.stdout and "best by iae:" not in res.stdout
    by_ratio = _best_points(res.stdout, "tube_max_ratio")
    assert by_ratio == list(df.sort_values("tube_max_ratio", kind="stable").point[:5])
    assert by_ratio != _best_points(table, "iae")
    res = usvx("report", out, "--sort-by", "tube_max_ratoi", "--no-plots")  # a typo: exit 2, the close match named
    assert res.returncode == 2 and not res.stdout, _explain(res)
    assert res.stderr.strip() == (f"error: --sort-by: no column 'tube_max_ratoi' in {out / 'summary.parquet'}; "
                                  "did you mean 'tube_max_ratio'?")

    # --no-plots draws nothing
    shutil.rmtree(out / "plots")
    assert usvx("report", out, "--no-plots").returncode == 0
    assert not (out / "plots").exists()


def test_report_of_a_folder_that_is_not_a_sweep(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    half = tmp_path / "half"
    half.mkdir()
    (half / "sweep.json").write_text(json.dumps({"name": "x", "axes": [], "sort_by": "iae", "points": []}))
    for folder in (empty, half, tmp_path / "missing"):
        res = usvx("report", folder)
        assert res.returncode == 2, _explain(res)
        assert res.stderr.strip() == f"error: {folder}: not a sweep output folder (needs sweep.json and summary.parquet)"
        assert res.stdout == ""
    assert not (empty / "plots").exists()


# ---------------------------------------------------------- 8. Monte-Carlo summary


FRACTIONS = re.compile(r"^(\d+) points: (\d+) ok, (\d+) failed; tube held in (\d+) of 6 \(([\d.]+)%\) with a tube, no "
                       r"constraint violated in (\d+) of 6 \(([\d.]+)%\) ok, both in (\d+) of 6 \(([\d.]+)%\); w bound "
                       r"exceeded in (\d+)$")


def test_monte_carlo_robustness_summary(tmp_path):
    write_base(tmp_path, PAPER_RANDOM, duration=4.0)
    lo, hi = [0.05, 0.05, 0.02], [0.3, 0.3, 0.15]  # up to 2.5x the tube's w bound: some runs leave the tube
    f = write_sweep(tmp_path, name="mc", repeat=6, seed=3, sort_by="tube_max_ratio",
                    random={"disturbance.amplitude": {"uniform": [lo, hi]}})
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout == "", _explain(res)
    assert not (out / "plots").exists()

    df = summary(out)
    assert list(df.seed) == [3, 4, 5, 6, 7, 8] and list(df.repeat) == [0, 1, 2, 3, 4, 5]
    assert set(df.status) == {"ok"}
    assert list(df["disturbance.amplitude"]) == [json.dumps(np.random.default_rng(s).uniform(lo, hi).tolist())
                                                 for s in range(3, 9)]
    assert [p.scenario["disturbance"]["seed"] for p in grid.load(f)[1]] == [3, 4, 5, 6, 7, 8]

    in_tube = int((df.tube_max_ratio <= 1 + 1e-9).sum())
    no_violation = int((df.constraint_violations == 0).sum())
    both = int(((df.tube_max_ratio <= 1 + 1e-9) & (df.constraint_violations == 0)).sum())
    exceeded = int(df.w_bound_exceeded.sum())
    assert 0 < in_tube < 6, "the fixture should mix runs inside and outside the tube"
    assert report.robustness(df) == {"points": 6, "ok": 6, "failed": 0, "with_tube": 6, "in_tube": in_tube,
                                     "no_violation": no_violation, "both": both, "w_bound_exceeded": exceeded}

    rep = usvx("report", out)
    assert rep.returncode == 0, _explain(rep)
    first = rep.stdout.splitlines()[0]
    m = FRACTIONS.match(first)
    assert m, first
    assert [int(m[i]) for i in (1, 2, 3, 4, 6, 8, 10)] == [6, 6, 0, in_tube, no_violation, both, exceeded]
    assert [m[i] for i in (5, 7, 9)] == [f"{100 * n / 6:.1f}" for n in (in_tube, no_violation, both)]
    assert first == report.table(df, ["disturbance.amplitude"], "tube_max_ratio").splitlines()[0]
    # ranked by the file's sort_by, the worst point first among the worst
    assert "best by tube_max_ratio:" in rep.stdout
    worst = rep.stdout.splitlines()[rep.stdout.splitlines().index("worst by tube_max_ratio:") + 2]
    assert int(worst.split()[0]) == int(df.point[df.tube_max_ratio.idxmax()])
    # a random draw per point: no per-axis plot, the empirical CDFs instead
    assert sorted(p.name for p in (out / "plots").iterdir()) == ["montecarlo.png"]
    assert "by_disturbance_amplitude.png: each value of disturbance.amplitude is one point's random draw" in rep.stdout


# ----------------------------------------------------------- point records are written atomically
_TORN_SAVE = r"""
import resource, signal, sys
from pathlib import Path
from usvx.sweep.grid import Point
from usvx.sweep.store import Store

store = Store(Path(sys.argv[1]))
point = Point(index=0, values={"mpc.horizon": 10}, repeat=0, seed=None, scenario={}, id="p0")
store.save(point, {"status": "failed", "error": None, "metrics": None, "note": "first"})
# From here on no file of this process may grow past 200 bytes: the second record (100 kB) is
# written in part, then the write fails with EFBIG (SIGXFSZ ignored), as on a full disk.
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (200, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    store.save(point, {"status": "failed", "error": None, "metrics": None, "note": "x" * 100_000})
except OSError as err:
    print("save failed:", err.errno)
else:
    print("save succeeded")
"""


def test_a_point_record_interrupted_mid_write_leaves_the_previous_one_intact(tmp_path):
    """A save that fails halfway (the file size limit hit after 200 bytes) must leave no torn
    points/<id>.json: the earlier complete record survives and a resume reads it (a write straight
    to the final path would leave 200 bytes of the new record there, which a resume discards)."""
    import errno

    from usvx.sweep.store import Store

    proc = subprocess.run([sys.executable, "-c", _TORN_SAVE, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"save failed: {errno.EFBIG}"  # the write really failed part-way
    points = tmp_path / "points"
    assert [p.name for p in points.iterdir()] == ["p0.json"]  # nor is a temporary file left behind
    first = {"index": 0, "id": "p0", "values": {"mpc.horizon": 10}, "repeat": 0, "seed": None, "status": "failed",
             "error": None, "metrics": None, "note": "first"}
    assert json.loads((points / "p0.json").read_text()) == first
    assert Store(tmp_path).done() == {"p0": first}


def test_the_robustness_counts_only_runs_with_a_tube_and_sets_failed_points_apart():
    """Issue 23's misleading words: 'tube held' counted nominal and nmpc (no tube) and failed points."""
    df = pd.DataFrame({"status": ["ok", "ok", "ok", "ok", "failed"],
                       "controller": ["tube", "offset_free", "nominal", "nmpc", "tube"],
                       "tube_max_ratio": [0.5, 1.5, 0.2, 0.3, float("nan")],
                       "constraint_violations": [0, 0, 0, 2, 0], "w_bound_exceeded": [False, True, False, False, False]})
    r = report.robustness(df)
    assert r == {"points": 5, "ok": 4, "failed": 1, "with_tube": 2, "in_tube": 1, "no_violation": 3, "both": 1,
                 "w_bound_exceeded": 1}
    first = report.table(df.assign(point=range(5), error=None, seed=None), [], "tube_max_ratio").splitlines()[0]
    assert first == ("5 points: 4 ok, 1 failed; tube held in 1 of 2 (50.0%) with a tube, no constraint violated in "
                     "3 of 4 (75.0%) ok, both in 1 of 2 (50.0%); w bound exceeded in 1")
