"""OUT/report.html (README "Outputs"): one self-contained page per run and per sweep, to open in
any browser without the folder beside it: the plots embedded as PNG data, the metrics, the
resolved scenario and the provenance; for a sweep the summary table (sortable by a click on a
column's head, no library) below its plots. The metrics' meaning: docs/method.md sections 5-6.
"""
from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

from .atomic import atomic_write_text
from .outputs import REPORT
MAX_ROWS = 20_000  # summary rows shown on a sweep's page (all of them are in summary.parquet)
SWEEP_COLUMNS = ["point", "base", "seed", "status", "iae", "rms_error_x", "rms_error_y", "rms_error_psi",
                 "max_abs_error_x", "max_abs_error_y", "steady_error_xy", "tube_max_ratio", "constraint_violations",
                 "infeasible_steps", "w_norm_max_seen", "w_bound_exceeded", "solve_time_us_median", "wall_time_s",
                 "error"]  # after the axes; those the summary has

_STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1200px;padding:0 1em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #ddd;padding:.2em .5em;text-align:left}
th{background:#f3f3f3}table.sortable th{cursor:pointer}td.num{text-align:right;font-variant-numeric:tabular-nums}
.plots{display:flex;flex-wrap:wrap;gap:1em}.plots figure{margin:0;flex:1 1 560px;max-width:100%}.plots img{max-width:100%}
figcaption{font-size:.8em;color:#555}pre{background:#f7f7f7;padding:.8em;overflow:auto;font-size:.8em}
.bad{color:#b00}.scroll{max-height:70vh;overflow:auto}
"""

_SORT = """
document.querySelectorAll('table.sortable').forEach(function (table) {
  table.querySelectorAll('th').forEach(function (th, col) {
    th.addEventListener('click', function () {
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var up = th.getAttribute('aria-sort') !== 'ascending';
      table.querySelectorAll('th').forEach(function (h) { h.removeAttribute('aria-sort'); });
      th.setAttribute('aria-sort', up ? 'ascending' : 'descending');
      function key(row) {
        var c = row.cells[col], v = c.getAttribute('data-v');
        return v !== null ? parseFloat(v) : c.textContent;
      }
      rows.sort(function (a, b) {
        var x = key(a), y = key(b), nx = typeof x === 'number' && !isNaN(x), ny = typeof y === 'number' && !isNaN(y);
        var r = nx && ny ? x - y : nx ? -1 : ny ? 1 : String(x).localeCompare(String(y));
        return up ? r : -r;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
});
"""


def _esc(v) -> str:
    return html.escape(str(v), quote=True)


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-" if v is None else str(v)
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _cell(v) -> str:
    """A table cell; a finite number carries its value for sorting (data-v)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return f'<td class="num" data-v="{float(v)!r}">{_esc(_fmt(v))}</td>'
    return f"<td>{_esc(_fmt(v))}</td>"


def _plots(folder: Path) -> str:
    """The PNGs of folder, embedded (data: URIs), each with its file name under it."""
    pngs = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not pngs:
        return "<p>No plots (drawn with plots on; `usvx report` draws a sweep's).</p>"
    figs = []
    for p in pngs:
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        figs.append(f'<figure><img alt="{_esc(p.stem)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>plots/{_esc(p.name)}</figcaption></figure>")
    return '<div class="plots">' + "".join(figs) + "</div>"


def _pairs(rows) -> str:
    return "<table><tbody>" + "".join(f"<tr><th>{_esc(k)}</th>{_cell(v)}</tr>" for k, v in rows) + "</tbody></table>"


def _flat(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{_esc(title)}</title>'
            f"<style>{_STYLE}</style></head><body>{body}<script>{_SORT}</script></body></html>\n")


def run_page(folder: Path) -> str:
    """The page of a run folder: status, plots, metrics, resolved scenario, provenance."""
    m = json.loads((folder / "metrics.json").read_text())
    prov = m.pop("provenance", None) or {}
    scenario = (folder / "scenario.resolved.yaml").read_text()
    status = "completed" if m.get("completed") else f'<span class="bad">stopped early: {_esc(m.get("error"))}</span>'
    body = [f"<h1>usvx run: {_esc(m.get('scenario'))}</h1>",
            f"<p>controller {_esc(m.get('controller'))}, {_esc(m.get('steps'))} steps, "
            f"{_esc(_fmt(m.get('duration_s')))} s simulated; {status}</p>",
            "<h2>Plots</h2>", _plots(folder / "plots"),
            "<h2>Metrics</h2>", _pairs(_flat(m)),
            "<h2>Resolved scenario</h2>", f"<pre>{_esc(scenario)}</pre>",
            "<h2>Provenance</h2>", _pairs(prov.items())]
    return _page(f"usvx run {m.get('scenario')}", "".join(body))


def sweep_page(folder: Path, meta: dict, df) -> str:
    """The page of a sweep folder (meta: sweep.json, df: its summary): plots, then the summary table."""
    axes = [a for a in meta.get("axes", []) if a in df.columns]
    cols = list(dict.fromkeys(["point", *axes, *[c for c in SWEEP_COLUMNS if c in df.columns]]))
    shown = df.sort_values("point").head(MAX_ROWS) if len(df) else df
    head = "".join(f"<th>{_esc(c)}</th>" for c in cols)
    rows = []
    for rec in shown[cols].to_dict("records"):
        rows.append("<tr>" + "".join(_cell(_plain(rec[c])) for c in cols) + "</tr>")
    n_ok = int((df.status == "ok").sum()) if len(df) else 0
    more = f" (the first {MAX_ROWS}; all are in summary.parquet)" if len(df) > MAX_ROWS else ""
    body = [f"<h1>usvx sweep: {_esc(meta.get('name'))}</h1>",
            f"<p>{len(df)} points stored, {n_ok} ran, {len(df) - n_ok} failed; ranked by {_esc(meta.get('sort_by'))} "
            f"in the terminal table (click a column's head to sort here).</p>",
            "<h2>Plots</h2>", _plots(folder / "plots"),
            f"<h2>Summary{_esc(more)}</h2>",
            f'<div class="scroll"><table class="sortable" id="summary"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>",
            "<h2>Provenance</h2>", _pairs((meta.get("provenance") or {}).items())]
    return _page(f"usvx sweep {meta.get('name')}", "".join(body))


def _plain(v):
    """A summary cell as a plain Python value (numpy scalars, NaN as None)."""
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def write_run(folder: Path) -> Path:
    """Write folder/report.html for a run folder (atomically)."""
    return atomic_write_text(folder / REPORT, run_page(folder))


def write_sweep(folder: Path, meta: dict, df) -> Path:
    """Write folder/report.html for a sweep folder (atomically)."""
    return atomic_write_text(folder / REPORT, sweep_page(folder, meta, df))
