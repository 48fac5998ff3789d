"""Running sweep points: locally in worker processes or on a Dask distributed cluster.

Every point runs the same code path as `usvx run` (experiment.build, first_step, run, metrics).
Results are written by the driver as each point finishes, one JSON file per point under
OUT/points/ (written to a temporary name and renamed), so an interrupted sweep loses no finished
point; a rerun skips the points whose resolved scenario (its hash) is already there.
"""
from __future__ import annotations

import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Callable, Iterable

from ..outputs import write_metrics
from .grid import Point


def run_point(task: dict) -> dict:
    """Run one point (in a worker). Never raises: failures come back with status 'failed'."""
    from .. import experiment
    from ..runner import run_and_write
    from ..scenario import Scenario

    t0 = time.perf_counter()
    metrics, status, error, exp = None, "ok", None, None
    try:
        sc = Scenario.model_validate(task["scenario"])
        exp = experiment.build(sc)
        experiment.first_step(exp)
        dest = Path(task["run_dir"]) if task.get("keep_runs") else None
        metrics, _ = run_and_write(exp, dest, plots=task.get("plots", False))
        if not metrics["completed"]:
            status, error = "failed", metrics["error"]
    except experiment.DesignError as err:
        status, error = "failed", f"{err.field}: {err}"
    except Exception as err:  # a point's failure must not stop the others
        status, error = "failed", f"{type(err).__name__}: {err}"
    finally:
        if exp is not None:
            experiment.close(exp)
    return {"id": task["id"], "status": status, "error": error, "metrics": metrics,
            "wall_time_s": time.perf_counter() - t0, "worker_pid": os.getpid()}


class Store:
    """OUT/points/<id>.json per finished point, OUT/runs/<id>/metrics.json, OUT/sweep.json."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.points_dir = self.out / "points"

    def done(self) -> dict[str, dict]:
        found = {}
        if self.points_dir.is_dir():
            for f in self.points_dir.glob("*.json"):
                try:
                    found[f.stem] = json.loads(f.read_text())
                except (OSError, json.JSONDecodeError):
                    continue  # a torn file cannot exist (atomic rename), but be lenient
        return found

    def save(self, point: Point, result: dict) -> None:
        self.points_dir.mkdir(parents=True, exist_ok=True)
        record = {"index": point.index, "values": point.values, "repeat": point.repeat, "seed": point.seed, **result}
        tmp = self.points_dir / f".{point.id}.json.tmp"
        tmp.write_text(json.dumps(record, default=_jsonable))
        os.replace(tmp, self.points_dir / f"{point.id}.json")
        if result.get("metrics") is not None:
            write_metrics(self.out / "runs" / point.id, result["metrics"])

    def write_manifest(self, sweep_path: str, sw, points: list[Point]) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        data = {"sweep": str(sweep_path), "name": sw.name, "axes": list(sw.axes) + list(sw.random),
                "sort_by": sw.sort_by, "points": [{"index": p.index, "id": p.id} for p in points]}
        tmp = self.out / ".sweep.json.tmp"
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, self.out / "sweep.json")


def _jsonable(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def tasks_for(points: Iterable[Point], out: Path, keep_runs: bool, plots: bool = False) -> list[tuple[Point, dict]]:
    return [(p, {"id": p.id, "scenario": p.scenario, "keep_runs": keep_runs, "plots": plots,
                 "run_dir": str(Path(out).resolve() / "runs" / p.id)}) for p in points]


def run_local(tasks: list[tuple[Point, dict]], workers: int, on_result: Callable[[Point, dict], None]) -> None:
    """Run in `workers` processes; on_result is called in this process as each point finishes."""
    if not tasks:
        return
    from .. import runner  # noqa: F401  (imported before the fork: workers start warm)

    with ProcessPoolExecutor(max_workers=workers) as pool:
        pending = {pool.submit(run_point, task): point for point, task in tasks}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    point = pending.pop(fut)
                    on_result(point, fut.result())
        except BaseException:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def run_dask(tasks: list[tuple[Point, dict]], address: str, on_result: Callable[[Point, dict], None]) -> None:
    """Run on an existing Dask distributed cluster (`dask scheduler` / `dask worker`)."""
    from distributed import Client, as_completed

    if not tasks:
        return
    with Client(address, timeout="10s") as client:
        futures = {client.submit(run_point, task, key=f"usvx-{point.id}", pure=False): point for point, task in tasks}
        try:
            for fut in as_completed(futures):
                on_result(futures[fut], fut.result())
        except BaseException:
            client.cancel(list(futures))
            raise
