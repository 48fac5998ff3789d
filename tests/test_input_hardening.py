"""Hardened inputs (issue 12, items 3a, 6, 7 and 9): each bad value found by the adversarial review is
refused with exit 2, the right field, the file and line where it is, no traceback and nothing written.

The cases run through the CLI (`usvx validate` / `usvx run`, in this process by typer's CliRunner: the
console script's exit path is tests/test_cli_errors.py's); the expected line numbers are found in the written file by a plain text search, not by usvx's LineMap. The loader's
limits (depth, integer digits, file size) are also checked in-process at their exact boundaries.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from conftest import ROOT, console_script, usvx_in_process
from usvx.errors import FieldError
from usvx.experiment import build
from usvx.experiment.checks import numeric
from usvx.spec.loader import MAX_DEPTH, MAX_INT_DIGITS, InputError, load_yaml

PAPER = ROOT / "scenarios" / "paper.yaml"


def _usvx() -> list[str]:
    return console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def cli(*args, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(_usvx() + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**os.environ, **(env or {})})


# ------------------------------------------------------------------ scenario files


def paper_data() -> dict:
    return yaml.safe_load(PAPER.read_text())


def changed(**sections) -> dict:
    """paper.yaml with some keys replaced: changed(filter={"wn": x}) updates filter.wn; a non-dict value
    (or a dict with another 'kind') replaces the section."""
    data = paper_data()
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict) and value.get("kind", data[key].get("kind")) == \
                data[key].get("kind"):
            data[key].update(value)
        else:
            data[key] = value
    return data


class _Dumper(yaml.SafeDumper):
    """Mappings in block style; a list of scalars in flow style, on its key's line."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence(
    "tag:yaml.org,2002:seq", v, flow_style=not any(isinstance(x, (list, dict)) for x in v)))


def dump(data: dict) -> str:
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False)


def line_of(text: str, dotted: str) -> int:
    """1-based line of the key at `dotted` (list indices skipped: flow lists sit on their key's line),
    by a text search of the block-style YAML that yaml.safe_dump writes."""
    lines = text.splitlines()
    pos, indent = 0, -1
    for key in (k for k in dotted.split(".") if not k.isdigit()):
        for i in range(pos, len(lines)):
            m = re.match(r"^(\s*)(- )?" + re.escape(key) + r":", lines[i])
            if m and len(m.group(1)) + len(m.group(2) or "") > indent:
                pos, indent = i, len(m.group(1)) + len(m.group(2) or "")
                break
        else:
            raise AssertionError(f"{dotted}: key {key} not found")
    return pos + 1


@dataclass(frozen=True)
class Case:
    id: str
    data: dict | None  # scenario data, dumped to <id>.yaml; None: `text` is the file
    field: str | None  # the field the message must name (None: a loader message without a field)
    fragments: tuple[str, ...] = ()
    text: str | None = None  # the file's text, when it cannot be written by yaml.safe_dump
    line: int | None = None  # expected line when `text` is given
    command: str = "validate"  # or "run" (with --out, or without when the name is the problem)
    env: dict = field(default_factory=dict)


def _big_int_text() -> str:
    data = changed(mpc={"horizon": 777777})
    return dump(data).replace("777777", "9" * 5000)


def _deep_text() -> str:
    return "name: deep\nvessel:\n  initial_pose: " + "[" * 1000 + "]" * 1000 + "\n"


REF_FASTER = changed(constraints={"velocity_bounds_on": "absolute", "velocity_min": [-2.0, -2.0, -2.0],
                                  "velocity_max": [2.0, 2.0, 1.0]})
SHORT = {"duration": 1.0, "substeps": 10, "steady_window": 0.5}

CASES = [
    # 3a: the name becomes a folder name
    Case("name_dotdot", changed(name=".."), "name", ("'..'", "never '.' or '..'")),
    Case("name_dot", changed(name="."), "name", ("'.'",)),
    Case("name_slash", changed(name="a/../.."), "name", ("'a/../..'",)),
    # 6: sizes before allocation
    Case("dt_tiny", changed(mpc={"dt": 1e-300}), "mpc.dt", ("time grid", "2e+07")),
    Case("dt_long_run", changed(mpc={"dt": 1e-4}, simulation={"duration": 1000.0, "substeps": 10, "steady_window": 5.0}),
         "mpc.dt", ("time grid", "2e+08 points")),
    Case("random_interval_tiny", changed(disturbance={"kind": "random", "amplitude": [0.1, 0.1, 0.05], "interval": 1e-9}),
         "disturbance.interval", ("knots", "1e+07")),
    Case("random_interval_tiny_in_sum", changed(disturbance={"kind": "sum", "terms": [
        {"kind": "none"}, {"kind": "random", "amplitude": [0.1, 0.1, 0.05], "interval": 1e-9}]}),
         "disturbance.terms.1.interval", ("knots",)),
    # 6: .inf / .nan that reached terminal.check (LinAlgError)
    Case("waypoints_speed_inf", changed(command={"kind": "waypoints", "points": [[0, 0], [5, 5]], "speed": float("inf")}),
         "command.speed", ("finite",)),
    Case("circle_radius_nan", changed(command={"kind": "circle", "radius": float("nan")}), "command.radius", ("finite",)),
    Case("circle_speed_inf", changed(command={"kind": "circle", "speed": float("inf")}), "command.speed", ("finite",)),
    Case("circle_start_angle_inf", changed(command={"kind": "circle", "start_angle": float("inf")}),
         "command.start_angle", ("finite",)),
    Case("line_heading_nan", changed(command={"kind": "line", "heading": float("nan")}), "command.heading", ("finite",)),
    Case("lemniscate_size_inf", changed(command={"kind": "lemniscate", "size": float("inf")}), "command.size",
         ("finite",)),
    Case("filter_wn_inf", changed(filter={"wn": float("inf")}), "filter.wn", ("finite",)),
    Case("filter_zeta_nan", changed(filter={"zeta": float("nan")}), "filter.zeta", ("finite",)),
    Case("lambda_huge", changed(gains={"Lambda": [-1e308, -0.5, -0.5]}), "gains.Lambda.0", ("-1000",)),
    # 6: OverflowError, RecursionError, a 5000-digit integer
    Case("filter_wn_huge", changed(filter={"wn": 1e300}), "filter.wn", ("less than or equal to 1000",)),
    # in range, but too fast for the step dt / substeps: they overflowed mid-run (exit 1, no field named)
    Case("lambda_too_fast_for_the_step", changed(gains={"Lambda": [-1000, -1000, -1000]}), "gains.Lambda.0",
         ("too fast for the step h = mpc.dt / simulation.substeps = 0.01 s", "keep |Lambda_ii| <= 200 1/s")),
    Case("observer_gains_too_fast_for_the_step",
         changed(controller={"kind": "offset_free"}, observer={"gains": {"L1": [1e6] * 3, "L2": [1e6] * 3}},
                 tube={"shape": "box", "w_max": [0.1, 0.1, 0.05]}),
         "observer.gains", ("fastest pole", "too fast for the step", "within 200 rad/s")),
    Case("yaml_depth_1000", None, None, ("nested deeper than 100 levels",), text=_deep_text(), line=3),
    Case("int_5000_digits", None, None, ("integer of 5000 digits", "at most 30"), text=_big_int_text(),
         line=line_of(_big_int_text(), "mpc.horizon")),
    # 9: wrong field before
    Case("pose_huge", changed(vessel={"initial_pose": [1e308, 0.0, 0.0]}), "vessel.initial_pose.0",
         ("less than or equal to 100000000",)),
    Case("command_pose_huge", changed(command={"pose": [0.0, 1e308, 0.0]}), "command.pose.1",
         ("less than or equal to 100000000",)),
    Case("Q_huge", changed(gains={"Q": [1e308, 1.0, 1.0]}), "gains.Q.0", ("less than or equal to",)),
    Case("R_tiny", changed(gains={"R": [1e-300, 0.2, 0.2]}), "gains.R", ("eigenvalues of R", "1e-12")),
    Case("Q_2x2", changed(gains={"Q": [[1.0, 0.0], [0.0, 1.0]]}), "gains.Q",
         ("3-list (the diagonal) or a 3x3 nested list", "got a 2x2 nested list")),
    Case("P_2x2", changed(gains={"P": [[1.0, 0.0], [0.0, 1.0]]}), "gains.P", ("3x3 nested list",)),
    # 9: no field before (the plant state became non-finite at step 0)
    Case("current_speed_inf", changed(disturbance={"kind": "current", "speed": float("inf")}), "disturbance.speed",
         ("finite",)),
    Case("current_direction_nan", changed(disturbance={"kind": "current", "speed": 0.1, "direction": float("nan")}),
         "disturbance.direction", ("finite",)),
    Case("random_interval_inf", changed(disturbance={"kind": "random", "amplitude": [0.1, 0.1, 0.05],
                                                     "interval": float("inf")}), "disturbance.interval", ("finite",)),
    # 9: silently accepted before
    Case("horizon_yes", changed(mpc={"horizon": True}), "mpc.horizon", ("not a boolean",)),
    Case("wn_true", changed(filter={"wn": True}), "filter.wn", ("not a boolean",)),
    Case("Q_entry_true", changed(gains={"Q": [1.0, True, 1.0]}), "gains.Q.1", ("not a boolean",)),
    # 9: misleading advice before
    Case("reference_faster_than_absolute_limits", REF_FASTER, "constraints.velocity_max",
         ("the reference itself exceeds the absolute limit on u", "filter.wn", "m/s above velocity_max[0] = 2")),
    Case("reference_faster_empties_the_tightened_set",
         {**REF_FASTER, "tube": {"shape": "ball", "w_max": 0.3}, "constraints": {**REF_FASTER["constraints"],
                                                                              "error_max": [5.0, 5.0, 5.0]}},
         "constraints.velocity_max", ("tightened input set V (-) K Omega is empty", "the reference itself exceeds",
                                      "about wn <= 1.4")),
    # (weights_spread, R = 1e-7 I, is gone: DAQP's plugin failed on it, and usvx's structured QP, PROXQP, OSQP
    # and qpOASES solve it; the schema's WEIGHT_SPREAD still refuses spreads above 1e12)
    # `usvx run` stops at the same checks and writes nothing
    Case("run_name_dotdot_default_out", changed(name="..", simulation=SHORT), "name", ("'..'",), command="run-default"),
    Case("run_dt_tiny", changed(mpc={"dt": 1e-300}, simulation=SHORT), "mpc.dt", command="run"),
    Case("run_current_speed_inf", changed(disturbance={"kind": "current", "speed": float("inf")}, simulation=SHORT),
         "disturbance.speed", command="run"),
    Case("run_reference_faster", {**REF_FASTER, "simulation": SHORT}, "constraints.velocity_max", command="run"),
    Case("run_yaml_depth", None, None, ("nested deeper",), text=_deep_text(), line=3, command="run"),
    # the size limit is an environment variable
    Case("file_limit_env", paper_data(), None, ("larger than 0.0005 MB", "USVX_MAX_FILE_MB"),
         env={"USVX_MAX_FILE_MB": "0.0005"}),
    Case("file_limit_env_garbage", paper_data(), None, ("USVX_MAX_FILE_MB", "'lots'"), env={"USVX_MAX_FILE_MB": "lots"}),
]


def _write(case: Case, folder: Path) -> Path:
    path = folder / f"{case.id}.yaml"
    path.write_text(case.text if case.text is not None else dump(case.data))
    return path


def _args(case: Case, path: Path, cwd: Path) -> list:
    if case.command == "run":
        return ["run", path, "--out", cwd / "out", "--no-plots"]
    if case.command == "run-default":  # no --out: the scenario's output.dir, runs/{name}, in cwd
        return ["run", path, "--no-plots"]
    return ["validate", path]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Every case once, in this process (usvx_in_process): its own folder holds the file; the run's
    working folder is empty."""
    root = tmp_path_factory.mktemp("hardening")

    def one(case: Case):
        folder = root / case.id
        cwd = folder / "cwd"
        cwd.mkdir(parents=True)
        path = _write(case, folder)
        return case.id, (usvx_in_process(*_args(case, path, cwd), cwd=cwd, env=case.env), path, cwd)

    return dict(one(case) for case in CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_exits_2_naming_the_field(case, results):
    res, path, cwd = results[case.id]
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    msg = lines[0]
    if case.env:  # the limit itself: the file, no line
        assert msg.startswith(f"error: {path}: ") or msg.startswith("error: USVX_MAX_FILE_MB: "), msg
    elif case.field is None:
        assert msg.startswith(f"error: {path}:{case.line}: "), msg
    else:
        text = path.read_text()
        line = line_of(text, case.field)
        assert msg.startswith(f"error: {path}:{line}: {case.field}: "), (msg, line)
    for fragment in case.fragments:
        assert fragment in msg, (fragment, msg)
    assert not any(cwd.iterdir()), sorted(cwd.rglob("*"))  # nothing written: neither --out nor runs/{name}


def test_a_valid_scenario_still_validates_with_ints_for_floats(tmp_path):
    """Ints stay numbers (only booleans are refused): the paper with wn: 4 and duration: 20 as ints is
    the paper."""
    data = changed(filter={"wn": 4}, simulation={"duration": 20, "substeps": 10, "steady_window": 5})
    path = tmp_path / "ints.yaml"
    path.write_text(dump(data))
    assert "wn: 4\n" in path.read_text()
    a, b = cli("validate", path, cwd=tmp_path), cli("validate", PAPER, cwd=tmp_path)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert a.stdout.replace(str(path), "F") == b.stdout.replace(str(PAPER), "F")


def test_50_mb_yaml_list_is_refused_by_its_size(tmp_path):
    """Item 7: a 50 MB list is refused from its size, before it is parsed (it used to run > 200 s)."""
    path = tmp_path / "big.yaml"
    with path.open("w") as f:
        f.write("name: big\nwaypoints:\n")
        f.write("- [1.0, 2.0]\n" * (50_000_000 // 13 + 1))
    assert path.stat().st_size > 50e6
    res = cli("validate", path, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert res.stderr.strip() == (f"error: {path}: file larger than 10 MB, the limit for a YAML file (set "
                                  "USVX_MAX_FILE_MB to a larger number of megabytes to allow it)")


# ------------------------------------------- the reference faster than absolute limits


def _filter_u_bar(zeta, wn, target, t):
    """u_bar of the paper's command filter (eq. 3) from rest at 0, by an ODE solver: independent of usvx."""
    def rhs(_, s):
        eta, rate = s[:3], s[3:]
        return np.concatenate([rate, wn**2 * (target - eta) - 2 * zeta * wn * rate])

    sol = solve_ivp(rhs, (0, t[-1]), np.zeros(6), t_eval=t, rtol=1e-11, atol=1e-12, method="DOP853")
    psi, xd, yd = sol.y[2], sol.y[3], sol.y[4]
    return np.cos(psi) * xd + np.sin(psi) * yd


def test_reference_faster_message_gives_the_peak_and_an_advice_that_works(results, tmp_path):
    res, _, _ = results["reference_faster_than_absolute_limits"]
    msg = res.stderr
    m = re.search(r"u_bar reaches ([\d.]+) m/s at t = ([\d.]+) s, ([\d.]+) m/s above velocity_max\[0\] = 2 "
                  r"\(from t = ([\d.]+) s\).*about wn <= ([\d.]+) keeps", msg)
    assert m, msg
    peak, t_peak, excess, t_first, wn_ok = map(float, m.groups())
    d = REF_FASTER
    dt, N = d["mpc"]["dt"], d["mpc"]["horizon"]
    t = np.arange(2 * N + 1) * dt / 2  # the first QP's nodes
    u = _filter_u_bar(d["filter"]["zeta"], d["filter"]["wn"], np.asarray(d["command"]["pose"]), t)
    assert peak == pytest.approx(u.max(), rel=1e-3)
    assert t_peak == pytest.approx(t[np.argmax(u)])
    assert excess == pytest.approx(u.max() - 2.0, rel=1e-3)
    assert t_first == pytest.approx(t[np.argmax(u > 2.0)])
    # the advice: with that wn the same reference stays inside, and the scenario validates
    slower = {**d, "filter": {**d["filter"], "wn": wn_ok}}
    fine = np.linspace(0.0, 10.0, 2001)
    assert _filter_u_bar(d["filter"]["zeta"], wn_ok, np.asarray(d["command"]["pose"]), fine).max() <= 2.0 * (1 + 1e-3)
    path = tmp_path / "slower.yaml"
    path.write_text(dump(slower))
    ok = cli("validate", path, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr


# ------------------------------------------------------- the loader's limits, exactly


def _nested(depth: int) -> str:
    """A mapping (level 1) holding lists nested to `depth` levels in all."""
    return "a: " + "[" * (depth - 1) + "1" + "]" * (depth - 1) + "\n"


def test_depth_limit_is_exact(tmp_path):
    ok, bad = tmp_path / "ok.yaml", tmp_path / "bad.yaml"
    ok.write_text(_nested(MAX_DEPTH))
    bad.write_text(_nested(MAX_DEPTH + 1))
    data, _ = load_yaml(ok)
    depth, cur = 1, data["a"]
    while isinstance(cur, list):
        depth, cur = depth + 1, cur[0]
    assert depth == MAX_DEPTH == 100
    with pytest.raises(InputError, match=rf"^{re.escape(str(bad))}:1: lists and mappings nested deeper than 100"):
        load_yaml(bad)


def test_depth_through_aliases_is_refused(tmp_path):
    """Each level below 100, but aliases stack them to 5 x 30 levels: refused before construction."""
    lines = ["l0: &a0 " + "[" * 30 + "1" + "]" * 30]
    lines += [f"l{i}: &a{i} " + "[" * 30 + f"*a{i - 1}" + "]" * 30 for i in range(1, 5)]
    path = tmp_path / "alias.yaml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="nested deeper than 100 levels through aliases"):
        load_yaml(path)


def test_recursive_alias_still_loads_as_before(tmp_path):
    path = tmp_path / "rec.yaml"
    path.write_text("a: &x [1, *x]\n")
    data, lines = load_yaml(path)
    assert data["a"][1] is data["a"] and lines.line(("a", 0)) == 1


def test_integer_digit_limit_is_exact_and_covers_merged_and_block_values(tmp_path):
    ok = tmp_path / "ok.yaml"
    ok.write_text(f"a: {'9' * MAX_INT_DIGITS}\nb: -{'1' * MAX_INT_DIGITS}\n")
    assert load_yaml(ok)[0] == {"a": int("9" * 30), "b": -int("1" * 30)}
    for name, text, line in [("plain", f"a: 1\nb: {'9' * 31}\n", 2),
                             ("merged", f"a:\n  <<: {{b: {'9' * 5000}}}\n", 2),
                             ("in_list", f"a:\n  - 1\n  - {'7' * 40}\n", 3)]:
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        with pytest.raises(InputError, match=rf"^{re.escape(str(path))}:{line}: integer of \d+ digits; at most 30"):
            load_yaml(path)
    floats = tmp_path / "floats.yaml"
    floats.write_text(f"a: {'9' * 40}.0\n")  # a float is not an integer: no digit limit (the schema checks finiteness)
    assert load_yaml(floats)[0]["a"] == float("9" * 40)


def test_file_size_limit_is_exact(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text("a: 1\n" + "#" * 994 + "\n")
    assert path.stat().st_size == 1000
    assert load_yaml(path, max_mb=0.001)[0] == {"a": 1}
    with pytest.raises(InputError, match="larger than 0.000999 MB"):
        load_yaml(path, max_mb=0.000999)


def test_a_fifo_or_a_device_is_refused_unread(tmp_path):
    """A FIFO would block the read until a writer came, /dev/zero never end: exit 2 at once."""
    import os

    fifo = tmp_path / "s.yaml"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="is a FIFO, expected a YAML file"):
        load_yaml(fifo)
    if Path("/dev/zero").exists():
        with pytest.raises(InputError, match="is a device, expected a YAML file"):
            load_yaml("/dev/zero", max_mb=0.01)
    res = subprocess.run(_usvx() + ["validate", str(fifo)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr == f"error: {fifo}: is a FIFO, expected a YAML file\n", res.stderr


def test_a_long_list_and_an_alias_bomb_are_refused_before_they_are_built(tmp_path):
    """A list of 1 000 000 zeros (validate once took 139 s) and 9 levels of 9 aliases (387 million
    values once expanded): refused naming the line, in seconds."""
    import time

    from usvx.spec.loader import MAX_EXPANDED, MAX_ITEMS

    big = tmp_path / "big.yaml"
    big.write_text("name: x\nvessel:\n  initial_pose: [" + ", ".join(["0"] * 1_000_000) + "]\n")
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=rf"big.yaml:3: a list or mapping of more than {MAX_ITEMS} entries"):
        load_yaml(big)
    bomb = tmp_path / "bomb.yaml"
    lines = ["a0: &a0 [0, 0, 0, 0, 0, 0, 0, 0, 0]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    bomb.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=rf"aliases expand this to more than {MAX_EXPANDED} values"):
        load_yaml(bomb)
    elapsed = time.perf_counter() - t0
    assert elapsed < 120, elapsed  # a hang guard only (it was minutes), not a speed target


def test_schema_limits_are_json_schema_keywords():
    """The bool check wraps the constrained number, so the schema keeps minimum/maximum (not pydantic's ge/le)."""
    out = subprocess.run(_usvx() + ["schema"], capture_output=True, text=True, timeout=120)
    schema = json.loads(out.stdout)
    text = json.dumps(schema)
    assert not re.search(r'"(ge|le|gt|lt)":', text)
    wn = schema["$defs"]["Filter"]["properties"]["wn"]
    assert wn["maximum"] == 1000 and wn["exclusiveMinimum"] == 0


# ------------------------------------------------ numerical failures in the build


def test_numeric_turns_numerical_failures_into_the_named_field():
    def singular():
        return np.linalg.inv(np.zeros((3, 3)))

    with pytest.raises(FieldError, match="LinAlgError") as err:
        numeric("gains.P", "P", singular)
    assert err.value.field == "gains.P"
    with pytest.raises(FieldError, match="not finite") as err:
        numeric("filter.wn", "the reference", lambda: np.array([1.0, np.exp(1e3)]))
    assert err.value.field == "filter.wn"

    def no_memory():
        raise MemoryError

    with pytest.raises(FieldError, match="out of memory") as err:
        numeric("command", "the command", no_memory)
    assert err.value.field == "mpc.dt"  # the grid's length is the cause, whatever the stage
    assert numeric("x", "fine", lambda: (np.ones(3), 2.0)) is not None


def test_build_checks_the_grid_size_before_allocating_even_without_the_schema(paper):
    """A scenario changed after validation (validate_assignment checks mpc alone, not the grid) is still
    refused before np.arange would allocate 4e11 points (2e10 steps x 2 x 10 substeps)."""
    sc = paper.model_copy(deep=True)
    sc.mpc.dt = 1e-9
    sc.simulation.duration = 20.0
    with pytest.raises(FieldError, match="time grid would have 4e\\+11 points") as err:
        build(sc)
    assert err.value.field == "mpc.dt"


def test_an_fmu_path_that_is_a_fifo_a_device_or_a_link_loop_says_what_it_is(tmp_path):
    """They were all 'file not found'."""
    import os

    from usvx.errors import FieldError
    from usvx.fmi.session import read

    fifo, loop, dangling = tmp_path / "p.fmu", tmp_path / "loop.fmu", tmp_path / "gone.fmu"
    os.mkfifo(fifo)
    loop.symlink_to(loop)
    dangling.symlink_to(tmp_path / "nothing.fmu")
    cases = [(fifo, "is a FIFO"), (loop, "cannot be read (Too many levels of symbolic links)"),
             (dangling, "file not found (a symbolic link to nothing)")]
    if Path("/dev/null").exists():
        cases.append((Path("/dev/null"), "is a device"))
    for path, said in cases:
        with pytest.raises(FieldError) as err:
            read(path)
        assert err.value.field == "plant.fmu" and str(err.value) == f"{path}: {said}" + (
            "; an FMU is a .fmu file (a zip archive)" if said.startswith("is a") else "")
