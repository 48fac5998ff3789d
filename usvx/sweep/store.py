"""A sweep's results on disk (the metrics: docs/method.md sections 5-6): OUT/points/<id>.json per
finished point (written atomically, once: its metrics are in it), with --keep-runs also the point's
run folder OUT/runs/<id>/ (timeseries, metrics.json, ...), and the manifest OUT/sweep.json. A rerun
skips the points whose resolved scenario (its hash, the id) is already stored.

A stored record is only taken as done if it is one that a finished point writes (`check_record`);
any other file (unreadable, not JSON, {}, [], wrong types, `status: ok` without metrics) is listed
in `Store.rejected` and its point is computed again.

OUT/.lock (`Store.lock`) keeps a second sweep out of OUT while one runs: an fcntl.flock on the file,
which the kernel releases when its holder ends, however it ends (kill -9 included), with the holder's
PID written inside for the message.
"""
from __future__ import annotations

import contextlib
import json
import math
import stat
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import LockedError as AtomicLocked, atomic_write_text, folder_lock
from ..io import provenance
from ..io.outputs import RunFolder
from .grid import Point

MAX_RECORD_BYTES = 16 * 2**20  # a point's record is a few kB; a bigger file is not one usvx wrote
STATUSES = ("ok", "failed")


class LockedError(InputError):
    """OUT is held by another sweep (str: the message, naming its PID)."""


def check_record(rec) -> str | None:
    """Why `rec` (a parsed OUT/points/<id>.json) is not a finished point's record; None if it is.

    A record is a mapping with its id (a text), status 'ok' or 'failed', error a text or null,
    metrics a mapping or null ('ok' needs metrics with completed: true), and, where present, numbers
    for wall_time_s, index, repeat, seed and worker_pid and a mapping for values."""
    if not isinstance(rec, dict):
        return f"a JSON {_kind(rec)}, not an object"
    if not isinstance(rec.get("id"), str):
        return "id: missing" if "id" not in rec else f"id: expected a text, got a {_kind(rec['id'])}"
    if "status" not in rec:
        return "status: missing"
    if rec["status"] not in STATUSES:
        return f"status: {json.dumps(rec['status'])[:40]} is not one of ok, failed"
    if "metrics" not in rec:
        return "metrics: missing"
    metrics = rec["metrics"]
    if metrics is not None and not isinstance(metrics, dict):
        return f"metrics: expected an object or null, got a {_kind(metrics)}"
    if rec["status"] == "ok" and (metrics is None or metrics.get("completed") is not True):
        return "status is ok but metrics is null" if metrics is None else \
            "status is ok but metrics.completed is not true"
    if rec.get("error") is not None and not isinstance(rec["error"], str):
        return f"error: expected a text or null, got a {_kind(rec['error'])}"
    for key in ("wall_time_s", "index", "repeat", "seed", "worker_pid"):
        v = rec.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            return f"{key}: expected a finite number or null, got {_kind(v) if not isinstance(v, float) else v}"
    if rec.get("values") is not None and not isinstance(rec["values"], dict):
        return f"values: expected an object, got a {_kind(rec['values'])}"
    return None


def _kind(v) -> str:
    return {dict: "object", list: "array", str: "text", bool: "boolean", type(None): "null"}.get(
        type(v), "number" if isinstance(v, (int, float)) else type(v).__name__)


def read_record(path: Path) -> tuple[dict | None, str | None]:
    """(record, None) for a valid point file, else (None, why not)."""
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            return None, "not a regular file"
        if st.st_size > MAX_RECORD_BYTES:
            return None, f"over {MAX_RECORD_BYTES // 2**20} MB"
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        return None, f"unreadable ({err.strerror or err})"
    except UnicodeDecodeError:
        return None, "not UTF-8 text"
    try:
        rec = json.loads(text)
    except (ValueError, RecursionError):  # JSONDecodeError is a ValueError; so are 5000-digit integers
        return None, "not JSON"
    why = check_record(rec)
    return (None, why) if why else (rec, None)


class Store:
    """OUT/points/<id>.json per finished point, OUT/runs/<id>/ for kept runs, OUT/sweep.json."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.points_dir = self.out / "points"
        self.rejected: dict[Path, str] = {}  # the last done()'s invalid point files -> why

    def done(self) -> dict[str, dict]:
        """The valid records by point id; the invalid files are in self.rejected (not done)."""
        found, self.rejected = {}, {}
        if self.points_dir.is_dir():
            for f in sorted(self.points_dir.glob("*.json")):
                rec, why = read_record(f)
                if rec is not None and rec["id"] != f.stem:
                    rec, why = None, f"id {json.dumps(rec['id'])[:40]} is not its file's name"
                if rec is None:
                    self.rejected[f] = why
                else:
                    found[f.stem] = rec
        return found

    def rejected_message(self, limit: int = 10) -> str | None:
        """One warning line naming the invalid point files of the last done() (None if there are none)."""
        if not self.rejected:
            return None
        items = [f"{f} ({why})" for f, why in list(self.rejected.items())[:limit]]
        more = len(self.rejected) - limit
        n = len(self.rejected)
        return (f"warning: {n} point file{'s are' if n > 1 else ' is'} unreadable or invalid and taken as not done "
                f"(recomputed if in the grid): " + ", ".join(items) + (f" and {more} more" if more > 0 else ""))

    def save(self, point: Point, result: dict) -> None:
        """Store a finished point: with kept runs its run folder OUT/runs/<id> (the files in
        result['files']) first, then its record (its metrics inside), which marks it done."""
        result = dict(result)
        files = result.pop("files", None)
        if files:
            run = RunFolder(self.out / "runs" / point.id)
            try:
                run.write(files)
                run.commit()
            except BaseException:
                run.keep()
                raise
        self.points_dir.mkdir(parents=True, exist_ok=True)
        record = {"index": point.index, "id": point.id, "values": point.values, "repeat": point.repeat, "seed": point.seed,
                  **result}
        atomic_write_text(self.points_dir / f"{point.id}.json", json.dumps(record, default=_jsonable))

    def write_manifest(self, sweep_path: str, sw, points: list[Point]) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        data = {"sweep": str(sweep_path), "name": sw.name, "axes": sw.axis_names(),
                "sort_by": sw.sort_by, "provenance": provenance.collect(),
                "points": [{"index": p.index, "id": p.id} for p in points]}
        atomic_write_text(self.out / "sweep.json", json.dumps(data, indent=1))

    @contextlib.contextmanager
    def lock(self, wait: bool = False, on_wait=None):
        """Hold OUT/.lock for the block (creating OUT). Raise LockedError naming the holder's PID if
        another process holds it, or with `wait` wait until it is released (calling on_wait(message)
        once as it starts waiting)."""
        self.out.mkdir(parents=True, exist_ok=True)
        try:
            with folder_lock(self.out / ".lock", "sweep", wait=wait, on_wait=on_wait):
                yield
        except AtomicLocked as err:
            raise LockedError(f"{self.out}: {str(err).replace('writing to it', 'writing to this folder')}") from None


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
