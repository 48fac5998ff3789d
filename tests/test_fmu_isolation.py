"""FMUs out of process (README "Reliability", docs/method.md section 6.2): purpose-built bad FMUs,
extracted-FMU cleanup and the checks on FMU archives.

The bad FMUs are built from usvx's own exported sources (tests/fmu_builders.py): export the paper's
plant, patch fmi2DoStep (in a temporary copy) so that from t = 1 s it calls abort(), dereferences
NULL, calls exit(0), loops forever or returns fmi2Error, and recompile with the exporter's gcc flags.
Until t = 1 s each behaves exactly as the good FMU, so the partial timeseries of a bad run must equal
the first rows of the good run.

A test that signals a process waits for an event proving the phase it means to interrupt (a marker
file an FMU creates when it is stepped past t = 1 s), never for a fixed time.

Every `usvx run` / `usvx sweep` here gets a fresh TMPDIR, which must be empty afterwards (no
extracted FMU left), and no process carrying that TMPDIR may outlive the command (no child left).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, console_script, dp_ship_folder, left_behind, need_module, unavailable, wait_for

need_module("fmpy", "pip install fmpy (usvx's FMU plant runs FMUs through it)")
if shutil.which("gcc") is None:
    unavailable("gcc is not on PATH: the bad FMUs of these tests are compiled from usvx's exported C", True)
if not Path("/proc/self/environ").exists():
    unavailable("no /proc: the leftover-process checks read /proc/<pid>/environ", True)

from fmu_builders import MARK, MARKER_ENV, build_fmu, good_fmu  # noqa: E402
from usvx.errors import FieldError  # noqa: E402
from usvx.fmi.isolated import FmuCrash, IsolatedSession  # noqa: E402
from usvx.fmi.session import FmuSession, extract, read  # noqa: E402
from usvx.spec.loader import load_model  # noqa: E402
from usvx.spec.scenario import Scenario  # noqa: E402

STEP_TIMEOUT = 10.0  # s: 5x a slow step on a loaded machine, with six runs at once; the hanging FMU's wait
FAULTS = {  # C run by fmi2DoStep from t = 1 s on
    "abort": "abort();",
    "segfault": "{ volatile int *p = NULL; *p = 1; }",
    "exit": "exit(0);",
    "hang": "{ " + MARK + " volatile int spin = 1; while (spin) { } }",  # the marker: it hangs now
    "error": 'return fail(i, "fmi2DoStep", "injected fault at t >= 1 s");',
}
MARKERS = {  # what the error message must say for each fault
    "abort": "killed by signal SIGABRT",
    "segfault": "killed by signal SIGSEGV",
    "exit": "exited with code 0",
    "hang": f"did not answer within {STEP_TIMEOUT:g} s (plant.step_timeout)",
    "error": "fmi2DoStep failed with status 3 (error)",
}
DURATION = 3.0


def _usvx() -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("fmus")
    good = good_fmu(folder / "good.fmu")
    return {"good": good, **{name: build_fmu(good, code, folder / f"{name}.fmu") for name, code in FAULTS.items()}}


def _scenario(path: Path, fmu: Path, name: str, out: Path | None = None, **plant) -> Path:
    """scenarios/paper_fmu.yaml on `fmu`, DURATION s, no plots."""
    data = yaml.safe_load((ROOT / "scenarios" / "paper_fmu.yaml").read_text())
    data["name"] = name
    data["simulation"] = {"duration": DURATION}
    data["plant"].update(fmu=str(fmu), step_timeout=STEP_TIMEOUT, **plant)
    data["output"] = {"dir": str(out or path.parent / f"runs_{name}"), "plots": False}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _cli(args: list, tmpdir: Path, timeout: float = 600) -> dict:
    """Run usvx with TMPDIR=tmpdir; report its outcome and the processes it left behind right after."""
    tmpdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmpdir), MPLBACKEND="Agg")
    p = subprocess.run(_usvx() + [str(a) for a in args], capture_output=True, text=True, env=env, timeout=timeout)
    return {"rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr, "left": left_behind(tmpdir),
            "tmp": sorted(x.name for x in tmpdir.iterdir())}


@pytest.fixture(scope="module")
def runs(fmus, tmp_path_factory) -> dict[str, dict]:
    """`usvx run` on the good FMU and on each bad one, all at the same time."""
    folder = tmp_path_factory.mktemp("runs")

    def one(name):
        out = folder / f"out_{name}"
        path = _scenario(folder / f"{name}.yaml", fmus[name], name, out)
        return name, {**_cli(["run", path, "-q"], folder / f"tmp_{name}"), "out": out, "fmu": fmus[name]}

    with ThreadPoolExecutor(max_workers=len(fmus)) as pool:
        return dict(pool.map(one, fmus))


# ------------------------------------------------------------------------ usvx run
def test_good_fmu_runs_to_the_end(runs):
    r = runs["good"]
    assert r["rc"] == 0, r["stderr"]
    m = json.loads((r["out"] / "metrics.json").read_text())
    assert m["completed"] is True and m["error"] is None
    ts = pd.read_parquet(r["out"] / "timeseries.parquet")
    assert len(ts) == round(DURATION / 0.1) + 1
    assert r["left"] == [] and r["tmp"] == []  # the child ended, the extracted FMU removed


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_bad_fmu_ends_the_run_with_its_partial_results(runs, fault):
    """exit 1 (not 134, 139, 0 or a hang), a message naming the FMU, the time and the cause; the rows
    before t = 1 s equal the good run's; metrics say not completed; no child, no extracted FMU left."""
    r, good = runs[fault], runs["good"]
    assert r["rc"] == 1, (r["rc"], r["stderr"])
    err = r["stderr"]
    assert "Traceback" not in err
    line = next(ln for ln in err.splitlines() if ln.startswith("error: the run stopped early"))
    assert str(r["fmu"]) in line and MARKERS[fault] in line, line
    assert "in the step from t = 1 s to 1.01 s" in line, line
    ts = pd.read_parquet(r["out"] / "timeseries.parquet")
    ts_good = pd.read_parquet(good["out"] / "timeseries.parquet")
    # samples 0, 0.1, ..., 0.9 s finished, the interval from 1 s failed; the last row is the state at 1 s
    assert np.allclose(ts.t, np.arange(11) * 0.1)
    assert list(ts.qp_status) == ["ok"] * 10 + ["end"]
    for col in ("x", "y", "psi", "u", "v", "r"):
        assert np.allclose(ts[col].to_numpy()[:10], ts_good[col].to_numpy()[:10], rtol=0, atol=1e-12), col
    assert np.allclose(ts[["x", "y", "psi"]].to_numpy()[10], ts_good[["x", "y", "psi"]].to_numpy()[10], atol=1e-12)
    m = json.loads((r["out"] / "metrics.json").read_text())
    assert m["completed"] is False and MARKERS[fault] in m["error"]
    assert r["left"] == [], r["left"]
    assert r["tmp"] == [], r["tmp"]


def test_isolation_none_runs_in_process_and_reports_an_fmu_error_the_same_way(fmus, tmp_path, tmpdir_):
    from usvx import experiment

    sc = load_model(_scenario(tmp_path / "s.yaml", fmus["error"], "s", isolation="none"), Scenario)
    exp = experiment.build(sc)
    assert isinstance(exp.plant.session, FmuSession)  # no child process
    res = experiment.run(exp)
    assert MARKERS["error"] in res.error and str(fmus["error"]) in res.error and "from t = 1 s" in res.error
    assert res.error.startswith("FmuError: ")
    assert len(res.timeseries) == 11
    assert list(tmpdir_.iterdir()) == []  # run() closed the plant: its extracted FMU is gone


def _long(path: Path, duration: float = 2000.0) -> Path:
    """The scenario file at path, run for `duration` s."""
    data = yaml.safe_load(path.read_text())
    data["simulation"]["duration"] = duration
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_ctrl_c_of_usvx_run_with_an_isolated_fmu(fmus, tmp_path):
    """SIGINT to the whole process group (a terminal's Ctrl-C) mid-run: the child ignores it, usvx writes
    the partial timeseries and exits 130; no child and no extracted FMU are left. The signal is sent
    once the FMU has been stepped past t = 1 s (a marker it creates): the loop has computed 10 samples.
    (A fixed 1.5 s after the child started once landed before the loop on a loaded machine.)"""
    marking = build_fmu(fmus["good"], MARK, tmp_path / "marking.fmu")
    path = _long(_scenario(tmp_path / "long.yaml", marking, "long", tmp_path / "out"))
    tmpdir, marker = tmp_path / "tmp", tmp_path / "stepped-past-1s"
    tmpdir.mkdir()
    p = subprocess.Popen(_usvx() + ["run", str(path), "-q"], start_new_session=True, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, TMPDIR=str(tmpdir), **{MARKER_ENV: str(marker)}))
    try:
        wait_for("the FMU was stepped past t = 1 s", marker.exists, p)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    ts = pd.read_parquet(tmp_path / "out" / "timeseries.parquet")
    assert 11 < len(ts) < 20001 and ts.qp_status.iloc[-1] == "end"  # samples 0 .. 1 s at least, and the end
    assert left_behind(tmpdir) == [] and list(tmpdir.iterdir()) == []


# ------------------------------------------------------------------------ sweeps
def test_sweep_mixing_bad_and_good_fmus(fmus, tmp_path):
    """Every good point saved with status ok, every bad one failed with its message; the workers survive."""
    _scenario(tmp_path / "base.yaml", fmus["good"], "base")
    order = ["good", "abort", "segfault", "exit", "hang", "error"]
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"name": "mixed", "base": "base.yaml", "sort_by": "iae",
                                     "axes": {"plant.fmu": [str(fmus[n]) for n in order] + [str(fmus["good"]) + "x"]}}))
    # the last value is not an FMU: a point failing at build time, beside the crashing ones
    Path(str(fmus["good"]) + "x").write_bytes(b"not a zip")
    out = tmp_path / "OUT"
    r = _cli(["sweep", sweep, "--out", out, "--workers", "2", "-q"], tmp_path / "tmp")
    assert r["rc"] == 1, r["stderr"]
    assert "Traceback" not in r["stderr"] and "BrokenProcessPool" not in r["stderr"]
    df = pd.read_parquet(out / "summary.parquet").sort_values("point")
    assert len(df) == len(order) + 1
    by_fmu = {Path(f).name: row for f, row in zip(df["plant.fmu"], df.itertuples())}
    assert by_fmu["good.fmu"].status == "ok" and pd.isna(by_fmu["good.fmu"].error)
    for name in order[1:]:
        row = by_fmu[f"{name}.fmu"]
        assert row.status == "failed" and MARKERS[name] in row.error and f"{name}.fmu" in row.error, row.error
    assert by_fmu["good.fmux"].status == "failed" and "not an FMU" in by_fmu["good.fmux"].error
    records = [json.loads(p.read_text()) for p in (out / "points").glob("*.json")]
    assert sorted(rec["status"] for rec in records) == ["failed"] * len(order) + ["ok"]
    assert r["left"] == [], r["left"]
    assert r["tmp"] == [], r["tmp"]


# ------------------------------------------------------------------------ cleanup, in process
def _pid_alive(pid: int) -> bool:
    try:
        state = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("State:"))
    except (OSError, StopIteration):
        return False
    return "Z" not in state.split()[1]


@pytest.fixture
def tmpdir_(tmp_path, monkeypatch) -> Path:
    """tempfile's folder for this test: every extracted FMU must land (and vanish) here."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def _session(fmu: Path, **kw) -> IsolatedSession:
    md = read(fmu)
    s = IsolatedSession(fmu, md, "cs", **kw)
    s.set({"x0": 0.0, "y0": 0.0, "psi0": 0.0})
    s.initialize()
    return s


def _step_until_failure(s: IsolatedSession, t_end: float = 2.0):
    refs_in, refs_out = s.refs(["u", "v", "r"]), s.refs(["x", "y", "psi"])
    while s.t < t_end:
        s.advance(refs_in, [1.0, 0.0, 0.0], 0.01, refs_out)


def test_in_process_session_removes_its_extracted_folder(fmus, tmpdir_):
    s = FmuSession(fmus["good"], read(fmus["good"]), "cs")
    (folder,) = tmpdir_.iterdir()
    assert (folder / "modelDescription.xml").is_file()
    s.close()
    assert list(tmpdir_.iterdir()) == []


def test_isolated_session_close_ends_the_child_and_removes_the_folder(fmus, tmpdir_):
    s = _session(fmus["good"])
    assert _pid_alive(s.pid) and len(list(tmpdir_.iterdir())) == 1
    ref = FmuSession(fmus["good"], read(fmus["good"]), "cs")  # the same calls in this process
    ref.set({"x0": 0.0, "y0": 0.0, "psi0": 0.0})
    ref.initialize()
    for nu in ([1.0, 0.0, 0.0], [0.5, -0.2, 0.3]):
        y = s.advance(s.refs(["u", "v", "r"]), nu, 0.5, s.refs(["x", "y", "psi", "d_x"]))
        assert np.array_equal(y, ref.advance(ref.refs(["u", "v", "r"]), nu, 0.5, ref.refs(["x", "y", "psi", "d_x"])))
    assert s.t == ref.t == 1.0 and y[0] > 0.5
    ref.close()
    pid = s.pid
    s.close()
    s.close()
    assert not _pid_alive(pid) and list(tmpdir_.iterdir()) == []


def test_crash_of_the_child_removes_the_folder_at_once(fmus, tmpdir_):
    s = _session(fmus["segfault"])
    pid = s.pid
    with pytest.raises(FmuCrash, match="SIGSEGV") as err:
        _step_until_failure(s)
    assert "segfault.fmu" in str(err.value) and "t = 1 s" in str(err.value)
    assert not _pid_alive(pid) and list(tmpdir_.iterdir()) == []
    s.close()  # nothing left to do, no error


def test_ctrl_c_during_a_hanging_step_kills_the_child(fmus, tmp_path, tmpdir_, monkeypatch):
    marker = tmp_path / "hanging"
    monkeypatch.setenv(MARKER_ENV, str(marker))  # the child inherits it: the FMU creates it as it starts to hang
    s = _session(fmus["hang"], step_timeout=600.0)
    pid, main = s.pid, threading.get_ident()
    done = threading.Event()
    sent = []

    def ctrl_c_once_hanging():
        # the FMU hangs in its step from t = 1 s: Ctrl-C once it is in there (its marker), not after a
        # fixed delay, which on a loaded machine can land before the hang
        while not marker.exists():
            if done.wait(0.01):
                return
        sent.append(time.monotonic())
        signal.pthread_kill(main, signal.SIGINT)

    watcher = threading.Thread(target=ctrl_c_once_hanging, daemon=True)
    watcher.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            _step_until_failure(s)
    finally:
        done.set()
        watcher.join()
    assert sent and time.monotonic() - sent[0] < 120  # at once, not at the 600 s watchdog
    assert abs(s.t - 1.0) < 1e-9  # interrupted in the hanging step from t = 1 s
    assert not _pid_alive(pid) and list(tmpdir_.iterdir()) == []


def test_child_exits_when_its_parent_is_killed(fmus, tmp_path):
    """kill -9 of the process driving a hanging FMU: the child notices and exits (no orphan spinning)."""
    script = ("from usvx.fmi.isolated import IsolatedSession\nfrom usvx.fmi.session import read\n"
              f"path = {str(fmus['hang'])!r}\ns = IsolatedSession(path, read(path), 'cs', step_timeout=60.0)\n"
              "s.initialize()\nprint(s.pid, flush=True)\n"
              "while True:\n    s.advance(s.refs(['u', 'v', 'r']), [1.0, 0.0, 0.0], 0.01, s.refs(['x']))\n")
    marker = tmp_path / "hanging"
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                         env=dict(os.environ, TMPDIR=str(tmp_path), **{MARKER_ENV: str(marker)}))
    try:
        child = int(p.stdout.readline())
        wait_for("the FMU hangs in its step from t = 1 s", marker.exists, p)  # in the endless doStep
        assert _pid_alive(child)
    finally:
        p.kill()
        p.wait()
    wait_for(f"the child {child} exited after its parent was killed", lambda: not _pid_alive(child), timeout=60)


# C run once by fmi2DoStep at t = 1 s: fork a grandchild that keeps the FMU's stdout and stderr (and
# leaves the process group with setsid() if $USVX_TEST_SETSID is set), says so on stderr, writes
# "PID PGID" into $USVX_TEST_MARKER and sleeps 600 s; the FMU waits for that file (the grandchild is then
# in place, whatever comes next) and goes on. The grandchild makes async-signal-safe calls only: it was
# forked from a process with threads.
FORK_GRANDCHILD = r"""{
    static int forked = 0;
    if (!forked) {
        forked = 1;
        const char *marker = getenv("USVX_TEST_MARKER");
        char tmp[4096], line[64];
        if (marker == NULL || snprintf(tmp, sizeof tmp, "%s.tmp", marker) >= (int) sizeof tmp) abort();
        int escape = getenv("USVX_TEST_SETSID") != NULL;
        pid_t pid = fork();
        if (pid == 0) {
            if (escape) setsid();
            static const char said[] = "grandchild of the FMU: sleeping 600 s\n";
            long v[2] = {(long) getpid(), (long) getpgrp()};
            int n = 0;
            for (int j = 0; j < 2; j++) {
                char digits[24];
                int m = 0;
                long x = v[j];
                do { digits[m++] = (char) ('0' + x % 10); x /= 10; } while (x > 0);
                while (m > 0) line[n++] = digits[--m];
                line[n++] = j == 0 ? ' ' : '\n';
            }
            if (write(2, said, sizeof said - 1) < 0) { }
            int fd = open(tmp, O_WRONLY | O_CREAT | O_TRUNC, 0644);
            if (fd >= 0) { if (write(fd, line, n) < 0) { } close(fd); rename(tmp, marker); }
            struct timespec ts = {600, 0};
            nanosleep(&ts, NULL);
            _exit(0);
        }
        if (pid < 0) abort();
        for (int k = 0; k < 60000 && access(marker, F_OK) != 0; k++) {
            struct timespec ts = {0, 10000000};
            nanosleep(&ts, NULL);
        }
    }
}"""
# how usvx ends -> its exit code; "escaped": it finishes, its grandchild having left the process group
GRANDCHILD_ENDS = {"finished": 0, "crashed": 1, "SIGTERM": 143, "SIGKILL": -9, "escaped": 0}


def _read_to_eof(fd: int, chunks: list) -> None:
    try:
        while chunk := os.read(fd, 65536):
            chunks.append(chunk)
    finally:
        os.close(fd)


def _holding(inode: int) -> list[str]:
    """The processes (other than this one) with a descriptor on the pipe of this inode."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if any(os.readlink(fd) == f"pipe:[{inode}]" for fd in (d / "fd").iterdir()):
                    found.append(f"{d.name}: {(d / 'cmdline').read_bytes().replace(bytes(1), b' ').decode()}")
            except OSError:
                continue
    return found


def _in_group(pgid: int) -> list[str]:
    """The live processes (not zombies) of process group pgid."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                text = (d / "stat").read_text()
            except OSError:
                continue
            state, _, group = text[text.rindex(")") + 2:].split()[:3]
            if int(group) == pgid and state not in "ZX":
                found.append(f"{d.name} ({state})")
    return found


@pytest.mark.parametrize("end", list(GRANDCHILD_ENDS))
def test_a_grandchild_of_the_fmu_never_holds_the_output_of_usvx_open(fmus, tmp_path, end):
    """An FMU whose doStep forks a grandchild that sleeps 600 s holding the FMU's stdout and stderr:
    `usvx run ... 2>&1 | reader` ends (the reader sees end of file) when usvx ends, however it ends (the
    run finished, the FMU crashed, SIGTERM, kill -9 of usvx), what the grandchild printed reached usvx's
    stderr, and no process of the grandchild's process group is left. (The grandchild once held usvx's
    own stderr: `usvx run ... 2>&1 | tee log` did not end before it did.) A grandchild that left the
    group (setsid) is out of usvx's reach, but holds only the pipe usvx relays: the reader's pipe ends."""
    crash = ' if (currentCommunicationPoint >= 1.9995) { printf("the FMU aborts at t = 2 s\\n"); abort(); }'
    crash = crash if end == "crashed" else ""
    fmu = build_fmu(fmus["good"], "{ " + FORK_GRANDCHILD + crash + " }", tmp_path / "forking.fmu")
    path = _scenario(tmp_path / "fork.yaml", fmu, "fork", tmp_path / "out")
    if end.startswith("SIG"):
        _long(path)
    marker, tmpdir = tmp_path / "grandchild", tmp_path / "tmp"
    tmpdir.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), MPLBACKEND="Agg", **{MARKER_ENV: str(marker)})
    env.pop("PYTHONUNBUFFERED", None)  # it would make the child's C stdout unbuffered: usvx must see to it
    if end == "escaped":
        env["USVX_TEST_SETSID"] = "1"
    r, w = os.pipe()
    inode = os.fstat(r).st_ino
    p = subprocess.Popen(_usvx() + ["run", str(path), "-q"], stdin=subprocess.DEVNULL, stdout=w, stderr=w, env=env,
                         start_new_session=True)
    os.close(w)
    chunks: list[bytes] = []
    reader = threading.Thread(target=_read_to_eof, args=(r, chunks), daemon=True)
    reader.start()
    grandchild = group = None
    try:
        text = wait_for("the FMU forked its grandchild", lambda: marker.exists() and marker.read_text(), p)
        grandchild, group = (int(x) for x in text.split())
        if end.startswith("SIG"):
            p.send_signal(getattr(signal, end))
        reader.join(180)
        assert not reader.is_alive(), (f"usvx's output pipe is still open 180 s on (usvx: exit {p.poll()}), held by "
                                       f"{_holding(inode)}")
        assert p.wait(timeout=60) == GRANDCHILD_ENDS[end], b"".join(chunks).decode(errors="replace")
        if end == "escaped":
            assert group == grandchild and _pid_alive(grandchild)  # its own group: left alone, as it asked
        else:
            deadline = time.monotonic() + 60  # after kill -9 the child ends its group itself (within 0.5 s)
            while _in_group(group) and time.monotonic() < deadline:
                time.sleep(0.05)
            left = _in_group(group)
            assert left == [], f"the grandchild {grandchild} outlived usvx by 60 s: its group {group} holds {left}"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        if grandchild is not None and _pid_alive(grandchild):  # the test's own cleanup
            os.kill(grandchild, signal.SIGKILL)
    out = b"".join(chunks).decode(errors="replace")
    assert "Traceback" not in out, out
    if end != "SIGKILL":  # kill -9 can come before usvx relayed it
        assert "grandchild of the FMU: sleeping 600 s" in out, out
    if end == "crashed":
        assert "killed by signal SIGABRT" in out and "in the step from t = 2 s to 2.01 s" in out, out
        assert "the FMU aborts at t = 2 s\n" in out, out  # its C stdout, flushed at each line: not lost,
        assert out.index("the FMU aborts") < out.index("error: the run stopped early"), out  # and before the error
    wait_for("no child of usvx is left", lambda: not left_behind(tmpdir), timeout=60)
    if end != "SIGKILL":  # kill -9 leaves the extracted FMU (nothing can remove it)
        assert list(tmpdir.iterdir()) == []


def test_validate_leaves_no_extracted_fmu_and_no_child(fmus, tmp_path):
    path = _scenario(tmp_path / "v.yaml", fmus["good"], "v")
    r = _cli(["validate", path], tmp_path / "tmp")
    assert r["rc"] == 0, r["stderr"]
    assert r["tmp"] == [] and r["left"] == []


# ------------------------------------------------------------------------ archive checks
def _with_entry(good: Path, out: Path, name: str, data: bytes = b"x") -> Path:
    """The good FMU plus one entry `name` (written as is: zipfile keeps '/', '\\' and '..' in names)."""
    shutil.copy(good, out)
    with zipfile.ZipFile(out, "a", zipfile.ZIP_DEFLATED) as z:
        z.writestr(zipfile.ZipInfo(name), data, compress_type=zipfile.ZIP_DEFLATED)
    assert name in zipfile.ZipFile(out).namelist()
    return out


UNSAFE = [("/tmp/usvx_abs", "an absolute path"), ("C:/usvx_drive", "an absolute path"),
          ("..\\..\\usvx_bs", "a backslash"), ("resources\\x", "a backslash"),
          ("resources/../../usvx_up", "a '..' component"), ("../usvx_up", "a '..' component")]


@pytest.mark.parametrize("entry,why", UNSAFE)
def test_unsafe_entries_are_refused_before_anything_is_unpacked(fmus, tmp_path, entry, why):
    from typer.testing import CliRunner

    from usvx.cli import app

    bad = _with_entry(fmus["good"], tmp_path / "bad.fmu", entry)
    with pytest.raises(FieldError) as err:
        read(bad)
    assert err.value.field == "plant.fmu" and repr(entry) in str(err.value) and why in str(err.value)
    dest = tmp_path / "deep" / "dest"
    dest.mkdir(parents=True)
    with pytest.raises(FieldError):
        extract(bad, dest)
    assert list(dest.iterdir()) == [] and sorted(p.name for p in (tmp_path / "deep").iterdir()) == ["dest"]
    res = CliRunner().invoke(app, ["inspect", str(bad)])
    assert res.exit_code == 2 and why in res.output and "Traceback" not in res.output


def test_validate_refuses_an_unsafe_fmu_with_file_line_and_field(fmus, tmp_path):
    from typer.testing import CliRunner

    from usvx.cli import app

    bad = _with_entry(fmus["good"], tmp_path / "bad.fmu", "..\\..\\usvx_bs")
    path = _scenario(tmp_path / "s.yaml", bad, "s")
    line = next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if ln.strip().startswith("fmu:"))
    res = CliRunner().invoke(app, ["validate", str(path)])
    assert res.exit_code == 2
    assert f"{path}:{line}: plant.fmu:" in res.output and "a backslash" in res.output


def test_size_limit_of_the_unpacked_archive(fmus, tmp_path, monkeypatch):
    """A few kB holding 20 MB of zeros: refused under a 10 MB limit (USVX_MAX_FMU_BYTES), read above it."""
    bomb = _with_entry(fmus["good"], tmp_path / "bomb.fmu", "resources/zeros.bin", bytes(20_000_000))
    assert bomb.stat().st_size < 200_000
    monkeypatch.setenv("USVX_MAX_FMU_BYTES", "10000000")
    with pytest.raises(FieldError) as err:
        read(bomb)
    assert "more than the limit of 10000000 bytes" in str(err.value) and "USVX_MAX_FMU_BYTES" in str(err.value)
    with pytest.raises(FieldError):
        extract(bomb, tmp_path)
    read(fmus["good"])  # well under the limit
    monkeypatch.setenv("USVX_MAX_FMU_BYTES", "30000000")
    assert read(bomb).modelName == "usvx_paper"
    monkeypatch.setenv("USVX_MAX_FMU_BYTES", "lots")
    with pytest.raises(FieldError, match="USVX_MAX_FMU_BYTES: expected a positive number of bytes"):
        read(fmus["good"])
    monkeypatch.delenv("USVX_MAX_FMU_BYTES")
    from usvx.fmi import session

    monkeypatch.setattr(session, "MAX_FMU_BYTES", 1000)  # the default limit is the module's constant
    with pytest.raises(FieldError, match="limit of 1000 bytes"):
        read(fmus["good"])


def _fake(path: Path, root_attrs: str) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("modelDescription.xml", f'<?xml version="1.0"?>\n<fmiModelDescription {root_attrs}/>\n')
    return path


def test_fmi_1_and_a_missing_fmi_version_get_a_clear_message(tmp_path):
    from typer.testing import CliRunner

    from usvx.cli import app

    # FMI 1.0 is run (tests/test_fmi1.py); a 1.0 root element without its body is not readable
    fmi1 = _fake(tmp_path / "fmi1.fmu", 'fmiVersion="1.0" modelName="m" modelIdentifier="m" guid="{0}"')
    with pytest.raises(FieldError) as err:
        read(fmi1)
    assert err.value.field == "plant.fmu" and "not a readable FMI 1.0 model description" in str(err.value)
    res = CliRunner().invoke(app, ["inspect", str(fmi1)])
    assert res.exit_code == 2 and "FMI 1.0" in res.output and "Traceback" not in res.output
    nover = _fake(tmp_path / "nover.fmu", 'modelName="m" guid="{0}"')
    with pytest.raises(FieldError, match="no fmiVersion attribute"):
        read(nover)
    res = CliRunner().invoke(app, ["inspect", str(nover)])
    assert res.exit_code == 2 and "no fmiVersion attribute" in res.output
    v4 = _fake(tmp_path / "v4.fmu", 'fmiVersion="4.0" modelName="m"')
    with pytest.raises(FieldError, match="'4.0' is not an FMI version usvx knows"):
        read(v4)


def test_real_fmi_1_fmus_are_listed_and_read(tmp_path):
    from typer.testing import CliRunner

    from usvx.cli import app

    fmu = dp_ship_folder() / "OSOM.fmu"
    md = read(fmu)  # FMI 1.0 runs since issue 9 (tests/test_fmi1.py drives it)
    assert md.fmiVersion == "1.0" and md.coSimulation is not None
    res = CliRunner().invoke(app, ["inspect", str(fmu)])
    assert res.exit_code == 0 and "FMI 1.0" in res.output and "q[1]" in res.output


def test_inspect_on_a_directory_says_so(tmp_path):
    from typer.testing import CliRunner

    from usvx.cli import app

    res = CliRunner().invoke(app, ["inspect", str(tmp_path)])
    assert res.exit_code == 2 and "is a directory" in res.output and "not found" not in res.output
    res = CliRunner().invoke(app, ["inspect", str(tmp_path / "missing.fmu")])
    assert res.exit_code == 2 and "file not found" in res.output


@pytest.mark.parametrize("isolation", ["process", "none"])
def test_an_fmu_whose_pose_runs_away_ends_the_run_naming_its_output(fmus, tmp_path, isolation):
    """x = 1e300 from t = 1 s (finite, so no non-finite check saw it): once exit 0 with `completed:
    true` and max_abs_error 1e300; now exit 1 naming the FMU's output variable, the value and the time."""
    bad = build_fmu(fmus["good"], "{ i->m.eta[0] = 1e300; }", tmp_path / "runaway.fmu")
    out = tmp_path / "out"
    path = _scenario(tmp_path / "runaway.yaml", bad, "runaway", out, isolation=isolation)
    r = _cli(["run", path, "-q"], tmp_path / "tmp")
    assert r["rc"] == 1, r["stderr"]
    line = next(ln for ln in r["stderr"].splitlines() if ln.startswith("error: the run stopped early"))
    assert "returned x = 1e+300 at t = 1.01 s, beyond 1e+08 (m, rad)" in line, line  # x: the FMU's variable
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and max(m["max_abs_error"]) < 1e3
    assert r["left"] == [] and r["tmp"] == []


def test_what_an_isolated_fmu_writes_into_its_working_folder_never_reaches_the_users(fmus, tmp_path):
    """The child runs in a scratch folder of its own, removed with it (it once ran in the user's
    current folder, so an FMU's log file landed there)."""
    code = '{ FILE *f = fopen("written-by-the-fmu.txt", "a"); if (f) { fputs("x", f); fclose(f); } }'  # stdio.h: in
    bad = build_fmu(fmus["good"], code, tmp_path / "writer.fmu")
    work = tmp_path / "cwd"
    work.mkdir()
    path = _scenario(tmp_path / "writer.yaml", bad, "writer", tmp_path / "out")
    env = dict(os.environ, TMPDIR=str(tmp_path / "tmp"), MPLBACKEND="Agg")
    (tmp_path / "tmp").mkdir()
    p = subprocess.run(_usvx() + ["run", str(path), "-q"], capture_output=True, text=True, env=env, cwd=work,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    assert list(work.iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []  # nor in TMPDIR
