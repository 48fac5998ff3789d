"""Writing a run's results (docs/method.md section 6): timeseries (Parquet, CSV), metrics.json,
the resolved scenario, plots.

Every file is written atomically (usvx.io.atomic), so a reader never sees half a file.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import yaml

from .atomic import atomic_write, atomic_write_text, umask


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


MARKER = "scenario.resolved.yaml"  # every run folder has it: a folder with it may be replaced as a whole


def check_destination(dest: Path, force: bool = False) -> str | None:
    """Why dest cannot take a run (None if it can): a file, or a non-empty folder that is not a usvx
    run folder (without force). An earlier run folder is replaced as a whole when the run ends."""
    if dest.exists() and not dest.is_dir():
        return f"{dest} is a file, not a folder"
    if dest.is_dir() and not force and not (dest / MARKER).is_file() and any(dest.iterdir()):
        return f"{dest} holds files that are not a usvx run (no {MARKER}); use --force to replace it"
    return None


class RunFolder:
    """A run's folder, written atomically as a whole (README, "Reliability").

    Everything is written into a fresh hidden folder next to dest; `close()` renames it into place,
    whether the run succeeded or not, replacing an earlier folder at dest as a whole. A reader never
    sees a mix of two runs. If the process is killed before close, dest is untouched and the hidden
    folder (.<name>.tmp-<pid>-...) holds what was written.
    """

    def __init__(self, dest: Path):
        self.dest = Path(dest)
        self.dest.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.dest.name}.tmp-{os.getpid()}-", dir=self.dest.parent))
        os.chmod(self.path, 0o777 & ~umask())  # as a plain mkdir would have created it

    def close(self) -> Path:
        old = None
        if self.dest.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.dest.name}.old-{os.getpid()}-", dir=self.dest.parent))
            os.replace(self.dest, old / "run")
        os.replace(self.path, self.dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.dest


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
