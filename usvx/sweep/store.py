"""A sweep's results on disk (the metrics: docs/method.md sections 5-6): OUT/points/<id>.json per
finished point (written atomically),
OUT/runs/<id>/metrics.json, and the manifest OUT/sweep.json. A rerun skips the points whose
resolved scenario (its hash, the id) is already stored."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from ..io.outputs import write_metrics
from .grid import Point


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
        atomic_write_text(self.points_dir / f"{point.id}.json", json.dumps(record, default=_jsonable))
        if result.get("metrics") is not None:
            write_metrics(self.out / "runs" / point.id, result["metrics"])

    def write_manifest(self, sweep_path: str, sw, points: list[Point]) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        data = {"sweep": str(sweep_path), "name": sw.name, "axes": sw.axis_names(),
                "sort_by": sw.sort_by, "points": [{"index": p.index, "id": p.id} for p in points]}
        atomic_write_text(self.out / "sweep.json", json.dumps(data, indent=1))


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
