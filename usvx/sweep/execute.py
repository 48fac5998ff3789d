"""Running sweep points (docs/method.md sections 1-6 per point): locally in worker processes or on
a Dask distributed cluster.

Every point runs the same code path as `usvx run` (experiment.build, first_step, run, metrics).
The driver hands each finished point to its callback (the CLI saves it in usvx.sweep.store at
once), so an interrupted sweep loses no finished point.

On Dask, points go to the workers in batches (`batch_size`: as many as take about BATCH_S s, from
the points finished so far; one at first), a few batches per worker in flight, so that small points
do not each cost a task's round trip; a task returns its batch's results together (a stop loses the
points of the batches running, about BATCH_S s of work each). Local workers take one point a task,
each result handed over as it finishes.

Local workers die with the driver: on Linux each worker asks the kernel for SIGKILL when its parent
ends (prctl PR_SET_PDEATHSIG), so a kill -9 of the driver leaves no orphaned worker computing on.
"""
from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import signal
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Iterable

from .. import experiment, proc
from ..control import compiled
from ..errors import STOP_SIGNALS, Failure, FieldError, InputError, env_limit
from ..io.outputs import run_files
from ..io.runner import run_only
from ..spec.scenario import Scenario
from .grid import Point


def run_point(task: dict) -> dict:
    """Run one point (in a worker). Never raises: failures come back with status 'failed'."""
    t0 = time.perf_counter()
    metrics, status, error, exp, files = None, "ok", None, None, None
    try:
        sc = Scenario.model_validate(task["scenario"])
        exp = experiment.build(sc)
        experiment.first_step(exp)
        metrics, res = run_only(exp)
        if task.get("keep_runs"):
            files = run_files(sc, res.timeseries, metrics)
        if not metrics["completed"]:
            status, error = "failed", metrics["error"]
    except FieldError as err:
        status, error = "failed", f"{err.field}: {err}"
    except Exception as err:  # a point's failure must not stop the others
        status, error = "failed", f"{type(err).__name__}: {err}"
    finally:
        if exp is not None:
            exp.close()
    return {"id": task["id"], "status": status, "error": error, "metrics": metrics,
            "wall_time_s": time.perf_counter() - t0, "worker_pid": os.getpid(), "files": files}


def die_with_parent(driver_pid: int, start_method: str = "fork") -> None:
    """Worker initializer: ignore the stop signals (a stop sent to the whole process group, as a
    terminal's Ctrl-C, `timeout` and systemd do, is the driver's to handle: it kills its workers), and
    SIGKILL this process when its parent ends (Linux; a no-op elsewhere).

    The death signal is armed first, then the parent is checked: had the driver died before that
    (between the fork and here), no signal would ever come, so the worker ends itself."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    if not proc.die_with_parent():
        return  # not Linux, or not allowed here (a sandbox): the worker simply lives as before
    # the kernel's parent is the driver for fork and spawn; for forkserver it is the fork server,
    # which exits when the driver does (its parent sentinel says so)
    parent = multiprocessing.parent_process()
    direct = start_method != "forkserver"
    if (direct and os.getppid() != driver_pid) or (parent is not None and not parent.is_alive()):
        os._exit(1)


def tasks_for(points: Iterable[Point], keep_runs: bool) -> list[tuple[Point, dict]]:
    """The task of each point. A task writes nothing: its result (with keep_runs, the run folder's
    files as bytes) comes back to the driver, which alone writes into OUT, so that nothing is written
    there once the driver has stopped, wherever the worker runs."""
    return [(p, {"id": p.id, "scenario": p.scenario, "keep_runs": keep_runs}) for p in points]


IN_FLIGHT_PER_WORKER = 4
BATCH_S = 0.5  # a Dask task holds about this many seconds of points (batch_size)
MAX_BATCH = 64  # points in one task at most


def batch_size(wall_times: list[float]) -> int:
    """Points per Dask task: about BATCH_S s of points by the mean wall time of those finished so far
    (s), between 1 and MAX_BATCH; 1 before any has finished."""
    if not wall_times:
        return 1
    mean = sum(wall_times) / len(wall_times)
    return max(1, min(MAX_BATCH, int(BATCH_S / mean) if mean > 0 else MAX_BATCH))


def run_points(tasks: list[dict]) -> list[dict]:
    """Run the points of one Dask task in turn (run_point); their results, in order."""
    return [run_point(task) for task in tasks]


NO_WORKERS_S = 120.0  # a Dask sweep stops when its scheduler has had no workers this long (USVX_DASK_NO_WORKERS_S)
POLL_S = 2.0  # how often a Dask sweep with nothing finished looks for workers


def run_local(tasks: list[tuple[Point, dict]], workers: int, on_result: Callable[[Point, dict], None]) -> None:
    """Run in `workers` processes; on_result is called in this process as each point finishes."""
    if not tasks:
        return
    compiled.available()  # a missing compiler is said here, once: forked workers inherit that it was said

    ctx = multiprocessing.get_context()
    queued = iter(tasks)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=die_with_parent,
                             initargs=(os.getpid(), ctx.get_start_method())) as pool:
        pending: dict = {}

        def submit() -> None:  # a few points per worker in flight: each wait() below then costs O(workers),
            for point, task in queued:  # not O(points) (10 000 pending futures made the driver a third core)
                pending[pool.submit(run_point, task)] = point
                if len(pending) >= IN_FLIGHT_PER_WORKER * workers:
                    return

        try:
            submit()
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    point = pending.pop(fut)
                    on_result(point, fut.result())
                submit()
        except BaseException:  # stopped: no more points; the workers are killed and reaped now
            for fut in pending:
                fut.cancel()
            workers_now = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for worker in workers_now:
                with contextlib.suppress(Exception):
                    worker.kill()
                    worker.join(10)
            raise


def run_dask(tasks: list[tuple[Point, dict]], address: str, on_result: Callable[[Point, dict], None]) -> None:
    """Run on an existing Dask distributed cluster (`dask scheduler` / `dask worker`)."""
    import logging

    from distributed import Client, wait as dask_wait

    if not tasks:
        return
    limit = env_limit("USVX_DASK_NO_WORKERS_S", NO_WORKERS_S, "seconds")
    logging.getLogger("distributed").setLevel(logging.CRITICAL)  # its tracebacks of a lost scheduler: ours says it
    run = uuid.uuid4().hex[:16]  # this sweep's own keys: two sweeps of the same grid never share a task
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as err:
        raise InputError(f"--scheduler: no Dask scheduler answers at {address} ({err})") from None
    with client:
        queued, walls = iter(tasks), []
        by_id = {task["id"]: point for point, task in tasks}
        futures: dict = {}  # in flight: future -> its batch's point ids

        def submit() -> None:  # a few batches per worker in flight, sized by the points finished so far
            room = IN_FLIGHT_PER_WORKER * max(len(client.scheduler_info().get("workers") or ()), 1)
            while len(futures) < room:
                batch = [task for _, task in itertools.islice(queued, batch_size(walls))]
                if not batch:
                    return
                fut = client.submit(run_points, batch, key=f"usvx-{run}-{batch[0]['id']}", pure=False)
                futures[fut] = [task["id"] for task in batch]

        alone_since = None
        try:
            submit()
            while futures:
                try:
                    finished, _ = dask_wait(list(futures), timeout=POLL_S, return_when="FIRST_COMPLETED")
                except TimeoutError:  # nothing finished within POLL_S (distributed raises rather than returns)
                    finished = set()
                for fut in finished:
                    futures.pop(fut)
                    for result in fut.result():
                        walls.append(result["wall_time_s"])
                        on_result(by_id[result["id"]], result)
                if not finished:  # nothing came back: are there workers at all?
                    if client.scheduler_info().get("workers"):
                        alone_since = None
                    elif (alone_since := alone_since or time.monotonic()) + limit < time.monotonic():
                        raise Failure(f"the Dask scheduler at {address} has had no workers for {limit:g} s "
                                      "(USVX_DASK_NO_WORKERS_S)")
                submit()
        except BaseException:
            with contextlib.suppress(Exception):
                client.cancel(list(futures), force=True)
            raise
