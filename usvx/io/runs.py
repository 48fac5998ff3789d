"""Earlier results on disk, for `usvx runs` and `usvx compare` (the metrics: README "Outputs",
docs/method.md sections 5-6): run folders (scenario.resolved.yaml and metrics.json) and sweep
folders (sweep.json and summary.parquet) below a folder, with their key metrics side by side.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import InputError
from .atomic import read_json

MAX_METRICS_BYTES = 16 * 2**20  # a metrics.json is a few kB; a bigger file is not one usvx wrote
# (column title, metrics key or (key, axis index), format) of `usvx runs`
LISTED = [("iae", "iae", ".4g"), ("rms x", ("rms_error", 0), ".3g"), ("rms y", ("rms_error", 1), ".3g"),
          ("rms psi", ("rms_error", 2), ".3g"), ("tube max", "tube_max_ratio", ".3g"),
          ("violations", "constraint_violations", "d"), ("infeasible", "infeasible_steps", "d")]


def is_run(folder: Path) -> bool:
    return (folder / "metrics.json").is_file() and (folder / "scenario.resolved.yaml").is_file()


def is_sweep(folder: Path) -> bool:
    return (folder / "sweep.json").is_file() and (folder / "summary.parquet").is_file()


def read_metrics(folder: Path) -> dict:
    """A run folder's metrics.json; InputError naming the folder if it is not a run folder usvx wrote."""
    path = folder / "metrics.json"
    if not is_run(folder):
        what = "a sweep's output folder (see it with `usvx report`)" if is_sweep(folder) else \
            "not a run folder (needs metrics.json and scenario.resolved.yaml)"
        raise InputError(f"{folder}: {what}")
    m = read_json(path, "a metrics file written by usvx run", MAX_METRICS_BYTES)
    if not isinstance(m, dict) or not isinstance(m.get("scenario"), str):
        raise InputError(f"{path}: not a metrics file written by usvx run (no scenario name)")
    return m


def find(root: Path, limit: int = 10_000) -> tuple[list[Path], list[Path]]:
    """(run folders, sweep folders) at or below root, sorted by path; hidden folders (a run being
    written) and the inside of a sweep folder (its points' runs) are not entered. At most `limit` of each."""
    runs, sweeps = [], []
    for here, dirs, _files in os.walk(root):
        p = Path(here)
        if is_sweep(p):
            sweeps.append(p)
            dirs.clear()
        elif is_run(p):
            runs.append(p)
            dirs.clear()
        else:
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        if len(runs) >= limit or len(sweeps) >= limit:
            break
    return sorted(runs), sorted(sweeps)


def value(m: dict, key):
    """The metric `key` (a name, or (name, axis index)) of metrics m; None where absent."""
    if isinstance(key, tuple):
        v = m.get(key[0])
        return v[key[1]] if isinstance(v, list) and len(v) > key[1] else None
    return m.get(key)


def _cell(v, fmt: str = ".4g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, float)):
        return format(v, fmt) if not (fmt == "d" and isinstance(v, float)) else format(v, ".4g")
    if isinstance(v, list):
        return "[" + ", ".join(_cell(x, fmt) for x in v) + "]"
    return str(v)


def grid(rows: list[list[str]]) -> str:
    """Rows of cells as aligned columns (the first row the header), two spaces apart."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def listing(root: Path) -> str:
    """`usvx runs ROOT`: one line per run folder (scenario, controller, date, status, key metrics), then
    one per sweep folder (name, points)."""
    runs, sweeps = find(root)
    out = []
    if runs:
        rows = [["run", "scenario", "controller", "date", "status"] + [t for t, _, _ in LISTED]]
        for folder in runs:
            try:
                m = read_metrics(folder)
            except InputError as err:
                rows.append([str(folder), f"(unreadable: {str(err).split(': ', 1)[-1]})"] + [""] * (3 + len(LISTED)))
                continue
            prov = m.get("provenance") if isinstance(m.get("provenance"), dict) else {}
            status = "ok" if m.get("completed") else ("stopped" if m.get("stopped_by") else "failed")
            rows.append([str(folder), m["scenario"], str(m.get("controller", "-")), str(prov.get("date", "-"))[:19],
                         status] + [_cell(value(m, key), fmt) for _, key, fmt in LISTED])
        out.append(grid(rows))
    if sweeps:
        rows = [["sweep", "name", "points", "date"]]
        for folder in sweeps:
            try:
                meta = json.loads((folder / "sweep.json").read_text())
                prov = meta.get("provenance") or {}
                rows.append([str(folder), str(meta.get("name", "-")), str(len(meta.get("points", []))),
                             str(prov.get("date", "-"))[:19]])
            except (OSError, ValueError, AttributeError, TypeError):
                rows.append([str(folder), "(unreadable sweep.json)", "", ""])
        out.append(grid(rows))
    if not out:
        return f"no run or sweep folders in {root}"
    return "\n\n".join(out)


COMPARED = [  # (row title, metrics key or (key, axis)) of `usvx compare`
    ("scenario", "scenario"), ("controller", "controller"), ("completed", "completed"), ("steps", "steps"),
    ("duration s", "duration_s"), ("rms error [x, y, psi]", "rms_error"), ("max |error| [x, y, psi]", "max_abs_error"),
    ("final error [x, y, psi]", "final_error"), ("IAE", "iae"), ("constraint violations", "constraint_violations"),
    ("max constraint violation", "max_constraint_violation"), ("tube max ratio", "tube_max_ratio"),
    ("steady planar error", "steady_error_xy"), ("w norm max seen", "w_norm_max_seen"),
    ("w bound exceeded", "w_bound_exceeded"), ("infeasible steps", "infeasible_steps"),
    ("solve time median us", None), ("wall time s", "wall_time_s"),
]
PROVENANCE_ROWS = ("usvx", "casadi", "git_commit", "date", "host", "command")


def compare(folders: list[Path]) -> str:
    """`usvx compare RUN RUN...`: one column per run folder, one row per key metric (then its
    provenance); rows whose values differ are marked with '*'."""
    ms = [read_metrics(f) for f in folders]
    rows = [["", *[str(f) for f in folders]]]
    for title, key in COMPARED:
        if key is None:
            cells = [_cell((m.get("solve_time_us") or {}).get("median")) for m in ms]
        else:
            cells = [_cell(value(m, key)) for m in ms]
        rows.append([("* " if len(set(cells)) > 1 else "  ") + title, *cells])
    for key in PROVENANCE_ROWS:
        cells = [_cell((m.get("provenance") or {}).get(key)) for m in ms]
        rows.append([("* " if len(set(cells)) > 1 else "  ") + key, *cells])
    differ = any(r[0].startswith("* ") for r in rows[1:])
    return grid(rows) + ("\n* the runs differ in this row" if differ else "")
