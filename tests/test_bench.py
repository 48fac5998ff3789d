"""`usvx bench --build / --whole / --sweep N` (usvx.studies.bench): which rows and columns they
print, which scenarios they build, what a sweep bench returns, and the short exit-2 messages for
bad values. No timing is asserted: only that the figures are there and are positive numbers.

The command line runs as a user runs it (a subprocess of the console script), the cases in parallel.
"""
from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import yaml
from conftest import console_script

from usvx.errors import InputError
from usvx.studies import bench
from usvx.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.yaml"
RANDOM = ROOT / "scenarios" / "paper_random.yaml"
BAD = Path(__file__).resolve().parent / "data" / "bad"
USVX = console_script("usvx", [sys.executable, "-c", "from usvx.cli import app; app()"])


def usvx(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([*USVX, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


def table(stdout: str, title: str) -> dict:
    """The one-row table whose header starts with `title`: its header line and its row's cells."""
    lines = stdout.splitlines()
    i = next(k for k, line in enumerate(lines) if line.split()[:1] == [title])
    return {"header": lines[i], "row": lines[i + 1].split()}


def row_of(r: subprocess.CompletedProcess, title: str, columns: tuple) -> list:
    """The cells of the one-row table `title` of a successful bench, after checking its header has columns."""
    assert r.returncode == 0, r.stderr
    t = table(r.stdout, title)
    for col in columns:
        assert col in t["header"]
    return t["row"]


def _positive(cells) -> bool:
    return all(float(c) > 0 for c in cells)


@pytest.fixture(scope="module")
def outputs():
    """Every command-line case of this module, run once, in parallel."""
    cases = {
        "build": (PAPER, "--build"),
        "whole": (PAPER, "--whole"),
        "build_random": (RANDOM, "--build"),
        "sweep": (PAPER, "--sweep", "2", "--workers", "2"),
        "sweep_failed": (BAD / "infeasible_start.yaml", "--sweep", "2", "--workers", "1"),
    }
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {k: pool.submit(usvx, "bench", *v) for k, v in cases.items()}
        return {k: f.result() for k, f in futures.items()}


def test_build_prints_cold_and_warm_build_times(outputs):
    r = outputs["build"]
    name, cold, warm, warm_min, n, field = row_of(
        r, "build", ("cold s", "warm s", "warm min s", "warm builds", "varied"))
    assert (name, n, field) == ("paper", str(bench.WARM_BUILDS), "tube.w_max")
    assert _positive([cold, warm, warm_min]) and float(warm_min) <= float(warm)
    assert "solver" not in r.stdout  # the per-step table is not printed instead


def test_build_varies_the_seed_of_a_seeded_scenario(outputs):
    r = outputs["build_random"]
    assert r.returncode == 0, r.stderr
    assert table(r.stdout, "build")["row"][0] == "paper_random"
    assert table(r.stdout, "build")["row"][-1] == "disturbance.seed"


def test_whole_prints_build_plus_run_medians(outputs):
    name, first, median, mn, b, run, repeats, steps = row_of(
        outputs["whole"], "whole", ("first s", "median s", "min s", "build s", "run s", "repeats", "steps"))
    sc, _ = load_scenario(PAPER)
    assert name == "paper" and int(repeats) == bench.WHOLE_REPEATS
    assert int(steps) == round(sc.simulation.duration / sc.mpc.dt)  # 200 samples of paper.yaml
    assert _positive([first, median, mn, b, run]) and float(mn) <= float(median)


def test_sweep_bench_prints_points_per_second(outputs):
    name, points, workers, wall, rate, point_s, failed, field = row_of(
        outputs["sweep"], "sweep", ("points", "workers", "wall s", "points/s", "point s", "failed", "varied"))
    assert (name, points, workers, failed, field) == ("paper", "2", "2", "0", "tube.w_max")
    assert _positive([wall, rate, point_s])
    assert float(rate) == pytest.approx(2 / float(wall), rel=0.01)


def test_sweep_bench_with_failed_points_exits_1_naming_the_failure(outputs):
    r = outputs["sweep_failed"]
    assert r.returncode == 1
    assert table(r.stdout, "sweep")["row"][6] == "2"  # both points failed
    assert r.stderr.startswith("error: 2 of 2 points failed: ") and "infeasible" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_sweep_bench_of_2_points_returns_2_finished_points():
    sc, _ = load_scenario(PAPER)
    r = bench.bench_sweep(sc, "tube.w_max", 2, workers=1, path=str(PAPER))
    assert r["points"] == 2 and r["failed"] == 0
    results = r["results"]
    assert len(results) == 2 and all(x["status"] == "ok" for x in results)
    assert len({x["id"] for x in results}) == 2  # two different scenarios
    for x in results:
        assert x["metrics"]["steps"] == 200 and x["metrics"]["completed"]
    # the varied field reached the points: their tubes differ, the first one is the file's own
    w = sorted(x["metrics"]["tube_size"]["w_bound"] for x in results)
    assert w[1] == pytest.approx(sc.tube.w_max) and w[0] == pytest.approx(sc.tube.w_max * (1 - bench.SPREAD / 2))


def test_warm_builds_each_change_the_varied_number(monkeypatch):
    """bench_build builds the file's scenario first, then WARM_BUILDS scenarios that differ from it and
    from each other in the varied field only."""
    built = []

    class Fake:
        def close(self):
            pass

    monkeypatch.setattr(bench, "build", lambda s: built.append(s) or Fake())
    monkeypatch.setattr(bench, "first_step", lambda exp: None)
    sc, _ = load_scenario(RANDOM)
    r = bench.bench_build(sc, "disturbance.seed")
    assert len(built) == 1 + bench.WARM_BUILDS == 1 + r["warm_builds"]
    assert built[0] == sc
    seeds = [s.disturbance.seed for s in built]
    assert seeds == list(range(sc.disturbance.seed, sc.disturbance.seed + len(built)))
    for s in built[1:]:  # nothing else changed
        a, b = s.model_dump(), sc.model_dump()
        a["disturbance"].pop("seed"), b["disturbance"].pop("seed")
        assert a == b


def test_varied_values_are_distinct_and_start_at_the_files_value():
    sc, _ = load_scenario(RANDOM)
    w = bench.varied_values(sc, "tube.w_max", 3)  # a per-axis list: each element scaled
    assert w[0] == sc.tube.w_max and len({tuple(v) for v in w}) == 3
    assert w[2] == pytest.approx([x * (1 - 2 * bench.SPREAD / 3) for x in sc.tube.w_max])
    assert bench.varied_values(sc, "disturbance.seed", 3) == [0, 1, 2]


def test_the_default_varied_field(tmp_path):
    assert bench.vary_field(load_scenario(PAPER)[0]) == "tube.w_max"
    assert bench.vary_field(load_scenario(RANDOM)[0]) == "disturbance.seed"
    data = yaml.safe_load(PAPER.read_text())
    data["tube"]["w_max"] = "auto"
    (tmp_path / "auto.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="--vary"):
        bench.vary_field(load_scenario(tmp_path / "auto.yaml")[0])


def _lambda_at_its_limit(tmp: Path) -> Path:
    data = yaml.safe_load(PAPER.read_text())
    data["gains"]["Lambda"] = [-1e-6, -0.5, -0.5]  # scaled by 1 - SPREAD * i / n: below the allowed |a_ii|
    data["tube"]["w_max"] = 1e-8
    path = tmp / "slow_lambda.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


BAD_VALUES = [
    (["--sweep", "0"], "error: --sweep: the number of points must be between 1 and 100000, got 0"),
    (["--sweep", "100001"], "error: --sweep: the number of points must be between 1 and 100000"),
    (["--sweep", "2", "--workers", "0"], "error: --workers: expected a number of processes >= 1, got 0"),
    (["--workers", "2"], "error: --workers: only used with --sweep N"),
    (["--vary", "tube.w_max"], "error: --vary: only used with --build or --sweep N"),
    (["--build", "--vary", "tube.nope"], "error: --vary: tube.nope: no such field (allowed: shape, w_max"),
    (["--build", "--vary", "tube.shape"], "error: --vary: tube.shape is 'ball'; expected a number or a list of numbers"),
    (["--sweep", "2", "--vary", "gains.Lambda.7"], "error: --vary: gains.Lambda.7: expected a list index below 3"),
    (["--build", "--plant", PAPER], "error: --plant cannot be combined with --build"),
]


def test_bad_values_exit_2_with_a_message(tmp_path):
    slow = _lambda_at_its_limit(tmp_path)
    cases = [([PAPER, *args], msg) for args, msg in BAD_VALUES] + [
        ([slow, "--build", "--vary", "gains.Lambda"], f"{slow}: gains.Lambda: Lambda[0] = "),
        ([BAD / "tube_too_large.yaml", "--whole"], f"{BAD / 'tube_too_large.yaml'}:7: tube.w_max: the tube"),
    ]
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda c: usvx("bench", *c[0]), cases))
    for (args, msg), r in zip(cases, results):
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert msg in r.stderr, (args, r.stderr)
        assert r.stderr.startswith("error: ") and "Traceback" not in r.stderr, (args, r.stderr)
        assert r.stdout == "", (args, r.stdout)  # nothing was timed


HEAVY = ("numpy", "scipy", "pandas", "pyarrow", "matplotlib", "dask", "distributed", "fmpy", "casadi", "libcosimpy",
         "pydantic", "yaml")


def test_usvx_help_imports_none_of_the_heavy_packages():
    """Start-up: `usvx --help` (and importing the CLI) loads only typer and the CLI itself; the schema,
    the numerics and the I/O libraries come with the commands that use them."""
    probe = ("import json, sys\nsys.argv = ['usvx', '--help']\nfrom usvx.cli import app\ntry:\n    app()\n"
             "except SystemExit as e:\n    code = e.code\nprint(json.dumps([code, sorted(sys.modules)]))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    code, modules = json.loads(r.stdout.splitlines()[-1])
    assert code in (0, None) and "Usage: usvx" in r.stdout
    loaded = sorted({m.split(".")[0] for m in modules} & set(HEAVY))
    assert loaded == [], f"usvx --help imports {loaded}"
    assert "usvx.cli" in modules  # the probe did run the CLI
