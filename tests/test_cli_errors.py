"""The CLI's one error handler (usvx.cli._handled): every error a line on stderr and an exit code,
never a traceback unless asked (--debug, USVX_DEBUG=1); the two tracebacks that once reached users.
"""
from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest
import yaml
from typer.testing import CliRunner

from conftest import ROOT, console_script, dp_ship_folder
from usvx.cli import app

PAPER = ROOT / "scenarios" / "paper.yaml"


def _usvx(*args, env=None, cwd=None) -> subprocess.CompletedProcess:
    cmd = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"]) + [str(a) for a in args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=600)


def test_export_fmu_with_a_failing_gcc_exits_2_with_one_line(tmp_path):
    """It was a RuntimeError traceback with exit 1 (export-controller said the same case with exit 2)."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    gcc = bin_ / "gcc"
    gcc.write_text("#!/bin/sh\necho 'cc1: fatal error: out of memory' >&2\nexit 1\n")
    gcc.chmod(gcc.stat().st_mode | stat.S_IXUSR)
    env = {**os.environ, "PATH": f"{bin_}{os.pathsep}{os.environ['PATH']}"}
    res = _usvx("export-fmu", PAPER, "--out", tmp_path / "p.fmu", env=env)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stderr.startswith(f"error: {PAPER}: gcc failed building the FMU's binary (cc1: fatal error: out of "
                                 "memory)"), res.stderr
    assert not (tmp_path / "p.fmu").exists()


def test_export_system_of_a_structure_with_a_comment_inside_its_root(tmp_path):
    """It was `TypeError: cannot serialize <cyfunction Comment>` (an lxml tree given to xml.etree)."""
    dp_ship_folder()
    text = (ROOT / "fmu" / "dp_ship" / "OspSystemStructure.xml").read_text()
    head, sep, tail = text.partition("<Simulators>")
    (tmp_path / "OspSystemStructure.xml").write_text(head + "<!-- a user's note -->\n  " + sep + tail)
    data = yaml.safe_load((ROOT / "scenarios" / "dp_ship_hold.yaml").read_text())
    data["plant"]["structure"] = "OspSystemStructure.xml"
    sc = tmp_path / "s.yaml"
    sc.write_text(yaml.safe_dump(data, sort_keys=False))
    res = _usvx("export-system", sc, "--out", tmp_path / "sys", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    written = (tmp_path / "sys" / "OspSystemStructure.xml").read_text()
    assert "controller" in written and "Traceback" not in res.stderr


def test_an_unexpected_error_is_one_line_and_debug_shows_its_chain(monkeypatch):
    from usvx import experiment

    def broken(*a, **kw):
        try:
            raise KeyError("inner cause")
        except KeyError as err:
            raise RuntimeError("outer") from err

    monkeypatch.setattr(experiment, "build", broken)
    res = CliRunner().invoke(app, ["validate", str(PAPER)])
    assert res.exit_code == 1
    assert res.output.strip().splitlines() == [
        "error: internal error: RuntimeError: outer (a bug in usvx: please report it, with the traceback that "
        "--debug or USVX_DEBUG=1 prints)"]
    res = CliRunner().invoke(app, ["--debug", "validate", str(PAPER)])
    assert res.exit_code == 1 and "Traceback" in res.output and "inner cause" in res.output, res.output
    assert "The above exception was the direct cause" in res.output
    monkeypatch.setenv("USVX_DEBUG", "1")
    res = CliRunner().invoke(app, ["validate", str(PAPER)])
    assert res.exit_code == 1 and "Traceback" in res.output


def test_paths_that_cannot_be_names_exit_2_with_one_line(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for args in (["export-controller", PAPER, "--out", afile / "c.fmu"],
                 ["export-controller", PAPER, "--out", tmp_path / ("a" * 300 + ".fmu")],
                 ["run", PAPER, "--out", tmp_path / ("b" * 300), "-q", "--no-plots"]):
        res = _usvx(*args, cwd=tmp_path)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    data = yaml.safe_load(PAPER.read_text())
    data["output"] = {"dir": "x\0y"}
    (tmp_path / "n.yaml").write_text(yaml.safe_dump(data))
    res = _usvx("run", tmp_path / "n.yaml", "-q", cwd=tmp_path)
    assert res.returncode == 2 and "NUL" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_version_and_short_help():
    from importlib.metadata import version

    res = _usvx("--version")
    assert res.returncode == 0 and res.stdout == f"usvx {version('usvx')}\n"
    res = _usvx("-h")
    assert res.returncode == 0 and "Usage" in res.stdout and "--debug" in res.stdout
    res = _usvx("run", "-h")
    assert res.returncode == 0 and "--out" in res.stdout


def test_a_long_legal_out_an_empty_out_and_a_home_relative_output_dir(tmp_path):
    """A 250-character --out once failed as 'File name too long' (the hidden name beside it is longer);
    --out "" was silently ignored; output.dir: ~/x made a folder named '~'."""
    long = tmp_path / ("c" * 250)
    res = _usvx("run", PAPER, "--out", long, "-q", "--no-plots", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert (long / "metrics.json").is_file() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    res = _usvx("run", PAPER, "--out", "", "-q", "--no-plots", cwd=tmp_path)
    assert res.returncode == 2 and "--out: an empty folder name" in res.stderr, res.stderr
    data = yaml.safe_load(PAPER.read_text())
    data["output"] = {"dir": "~/from-home", "plots": False}
    (tmp_path / "h.yaml").write_text(yaml.safe_dump(data))
    home = tmp_path / "home"
    home.mkdir()
    res = _usvx("run", tmp_path / "h.yaml", "-q", cwd=tmp_path, env={**os.environ, "HOME": str(home)})
    assert res.returncode == 0, res.stderr
    assert (home / "from-home" / "metrics.json").is_file() and not (tmp_path / "~").exists()


def test_every_usvx_exception_is_a_usvx_error():
    """One base (usvx.errors.UsvxError, with its exit code) for every error class usvx defines; the
    stop signal (errors.Stopped) is a KeyboardInterrupt, as Ctrl-C is."""
    import importlib
    import inspect
    import pkgutil

    import usvx
    from usvx.errors import Stopped, UsvxError

    found = []
    for info in pkgutil.walk_packages(usvx.__path__, "usvx."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == info.name:
                found.append(obj)
    assert len(found) >= 10, found
    bad = [f"{c.__module__}.{c.__name__}" for c in found if not issubclass(c, UsvxError) and c is not Stopped]
    assert not bad, bad
    assert all(isinstance(c.exit_code, int) for c in found if issubclass(c, UsvxError))


BAD = """name: bad
gains:
  Lambda: [-1000, -1, -1]
tube:
  w_max: [5, 5, 5]
"""


def test_validate_reports_every_problem_and_run_the_first(tmp_path):
    """Four independent faults (a gain too fast for the step, a tube wider than E, the input set and the
    terminal set it empties): validate names all four, by line, the absent sections without a line;
    run stops at the first and writes nothing."""
    f = tmp_path / "bad.yaml"
    f.write_text(BAD)
    r = _usvx("validate", f)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert all(line.startswith("error: ") for line in lines), r.stderr
    fields = [line.split(": ")[2] for line in lines]
    assert sorted(fields) == ["constraints.velocity_min", "gains.Lambda.0", "gains.terminal_level", "tube.w_max"]
    where = {line.split(": ")[2]: line.split(": ")[1] for line in lines}
    assert where == {"constraints.velocity_min": str(f), "gains.terminal_level": f"{f}:2",
                     "gains.Lambda.0": f"{f}:3", "tube.w_max": f"{f}:5"}
    assert "Traceback" not in r.stderr
    run = _usvx("run", f, "--out", tmp_path / "out")
    assert run.returncode == 2
    assert run.stderr.count("error: ") == 1 and "gains.Lambda.0" in run.stderr
    assert not (tmp_path / "out").exists()


def test_validate_of_a_sound_scenario_says_ok_once():
    r = _usvx("validate", PAPER)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count(": ok (") == 1


def test_findings_strict_raises_the_first_and_collecting_keeps_all():
    from usvx.errors import FieldError, Problems
    from usvx.experiment.checks import Findings

    def bad(field):
        raise FieldError(field, "no")

    with pytest.raises(FieldError) as first:
        Findings().check(bad, "a")
    assert first.value.field == "a"
    found = Findings(collect=True)
    assert found.check(bad, "a") is None and found.check(lambda: 3) == 3 and found.check(bad, "b") is None
    with pytest.raises(Problems) as every:
        found.done()
    assert [e.field for e in every.value.errors] == ["a", "b"]
    Findings(collect=True).done()  # nothing found: no error
