"""Writing a run's results (docs/method.md section 6): timeseries (Parquet, CSV), metrics.json,
the resolved scenario, plots.

Every file is written atomically (usvx.io.atomic), so a reader never sees half a file.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import yaml

from .atomic import atomic_write, atomic_write_text


def _clean(obj):
    """JSON-safe: NaN and infinities become null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def output_dir(scenario, out: str | None) -> Path:
    return Path(out) if out else Path(scenario.output.dir.replace("{name}", scenario.name))


def write_scenario(out: Path, scenario) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(scenario.model_dump(mode="json"), sort_keys=False, allow_unicode=True)
    return atomic_write_text(out / "scenario.resolved.yaml", text)


def write_timeseries(out: Path, ts, csv: bool) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [atomic_write(out / "timeseries.parquet", lambda p: ts.to_parquet(p, index=False))]
    if csv:
        paths.append(atomic_write(out / "timeseries.csv", lambda p: ts.to_csv(p, index=False)))
    return paths


def write_metrics(out: Path, metrics: dict) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_clean(metrics), indent=2)
    return atomic_write_text(out / "metrics.json", text + "\n")
