"""Sweeps against hostile input (issue 12, items 3a, 4, 5, 6, 7, 8): corrupted point records are
recomputed with one warning, a second sweep on the same OUT is refused while the first holds its
lock (a lock that dies with its holder), kill -9 of the driver leaves no worker alive, a grid over
the size limit is refused before expansion, bad ranges and names exit 2 naming the field, labels of
a YAML alias bomb stay short, and `usvx report` refuses a garbage summary or manifest.

Sweeps run on 1-2 s copies of scenarios/paper.yaml (the helpers are those of test_sweep.py).
"""
from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, strategies as st

from usvx.errors import InputError
from usvx.spec.sweep import SweepFile
from usvx.sweep import execute, grid, report
from usvx.sweep.store import Store, check_record
from test_sweep import _explain, _usvx, comparable, summary, usvx, write_base, write_sweep

HORIZONS = [10, 11, 12, 13, 14, 15, 16, 17]  # 8 points: one per kind of corrupted record


def _no_traceback(res) -> None:
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout, _explain(res)


# ------------------------------------------------------------ 4. corrupted point records

def _valid_record(out: Path) -> dict:
    return json.loads(next((out / "points").glob("*.json")).read_text())


# name -> how a valid record's file is replaced (bytes, or a function of the parsed record)
CORRUPTIONS = {
    "empty object": b"{}",
    "array": b"[]",
    "null": b"null",
    "random bytes": bytes(np.random.default_rng(12).integers(0, 256, 300, dtype=np.uint8)),
    "metrics oops": lambda r: {**r, "metrics": "oops"},
    "metrics removed": lambda r: {k: v for k, v in r.items() if k != "metrics"},
    "ok with null metrics": lambda r: {**r, "metrics": None},
    "wrong types": lambda r: {**r, "status": 1, "wall_time_s": "fast"},
    "id missing": lambda r: {k: v for k, v in r.items() if k != "id"},  # once a KeyError after every point ran
    "id not a text": lambda r: {**r, "id": 7},
    "id of another point": lambda r: {**r, "id": "p0"},
}


@pytest.mark.parametrize("kind", CORRUPTIONS)
def test_store_takes_a_corrupted_record_as_not_done(tmp_path, kind):
    good = {"index": 0, "values": {"mpc.horizon": 10}, "repeat": 0, "seed": None, "id": "p0", "status": "ok",
            "error": None, "metrics": {"completed": True, "iae": 1.5}, "wall_time_s": 0.2, "worker_pid": 7}
    points = tmp_path / "points"
    points.mkdir()
    (points / "p0.json").write_text(json.dumps(good))
    bad = CORRUPTIONS[kind]
    (points / "bad.json").write_bytes(bad if isinstance(bad, bytes) else json.dumps(bad({**good, "id": "bad"})).encode())
    store = Store(tmp_path)
    assert store.done() == {"p0": good}
    assert list(store.rejected) == [points / "bad.json"]
    line = store.rejected_message()
    assert "\n" not in line and str(points / "bad.json") in line and "p0.json" not in line


def test_check_record_accepts_what_a_point_writes():
    assert check_record({"id": "p", "status": "failed", "error": "x: boom", "metrics": None}) is None
    assert check_record({"id": "p", "status": "ok", "error": None, "metrics": {"completed": True}}) is None
    assert check_record({"id": "p", "status": "ok", "error": None, "metrics": {"completed": False}}) is not None
    assert check_record({"status": "ok", "error": None, "metrics": {"completed": True}}) == "id: missing"
    assert check_record({"id": "p", "status": "done", "error": None, "metrics": None}) == \
        "status: \"done\" is not one of ok, failed"
    assert check_record({"id": "p", "status": "failed", "error": 3, "metrics": None}).startswith("error:")
    assert check_record({"id": "p", "status": "failed", "metrics": None, "index": True}).startswith("index:")


def test_corrupted_point_files_are_recomputed_with_one_warning(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="c8", axes={"mpc.horizon": HORIZONS})
    out = tmp_path / "OUT"
    res = usvx("sweep", f, "--out", out, "--workers", "2", "-q", cwd=tmp_path)
    assert res.returncode == 0 and res.stderr == "", _explain(res)
    reference = summary(out)
    files = sorted((out / "points").glob("*.json"))
    assert len(files) == 8
    for path, (kind, bad) in zip(files, CORRUPTIONS.items()):
        rec = json.loads(path.read_text())
        path.write_bytes(bad if isinstance(bad, bytes) else json.dumps(bad(rec)).encode())
    stale = out / "points" / "0000000000000000.json"  # not a point of this grid: named, not recomputed
    stale.write_bytes(b"\x00garbage")

    res = usvx("sweep", f, "--out", out, "--workers", "2", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    _no_traceback(res)
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1, res.stderr
    assert warnings[0].startswith("warning: 9 point files are unreadable or invalid and taken as not done")
    for path in files + [stale]:
        assert str(path) in warnings[0]
    assert res.stdout.splitlines()[0].startswith("c8: 8 points, 0 already done, 8 to run")
    # every point was computed again, to the same results
    pd.testing.assert_frame_equal(comparable(summary(out)), comparable(reference), check_exact=True)
    for path in files:
        assert check_record(json.loads(path.read_text())) is None
    # the warning came once: the next run finds nothing to warn about but the stale file, and nothing to run
    stale.unlink()
    res = usvx("sweep", f, "--out", out, "-q", cwd=tmp_path)
    assert res.returncode == 0 and res.stderr == "", _explain(res)


# ------------------------------------------------------------------- 5. the lock on OUT

_HOLD_LOCK = r"""
import sys, time
from pathlib import Path
from usvx.sweep.store import Store

with Store(Path(sys.argv[1])).lock():
    print("locked", flush=True)
    time.sleep(600)
"""


def _readline(stream, timeout: float = 60.0) -> str:
    sel = selectors.DefaultSelector()
    sel.register(stream, selectors.EVENT_READ)
    ready = sel.select(timeout)
    sel.close()
    assert ready, f"no line within {timeout} s"
    return stream.readline()


def _hold_lock(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    assert _readline(proc.stdout) == "locked\n"
    return proc


def test_a_second_sweep_on_the_same_out_exits_2_naming_the_holder(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="lk", axes={"mpc.horizon": [10, 12]})
    out = tmp_path / "OUT"
    holder = _hold_lock(out)
    try:
        res = usvx("sweep", f, "--out", out, "-q", cwd=tmp_path)
        assert res.returncode == 2, _explain(res)
        assert res.stderr.strip() == (f"error: {out}: another sweep (PID {holder.pid}) is writing to this folder; "
                                      "wait until it ends, or use --wait")
        assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing else was written
    finally:
        holder.kill()  # kill -9: the kernel releases the lock with its holder
        holder.wait()
    res = usvx("sweep", f, "--out", out, "-q", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    assert list(summary(out).status) == ["ok", "ok"]


def test_wait_waits_for_the_holder(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="lk", axes={"mpc.horizon": [10]})
    out = tmp_path / "OUT"
    holder = _hold_lock(out)
    waiter = subprocess.Popen(_usvx() + ["sweep", str(f), "--out", str(out), "-q", "--wait"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _readline(waiter.stderr) == f"waiting for PID {holder.pid} to release {out / '.lock'}\n"
        assert waiter.poll() is None and not (out / "sweep.json").exists()
        holder.send_signal(signal.SIGTERM)
        holder.wait()
        stdout, stderr = waiter.communicate(timeout=120)
        assert waiter.returncode == 0, (stdout, stderr)
    finally:
        for p in (holder, waiter):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert list(summary(out).status) == ["ok"]


def test_summary_and_manifest_never_use_a_shared_temporary_name(tmp_path):
    """The temporary names of summary.parquet and sweep.json are unique to the writer: the fixed
    names an earlier version shared between processes are in the way here, and are not used."""
    for name in (".summary.parquet.tmp", ".sweep.json.tmp"):
        (tmp_path / name).mkdir()
    sw = SweepFile.model_validate({"base": "b.yaml", "axes": {"mpc.horizon": [10]}})
    Store(tmp_path).write_manifest("s.yaml", sw, [])
    df = report.summary_frame([], sw.axis_names())
    report.write_summary(tmp_path, df)
    assert json.loads((tmp_path / "sweep.json").read_text())["axes"] == ["mpc.horizon"]
    assert list(pd.read_parquet(tmp_path / "summary.parquet").columns) == list(df.columns)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".summary.parquet.tmp", ".sweep.json.tmp",
                                                          "summary.parquet", "sweep.json"]


# ------------------------------------------------------- 8. workers die with the driver


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(ppid, state, start time) of a process from /proc, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2:].split()
    return int(fields[1]), fields[0], int(fields[19])


def _children(pid: int) -> dict[int, int]:
    """The live children of pid -> their start time."""
    kids = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            s = _stat(int(entry.name))
            if s and s[0] == pid and s[1] != "Z":
                kids[int(entry.name)] = s[2]
    return kids


def _alive(pid: int, start: int) -> bool:
    s = _stat(pid)
    return s is not None and s[2] == start and s[1] != "Z"  # a zombie has ended (nobody reaped it yet)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the workers through /proc (Linux)")
def test_kill_9_of_the_driver_leaves_no_worker_alive(tmp_path):
    write_base(tmp_path, duration=2.0)
    f = write_sweep(tmp_path, name="k9", axes={"mpc.horizon": list(range(10, 22))})
    out = tmp_path / "OUT"
    driver = subprocess.Popen(_usvx() + ["sweep", str(f), "--out", str(out), "--workers", "2", "-q"], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    workers = {}
    try:
        deadline = time.monotonic() + 120
        while len(workers) < 2 or not list((out / "points").glob("*.json")):  # the workers are computing
            assert driver.poll() is None, f"the sweep ended early (exit {driver.returncode})"
            assert time.monotonic() < deadline, "no worker finished a point within 120 s"
            workers = _children(driver.pid)
            time.sleep(0.02)
        assert len(workers) == 2, workers
        driver.send_signal(signal.SIGKILL)
        driver.wait()
        deadline = time.monotonic() + 30
        while any(_alive(p, s) for p, s in workers.items()) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = [p for p, s in workers.items() if _alive(p, s)]
        assert not survivors, f"workers {survivors} outlived the driver by 30 s"
    finally:
        try:
            os.killpg(driver.pid, signal.SIGKILL)  # whatever is left of the sweep's session
        except ProcessLookupError:
            pass
    assert len(list((out / "points").glob("*.json"))) < 12  # it was killed mid-sweep


def test_the_worker_initializer_ends_a_worker_whose_driver_is_gone():
    """A driver that died between the fork and the initializer: no death signal would come, so the
    initializer ends the worker (run in a child whose 'driver' PID is not its parent)."""
    code = ("import os; from usvx.sweep.execute import die_with_parent; die_with_parent(os.getppid() + 10**6);"
            "print('still here')")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    if sys.platform.startswith("linux"):
        assert res.returncode == 1 and res.stdout == "", (res.returncode, res.stdout, res.stderr)
    else:  # a no-op elsewhere
        assert res.returncode == 0 and res.stdout == "still here\n"
    code = "import os; from usvx.sweep.execute import die_with_parent; die_with_parent(os.getppid()); print('ok')"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout == "ok\n", res.stderr


# -------------------------------------------------------------- 7. the grid's size limit


@pytest.mark.parametrize("spec, size", [
    ({"axes": {"a": [1, 2, 3], "b": {"linspace": [0, 1, 4]}}}, 12),
    ({"axes": {"a": [1, 2, 3], "b": {"arange": [0, 9, 3]}}, "combine": "zip"}, 3),
    ({"axes": {"a": {"arange": [10, 35, 5]}}, "repeat": 3, "random": {"tube.w_max": {"uniform": [0.1, 0.2]}}}, 15),
    ({"repeat": 4, "random": {"tube.w_max": {"uniform": [0.1, 0.2]}}}, 4),
    ({"axes": {"a": {"arange": [7, -8, -3]}}, "base": ["x.yaml", "y.yaml"]}, 10),
])
def test_size_is_the_number_of_points(spec, size):
    sw = SweepFile.model_validate({"base": "b.yaml", **spec})
    combos = grid.combinations(sw)
    assert sw.size() == size == len(combos) * sw.repeat * len(sw.bases)
    for ax in sw.axes.values():  # arange's count against Python's own range of the same integers
        if not isinstance(ax, list) and hasattr(ax, "arange"):
            a, b, step = map(int, ax.arange)
            assert ax.count() == len(range(a, b, step))


def _limit_message(f: Path, line: int, field: str, n: int, detail: str, limit: int = 100000) -> str:
    return (f"error: {f}:{line}: {field}: the sweep would have {n} points ({detail}), more than the limit of "
            f"{limit}; --max-points N raises the limit")


@pytest.mark.parametrize("axis, n", [({"linspace": [0.1, 0.2, 10**12]}, 10**12),
                                     ({"arange": [0, 10**12, 1]}, 10**12),
                                     ({"arange": [0, 100001, 1]}, 100001)])
def test_a_grid_over_the_limit_is_refused_before_expansion(tmp_path, axis, n):
    write_base(tmp_path)
    f = write_sweep(tmp_path, name="big", axes={"tube.w_max": axis})
    res = usvx("sweep", f, "--dry-run", cwd=tmp_path, timeout=60)  # building 1e12 values would not end in time
    assert res.returncode == 2, _explain(res)
    assert res.stderr.strip() == _limit_message(f, 4, "axes.tube.w_max", n, f"{n} (axes.tube.w_max)")
    assert res.stdout == ""


def test_the_limit_counts_axes_repeats_and_bases_and_max_points_raises_it(tmp_path):
    write_base(tmp_path, name="a.yaml")
    write_base(tmp_path, name="b.yaml", duration=2.0)
    f = write_sweep(tmp_path, name="lim", base=["a.yaml", "b.yaml"], axes={"mpc.horizon": [10, 20, 30]},
                    repeat=2, random={"tube.w_max": {"uniform": [0.1, 0.2]}})  # 2 bases x 3 x 2 = 12
    res = usvx("sweep", f, "--dry-run", "--max-points", "11", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    # the largest factor is blamed, at its line
    assert res.stderr.strip() == _limit_message(f, 6, "axes.mpc.horizon", 12,
                                                "3 (axes.mpc.horizon) x 2 (repeat) x 2 (base)", 11)
    res = usvx("sweep", f, "--dry-run", "--max-points", "12", cwd=tmp_path)
    assert res.returncode == 0, _explain(res)
    assert res.stdout.splitlines()[-1] == "12 points"
    # the default limit, exactly at the edge (counted, not expanded)
    sw = SweepFile.model_validate({"base": "b.yaml", "axes": {"a": {"arange": [0, 1000, 1]}, "b": [1] * 100}})
    assert grid.check_size(sw) == 100000
    with pytest.raises(InputError, match="100100 points"):
        grid.check_size(SweepFile.model_validate({"base": "b.yaml", "axes": {"a": {"arange": [0, 1001, 1]},
                                                                              "b": [1] * 100}}))


# ------------------------------------------------------------------- 6. bad ranges, names


def _load_error(tmp_path: Path, **fields) -> str:
    write_base(tmp_path)
    f = write_sweep(tmp_path, **fields)
    with pytest.raises(InputError) as err:
        grid.load(f)
    return str(err.value).replace(str(f), "F")


@pytest.mark.parametrize("fields, message", [
    ({"axes": {"mpc.horizon": {"arange": [10, float("inf"), 1]}}},
     "F:4: axes.mpc.horizon: arange: start, stop and step must be finite numbers (got [10, inf, 1])"),
    ({"axes": {"mpc.horizon": {"arange": [10, 20, float("nan")]}}},
     "F:4: axes.mpc.horizon: arange: start, stop and step must be finite numbers (got [10, 20, nan])"),
    ({"axes": {"mpc.horizon": {"arange": [0, 1e300, 1e-300]}}},
     "F:4: axes.mpc.horizon: arange: (stop - start) / step overflows (got [0, 1e+300, 1e-300])"),
    ({"axes": {"tube.w_max": {"linspace": [0.1, float("nan"), 3]}}},
     "F:4: axes.tube.w_max: linspace: start and stop must be finite numbers (got [0.1, nan, 3])"),
    ({"axes": {"tube.w_max": {"linspace": [0.1, 0.2, True]}}},
     "F:5: axes.tube.w_max.linspace: expected numbers, got a boolean"),
    ({"axes": {"tube.w_max": {"range": [1, 2]}}},
     "F:4: axes.tube.w_max: an axis is a list of values, {linspace: [start, stop, num]} or {arange: [start, stop, step]}"),
    ({"repeat": 2, "random": {"disturbance.amplitude": {"uniform": [[0.1, 0.2], [0.3, 0.4, 0.5]]}}},
     "F:5: random.disturbance.amplitude: uniform: low and high must have the same length (got 2 and 3)"),
    ({"repeat": 2, "random": {"tube.w_max": {"uniform": [0.1, float("nan")]}}},
     "F:5: random.tube.w_max: uniform: low and high must be finite numbers (got [0.1, nan])"),
    ({"repeat": 2, "random": {"tube.w_max": {"uniform": [[0.1, 0.1], [float("inf"), 0.2]]}}},
     "F:5: random.tube.w_max: uniform: low and high must be finite numbers (got [0.1, 0.1, inf, 0.2])"),
    ({"repeat": 2, "random": {"tube.w_max": {"uniform": [-1e308, 1e308]}}},
     "F:5: random.tube.w_max: uniform: high - low overflows"),
    ({"repeat": 2, "random": {"vessel.initial_pose": {"uniform": [[-0.05, -0.05, -0.02], [-1e308, 0.05, 0.02]]}}},
     "F:5: random.vessel.initial_pose: uniform: high must not be below low (got low [-0.05, -0.05, -0.02], high "
     "[-1e+308, 0.05, 0.02])"),  # found by the fuzz test under the explore profile
    ({"repeat": True, "random": {"tube.w_max": {"uniform": [0.1, 0.2]}}},
     "F:3: repeat: expected a number, got a boolean (got true)"),
])
def test_bad_ranges_name_the_field(tmp_path, fields, message):
    assert _load_error(tmp_path, **fields) == message


def test_a_missing_base_names_the_base_field(tmp_path):
    write_base(tmp_path)
    assert _load_error(tmp_path, base="nope.yaml", axes={"mpc.horizon": [10]}) == (
        f"F:2: base: {tmp_path / 'nope.yaml'}: no such file (the base scenario, relative to the sweep file)")
    (tmp_path / "dir.yaml").mkdir()
    assert _load_error(tmp_path, base=["base.yaml", "dir.yaml"], axes={"mpc.horizon": [10]}) == (
        f"F:4: base.1: {tmp_path / 'dir.yaml'}: is a directory (the base scenario, relative to the sweep file)")


@pytest.mark.parametrize("fields, where", [
    ({"axes": {"tube.shape": ["ball", "box"], "mpc.horizon": [10, 12, 10]}}, "F:7: axes.mpc.horizon: points 0 and 2"),
    ({"axes": {"mpc.horizon": [10, 10.0]}}, "F:4: axes.mpc.horizon: points 0 and 1"),
    ({"base": ["base.yaml", "base.yaml"], "axes": {"mpc.horizon": [10]}}, "F:2: base: points 0 and 1"),
])
def test_duplicate_points_name_the_field(tmp_path, fields, where):
    assert _load_error(tmp_path, **fields).startswith(where + " resolve to the same scenario")


@pytest.mark.parametrize("name", ["..", ".", ".hidden", "a/b", "..\\x", "", "x" * 101])
def test_names_that_are_no_plain_folder_name_are_refused(name):
    with pytest.raises(Exception, match="name"):
        SweepFile.model_validate({"name": name, "base": "b.yaml", "axes": {"a": [1]}})


@pytest.mark.parametrize("name", ["s12", "a.b", "x-1_2", "a..b", "_"])
def test_plain_names_are_accepted(name):
    assert SweepFile.model_validate({"name": name, "base": "b.yaml", "axes": {"a": [1]}}).name == name


def test_a_sweep_named_dot_dot_writes_nothing(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="..", axes={"mpc.horizon": [10]})
    (tmp_path / "runs").mkdir()
    res = usvx("sweep", f, cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert res.stderr.strip() == (f"error: {f}:1: name: a sweep name is a folder name: letters, digits, '_', '-' and "
                                  "'.', not starting with '.' (so never '.' or '..') (got '..')")
    assert list((tmp_path / "runs").iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base.yaml", "runs", "sweep.yaml"]


# ------------------------------------------------------------- 7. labels of an alias bomb

BOMB_LEVELS = 10  # 9**10 = 3.5e9 leaves behind a few hundred bytes of YAML


def _bomb_yaml() -> str:
    lines = ["    - &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, BOMB_LEVELS):
        lines.append(f"    - &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "name: bomb\nbase: base.yaml\naxes:\n  mpc.horizon:\n" + "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_before_it_is_expanded(tmp_path):
    """10 levels of 9 aliases (3.5e9 values expanded; json.dumps of the last alone would be 20 GB):
    the loader refuses the document at the first level past its limit, naming that line."""
    from usvx.spec.loader import MAX_EXPANDED

    write_base(tmp_path)
    f = tmp_path / "sweep.yaml"
    f.write_text(_bomb_yaml())
    assert len(f.read_bytes()) < 700
    with pytest.raises(InputError) as err:
        grid.load(f)
    size = [10]  # values at and below level k: the list node and its 9 items, each expanded
    for _ in range(BOMB_LEVELS - 1):
        size.append(1 + 9 * size[-1])
    first_too_big = next(k for k, n in enumerate(size) if n > MAX_EXPANDED)
    assert str(err.value) == (f"{f}:{5 + first_too_big}: aliases expand this to more than {MAX_EXPANDED} values "
                              "(the limit of a usvx file)")


def test_labels_of_recursive_and_huge_values_are_short():
    rec = []
    rec.append(rec)
    assert grid._short(rec) == "[" * 37 + "..."
    assert grid._short(10**5000) == "2**16609..."
    assert grid._short("x" * 10**7) == '"' + "x" * 36 + "..."
    assert grid._short({"a": [1, {"b": None}], 2: True}) == '{"a": [1, {"b": null}], "2": true}'


JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=50),
                    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
                    max_leaves=20)


@given(JSON)
def test_short_labels_are_json_cut_at_40_characters(value):
    s = json.dumps(value)
    assert grid._short(value) == (s if len(s) <= 40 else s[:37] + "...")


# -------------------------------------------------------------- 6. report on garbage


def _summary_folder(folder: Path) -> Path:
    """A sweep output folder as `usvx sweep` writes it (one point)."""
    sw = SweepFile.model_validate({"base": "b.yaml", "axes": {"mpc.horizon": [10]}})
    Store(folder).write_manifest("s.yaml", sw, [])
    rec = {"index": 0, "id": "p0", "values": {"mpc.horizon": 10}, "seed": None, "repeat": 0, "status": "ok",
           "error": None, "wall_time_s": 0.1, "metrics": {"completed": True, "iae": 1.25, "tube_max_ratio": 0.5,
                                                           "constraint_violations": 0}}
    report.write_summary(folder, report.summary_frame([rec], sw.axis_names()))
    return folder


def _invoke(*args):
    from typer.testing import CliRunner

    from usvx.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_report_of_a_well_formed_folder(tmp_path):
    out = _summary_folder(tmp_path / "OUT")
    res = _invoke("report", out, "--no-plots")
    assert res.exit_code == 0, (res.output, res.exception)
    assert res.stdout.splitlines()[0].startswith("1 points: 1 ok, 0 failed; tube held in 1 of 1 (100.0%) with a tube")
    # an empty summary (a sweep stopped before its first point finished) is one too
    df = report.summary_frame([], ["mpc.horizon"])
    report.write_summary(out, df)
    assert {"point", "id", "status", "error", "seed", "mpc.horizon"} <= set(pd.read_parquet(out / "summary.parquet"))
    res = _invoke("report", out, "--no-plots")
    assert res.exit_code == 0, (res.output, res.exception)


@pytest.mark.parametrize("content, message", [
    (b"\x89garbage\x00" * 50, "not a summary written by usvx sweep (cannot read it as Parquet: "),
    (b"", "not a summary written by usvx sweep (cannot read it as Parquet: "),
    ("frame", "not a summary written by usvx sweep (no column point, id, status, error, seed)"),
])
def test_report_of_a_garbage_summary(tmp_path, content, message):
    out = _summary_folder(tmp_path / "OUT")
    if content == "frame":
        pd.DataFrame({"a": [1, 2]}).to_parquet(out / "summary.parquet")
    else:
        (out / "summary.parquet").write_bytes(content)
    res = _invoke("report", out)
    assert res.exit_code == 2, (res.output, res.exception)
    assert res.stdout == ""
    assert res.stderr.startswith(f"error: {out / 'summary.parquet'}: {message}") and res.stderr.count("\n") == 1
    assert not (out / "plots").exists()


@pytest.mark.parametrize("content, message", [
    (b"\xff\xfe garbage {", "not a sweep manifest (not JSON text)"),
    (b"{}", "not a sweep manifest (missing axes and sort_by)"),
    (b"[]", "not a sweep manifest (a JSON array, expected an object with axes and sort_by)"),
    (b"null", "not a sweep manifest (a JSON null, expected an object with axes and sort_by)"),
    (b'{"axes": ["mpc.horizon"]}', "not a sweep manifest (missing sort_by)"),
    (b'{"axes": "mpc.horizon", "sort_by": "iae"}', "axes: expected a list of column names"),
    (b'{"axes": [], "sort_by": 3}', "sort_by: expected a metric name"),
    (b"[" * 100000, "not a sweep manifest (not JSON text)"),
])
def test_report_of_a_garbage_manifest(tmp_path, content, message):
    out = _summary_folder(tmp_path / "OUT")
    (out / "sweep.json").write_bytes(content)
    res = _invoke("report", out)
    assert res.exit_code == 2, (res.output, res.exception)
    assert res.stdout == "" and res.stderr == f"error: {out / 'sweep.json'}: {message}\n"


def test_report_on_garbage_end_to_end(tmp_path):
    """As a user runs it: exit 2, one line, no traceback."""
    out = _summary_folder(tmp_path / "OUT")
    (out / "summary.parquet").write_bytes(os.urandom(4096))
    res = usvx("report", out)
    assert res.returncode == 2, _explain(res)
    _no_traceback(res)
    assert res.stderr.startswith(f"error: {out / 'summary.parquet'}: not a summary written by usvx sweep")
    (out / "summary.parquet").unlink()
    _summary_folder(out)
    (out / "sweep.json").write_text("[]")
    res = usvx("report", out)
    assert res.returncode == 2 and res.stderr.startswith(f"error: {out / 'sweep.json'}: not a sweep manifest"), \
        _explain(res)


# ------------------------------------------------------------ 8. the scheduler and OUT


def test_a_scheduler_that_is_not_an_address_or_does_not_answer_exits_2(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="sch", axes={"mpc.horizon": [10]})
    res = usvx("sweep", f, "--out", tmp_path / "OUT", "--scheduler", "tcp://not an address", "-q", cwd=tmp_path)
    assert res.returncode == 2 and "--scheduler:" in res.stderr and "run the same command" not in res.stderr, \
        _explain(res)
    import socket

    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = usvx("sweep", f, "--out", tmp_path / "OUT", "--scheduler", f"tcp://127.0.0.1:{port}", "-q", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert f"--scheduler: no Dask scheduler answers at tcp://127.0.0.1:{port}" in res.stderr
    assert "run the same command" not in res.stderr and "Traceback" not in res.stderr


def test_a_scheduler_without_workers_ends_the_sweep_with_exit_1(tmp_path):
    """USVX_DASK_NO_WORKERS_S (3 s here): the driver does not wait forever for workers that are gone."""
    from test_sweep import _dask, _free_port, _stop

    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="nw", axes={"mpc.horizon": [10]})
    port = _free_port()
    sched = subprocess.Popen(_dask() + ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                             env={**os.environ, "DASK_TEMPORARY_DIRECTORY": str(tmp_path)})
    try:
        env = {**os.environ, "USVX_DASK_NO_WORKERS_S": "3"}
        deadline = time.monotonic() + 60
        while True:  # until the scheduler answers (then the sweep's own wait starts)
            res = subprocess.run(_usvx() + ["sweep", str(f), "--out", str(tmp_path / "OUT"), "--scheduler",
                                            f"tcp://127.0.0.1:{port}", "-q"], cwd=tmp_path, capture_output=True,
                                 text=True, timeout=180, env=env)
            if "no Dask scheduler answers" not in res.stderr or time.monotonic() > deadline:
                break
        assert res.returncode == 1, _explain(res)
        assert f"the Dask scheduler at tcp://127.0.0.1:{port} has had no workers for 3 s" in res.stderr, res.stderr
        assert "Traceback" not in res.stderr
    finally:
        _stop(sched)


def test_an_out_that_cannot_take_a_point_exits_2_without_the_advice_to_rerun(tmp_path):
    write_base(tmp_path, duration=1.0)
    f = write_sweep(tmp_path, name="po", axes={"mpc.horizon": [10]})
    out = tmp_path / "OUT"
    out.mkdir()
    (out / "points").write_text("a file where the points folder goes")
    res = usvx("sweep", f, "--out", out, "-q", "--workers", "1", cwd=tmp_path)
    assert res.returncode == 2, _explain(res)
    assert "cannot write the results into" in res.stderr and "run the same command" not in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


# -------------------------------------------------------------- 11. Dask points in batches (usvx.sweep.execute)


def test_batch_size_is_about_batch_s_of_points():
    assert execute.batch_size([]) == 1  # nothing finished yet: one point a task
    assert execute.batch_size([0.01] * 5) == round(execute.BATCH_S / 0.01)
    assert execute.batch_size([1e-4]) == execute.MAX_BATCH
    assert execute.batch_size([0.2, 5.0, 0.3]) == 1


def _fake_point(task: dict) -> dict:
    """run_point's stand-in: instant."""
    return {"id": task["id"], "status": "ok", "error": None, "metrics": {"completed": True, "n": task["n"]},
            "wall_time_s": 0.002, "worker_pid": os.getpid(), "files": None}


def _tasks(ids) -> list:
    return [(grid.Point(index=i, id=pid, values={}, scenario={}, repeat=0, seed=None), {"id": pid, "n": i})
            for i, pid in enumerate(ids)]


def test_dask_points_run_in_batches_and_each_comes_back_once(monkeypatch):
    """run_dask on an in-process cluster (threads: the stand-in run_point is seen): every point's result
    reaches the callback once, with its point, and the batches grew once points had finished."""
    distributed = pytest.importorskip("distributed")
    monkeypatch.setattr(execute, "run_point", _fake_point)
    sizes, got = [], []
    size = execute.batch_size
    monkeypatch.setattr(execute, "batch_size", lambda walls: sizes.append(size(walls)) or sizes[-1])
    tasks = _tasks([f"p{i}" for i in range(300)])
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        execute.run_dask(tasks, cluster.scheduler_address, lambda point, result: got.append((point, result)))
    assert sorted(r["id"] for _, r in got) == sorted(t["id"] for _, t in tasks)  # each point once
    assert all(p.id == r["id"] and r["metrics"]["n"] == p.index for p, r in got)
    assert max(sizes) > 1 and sum(sizes) >= 300  # batched once points had finished
