"""Writing a run's results (docs/method.md section 6): timeseries (Parquet, CSV), metrics.json,
the resolved scenario, plots.

Every file is written atomically (usvx.io.atomic), so a reader never sees half a file.
"""
from __future__ import annotations

import ctypes
import datetime
import errno
import io
import json
import math
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

import yaml

from ..proc import pid_alive
from . import provenance
from .atomic import atomic_write_text, folder_lock, fsync_path, signals_deferred, umask, write_synced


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
    """--out if given, else the scenario's output.dir with {name} replaced and ~ expanded."""
    if out is not None:
        return Path(out)
    return Path(os.path.expanduser(scenario.output.dir.replace("{name}", scenario.name)))


NAME_MAX = 255  # bytes of one file name on the usual file systems


def short(name: str, room: int) -> str:
    """name, or a shortened but unique stand-in for it (its start and a hash), such that `room` more
    characters still fit in one file name: the hidden and visible names usvx puts beside dest."""
    if len(os.fsencode(name)) + room <= NAME_MAX:
        return name
    import hashlib

    digest = hashlib.sha256(os.fsencode(name)).hexdigest()[:12]
    keep = name.encode("utf-8", "surrogateescape")[:NAME_MAX - room - 14].decode("utf-8", "ignore")
    return f"{keep}~{digest}"


MARKER = "scenario.resolved.yaml"  # every run folder has it: a folder with it may be replaced as a whole
REPORT = "report.html"  # the run's page (usvx.io.report_html)
RUN_FILES = (MARKER, "timeseries.parquet", "timeseries.csv", "metrics.json", REPORT)  # what a run writes, and plots/*.png


def foreign(dest: Path) -> list[str]:
    """The entries of the folder dest that usvx's run did not write (all of them without the marker)."""
    names = sorted(p.name for p in dest.iterdir())
    if MARKER not in names:
        return names
    bad = [n for n in names if n not in RUN_FILES and n != "plots"]
    plots = dest / "plots"
    if plots.is_symlink() or (plots.exists() and not plots.is_dir()):
        bad.append("plots")
    elif plots.is_dir():
        bad += [f"plots/{p.name}" for p in sorted(plots.iterdir()) if p.suffix != ".png" or not p.is_file()]
    return bad


def check_destination(dest: Path, force: bool = False) -> str | None:
    """Why dest cannot take a run (None if it can): a file, or (without force) a folder holding
    anything a usvx run did not write. An earlier run folder is replaced as a whole, once the new
    run is completely written."""
    if dest.is_symlink() and not dest.exists():
        return f"{dest} is a symbolic link to nothing ({os.readlink(dest)})"
    if dest.exists() and not dest.is_dir():
        return f"{dest} is a file, not a folder"
    if dest.is_dir() and not force:
        bad = foreign(dest)
        if bad:
            shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
            return f"{dest} holds files that a usvx run did not write ({shown}); use --force to replace it"
    return None


class RunFolder:
    """A run's folder, written as a whole (README, "Reliability").

    Everything is written into a fresh hidden folder next to dest (.<name>.tmp-<pid>-...). `commit()`
    syncs it and swaps it into place, replacing an earlier folder at dest only then; `keep()` (after a
    failure) leaves an earlier folder at dest as it was and puts what was written beside it, under a
    visible name (dest itself if there is nothing to replace). The swap holds back stop signals, so a
    second Ctrl-C cannot split it; a process killed before either leaves its hidden folder, which the
    next run on dest tidies (`tidy`).
    """

    def __init__(self, dest: Path):
        self.dest = Path(dest)
        self.dest.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{short(self.dest.name, 40)}.tmp-{os.getpid()}-",
                                          dir=self.dest.parent))
        os.chmod(self.path, 0o777 & ~umask())  # as a plain mkdir would have created it

    def write(self, files: dict[str, bytes]) -> None:
        """Write each file (name relative to the run folder), synced to disk."""
        for name, data in files.items():
            write_synced(self.path / name, data)

    def commit(self) -> Path:
        """Sync the folder and put it at dest, replacing an earlier one there (removed afterwards)."""
        fsync_path(self.path)
        with signals_deferred():
            if self.dest.exists() or self.dest.is_symlink():
                old = self.path.with_name(self.path.name.replace(".tmp-", ".old-", 1))
                if _exchange(self.path, self.dest):
                    os.rename(self.path, old)
                else:  # no atomic exchange here: two renames, signals held back between them
                    os.rename(self.dest, old)
                    os.rename(self.path, self.dest)
                fsync_path(self.dest.parent)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(self.path, self.dest)
                fsync_path(self.dest.parent)
        return self.dest

    def keep(self) -> Path | None:
        """After a failure: move what was written to dest if nothing is there, else beside it under
        a visible name (returned); an earlier run at dest stays as it was. None if nothing but the
        resolved scenario was written (the folder is removed). Idempotent: a stop signal held back
        meanwhile and raised as the block ends leaves the answer for the next call."""
        if not hasattr(self, "kept"):
            with signals_deferred():
                self.kept = self._keep()
        return self.kept

    def _keep(self) -> Path | None:
        if not self.path.exists():
            return None
        if sorted(p.name for p in self.path.iterdir()) in ([], [MARKER]):
            shutil.rmtree(self.path, ignore_errors=True)
            return None
        target = self.dest if not (self.dest.exists() or self.dest.is_symlink()) else _visible_sibling(self.dest)
        os.rename(self.path, target)
        return target


def _visible_sibling(dest: Path) -> Path:
    """A new name beside dest for a run that could not replace it: NAME.incomplete-YYYYmmdd-HHMMSS[-n]."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        path = dest.with_name(f"{short(dest.name, 40)}.incomplete-{stamp}" + (f"-{n}" if n else ""))
        if not (path.exists() or path.is_symlink()):
            return path
    raise FileExistsError(f"no free name beside {dest}")


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths a and b atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):  # a file system without exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def run_lock(dest: Path, wait: bool = False, on_wait=None):
    """The lock that keeps a second `usvx run` out of dest: .<name>.lock beside it, removed on release."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    return folder_lock(dest.parent / f".{short(dest.name, 40)}.lock", "usvx run", wait=wait, on_wait=on_wait,
                       remove=True)


_LEFT = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)-[^/]*$")


def tidy(dest: Path) -> list[str]:
    """Tidy what runs on dest left when they were killed (call it holding run_lock): hidden folders
    whose owner (the PID in the name) is dead. An old run that was being replaced is removed; a new
    run's folder is removed if it holds only the resolved scenario, else moved to a visible name.
    Returns one line per folder, saying what was done."""
    said = []
    if not dest.parent.is_dir():
        return said
    for p in sorted(dest.parent.iterdir()):
        m = _LEFT.match(p.name)
        if not m or m["name"] != short(dest.name, 40) or not p.is_dir() or p.is_symlink() or pid_alive(int(m["pid"])):
            continue
        if m["kind"] == "old" or sorted(q.name for q in p.iterdir()) in ([], [MARKER]):
            shutil.rmtree(p, ignore_errors=True)
            said.append(f"removed {p}, left by a stopped run (PID {m['pid']})")
        else:
            target = _visible_sibling(dest)
            os.rename(p, target)
            said.append(f"moved the results of a stopped run (PID {m['pid']}) from {p} to {target}")
    return said


def scenario_text(scenario, prov: dict | None = None) -> bytes:
    """The resolved scenario as YAML, under a comment block with its provenance (prov, else collected now)."""
    head = provenance.header(prov if prov is not None else provenance.collect())
    return (head + yaml.safe_dump(scenario.model_dump(mode="json"), sort_keys=False, allow_unicode=True)).encode()


def metrics_text(metrics: dict, prov: dict | None = None) -> str:
    """metrics.json's text: the metrics and, under "provenance", where they came from (prov, else collected now)."""
    record = {**metrics, "provenance": prov if prov is not None else provenance.collect()}
    return json.dumps(_clean(record), indent=2) + "\n"


def run_files(scenario, ts, metrics: dict, csv: bool = False) -> dict[str, bytes]:
    """Every file of a run folder but the plots and the page, as bytes: the resolved scenario, the
    timeseries (Parquet, and CSV if asked) and metrics.json, the first and the last with the same provenance."""
    prov = provenance.collect()
    buf = io.BytesIO()
    ts.to_parquet(buf, index=False)
    files = {MARKER: scenario_text(scenario, prov), "timeseries.parquet": buf.getvalue()}
    if csv:
        files["timeseries.csv"] = ts.to_csv(index=False).encode()
    files["metrics.json"] = metrics_text(metrics, prov).encode()
    return files


def write_metrics(out: Path, metrics: dict) -> Path:
    """out/metrics.json (metrics_text), written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(out / "metrics.json", metrics_text(metrics))


def calibrated_text(data: dict, source: Path, dest: Path, cal, command: str) -> str:
    """The calibrated scenario (docs/method.md section 4.5): the scenario file's data with tube.w_max
    set to the calibrated bound, its relative paths rewritten for dest's folder, and a header saying
    where the numbers came from."""
    data = dict(data)
    seeds = [x for x in cal.seeds if x is not None]
    name = str(data.get("name", "scenario"))
    data["name"] = f"{name}_calibrated"
    output = dict(data.get("output") or {})
    if isinstance(output.get("dir"), str) and name in output["dir"]:
        output["dir"] = output["dir"].replace(name, data["name"])
        data["output"] = output
    section, sized = cal.field.split(".")
    data[section] = dict(data.get(section) or {}) | {sized: cal.w_max}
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

    norm = cal.signal != "deviation"  # the dynamic model's nine deviations have no norm
    lines = [
        f"# Calibrated by `{command}` on {datetime.date.today().isoformat()} from {source.name}.",
        f"# {cal.field} = {cal.margin:g} x the largest {cal.signal} seen over {len(cal.runs)} run(s) on this plant"
        + (f", seeds {min(seeds)}-{max(seeds)}" if seeds else "")
        + (f", varying {', '.join(cal.varied)}" if cal.varied else "") + ",",
        f"# in {len(cal.rounds)} round(s); per round: {sized} used -> max |{cal.signal}_i| seen, "
        + (f"max ||{cal.signal}|| seen, " if norm else "") + "tube max ratio, violations:",
    ]
    for k, r in enumerate(cal.rounds):
        used = r.w_max if isinstance(r.w_max, str) else (fmt(r.w_max) if isinstance(r.w_max, list) else f"{r.w_max:.6g}")
        lines.append(f"#   {k}: {used} -> {fmt(r.w_axes_seen)}, " + (f"{r.w_norm_seen:.6g}, " if norm else "")
                     + f"{r.tube_max_ratio:.4g}, {r.violations}")
    lines.append("# " + ("The last round stayed within the calibrated bound." if cal.consistent else
                        f"WARNING: no round stayed within its bound; this {sized} is not verified."))
    lines.append("# EMPIRICAL: the bound holds on these runs only; verify it on other seeds (a Monte-Carlo sweep).")
    return "\n".join(lines) + "\n" + yaml.safe_dump(data, sort_keys=False, allow_unicode=True, default_flow_style=None)
