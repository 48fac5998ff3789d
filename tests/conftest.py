import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import settings

from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Hypothesis profiles. `ci` (the default, also for the README's plain `python -m pytest -q`): the
# examples are derived from each test's own source (derandomize), no example database, so every
# run tests the same cases. `explore` (HYPOTHESIS_PROFILE=explore): many random examples, to hunt
# for counterexamples by hand; whatever it finds becomes an @example of the test. The property
# tests set no max_examples of their own, so the profile's count applies to each of them.
settings.register_profile("ci", max_examples=50, derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("explore", max_examples=2000, derandomize=False, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def in_ci() -> bool:
    """True under CI (.ci/run sets CI): a dependency or file that CI provides must then be there."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def unavailable(reason: str, module_level: bool = False):
    """Skip with a one-line reason on a developer's machine; fail under CI, which installs it."""
    reason = " ".join(str(reason).split())
    if in_ci():
        pytest.fail(f"{reason} (CI provides it, so this is an error there)", pytrace=False)
    pytest.skip(reason, allow_module_level=module_level)


def need_module(name: str, hint: str, module_level: bool = True):
    """Import `name`, else unavailable(...) naming what to install (`hint`)."""
    try:
        return __import__(name)
    except (ImportError, OSError) as err:  # OSError: a native library of the package is missing
        unavailable(f"{name} cannot be imported ({type(err).__name__}: {err}); {hint}", module_level)


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_model(ROOT / "scenarios" / "paper.yaml", Scenario)


def variant(sc: Scenario, **sections) -> Scenario:
    """A copy of sc with some sections updated, re-validated."""
    data = sc.model_dump(mode="json")
    for key, value in sections.items():
        same_kind = not isinstance(value, dict) or value.get("kind", data.get(key, {}).get("kind")) == data.get(key, {}).get("kind")
        if isinstance(value, dict) and isinstance(data.get(key), dict) and same_kind:
            data[key].update(value)
        else:
            data[key] = value
    return Scenario.model_validate(data)


def import_ecospy():
    """ecospy, else a skip (a failure under CI, whose .ci/run installs it and libtbb12)."""
    try:
        import ecospy
    except OSError as e:  # its native library needs libtbb.so.12
        unavailable(f"ecospy's native library cannot be loaded ({e}); apt-get install libtbb12")
    except ImportError as e:
        unavailable(f"ecospy cannot be imported ({e}); pip install -e '.[test]'")
    return ecospy


def ecos_program(tmp_path: pathlib.Path) -> pathlib.Path:
    """ecospy's `ecos` program (copied into tmp_path with the executable bit, which the wheel omits)."""
    exe = pathlib.Path(import_ecospy().__file__).parent / "binaries" / "ecos"
    if not os.access(exe, os.X_OK):
        exe = pathlib.Path(shutil.copy(exe, tmp_path / "ecos"))
        exe.chmod(exe.stat().st_mode | 0o100)
    return exe


def console_script(name: str, fallback: list[str]) -> list[str]:
    """A console script of this interpreter's environment (else one on PATH, else `fallback`)."""
    exe = pathlib.Path(sys.executable).with_name(name)
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    return [found] if found else fallback


def wait_for(what: str, ready, proc=None, timeout: float = 120.0, poll: float = 0.02):
    """Poll ready() until it returns something true (returned), failing after timeout s with a message
    naming what was awaited; proc (a Popen): fail at once, with its output, if it ends meanwhile. For
    the tests that signal a process once it has reached a phase: an event, never a fixed sleep."""
    deadline = time.monotonic() + timeout
    while True:
        got = ready()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate() if (proc.stdout or proc.stderr) else (None, None)
            raise AssertionError(f"the process ended (exit {proc.returncode}) before {what}\n{out or ''}\n{err or ''}")
        if time.monotonic() >= deadline:
            raise AssertionError(f"no sign within {timeout:g} s that {what}")
        time.sleep(poll)


_LOOP_MARKER = """
import sys
from pathlib import Path
from usvx.experiment.build import Experiment
marker, at = Path(sys.argv.pop(1)), int(sys.argv.pop(1))
nodes = Experiment.nodes
def marking(self, k):
    if k == at:
        marker.touch()
    return nodes(self, k)
Experiment.nodes = marking
from usvx.cli import app
app()
"""


def usvx_marking_loop(marker: pathlib.Path, at_sample: int = 10) -> list[str]:
    """The usvx command (its arguments follow) with the closed loop of experiment.run creating `marker`
    as it starts sample `at_sample` (samples 0 .. at_sample - 1 computed, in memory), through a wrapper
    of Experiment.nodes: the event a test waits for before it signals a run in its loop (the loop itself
    writes nothing a test could watch)."""
    return [sys.executable, "-c", _LOOP_MARKER, str(marker), str(at_sample)]


# A shell starts background jobs with SIGINT ignored (`pytest ... &`, `nohup`), and Python then keeps it
# ignored: the Ctrl-C tests would see no KeyboardInterrupt, in this process or in the usvx processes
# they start (which inherit the ignored disposition). Take SIGINT back, as in a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def vessel_fmu(tmp_path_factory) -> pathlib.Path:
    """The CyberShip II FMU (fmu/vessel3dof.py), built once per test session by fmu/build.py."""
    out = tmp_path_factory.mktemp("vessel_fmu")
    root = pathlib.Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "fmu" / "build.py"), str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return out / "Vessel3DOF.fmu"


@pytest.fixture(autouse=True, scope="session")
def compiled_cache(tmp_path_factory):
    """Compiled CasADi Functions (usvx.control.compiled) are kept in this session's folder, not in the
    user's cache; the usvx processes the tests start inherit it. A USVX_CACHE_DIR already set is kept."""
    if not os.environ.get("USVX_CACHE_DIR"):
        os.environ["USVX_CACHE_DIR"] = str(tmp_path_factory.mktemp("compiled"))
    yield


def usvx_in_process(*args, cwd, env: dict | None = None) -> subprocess.CompletedProcess:
    """`usvx ARGS` run in this process through typer's CliRunner, in the working folder cwd with env
    added to the environment (both restored after): the command's exit code, stdout and stderr, as a
    CompletedProcess. An exception that escaped usvx's handler is appended to stderr as its
    traceback. For the many-case input tests: no interpreter start and no imports per case; the
    console script's own exit path is tested by tests/test_cli_errors.py."""
    import traceback

    from typer.testing import CliRunner

    from usvx.cli import app

    argv = [str(a) for a in args]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    saved_env = {k: os.environ.get(k) for k in (env or {})}
    here = os.getcwd()
    os.chdir(cwd)
    os.environ.update(env or {})
    try:
        res = CliRunner().invoke(app, argv)
    finally:
        os.chdir(here)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        for s, h in handlers.items():
            signal.signal(s, h)
    stderr = res.stderr
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        stderr += "Traceback (escaped usvx's handler):\n" + "".join(traceback.format_exception(res.exception))
    return subprocess.CompletedProcess(["usvx", *argv], res.exit_code, res.stdout, stderr)


DP_SHIP_FMUS = ("OSOM", "ThMPC", "NLPobserver")  # what the DP-ship tests load from $USVX_DP_SHIP


def dp_ship_folder() -> pathlib.Path:
    """The OSP DP-ship FMUs ($USVX_DP_SHIP; third-party, never in the repository). Unset: skip with one
    line on a bare clone, fail under CI (whose .ci/run provides them). Set but without the FMUs: fail,
    naming what is missing (a wrong path must not pass as a skip)."""
    env = os.environ.get("USVX_DP_SHIP", "").strip()
    if not env:
        unavailable("USVX_DP_SHIP is not set: export USVX_DP_SHIP=/path/to/osp-dp-ship (the OSP DP-ship FMUs)")
    folder = pathlib.Path(env)
    missing = [f"{n}.fmu" for n in DP_SHIP_FMUS if not (folder / f"{n}.fmu").is_file()]
    if missing:
        pytest.fail(f"USVX_DP_SHIP={env} lacks {', '.join(missing)}: point it at the OSP DP-ship folder", pytrace=False)
    return folder


def left_behind(tmpdir) -> list[str]:
    """Processes (other than this one) whose environment has TMPDIR=tmpdir: children left behind by a
    command run with that TMPDIR ("PID: command line" each; Linux's /proc, else [])."""
    marker = f"TMPDIR={tmpdir}".encode()
    found = []
    proc = pathlib.Path("/proc")
    for d in proc.iterdir() if proc.is_dir() else ():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone meanwhile, or not ours
            continue
        if marker in env:
            found.append(f"{d.name}: {cmd}")
    return found
