"""Progress on the terminal (usvx.io.progress, README "Commands"): drawn on a terminal only, silent
with --quiet or when standard error is piped. One real terminal (a pseudo-terminal) for `usvx run`;
the other commands in this process with standard error taken for a terminal."""
import os
import re
import subprocess
import sys

import pytest
import yaml

from conftest import ROOT, console_script, usvx_in_process
from usvx.io import progress

PAPER = ROOT / "scenarios" / "paper.yaml"
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
USVX = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def _on_pty(args, cwd) -> tuple[int, str, str]:
    """Run usvx with standard error on a pseudo-terminal (standard output piped): (code, stdout, the terminal's text)."""
    master, slave = os.openpty()
    try:
        p = subprocess.Popen([*USVX, *map(str, args)], stdout=subprocess.PIPE, stderr=slave, cwd=cwd,
                             env={**os.environ, "TERM": "xterm", "COLUMNS": "120"})
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        out = p.stdout.read().decode()
        code = p.wait(timeout=300)
    finally:
        os.close(master)
    return code, out, b"".join(chunks).decode(errors="replace")


def test_run_shows_simulated_time_and_eta_on_a_terminal_only(tmp_path):
    args = ["run", PAPER, "--out", tmp_path / "a", "--no-plots", "--set", "simulation.duration=30"]
    code, out, term = _on_pty(args, tmp_path)
    assert code == 0, term
    text = ANSI.sub("", term).replace("\r", "\n")
    assert "paper: simulating" in text and "ETA" in text, text[-2000:]
    times = [float(t) for t in re.findall(r"t = ([0-9.]+) / 30 s", text)]
    assert times and max(times) <= 30 and times == sorted(times), times  # simulated time, rising to the duration
    assert "paper: 300 steps" in out  # the summary on standard output, unchanged
    code, out, term = _on_pty([*args, "-q"], tmp_path)  # --quiet: nothing on the terminal
    assert code == 0 and term == "" and out == "", term
    piped = usvx_in_process(*args, cwd=tmp_path)  # standard error not a terminal (captured): nothing drawn
    assert piped.returncode == 0 and "simulating" not in piped.stderr and "\x1b[" not in piped.stderr


@pytest.fixture
def terminal(monkeypatch):
    """Standard error taken for a terminal: what the commands draw lands in the captured stderr."""
    monkeypatch.setattr(progress, "terminal", lambda: True)


def _usvx(*args, cwd):
    return usvx_in_process(*args, cwd=cwd, env={"MPLBACKEND": "Agg"})


def test_validate_shows_its_checks_and_quiet_silences_them(terminal, tmp_path):
    res = _usvx("validate", PAPER, cwd=tmp_path)
    assert res.returncode == 0 and "paper: building and checking" in ANSI.sub("", res.stderr), res.stderr
    res = _usvx("validate", PAPER, "-q", cwd=tmp_path)
    assert res.returncode == 0 and "building" not in res.stderr and "\x1b[" not in res.stderr


def test_a_first_compile_is_shown(terminal, tmp_path, monkeypatch):
    from usvx.control import compiled

    if compiled.compiler() is None:
        pytest.skip("no C compiler: nothing is compiled")
    monkeypatch.setenv("USVX_CACHE_DIR", str(tmp_path / "cache"))  # an empty cache: every Function compiles
    monkeypatch.setattr(compiled, "_LOADED", {})
    res = _usvx("validate", PAPER, "--set", "mpc.horizon=13", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert re.search(r"compiling \w+ \(first use, then cached\)", ANSI.sub("", res.stderr)), res.stderr


def test_calibrate_shows_each_run_of_a_round(terminal, tmp_path):
    data = yaml.safe_load((ROOT / "scenarios" / "paper_random.yaml").read_text())
    data["simulation"] = {"duration": 3.0, "substeps": 5}
    data["output"] = {"dir": str(tmp_path / "runs" / "{name}"), "plots": False}
    data["calibration"] = {"repeat": 3, "seed": 1, "rounds": 2}
    src = tmp_path / "s.yaml"
    src.write_text(yaml.safe_dump(data, sort_keys=False))
    res = _usvx("calibrate", src, "--out", tmp_path / "c.yaml", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = ANSI.sub("", res.stderr)
    for n in (1, 2, 3):  # drawn as each run ends
        assert re.search(rf"paper_random: calibrating .* round 0: {n}/3 runs", text), text
    assert "round 0: tube.w_max" in res.stdout  # each round's line, as before
    res = _usvx("calibrate", src, "--out", tmp_path / "d.yaml", "-q", cwd=tmp_path)
    assert res.returncode == 0 and res.stderr == "" and res.stdout == ""
    assert (tmp_path / "c.yaml").read_text().split("\n", 1)[1] == (tmp_path / "d.yaml").read_text().split("\n", 1)[1]


def test_identify_shows_its_four_experiments(terminal, tmp_path, vessel_fmu):
    data = yaml.safe_load((ROOT / "scenarios" / "cosim_vessel_forces.yaml").read_text())
    data["plant"]["fmu"] = str(vessel_fmu)
    data["plant"]["velocity_loop"]["identify"] = {"amplitude": [0.02, 0.01, 0.005], "duration": 2.0}
    src = tmp_path / "s.yaml"
    src.write_text(yaml.safe_dump(data, sort_keys=False))
    res = _usvx("identify", src, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = ANSI.sub("", res.stderr)
    names = ("zero force", "force step on x", "force step on y", "torque step on psi")
    for i, name in enumerate(names, 1):  # drawn as each experiment starts
        assert f"experiment {i}/4 ({name})" in text, text
    quiet = _usvx("identify", src, "-q", cwd=tmp_path)
    assert quiet.returncode == 0 and quiet.stderr == "" and quiet.stdout == res.stdout  # the same fit, printed
