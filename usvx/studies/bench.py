"""Benchmarks (docs/method.md section 5.1 for the QP timed): the controller's time per step
(linearization, tightening and QP together), the run time of a whole closed loop, the build time
of a pipeline (cold and warm), build plus run in process, and a sweep's points per second.
Figures are printed by `usvx bench`, never asserted by tests.

"Build" is what every run does before its first sample: experiment.build and the first-step
check (experiment.first_step). Warm builds change one number of the scenario each time (the
varied field, `vary_field`), so nothing keyed on the exact scenario can be reused between them.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from ..sweep.grid import get_path, seed_paths
from ..experiment.build import build
from ..experiment.checks import first_step
from ..experiment.run import run
from ..spec.loader import validate
from ..spec.scenario import Scenario
from ..spec.sweep import SweepFile
from ..sweep import execute, grid
from ..sweep.grid import set_path

WARM_BUILDS = 7  # builds after the cold one (--build)
WHOLE_REPEATS = 7  # build + run repeats (--whole)
SPREAD = 0.1  # a varied number v takes values v * (1 - SPREAD * i / n), i = 0 .. n-1 (never twice the same)


def bench_controller(sc, horizon: int, solver: str, repeats: int = 3) -> dict:
    """Run the closed loop `repeats` times at the given horizon; time every controller call (us), and
    separately the calls that ran the solver (the others found x = 0 feasible: TubeMpc.solve)."""
    sc = sc.model_copy(deep=True)
    sc.mpc.horizon = horizon
    sc.mpc.qp_solver = solver
    times, solved, ok = [], [], 0
    for _ in range(repeats):
        exp = build(sc)
        flags = []
        mpc = exp.controller.mpc
        if mpc is not None:
            inner = mpc.solve

            def solve(e, window, inner=inner):
                plan = inner(e, window)
                flags.append(plan.solver_called)
                return plan

            mpc.solve = solve
        res = run(exp)
        ts = res.timeseries
        sel = ts["qp_status"] != "end"
        t = ts.loc[sel, "solve_time_us"].to_numpy()
        times.append(t)
        if len(flags) == len(t):
            solved.append(t[np.asarray(flags, bool)])
        ok += int((ts.loc[sel, "qp_status"] == "ok").sum())
    t = np.concatenate(times)
    s = np.concatenate(solved) if solved else np.zeros(0)
    return {"median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)), "steps": int(len(t)), "ok": ok,
            "solved": int(len(s)), "solved_median_us": float(np.median(s)) if len(s) else float("nan")}


def bench_run(sc, repeats: int = 7) -> dict:
    """Wall time of the closed-loop run alone (build excluded), median over repeats (s)."""
    times = []
    for _ in range(repeats):
        exp = build(sc)
        times.append(run(exp).wall_time_s)
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times)), "steps": exp.n_steps}


# ------------------------------------------------------------------ varied scenarios


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _numbers(v) -> bool:
    """A number, or a non-empty list of numbers: what --vary can vary."""
    return _is_number(v) or (isinstance(v, list) and bool(v) and all(_is_number(x) for x in v))


def vary_field(sc, field: str | None = None) -> str:
    """The field a warm build or a sweep bench varies: `field` if given (checked to be a number or a
    list of numbers), else the scenario's first 'seed' field, else tube.w_max when it is a number.
    Raises InputError naming the field (`--vary`) otherwise."""
    data = sc.model_dump(mode="json")
    if field is None:
        seeds = seed_paths(data)
        if seeds:
            return seeds[0]
        w = data["tube"]["w_max"]
        if _numbers(w):
            return "tube.w_max"
        raise InputError(f"--vary: {sc.name} has no seed field and tube.w_max is {w!r}, not a number: name a "
                         "numeric field to vary, e.g. --vary gains.terminal_level")
    try:
        value = get_path(data, field)
    except KeyError as err:
        raise InputError(f"--vary: {err.args[0]}") from None
    if not _numbers(value):
        raise InputError(f"--vary: {field} is {value!r}; expected a number or a list of numbers")
    return field


def varied_values(sc, field: str, n: int) -> list:
    """n distinct values of `field`: seed, seed + 1, ... for an integer field named 'seed' (or any
    integer), else v * (1 - SPREAD * i / n) for a float (each element of a list), the first one
    the scenario's own."""
    v = get_path(sc.model_dump(mode="json"), field)

    def one(x, i):
        if isinstance(x, int):
            return x + i
        return x * (1 - SPREAD * i / n) if x != 0 else SPREAD * i / n  # 0 would stay 0

    if isinstance(v, list):
        return [[one(x, i) for x in v] for i in range(n)]
    return [one(v, i) for i in range(n)]


def varied(sc, field: str, value, path: str = "bench"):
    """A copy of scenario `sc` with `field` set to `value`, validated as a sweep point is (InputError)."""
    data = sc.model_dump(mode="json")
    set_path(data, field, value)
    return validate(path, Scenario, data, None, context=f"--vary {field} = {value!r}: ")


# ------------------------------------------------------------------ build, whole, sweep


def _build_checked(sc):
    exp = build(sc)
    try:
        first_step(exp)
    except BaseException:
        exp.close()
        raise
    return exp


def bench_build(sc, field: str, warm: int = WARM_BUILDS, path: str = "bench") -> dict:
    """Build time (s): `cold` the first build of the scenario in this process, `warm` the median
    (and `warm_min`) of `warm` later builds, each with `field` changed to a new value."""
    values = varied_values(sc, field, warm + 1)
    scenarios = [sc] + [varied(sc, field, v, path) for v in values[1:]]  # validated before anything is timed
    times = []
    for s in scenarios:
        t0 = time.perf_counter()
        exp = _build_checked(s)
        times.append(time.perf_counter() - t0)
        exp.close()
    return {"cold_s": times[0], "warm_s": float(np.median(times[1:])), "warm_min_s": float(np.min(times[1:])),
            "warm_builds": warm, "field": field}


def bench_whole(sc, repeats: int = WHOLE_REPEATS) -> dict:
    """In-process build + run time (s) of the scenario: the first (`first_s`) and the median and
    minimum of the `repeats` after it, with the build and run medians apart."""
    builds, runs, total = [], [], []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        exp = _build_checked(sc)
        t1 = time.perf_counter()
        res = run(exp)  # releases the plant on every path
        t2 = time.perf_counter()
        if res.error:
            raise InputError(f"{sc.name}: the run stopped early: {res.error}")
        builds.append(t1 - t0)
        runs.append(t2 - t1)
        total.append(t2 - t0)
    return {"first_s": total[0], "median_s": float(np.median(total[1:])), "min_s": float(np.min(total[1:])),
            "build_median_s": float(np.median(builds[1:])), "run_median_s": float(np.median(runs[1:])),
            "repeats": repeats, "steps": exp.n_steps}


def bench_sweep(sc, field: str, n: int, workers: int, path: str = "bench") -> dict:
    """Run n points of scenario `sc`, `field` varied (varied_values), through the sweep machinery
    (usvx.sweep.grid.expand, usvx.sweep.execute.run_local) on `workers` local processes; nothing is
    written. Returns the wall time from the first submission to the last result, points per second
    and each point's result (as usvx.sweep.execute.run_point returns it), in finishing order."""
    sw = SweepFile(name="bench", base=str(path), axes={field: varied_values(sc, field, n)})
    points = grid.expand(sw, sc.model_dump(mode="json"), path, max_points=max(n, 1))
    results = []
    tasks = execute.tasks_for(points, keep_runs=False)
    t0 = time.perf_counter()
    execute.run_local(tasks, workers, lambda point, result: results.append(result))
    wall = time.perf_counter() - t0
    point_s = [r["wall_time_s"] for r in results]
    return {"points": n, "workers": workers, "wall_s": wall, "points_per_s": n / wall if wall > 0 else float("inf"),
            "failed": sum(r["status"] != "ok" for r in results), "point_median_s": float(np.median(point_s)),
            "field": field, "results": results}
