"""Compiled CasADi Functions (usvx.control.compiled) against CasADi's own interpreter of the same graph,
and the disk cache: hits, misses, damaged files, what the index's key covers (the sources' contents, the
compiler, its flags, casadi's version), and the fallbacks (no compiler, a failing compiler, an
unwritable cache, USVX_COMPILE=0), each said once. What the structure keys cover: test_structure_keys.py.

The compiled C and the interpreter evaluate the same IEEE operations in the same order (-O2 without
fast-math, -ffp-contract=off): here they agree bit for bit, and the tests ask for 1e-13.
"""
from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from usvx import experiment
from usvx.control import compiled as comp
from usvx.control import mpc as mpc_mod
from usvx.control.mpc import TUBE_QP_C
from usvx.plant import builtin
from usvx.plant.builtin import _stacked

from conftest import ROOT, console_script, unavailable, variant

TOL = 1e-13
USVX = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def need_compiler():
    if shutil.which(os.environ.get("CC") or "cc") is None:
        unavailable("no C compiler (cc) on this machine: usvx runs its Functions interpreted here")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache folder of this test, and a process that has compiled and said nothing yet."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("USVX_CACHE_DIR", str(folder))
    monkeypatch.delenv("USVX_COMPILE", raising=False)
    monkeypatch.setattr(comp, "_LOADED", {})
    monkeypatch.setattr(comp, "_C_LOADED", {})
    monkeypatch.setattr(comp, "_SAID", set())
    monkeypatch.setattr(mpc_mod, "_CACHE", {})
    builtin._run_interval.cache_clear()
    yield folder
    builtin._run_interval.cache_clear()  # none of this test's Functions outlive it


def fake_cc(tmp_path: Path, body: str) -> Path:
    """An executable shell script standing in for the C compiler."""
    path = tmp_path / "fake-cc"
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def counting_cc(tmp_path: Path) -> tuple[Path, Path]:
    """A compiler that appends a line to a log at each run, then runs the real one."""
    need_compiler()
    log = tmp_path / "cc.log"
    real = shutil.which(os.environ.get("CC") or "cc")
    return fake_cc(tmp_path, f'echo run >> "{log}"\nexec "{real}" "$@"'), log


def runs(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


def small(c: float = 2.0) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function("usvx_test_small", [x], [ca.sin(x) * c + x[0] ** 2])


def assert_same(f: ca.Function, g: ca.Function, rng, n: int = 20):
    for _ in range(n):
        args = [rng.normal(size=f.size_in(i)) for i in range(f.n_in())]
        for a, b in zip(f.call(args), g.call(args)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=TOL, atol=TOL)


def test_the_pipelines_functions_compile_to_the_interpreters_numbers(cache, paper):
    need_compiler()
    exp = experiment.build(variant(paper, simulation={"duration": 5.0}))
    fn = exp.controller.mpc.functions
    plant = _stacked(exp.plant.function)
    rng = np.random.default_rng(0)
    pairs = ((fn.data, fn.run_data), (fn.zero, fn.run_zero), (fn.bounds, fn.run_bounds), (fn.dynamics, fn.run_dynamics),
             (plant, comp.compiled(plant)))  # bounds and dynamics: the structured QP's (qp_solver daqp)
    for f, g in pairs:
        assert g is not f and g.is_a("External"), f.name()
        assert_same(f, g, rng)
    # the CasADi Functions' libraries, and tube_qp.c's (usvx's own C: the structured QP)
    assert len(list(cache.glob("*.so"))) == len(pairs) + 1 and len(list(cache.glob("tube_qp-*.so"))) == 1


def closed_loop(sc) -> tuple[pd.DataFrame, list]:
    """The run's timeseries (no timings), and the plant's and the QP's Functions it called."""
    exp = experiment.build(sc)
    experiment.first_step(exp)
    fn = exp.controller.mpc.functions
    used = [exp.plant._stacked.f, fn.run_data, fn.run_zero]
    return experiment.run(exp).timeseries.drop(columns=["solve_time_us"]), used


@pytest.mark.parametrize("name", ["paper.yaml", "circle_current.yaml", "paper_random_offset_free.yaml"])
def test_a_compiled_closed_loop_is_the_interpreted_one(cache, monkeypatch, name):
    need_compiler()
    from usvx.spec.loader import load_model
    from usvx.spec.scenario import Scenario

    sc = variant(load_model(ROOT / "scenarios" / name, Scenario), simulation={"duration": 40.0})
    fast, used = closed_loop(sc)
    assert all(f.is_a("External") for f in used)
    monkeypatch.setenv("USVX_COMPILE", "0")
    monkeypatch.setattr(mpc_mod, "_CACHE", {})
    builtin._run_interval.cache_clear()
    slow, used = closed_loop(sc)
    assert not any(f.is_a("External") for f in used)
    assert list(fast.columns) == list(slow.columns)
    assert fast["qp_status"].tolist() == slow["qp_status"].tolist()
    num = [c for c in fast.columns if pd.api.types.is_float_dtype(fast[c])]
    np.testing.assert_allclose(fast[num].to_numpy(), slow[num].to_numpy(), rtol=0, atol=1e-12)


def test_a_cached_library_is_loaded_without_compiling(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    f = small()
    g = comp.compiled(f)
    assert runs(log) == 1 and g.is_a("External")
    assert comp.compiled(f) is g and runs(log) == 1  # this process remembers it
    monkeypatch.setattr(comp, "_LOADED", {})  # a new process: the file is loaded, not compiled again
    h = comp.compiled(small())
    assert runs(log) == 1 and h.is_a("External")
    assert_same(f, h, np.random.default_rng(1))


def test_another_graph_or_number_is_another_library(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    a, b = comp.compiled(small(2.0)), comp.compiled(small(3.0))  # same name and shape, one constant apart
    assert runs(log) == 2 and len(list(cache.glob("usvx_test_small-*.so"))) == 2
    x = [0.1, 0.2, 0.3]
    assert float(a(x)[1]) != pytest.approx(float(b(x)[1]))
    np.testing.assert_allclose(np.asarray(b(x)), np.asarray(small(3.0)(x)), rtol=TOL)


def test_a_damaged_library_is_built_again(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    comp.compiled(small())
    (lib,) = cache.glob("*.so")
    damaged = cache / "damaged"
    damaged.write_bytes(b"not a shared library")
    os.replace(damaged, lib)  # a new file: this process keeps its mapping of the old one
    # a new process (this one would get its loaded library back from dlopen, by name)
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import numpy as np, test_compiled as t; "
            "from usvx.control.compiled import compiled; g = compiled(t.small()); assert g.is_a('External'); "
            "t.assert_same(t.small(), g, np.random.default_rng(2)); print('ok')")
    proc = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent)], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    assert runs(log) == 2 and lib.stat().st_size > 1000  # built again, in place of the damaged file


def test_no_compiler_runs_interpreted_and_says_so_once(cache, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    f, g = small(), small(5.0)
    assert comp.compiled(f) is f and comp.compiled(g) is g
    err = capsys.readouterr().err
    assert err.count("usvx: no C compiler") == 1 and "no-such-cc" in err, err
    assert not cache.exists()


def test_a_failing_compiler_runs_interpreted_and_leaves_nothing(cache, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CC", str(fake_cc(tmp_path, 'echo "cc1: fatal error: out of memory" >&2\nexit 1')))
    f = small()
    assert comp.compiled(f) is f
    assert comp.compiled(small(4.0)).is_a("SXFunction")
    err = capsys.readouterr().err
    assert err.count("usvx: the C compiler") == 1 and "out of memory" in err, err
    assert list(cache.iterdir()) == []  # no library, no half-built folder


def test_a_library_that_cannot_be_loaded_runs_interpreted(cache, tmp_path, monkeypatch, capsys):
    # a "compiler" that succeeds but writes no shared library
    monkeypatch.setenv("CC", str(fake_cc(tmp_path, 'while [ $# -gt 0 ]; do [ "$1" = "-o" ] && out="$2"; shift; done\n'
                                                   'echo junk > "$out"')))
    f = small()
    assert comp.compiled(f) is f
    err = capsys.readouterr().err
    assert err.count("cannot be loaded") == 1, err
    np.testing.assert_allclose(np.asarray(comp.compiled(f)([1, 2, 3])), np.asarray(small()([1, 2, 3])))


def test_an_unwritable_cache_runs_interpreted_and_says_so_once(cache, tmp_path, monkeypatch, capsys):
    need_compiler()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("USVX_CACHE_DIR", str(blocker / "cache"))
    f = small()
    assert comp.compiled(f) is f and comp.compiled(small(6.0)).is_a("SXFunction")
    err = capsys.readouterr().err
    assert err.count("cannot be kept in") == 1 and "USVX_CACHE_DIR" in err, err


@pytest.mark.parametrize("value", ["0", "off", "false", "no"])
def test_usvx_compile_off_is_silent_and_writes_nothing(cache, monkeypatch, capsys, value):
    monkeypatch.setenv("USVX_COMPILE", value)
    monkeypatch.setenv("CC", "/no/such/cc")
    f = small()
    assert comp.compiled(f) is f
    assert capsys.readouterr().err == "" and not cache.exists()


def test_the_cli_without_a_compiler_says_so_once_and_gives_the_same_run(cache, tmp_path):
    env = {**os.environ, "USVX_CACHE_DIR": str(cache)}
    out = {}
    for label, extra in (("compiled", {}), ("interpreted", {"CC": str(tmp_path / "no-such-cc")})):
        proc = subprocess.run([*USVX, "run", str(ROOT / "scenarios" / "paper.yaml"),
                               "--no-plots", "-q", "--out", str(tmp_path / label)],
                              capture_output=True, text=True, env={**env, **extra})
        assert proc.returncode == 0, proc.stderr
        said = proc.stderr.count("usvx: no C compiler")
        assert said == (1 if extra else 0), proc.stderr
        out[label] = pd.read_parquet(tmp_path / label / "timeseries.parquet").drop(columns=["solve_time_us"])
    pd.testing.assert_frame_equal(out["compiled"], out["interpreted"], rtol=0, atol=1e-12)


def test_a_sweep_without_a_compiler_says_so_once(cache, tmp_path):
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(f"name: cc\nbase: {ROOT / 'scenarios' / 'paper.yaml'}\n"
                     "axes:\n  tube.w_max: [0.001, 0.002, 0.003, 0.004]\n  simulation.duration: [5.0]\n")
    env = {**os.environ, "USVX_CACHE_DIR": str(cache), "CC": str(tmp_path / "no-such-cc")}
    proc = subprocess.run([*USVX, "sweep", str(sweep), "--workers", "2", "-q",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stderr.count("usvx: no C compiler") == 1, proc.stderr


def test_the_index_finds_a_library_without_building_its_graph(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    built = []

    def build(c=2.0):
        built.append(c)
        return small(c)

    key = ("usvx_test_small", 2.0)
    g = comp.by_structure(key, build)
    assert built == [2.0] and runs(log) == 1 and g.is_a("External")
    monkeypatch.setattr(comp, "_LOADED", {})  # a new process: the index names the library
    h = comp.by_structure(key, build)
    assert built == [2.0] and runs(log) == 1 and h.is_a("External")
    assert_same(small(), h, np.random.default_rng(3))
    # another key builds its own graph
    comp.by_structure(("usvx_test_small", 3.0), lambda: build(3.0))
    assert built == [2.0, 3.0] and runs(log) == 2


def test_changed_usvx_sources_miss_the_index(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    built = []
    key = ("usvx_test_small", 2.0)
    comp.by_structure(key, lambda: built.append(1) or small())
    monkeypatch.setattr(comp, "source_version", lambda: "usvx's code after an edit")
    monkeypatch.setattr(comp, "_LOADED", {})
    g = comp.by_structure(key, lambda: built.append(2) or small())
    assert built == [1, 2]  # the graph is built again: the index does not vouch for it any more
    assert runs(log) == 1 and g.is_a("External")  # the same C source: its library is found by content


def test_an_index_entry_whose_library_is_gone_builds_again(cache, tmp_path, monkeypatch):
    cc, log = counting_cc(tmp_path)
    monkeypatch.setenv("CC", str(cc))
    key = ("usvx_test_small", 2.0)
    comp.by_structure(key, small)
    (lib,) = cache.glob("*.so")
    lib.unlink()
    # a new process (this one would get its loaded library back from dlopen, by name)
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import numpy as np, test_compiled as t; "
            "from usvx.control.compiled import by_structure; g = by_structure(('usvx_test_small', 2.0), t.small); "
            "assert g.is_a('External'); t.assert_same(t.small(), g, np.random.default_rng(4)); print('ok')")
    proc = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent)], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    assert runs(log) == 2 and lib.exists()


def test_a_new_process_runs_the_pipeline_without_building_graphs(cache, paper):
    need_compiler()
    sc = variant(paper, simulation={"duration": 10.0})
    here, _ = closed_loop(sc)  # compiles, and records the index
    code = """
import sys, json, pandas as pd
from usvx import experiment
from usvx.plant import builtin
from usvx.spec.scenario import Scenario
sc = Scenario.model_validate(json.loads(sys.argv[1]))
exp = experiment.build(sc)
experiment.first_step(exp)
fn = exp.controller.mpc.functions
built = builtin._interval_function.cache_info().currsize, "_graphs" in vars(fn)
ts = experiment.run(exp).timeseries.drop(columns=["solve_time_us"])
ts.to_parquet(sys.argv[2])
print(json.dumps([*built, fn.run_data.is_a("External"), fn.data.is_a("SXFunction")]))
"""
    out = cache.parent / "there.parquet"
    proc = subprocess.run([sys.executable, "-c", code, sc.model_dump_json(), str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    # no graph was built for the run; the graph is still there when asked for (code generation)
    assert proc.stdout.split("\n")[-2] == "[0, false, true, true]", proc.stdout
    pd.testing.assert_frame_equal(pd.read_parquet(out), here, rtol=0, atol=0)


def test_processes_compiling_the_same_function_at_once_all_get_it(cache, tmp_path, monkeypatch):
    need_compiler()
    # four processes, one empty cache, the same graph: each compiles or loads it, none fails or sees half a file
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import numpy as np, test_compiled as t; "
            "from usvx.control.compiled import by_structure; g = by_structure(('usvx_test_small', 7.0), "
            "lambda: t.small(7.0)); assert g.is_a('External'); t.assert_same(t.small(7.0), g, "
            "np.random.default_rng(5)); print('ok')")
    env = {**os.environ, "USVX_CACHE_DIR": str(cache)}
    procs = [subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).parent)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(4)]
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0 and out.strip() == "ok", err
    assert len(list(cache.glob("usvx_test_small-*.so"))) == 1
    assert list(cache.rglob(".*")) == []  # no temporary file or folder left
    assert len(list((cache / "index").glob("*.txt"))) == 1


def test_a_hanging_compiler_falls_back_within_the_timeout_and_the_next_process_does_not_wait(cache, tmp_path):
    """USVX_COMPILE_TIMEOUT (2 s here): the compiler and the process it started are killed, the run
    goes on interpreted and says so once, and the next process, told by the cache, does not wait again."""
    marker = tmp_path / "started"
    cc = fake_cc(tmp_path, f'sleep 600 &\necho $! >> "{marker}"\nwait')
    env = {**os.environ, "USVX_CACHE_DIR": str(cache), "CC": str(cc), "USVX_COMPILE_TIMEOUT": "2"}
    sc = ROOT / "scenarios" / "paper.yaml"
    first = subprocess.run([*USVX, "run", str(sc), "--no-plots", "-q", "--out", str(tmp_path / "a"), "--force"],
                           capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stderr
    assert first.stderr.count("gave no result within 2 s") == 1, first.stderr
    sleepers = [int(x) for x in marker.read_text().split()]
    assert sleepers and not any(_alive(p) for p in sleepers)  # the compiler's own child too
    marker.unlink()
    second = subprocess.run([*USVX, "run", str(sc), "--no-plots", "-q", "--out", str(tmp_path / "b")],
                            capture_output=True, text=True, env=env)
    assert second.returncode == 0, second.stderr
    assert "took more than 2 s before" in second.stderr and not marker.exists(), second.stderr
    assert not [p for p in cache.rglob(".build-*")]


def test_a_killed_run_leaves_no_compiler_running_and_nothing_in_tmpdir(cache, tmp_path):
    """kill -9 of usvx while its compiler runs: the compiler's whole process group dies with it (the
    kernel tells its shell), nothing lands in TMPDIR, and the next compile removes the build folder."""
    marker, tmp = tmp_path / "started", tmp_path / "TMP"
    tmp.mkdir()
    cc = fake_cc(tmp_path, f'sleep 600 &\necho $! >> "{marker}"\ntouch "$TMPDIR/cc-temp"\nwait')
    env = {**os.environ, "USVX_CACHE_DIR": str(cache), "CC": str(cc), "TMPDIR": str(tmp)}
    proc = subprocess.Popen([*USVX, "run", str(ROOT / "scenarios" / "paper.yaml"), "--no-plots", "-q", "--out",
                             str(tmp_path / "a")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 120
    while not marker.exists() or not marker.read_text().strip():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    sleeper = int(marker.read_text().split()[0])
    proc.kill()
    proc.communicate()
    deadline = time.monotonic() + 20
    while _alive(sleeper):
        assert time.monotonic() < deadline, f"the compiler's child {sleeper} outlived usvx"
        time.sleep(0.05)
    assert list(tmp.iterdir()) == []  # the compiler's temporary files went to the cache's build folder
    assert list(cache.glob(".build-*"))
    comp.tidy(cache)
    assert not list(cache.glob(".build-*"))


def _alive(pid: int) -> bool:
    """Whether pid runs (a zombie, dead but not yet reaped by its new parent, counts as dead)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_the_source_version_covers_what_the_sources_say_not_only_their_names(tmp_path, monkeypatch):
    # a stand-in usvx tree: source_version hashes the package this module sits in
    tree = tmp_path / "usvx"
    (tree / "control").mkdir(parents=True)
    (tree / "control" / "compiled.py").write_text("# stands in for usvx/control/compiled.py\n")
    (tree / "control" / "mpc.py").write_text("BIG = 1e9\n")
    monkeypatch.setattr(comp, "__file__", str(tree / "control" / "compiled.py"))

    def version():
        comp.source_version.cache_clear()
        return comp.source_version()

    try:
        first = version()
        assert version() == first  # the same sources, the same version
        (tree / "control" / "mpc.py").write_text("BIG = 1e8\n")  # an edit: same names, another graph
        assert version() != first
        (tree / "control" / "mpc.py").write_text("BIG = 1e9\n")
        assert version() == first
        (tree / "control" / "nmpc.py").write_text("")  # a new module
        assert version() != first
    finally:
        comp.source_version.cache_clear()  # the real tree's, on next use


def _other_compiler(tmp_path, monkeypatch):
    (tmp_path / "b").mkdir()
    cc, log = counting_cc(tmp_path / "b")
    monkeypatch.setenv("CC", str(cc))
    return log


@pytest.mark.parametrize("change", ["compiler", "flags", "casadi"])
def test_the_index_does_not_vouch_for_another_compiler_or_casadi(cache, tmp_path, monkeypatch, change):
    """A library found through the index was built by this compiler, with these flags, for this casadi:
    after a change of any of them the graph is built (and compiled) again; back to the first, the index
    finds the first library again without building."""
    (tmp_path / "a").mkdir()
    cc, log = counting_cc(tmp_path / "a")
    monkeypatch.setenv("CC", str(cc))
    built = []
    key = ("usvx_test_small", 2.0)
    comp.by_structure(key, lambda: built.append(1) or small())
    assert built == [1] and runs(log) == 1
    with monkeypatch.context() as m:
        other = log
        if change == "compiler":
            other = _other_compiler(tmp_path, m)
        elif change == "flags":
            m.setattr(comp, "FLAGS", comp.FLAGS + ("-g0",))
        else:
            m.setattr(comp.ca, "__version__", comp.ca.__version__ + "-other")
        m.setattr(comp, "_LOADED", {})  # a new process
        g = comp.by_structure(key, lambda: built.append(2) or small())
        assert built == [1, 2], f"the {change} changed, yet the index entry of the first was used"
        assert runs(other) == (2 if other is log else 1) and g.is_a("External")
    monkeypatch.setattr(comp, "_LOADED", {})
    h = comp.by_structure(key, lambda: built.append(3) or small())
    assert built == [1, 2] and h.is_a("External")
    assert_same(small(), h, np.random.default_rng(6))


def test_usvx_own_c_falls_back_when_it_cannot_be_built_or_loaded(cache, tmp_path, monkeypatch, capsys, paper):
    """tube_qp.c (compiled.c_library): a failing compiler gives None (said once) and the tube MPC solves
    through DAQP's plugin; a junk library in the cache is built again, once."""
    need_compiler()
    real_cc = comp.compiler()
    monkeypatch.setenv("CC", str(fake_cc(tmp_path, 'echo "cc1: fatal error: out of memory" >&2\nexit 1')))
    assert comp.c_library(TUBE_QP_C) is None
    assert capsys.readouterr().err.count("usvx: the C compiler") == 1
    monkeypatch.setattr(mpc_mod, "_CACHE", {})
    assert experiment.build(variant(paper, simulation={"duration": 1.0})).controller.mpc.structured is None
    monkeypatch.setenv("CC", real_cc)
    monkeypatch.setattr(comp, "_C_LOADED", {})
    lib = comp._library(TUBE_QP_C.stem, TUBE_QP_C.read_text())
    lib.write_text("junk")  # a damaged library where the cache expects it
    assert comp.c_library(TUBE_QP_C) is not None and lib.stat().st_size > 100
