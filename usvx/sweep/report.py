"""A finished (or partial) sweep as one table: summary.parquet, the terminal table, and plots
(the metrics: docs/method.md sections 5-6).

`load` reads a sweep's output folder back for `usvx report`, refusing (InputError naming the file)
a sweep.json or summary.parquet that usvx did not write."""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd

from ..control.kinds import named

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..errors import InputError
from ..io import metric_names
from ..io.atomic import atomic_write, read_json

# the metrics the sweep plots draw (summary columns) and their axis labels with units; per axis, not
# summed over axes (iae and w_norm_max_seen add metres to radians)
PLOTTED = {
    "rms_error_x": "RMS $e_x$ [m]", "rms_error_y": "RMS $e_y$ [m]", "rms_error_psi": r"RMS $e_\psi$ [rad]",
    "max_abs_error_x": "max $|e_x|$ [m]", "max_abs_error_y": "max $|e_y|$ [m]",
    "steady_error_xy": "steady planar error [m]",
    "tube_max_ratio": r"max $|e-\bar e^*|$ / tube [-]",
    "w_max_seen_x": "max $|w_x|$ [m/s]", "w_max_seen_y": "max $|w_y|$ [m/s]",
    "w_max_seen_psi": r"max $|w_\psi|$ [rad/s]",
    "constraint_violations": "constraint violations [steps]", "infeasible_steps": "fallback steps [steps]",
    "solve_time_us_median": r"median QP solve time [$\mu$s]",
}
MAX_CATEGORIES = 24  # an axis with more distinct values is not drawn (its tick labels could not be read)
MAX_GROUPS = 12  # per axis of the controller-by-scenario chart
MAX_SCATTER = 2000  # a numeric axis with more distinct values than this is drawn as binned medians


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
SUMMARY_SKIPS = ("scenario", "error", "wall_time_s")  # metrics the summary has as its own columns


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
    meta = read_json(path, "a sweep manifest", MAX_MANIFEST_BYTES)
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
    """Counts over the points that ran to the end ("ok"; a failed point is counted apart): with_tube, those
    whose controller kind has a tube (usvx.control.kinds: the `controller` column; a summary without it
    counts every ok point); in_tube, those of them whose tube held; no_violation, the ok points with every
    constraint met; both, the points with a tube that did both."""
    ok = df[df.status == "ok"]
    n = len(df)
    if not n:
        return {"points": 0}
    tubed = ok.controller.isin(named(tube=True)) if "controller" in ok else pd.Series(True, index=ok.index)
    held = (ok.tube_max_ratio <= 1 + 1e-9) if "tube_max_ratio" in ok else pd.Series(False, index=ok.index)
    safe = (ok.constraint_violations == 0) if "constraint_violations" in ok else pd.Series(False, index=ok.index)
    in_tube = tubed & held
    return {"points": n, "ok": int(len(ok)), "failed": int(n - len(ok)), "with_tube": int(tubed.sum()),
            "in_tube": int(in_tube.sum()), "no_violation": int(safe.sum()), "both": int((in_tube & safe).sum()),
            "w_bound_exceeded": int(ok.w_bound_exceeded.sum()) if "w_bound_exceeded" in ok else 0}


def _share(k: int, of: int) -> str:
    return f"{k} of {of} ({100 * k / of:.1f}%)" if of else f"{k} of 0"


def table(df: pd.DataFrame, axes: list[str], sort_by: str, n: int = 5) -> str:
    """Best and worst points by sort_by (smaller is better), failures, and the robustness fractions."""
    lines = []
    r = robustness(df)
    if r["points"]:
        lines.append(f"{r['points']} points: {r['ok']} ok, {r['failed']} failed; tube held in "
                     f"{_share(r['in_tube'], r['with_tube'])} with a tube, no constraint violated in "
                     f"{_share(r['no_violation'], r['ok'])} ok, both in {_share(r['both'], r['with_tube'])}; "
                     f"w bound exceeded in {r['w_bound_exceeded']}")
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


@dataclass
class Drawn:
    """What `plots` drew: the files, and each figure it did not draw with the reason."""

    folder: Path
    paths: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def line(self) -> str:
        """The one line to print once the plots are written."""
        text = f"plots: {len(self.paths)} written to {self.folder}"
        return text + (f" (not drawn: {'; '.join(self.skipped)})" if self.skipped else "")


def _values(x: pd.Series) -> list[str]:
    """The distinct values of an axis column as text, in the order the points have them."""
    return list(dict.fromkeys(x.astype(str)))


def _tick(text: str, width: int = 11) -> str:
    """A category's tick label, wrapped after '_', ',', a space or a '.' before a letter, to lines of about
    `width` characters (never cut)."""
    text = text[:-5] if text.endswith(".yaml") else text
    parts = re.split(r"(?<=[_, ])|(?<=\.)(?=[A-Za-z])", text)
    lines = [""]
    for part in filter(None, parts):
        if lines[-1] and len(lines[-1]) + len(part.rstrip()) > width:
            lines.append("")
        lines[-1] += part
    return "\n".join(ln.strip() for ln in lines) or "''"


def _grid(n: int, ncol: int = 4) -> tuple[int, int]:
    return max(1, math.ceil(n / ncol)), min(ncol, n)


def _numeric(ok: pd.DataFrame, m: str) -> np.ndarray:
    return pd.to_numeric(ok[m], errors="coerce").to_numpy(dtype=float)


def _is_numeric(x: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(x) and not pd.api.types.is_bool_dtype(x)


def figures(df: pd.DataFrame, axes: list[str]) -> tuple[dict, list[str]]:
    """The sweep's figures from its summary, aggregated (a few artists per panel, whatever the number
    of points): each metric against each axis (box plots for a categorical axis, points and binned
    medians for a numeric one); for a sweep of two axes, a chart of the first's values by the
    second's (the controller-by-scenario comparison) instead of per-axis plots that would pool one;
    for a Monte-Carlo sweep (seeds that vary), the empirical CDF of each metric. An axis with more
    than MAX_CATEGORIES distinct non-numeric values is not drawn. Returns file name -> matplotlib
    Figure (the caller closes them) and, per figure not drawn, why."""
    return _figures(df, axes, None)


def plots(df: pd.DataFrame, axes: list[str], out_dir: Path) -> Drawn:
    """The figures of `figures` as PNG files in out_dir (each written whole, one at a time), and those of an
    earlier drawing that this one did not redraw removed."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    drawn = Drawn(out_dir)
    _, drawn.skipped = _figures(df, axes, lambda name, fig: drawn.paths.append(_save(fig, out_dir / name)))
    keep = {p.name for p in drawn.paths}
    for old in out_dir.glob("*.png"):
        if old.name not in keep and (old.name.startswith("by_") or old.name == "montecarlo.png"):
            old.unlink()
    return drawn


def _save(fig, path: Path) -> Path:
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)
    return path


def _figures(df, axes, each):
    """The figures, each passed to each(name, fig) as it is drawn (or collected when each is None)."""
    out, skipped = {}, []

    def emit(name, fig):
        if each is None:
            out[name] = fig
        else:
            each(name, fig)

    ok = df[df.status == "ok"]
    metrics = [m for m in PLOTTED if m in ok.columns and np.isfinite(_numeric(ok, m)).any()]
    if not len(ok) or not metrics:
        return out, ["no finished point has metrics"]
    usable = []
    for a in axes:
        if a not in ok.columns:
            continue
        n = len(_values(ok[a]))
        if not _is_numeric(ok[a]) and _monte_carlo(ok) and n == len(ok) > 1:
            skipped.append(f"by_{_slug(a)}.png: each value of {a} is one point's random draw; see montecarlo.png "
                           "for the spread")
        elif _is_numeric(ok[a]) or n <= MAX_CATEGORIES:
            usable.append(a)
        else:
            skipped.append(f"by_{_slug(a)}.png: {a} has {n} distinct values, more than {MAX_CATEGORIES} "
                           "can be labelled" + ("; see montecarlo.png for the spread" if _monte_carlo(ok) else ""))
    if len(usable) == 2 and all(len(_values(ok[a])) <= MAX_GROUPS for a in usable):
        emit(f"by_{_slug(usable[0])}_and_{_slug(usable[1])}.png", _fig_grouped(ok, metrics, *usable))
        skipped.append(f"by_{_slug(usable[0])}.png, by_{_slug(usable[1])}.png: each would pool the other "
                       "axis's values")
    else:
        for a in usable:
            emit(f"by_{_slug(a)}.png", _fig_axis(ok, metrics, a, [b for b in usable if b != a]))
    if _monte_carlo(ok):
        emit("montecarlo.png", _fig_ecdf(ok, metrics, usable))
    return out, skipped


def _slug(axis: str) -> str:
    return axis.replace(".", "_")


def _monte_carlo(ok: pd.DataFrame) -> bool:
    return "seed" in ok.columns and ok["seed"].nunique() > 1


def _panels(metrics, title):
    nrow, ncol = _grid(len(metrics))
    height = 2.9 * nrow + 1.0
    fig, axs = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, height), squeeze=False)
    # fixed margins (a layout engine would measure every tick label: most of the drawing time)
    fig.subplots_adjust(left=0.07, right=0.985, top=1 - 0.6 / height, bottom=0.9 / height, wspace=0.38,
                        hspace=0.55)
    for ax in list(axs.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(title)
    return fig, list(axs.flat)[:len(metrics)]


def _fig_axis(ok, metrics, axis, others):
    """Each metric against one axis: box plots per value (categorical), or the points with the median
    in equal-count bins (numeric)."""
    pooled = f" (pooled over {', '.join(others)})" if others else ""
    fig, panels = _panels(metrics, f"{len(ok)} points: metrics against {axis}{pooled}")
    x = ok[axis]
    cats = None if _is_numeric(x) else _values(x)
    xs = x.astype(str).to_numpy()
    for ax, m in zip(panels, metrics):
        y = _numeric(ok, m)
        if cats is None:
            xv = x.to_numpy(dtype=float)
            fin = np.isfinite(xv) & np.isfinite(y)
            ax.plot(xv[fin], y[fin], ".", ms=2.5, alpha=0.35, color="tab:blue", rasterized=True, label="points")
            if fin.sum() >= 2:
                centers, med = _binned_median(xv[fin], y[fin])
                ax.plot(centers, med, "-o", ms=3, lw=1.4, color="tab:orange", label="median per bin")
            ax.set_xlabel(f"{axis} (scenario field)")
        else:
            data = [y[(xs == c) & np.isfinite(y)] for c in cats]
            ax.boxplot([d if d.size else [np.nan] for d in data], showfliers=len(ok) <= 2000)
            ax.set_xticks(range(1, len(cats) + 1), [_tick(c) for c in cats],
                          rotation=0 if len(cats) <= 5 else 45, ha="center" if len(cats) <= 5 else "right", fontsize=7)
            ax.set_xlabel(axis)
        ax.set_ylabel(PLOTTED[m], fontsize=8)
        ax.grid(alpha=0.3)
        _all_zero(ax, y)
    if cats is None:
        panels[0].legend(fontsize=7, loc="upper right")
    return fig


def _all_zero(ax, y: np.ndarray) -> None:
    """Say so on a panel whose metric is 0 at every point (its chart is empty)."""
    fin = y[np.isfinite(y)]
    if fin.size and not np.any(fin):
        ax.text(0.5, 0.85, f"0 at all {fin.size} points", transform=ax.transAxes, ha="center", va="center",
                fontsize=9, color="0.3")


def _binned_median(x: np.ndarray, y: np.ndarray, bins: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Medians of y in up to `bins` bins of equal count along x (or per distinct x when there are few)."""
    ux = np.unique(x)
    if ux.size <= bins:
        return ux, np.array([np.median(y[x == v]) for v in ux])
    order = np.argsort(x, kind="stable")
    parts = np.array_split(order, bins)
    return (np.array([np.median(x[p]) for p in parts]), np.array([np.median(y[p]) for p in parts]))


def _fig_grouped(ok, metrics, groups, bars):
    """Each metric as bars: one group per value of `groups` (e.g. the base scenario), one bar per value of
    `bars` (e.g. the controller) in it; the bar is the median over the cell's points, the whisker their
    range when a cell has more than one."""
    gvals, bvals = _values(ok[groups]), _values(ok[bars])
    g, b = ok[groups].astype(str).to_numpy(), ok[bars].astype(str).to_numpy()
    fig, panels = _panels(metrics, f"{len(ok)} points: {bars} by {groups} (median per cell)")
    width = 0.8 / len(bvals)
    colours = plt.get_cmap("tab10")
    for ax, m in zip(panels, metrics):
        y = _numeric(ok, m)
        for j, bv in enumerate(bvals):
            med, lo, hi = [], [], []
            for gv in gvals:
                cell = y[(g == gv) & (b == bv) & np.isfinite(y)]
                med.append(np.median(cell) if cell.size else np.nan)
                lo.append(cell.min() if cell.size else np.nan)
                hi.append(cell.max() if cell.size else np.nan)
            pos = np.arange(len(gvals)) - 0.4 + width * (j + 0.5)
            med, lo, hi = map(np.asarray, (med, lo, hi))
            spread = np.nan_to_num(np.vstack([med - lo, hi - med]))
            ax.bar(pos, med, width, color=colours(j % 10), label=bv,
                   yerr=spread if np.any(spread > 0) else None, capsize=2)
        ax.set_xticks(range(len(gvals)), [_tick(v) for v in gvals], fontsize=7)
        ax.set_xlabel(groups)
        ax.set_ylabel(PLOTTED[m], fontsize=8)
        ax.grid(alpha=0.3, axis="y")
        _all_zero(ax, y)
    handles, labels = panels[0].get_legend_handles_labels()
    fig.legend(handles, labels, title=bars, loc="lower center", ncol=min(len(bvals), 6), fontsize=8)
    return fig


def _fig_ecdf(ok, metrics, usable):
    """The empirical CDF of each metric over the Monte-Carlo points; one curve per value of the first
    axis with at most 6 values (if any), else one for all."""
    split = next((a for a in usable if len(_values(ok[a])) <= 6 and not _is_numeric(ok[a])), None)
    fig, panels = _panels(metrics, f"{len(ok)} Monte-Carlo points: empirical CDF of each metric"
                          + (f" per {split}" if split else ""))
    groups = [(None, np.ones(len(ok), bool))] if split is None else \
        [(v, ok[split].astype(str).to_numpy() == v) for v in _values(ok[split])]
    for ax, m in zip(panels, metrics):
        y = _numeric(ok, m)
        for name, sel in groups:
            v = np.sort(y[sel & np.isfinite(y)])
            if v.size:
                ax.step(np.r_[v[0], v], np.r_[0.0, np.arange(1, v.size + 1) / v.size], where="post", lw=1.3,
                        label=f"{name} ({v.size})" if name is not None else f"{v.size} points")
        if m == "tube_max_ratio":
            ax.axvline(1.0, color="tab:red", ls=":", lw=1.2, label="tube edge (1)")
        ax.set_xlabel(PLOTTED[m], fontsize=8)
        ax.set_ylabel("fraction of points [-]", fontsize=8)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        _all_zero(ax, y)
    panels[0].legend(fontsize=7, loc="lower right")
    if "tube_max_ratio" in metrics:
        panels[metrics.index("tube_max_ratio")].legend(fontsize=7, loc="lower right")
    return fig
