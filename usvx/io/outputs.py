"""Writing a run's results (docs/method.md section 6): timeseries (Parquet, CSV), metrics.json,
the resolved scenario, plots.

Every file is written atomically (usvx.io.atomic), so a reader never sees half a file.
"""
from __future__ import annotations

import json
import math
import os
import re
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


def calibrated_text(data: dict, source: Path, dest: Path, cal, command: str) -> str:
    """The calibrated scenario (docs/method.md section 4.5): the scenario file's data with tube.w_max
    set to the calibrated bound, its relative paths rewritten for dest's folder, and a header saying
    where the numbers came from."""
    import datetime

    data = dict(data)
    seeds = [x for x in cal.seeds if x is not None]
    name = str(data.get("name", "scenario"))
    data["name"] = f"{name}_calibrated"
    output = dict(data.get("output") or {})
    if isinstance(output.get("dir"), str) and name in output["dir"]:
        output["dir"] = output["dir"].replace(name, data["name"])
        data["output"] = output
    data["tube"] = dict(data.get("tube") or {}) | {"w_max": cal.w_max}
    plant = dict(data.get("plant") or {})
    def moved(value: str) -> str:  # a path relative to the source's folder, made relative to dest's
        if not value or "$" in value or Path(value).is_absolute():
            return value
        return os.path.relpath((source.parent / value).resolve(), dest.parent.resolve())

    for key in ("fmu", "structure", "fmu_dir"):
        value = plant.get(key)
        if isinstance(value, str):
            # ${NAME:-default}: the default is a path too
            value = re.sub(r"(\$\{[A-Za-z_][A-Za-z0-9_]*:-)([^}]*)(\})", lambda m: m.group(1) + moved(m.group(2)) + m.group(3),
                           value)
            plant[key] = moved(value)
    if plant:
        data["plant"] = plant
    def fmt(v):
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    lines = [
        f"# Calibrated by `{command}` on {datetime.date.today().isoformat()} from {source.name}.",
        f"# tube.w_max = {cal.margin:g} x the largest {cal.signal} seen over {len(cal.runs)} run(s) on this plant"
        + (f", seeds {min(seeds)}-{max(seeds)}" if seeds else "")
        + (f", varying {', '.join(cal.varied)}" if cal.varied else "") + ",",
        f"# in {len(cal.rounds)} round(s); per round: w_max used -> max |{cal.signal}_i| seen, max ||{cal.signal}|| seen, "
        "tube max ratio, violations:",
    ]
    for k, r in enumerate(cal.rounds):
        used = r.w_max if isinstance(r.w_max, str) else (fmt(r.w_max) if isinstance(r.w_max, list) else f"{r.w_max:.6g}")
        lines.append(f"#   {k}: {used} -> {fmt(r.w_axes_seen)}, {r.w_norm_seen:.6g}, {r.tube_max_ratio:.4g}, "
                     f"{r.violations}")
    lines.append("# " + ("The last round stayed within the calibrated bound." if cal.consistent else
                        "WARNING: no round stayed within its bound; this w_max is not verified."))
    lines.append("# EMPIRICAL: the bound holds on these runs only; verify it on other seeds (a Monte-Carlo sweep).")
    return "\n".join(lines) + "\n" + yaml.safe_dump(data, sort_keys=False, allow_unicode=True, default_flow_style=None)
