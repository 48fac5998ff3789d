"""A finished (or partial) sweep as one table: summary.parquet, the terminal table, and plots
(the metrics: docs/method.md sections 5-6).

`load` reads a sweep's output folder back for `usvx report`, refusing (InputError naming the file)
a sweep.json or summary.parquet that usvx did not write."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..io import metric_names
from ..io.atomic import atomic_write

# metrics plotted against every axis (column names of the summary)
PLOTTED = ["iae", "rms_error_x", "rms_error_y", "rms_error_psi", "max_abs_error_x", "max_abs_error_y",
           "tube_max_ratio", "tube_size_radius", "w_norm_max_seen", "constraint_violations", "infeasible_steps",
           "solve_time_us_median"]


def flatten(metrics: dict | None) -> dict:
    """Scalar columns from a metrics dict: lists over axes become _x/_y/_psi, dicts prefix_key."""
    if not metrics:
        return {}
    out = {}
    for key, value in metrics.items():
        if key in ("terminal_P",):
            continue
        if isinstance(value, dict):
            for k, v in flatten(value).items():
                out[f"{key}_{k}"] = v
        elif isinstance(value, list):
            if len(value) == 3 and all(isinstance(v, (int, float)) or v is None for v in value):
                for axis, v in zip(("x", "y", "psi"), value):
                    out[f"{key}_{axis}"] = np.nan if v is None else float(v)
            else:
                out[key] = json.dumps(value)
        else:
            out[key] = value
    return out


def _cell(v):
    """Axis values as parquet-friendly scalars (lists become their JSON text)."""
    return json.dumps(v) if isinstance(v, (list, dict)) else v


# the columns every summary has (also an empty one: a sweep stopped before its first point finished)
BASE_COLUMNS = ["point", "id", "seed", "repeat", "status", "error", "wall_time_s"]
MAX_MANIFEST_BYTES = 64 * 2**20
SUMMARY_SKIPS = ("scenario", "controller", "error", "wall_time_s")  # metrics the summary has as its own columns


def known_columns(axes: list[str]) -> list[str]:
    """The columns a summary of a sweep with these axes can have, before any point has run (the
    metrics' from metric_names.example, with and without its lists; the terminal conditions'
    columns, named by the checks, aside)."""
    names = [*flatten(metric_names.example()), *flatten(metric_names.example(null=True))]
    from_metrics = [k for k in names if k not in SUMMARY_SKIPS]
    return list(dict.fromkeys(["point", "id", "base", *axes, *BASE_COLUMNS[2:], *from_metrics]))


def summary_frame(records: list[dict], axes: list[str]) -> pd.DataFrame:
    if not records:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in ["point", "id", *axes, *BASE_COLUMNS[2:]]})
    rows = []
    for rec in sorted(records, key=lambda r: r["index"]):
        row = {"point": rec["index"], "id": rec["id"]}
        for a in axes:
            row[a] = _cell(rec["values"].get(a))
        row.update(seed=rec.get("seed"), repeat=rec.get("repeat"), status=rec["status"], error=rec.get("error"),
                   wall_time_s=rec.get("wall_time_s"))
        for k, v in flatten(rec.get("metrics")).items():
            if k not in SUMMARY_SKIPS:
                row[k] = v
        rows.append(row)
    df = pd.DataFrame(rows)
    for col in df.columns:
        if df[col].dtype == object and col not in ("id", "status", "error"):
            kinds = {type(v) for v in df[col].dropna()}
            if len(kinds) > 1:  # mixed types: store as text
                df[col] = df[col].map(lambda v: None if v is None else str(v))
    return df


def write_summary(out: Path, df: pd.DataFrame) -> Path:
    return atomic_write(Path(out) / "summary.parquet", lambda p: df.to_parquet(p, index=False))


def load(out: Path) -> tuple[dict, pd.DataFrame]:
    """(manifest, summary) of a sweep's output folder; InputError naming the file if either is not
    what `usvx sweep` writes (garbage, {}, [], missing keys, a Parquet file without the summary's columns)."""
    out = Path(out)
    manifest, summary = out / "sweep.json", out / "summary.parquet"
    if not manifest.is_file() or not summary.is_file():
        raise InputError(f"{out}: not a sweep output folder (needs sweep.json and summary.parquet)")
    meta = _manifest(manifest)
    try:
        df = pd.read_parquet(summary)
    except Exception as err:  # pyarrow raises many kinds (ArrowInvalid, OSError, ...) for a bad file
        raise InputError(f"{summary}: not a summary written by usvx sweep (cannot read it as Parquet: "
                         f"{_first_line(err)})") from None
    missing = [c for c in ("point", "id", "status", "error", "seed") if c not in df.columns]
    if missing:
        raise InputError(f"{summary}: not a summary written by usvx sweep (no column {', '.join(missing)})")
    return meta, df


def load_manifest(path: Path) -> dict:
    """A sweep.json usvx wrote (InputError naming the file otherwise)."""
    return _manifest(path)


def _manifest(path: Path) -> dict:
    try:
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise InputError(f"{path}: not a sweep manifest (over {MAX_MANIFEST_BYTES // 2**20} MB)")
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise InputError(f"{path}: cannot read it ({err.strerror or err})") from None
    except (ValueError, RecursionError):  # not UTF-8 or not JSON
        raise InputError(f"{path}: not a sweep manifest (not JSON text)") from None
    if not isinstance(meta, dict):
        kind = {list: "array", str: "text", bool: "boolean", type(None): "null"}.get(type(meta), "number")
        raise InputError(f"{path}: not a sweep manifest (a JSON {kind}, expected an object with axes and sort_by)")
    problems = [k for k in ("axes", "sort_by") if k not in meta]
    if problems:
        raise InputError(f"{path}: not a sweep manifest (missing {' and '.join(problems)})")
    if not isinstance(meta["axes"], list) or not all(isinstance(a, str) for a in meta["axes"]):
        raise InputError(f"{path}: axes: expected a list of column names")
    if not isinstance(meta["sort_by"], str):
        raise InputError(f"{path}: sort_by: expected a metric name")
    return meta


def _first_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__)[:200]


def robustness(df: pd.DataFrame) -> dict:
    """Counts over all points (a failed point counts as neither held nor safe): tube held,
    every constraint met, both."""
    ok = df[df.status == "ok"]
    n = len(df)
    if not n:
        return {"points": 0}
    in_tube = (ok.tube_max_ratio <= 1 + 1e-9) if "tube_max_ratio" in ok else pd.Series(dtype=bool)
    safe = (ok.constraint_violations == 0) if "constraint_violations" in ok else pd.Series(dtype=bool)
    return {"points": n, "ok": int(len(ok)), "failed": int(n - len(ok)),
            "in_tube": int(in_tube.sum()), "no_violation": int(safe.sum()), "both": int((in_tube & safe).sum()),
            "w_bound_exceeded": int(ok.w_bound_exceeded.sum()) if "w_bound_exceeded" in ok else 0}


def table(df: pd.DataFrame, axes: list[str], sort_by: str, n: int = 5) -> str:
    """Best and worst points by sort_by (smaller is better), failures, and the robustness fractions."""
    lines = []
    r = robustness(df)
    if r["points"]:
        lines.append(f"{r['points']} points: {r['ok']} ran, {r['failed']} failed; tube held in {r['in_tube']} "
                     f"({100 * r['in_tube'] / r['points']:.1f}%), no constraint violated in {r['no_violation']} "
                     f"({100 * r['no_violation'] / r['points']:.1f}%), both in {r['both']} "
                     f"({100 * r['both'] / r['points']:.1f}%); w bound exceeded in {r['w_bound_exceeded']}")
    ok = df[df.status == "ok"]
    if sort_by not in df.columns:
        lines.append(f"(no metric {sort_by!r} to sort by; columns: {', '.join(c for c in df.columns[:40])})")
    elif len(ok):
        cols = ["point"] + axes + (["seed"] if df["seed"].notna().any() else []) + [sort_by, "tube_max_ratio",
                                                                                   "constraint_violations"]
        cols = list(dict.fromkeys(c for c in cols if c in df.columns))
        srt = ok.sort_values(sort_by, kind="stable")
        lines.append(f"best by {sort_by}:")
        lines.append(_fmt(srt.head(n)[cols]))
        lines.append(f"worst by {sort_by}:")
        lines.append(_fmt(srt.tail(n).iloc[::-1][cols]))
    bad = df[df.status != "ok"]
    if len(bad):
        lines.append("failed points:")
        for _, row in bad.iterrows():
            lines.append(f"  point {row.point}: {row.error}")
    return "\n".join(lines)


def markdown(df: pd.DataFrame) -> str:
    """The rows of df as a Markdown table (numbers to 4 significant digits)."""
    def f(v):
        if isinstance(v, float):
            return "" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(map(str, df.columns)) + " |", "|" + " --- |" * len(df.columns)]
    lines += ["| " + " | ".join(f(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def _fmt(df: pd.DataFrame) -> str:
    def f(v):
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        s = str(v)
        return s if len(s) <= 28 else s[:25] + "..."

    cells = [[str(c) for c in df.columns]] + [[f(v) for v in row] for row in df.itertuples(index=False)]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    return "\n".join("  " + "  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells)


def plots(df: pd.DataFrame, axes: list[str], out_dir: Path) -> list[Path]:
    """One figure per axis (and per seed for Monte-Carlo sweeps): each metric against it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ok = df[df.status == "ok"]
    metrics = [m for m in PLOTTED if m in ok.columns and ok[m].notna().any()]
    xs = list(axes) + (["seed"] if df["seed"].notna().any() and df["seed"].nunique() > 1 else [])
    paths = []
    for axis in xs:
        if axis not in ok.columns or not metrics:
            continue
        ncol = 4
        nrow = math.ceil(len(metrics) / ncol)
        fig, axs = plt.subplots(nrow, ncol, figsize=(4 * ncol, 3 * nrow), squeeze=False)
        x = ok[axis]
        numeric = pd.api.types.is_numeric_dtype(x)
        cats = sorted(x.astype(str).unique()) if not numeric else None
        for ax, m in zip(axs.flat, metrics):
            y = ok[m].astype(float)
            if numeric:
                ax.plot(x, y, ".", alpha=0.5)
                mean = ok.groupby(axis)[m].mean()
                ax.plot(mean.index, mean.values, "-", lw=1.5, label="mean")
            else:
                data = [y[x.astype(str) == c].dropna().to_numpy() for c in cats]
                ax.boxplot(data, tick_labels=[c if len(c) < 18 else c[:15] + "..." for c in cats])
                ax.tick_params(axis="x", labelrotation=20, labelsize=7)
            ax.set_title(m, fontsize=9)
            ax.grid(alpha=0.3)
        for ax in list(axs.flat)[len(metrics):]:
            ax.axis("off")
        fig.suptitle(f"metrics against {axis}")
        fig.tight_layout()
        p = out_dir / f"by_{axis.replace('.', '_')}.png"
        atomic_write(p, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
        plt.close(fig)
        paths.append(p)
    return paths
