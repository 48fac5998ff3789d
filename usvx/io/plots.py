"""Figures of one tube-MPC run (after Wang, Sun, Yu 2016; docs/method.md sections 4-6).

:func:`write_plots` draws the run's figures as PNG files (:func:`draw_plots`: those of a
run's Experiment and RunResult, once its folder is in place):

* ``fig1_error.png``    -- tracking error e = eta - eta_bar, the nominal error
  e_bar*, the tube around it and the state limits (paper Fig. 1);
* ``fig2_tracking.png`` -- command, filtered reference and vessel pose (Fig. 2);
* ``fig3_control.png``  -- control inputs against their limits (Fig. 3);
* ``path_xy.png``       -- the paths in the x-y plane with the tube around the
  nominal path;
* ``disturbance.png``   -- the lumped disturbance seen and the bound the tube
  was sized for;
* ``solve_time.png``    -- QP solve time per step, failed solves in red.
"""

from __future__ import annotations

import math
import pathlib

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402
from matplotlib.transforms import blended_transform_factory  # noqa: E402

from ..model.vessel import UNITS  # noqa: E402
from . import metrics as metrics_mod  # noqa: E402

__all__ = ["write_plots", "draw_plots"]

_DPI = 120
_MAX_TUBE_PATCHES = 400

_AXES = ("x", "y", "psi")
_AXIS_TEX = {"x": "x", "y": "y", "psi": r"\psi"}
_VEL = ("u", "v", "r")

# colours
_C_VESSEL = "tab:blue"
_C_NOMINAL = "tab:orange"
_C_REF = "tab:green"
_C_CMD = "0.35"
_C_TUBE = "tab:orange"
_C_LIMIT = "tab:red"


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def _col(ts, name) -> np.ndarray:
    """Column ``name`` as a float array (all-NaN if the column is missing)."""
    if name in ts.columns:
        return np.asarray(ts[name].to_numpy(dtype=float, na_value=np.nan), dtype=float)
    return np.full(len(ts), np.nan)


def _vec3(info: dict, key: str, default=math.nan) -> list[float]:
    """``info[key]`` as a list of three floats (scalars are repeated)."""
    val = info.get(key, None)
    if val is None:
        return [float(default)] * 3
    arr = np.atleast_1d(np.asarray(val, dtype=float)).ravel()
    if arr.size == 0:
        return [float(default)] * 3
    if arr.size < 3:
        arr = np.resize(arr, 3)
    return [float(a) for a in arr[:3]]


def _scalar(info: dict, key: str, default=math.nan) -> float:
    val = info.get(key, None)
    if val is None:
        return float(default)
    try:
        return float(np.asarray(val, dtype=float).ravel()[0])
    except (TypeError, ValueError, IndexError):
        return float(default)


def _finite(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _style(ax, ylabel: str, legend: bool = True) -> None:
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.4, linewidth=0.6)
    if legend:
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="best", fontsize=8, framealpha=0.85)


def _suptitle(fig, title: str, what: str) -> None:
    fig.suptitle(f"{title} - {what}" if title else what, fontsize=12)


def _save(fig, out_dir: pathlib.Path, name: str) -> pathlib.Path:
    path = out_dir / name
    try:
        fig.savefig(path, dpi=_DPI)
    finally:
        plt.close(fig)
    return path


# --------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------
def _fig_error(ts, info, out_dir, title) -> pathlib.Path:
    t = _col(ts, "t")
    e_max = _vec3(info, "e_max")
    half = _vec3(info, "tube_halfwidth")
    shape = str(info.get("tube_shape", "")).lower()
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    for i, (ax, a) in enumerate(zip(axs, _AXES)):
        e = _col(ts, f"e_{a}")
        eb = _col(ts, f"ebar_{a}")
        tex = _AXIS_TEX[a]
        if _finite(half[i]) and np.any(np.isfinite(eb)):
            band = rf"tube $\bar e^*_{{{tex}}} \pm {half[i]:.3g}$" + (f" ({shape})" if shape else "")
            ax.fill_between(t, eb - half[i], eb + half[i], color=_C_TUBE, alpha=0.18,
                            linewidth=0, label=band)
        ax.plot(t, e, color=_C_VESSEL, lw=1.4, label=rf"$e_{{{tex}}}$ (actual)")
        ax.plot(t, eb, color=_C_NOMINAL, lw=1.3, ls="--", label=rf"$\bar e^*_{{{tex}}}$ (nominal)")
        if _finite(e_max[i]):
            ax.axhline(e_max[i], color=_C_LIMIT, ls=":", lw=1.4, label=rf"$\pm e_{{\max}}$ = {e_max[i]:.3g}")
            ax.axhline(-e_max[i], color=_C_LIMIT, ls=":", lw=1.4)
        _style(ax, rf"$e_{{{tex}}}$ [{UNITS[a]}]")
    axs[-1].set_xlabel("t [s]")
    z = _col(ts, "z_ratio")
    what = "tracking error e = eta - eta_bar"
    if np.any(np.isfinite(z)):
        what += f"  (max |e - e_bar*| / tube = {np.nanmax(z):.2f})"
    _suptitle(fig, title, what)
    return _save(fig, out_dir, "fig1_error.png")


def _fig_tracking(ts, info, out_dir, title) -> pathlib.Path:
    t = _col(ts, "t")
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    for ax, a in zip(axs, _AXES):
        tex = _AXIS_TEX[a]
        ax.step(t, _col(ts, f"{a}_com"), where="post", color=_C_CMD, lw=1.0,
                label=rf"command ${tex}_{{com}}$")
        ax.plot(t, _col(ts, f"{a}_bar"), color=_C_REF, lw=1.4, ls="--",
                label=rf"reference $\bar {tex}$")
        ax.plot(t, _col(ts, a), color=_C_VESSEL, lw=1.4, label=rf"vessel ${tex}$")
        _style(ax, rf"${tex}$ [{UNITS[a]}]")
    axs[-1].set_xlabel("t [s]")
    _suptitle(fig, title, "command, reference and vessel pose (earth frame)")
    return _save(fig, out_dir, "fig2_tracking.png")


def _fig_control(ts, info, out_dir, title) -> pathlib.Path:
    t = _col(ts, "t")
    lo = _vec3(info, "input_lower")
    hi = _vec3(info, "input_upper")
    mode = str(info.get("input_bounds_on", "deviation")).lower()
    deviation = mode != "absolute"
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    for i, (ax, a) in enumerate(zip(axs, _VEL)):
        unit = UNITS[a]
        extra = []
        if deviation:
            # the absolute velocity is usually much larger than the deviation
            # limits: draw it lightly on its own (right) axis so that omega
            # against its limits stays readable.
            axr = ax.twinx()
            axr.plot(t, _col(ts, a), color=_C_VESSEL, lw=1.0, alpha=0.35,
                     label=f"{a} (applied, right axis)")
            axr.set_ylabel(f"{a} [{unit}]", color="0.45")
            axr.tick_params(axis="y", colors="0.45")
            ax.set_zorder(axr.get_zorder() + 1)
            ax.patch.set_visible(False)
            extra = [axr]
            om_b = _col(ts, f"omegabar_{a}")
            if np.any(np.isfinite(om_b)):
                ax.plot(t, om_b, color=_C_NOMINAL, lw=1.1, ls="--",
                        label=f"omegabar_{a} (nominal)")
            ax.plot(t, _col(ts, f"omega_{a}"), color="tab:purple", lw=1.5,
                    label=f"omega_{a} = {a} - {a}_bar")
            ylabel = f"omega_{a} [{unit}]"
            bound_name = f"omega_{a}"
        else:
            ax.plot(t, _col(ts, f"{a}_bar"), color=_C_REF, lw=1.1, ls="--",
                    label=f"{a}_bar (reference)")
            ax.plot(t, _col(ts, a), color=_C_VESSEL, lw=1.5, label=f"{a} (applied)")
            ylabel = f"{a} [{unit}]"
            bound_name = a
        if _finite(hi[i]):
            ax.axhline(hi[i], color=_C_LIMIT, ls=":", lw=1.4,
                       label=f"limits on {bound_name}: [{lo[i]:.3g}, {hi[i]:.3g}]")
        if _finite(lo[i]):
            ax.axhline(lo[i], color=_C_LIMIT, ls=":", lw=1.4,
                       label=None if _finite(hi[i]) else f"lower limit on {bound_name}: {lo[i]:.3g}")
        _style(ax, ylabel, legend=False)
        handles, labels = ax.get_legend_handles_labels()
        for other in extra:
            h2, l2 = other.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        if handles:
            ax.legend(handles, labels, loc="best", fontsize=8, framealpha=0.85)
    axs[-1].set_xlabel("t [s]")
    what = ("control: deviation omega = nu - nu_bar against its limits" if deviation
            else "control: body velocity nu against its limits")
    _suptitle(fig, title, what)
    return _save(fig, out_dir, "fig3_control.png")


def _fig_path(ts, info, out_dir, title) -> pathlib.Path:
    x_bar, y_bar = _col(ts, "x_bar"), _col(ts, "y_bar")
    x_nom = x_bar + _col(ts, "ebar_x")
    y_nom = y_bar + _col(ts, "ebar_y")
    half = _vec3(info, "tube_halfwidth")
    shape = str(info.get("tube_shape", "ball")).lower()

    fig, ax = plt.subplots(figsize=(9, 8), constrained_layout=True)

    # tube cross sections around the nominal path
    ok = np.isfinite(x_nom) & np.isfinite(y_nom)
    idx = np.flatnonzero(ok)
    hx = half[0]
    hy = half[0] if shape == "ball" else half[1]
    if idx.size and _finite(hx) and _finite(hy) and hx > 0 and hy > 0:
        if idx.size > _MAX_TUBE_PATCHES:
            sel = np.unique(np.linspace(0, idx.size - 1, _MAX_TUBE_PATCHES).round().astype(int))
            idx = idx[sel]
        if shape == "box":
            patches = [Rectangle((x_nom[k] - hx, y_nom[k] - hy), 2 * hx, 2 * hy) for k in idx]
            tube_label = f"tube (box, half-widths {hx:.3g} m x {hy:.3g} m)"
        else:
            patches = [Circle((x_nom[k], y_nom[k]), hx) for k in idx]
            tube_label = f"tube (ball, radius {hx:.3g} m)"
        pc = PatchCollection(patches, facecolor=_C_TUBE, edgecolor="none", alpha=0.25,
                             zorder=1)
        ax.add_collection(pc)
        # proxy artist for the legend
        ax.fill([], [], color=_C_TUBE, alpha=0.4, lw=0, label=tube_label)

    # command points: where the command changes
    x_c, y_c = _col(ts, "x_com"), _col(ts, "y_com")
    okc = np.isfinite(x_c) & np.isfinite(y_c)
    if okc.any():
        xc, yc = x_c[okc], y_c[okc]
        change = np.ones(xc.size, dtype=bool)
        change[1:] = (np.abs(np.diff(xc)) > 1e-12) | (np.abs(np.diff(yc)) > 1e-12)
        ax.plot(xc[change], yc[change], color=_C_CMD, lw=0.8, ls=":", marker="s", ms=5,
                mfc="none", label="command points", zorder=3)

    ax.plot(x_bar, y_bar, color=_C_REF, lw=1.4, ls="--", label="reference (x_bar, y_bar)", zorder=4)
    ax.plot(x_nom, y_nom, color=_C_NOMINAL, lw=1.2, ls="-.",
            label="nominal (eta_bar + e_bar*)", zorder=4)
    x, y = _col(ts, "x"), _col(ts, "y")
    ax.plot(x, y, color=_C_VESSEL, lw=1.6, label="vessel", zorder=5)
    okv = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    if okv.size:
        ax.plot(x[okv[0]], y[okv[0]], "o", color=_C_VESSEL, ms=6, label="start", zorder=6)
        ax.plot(x[okv[-1]], y[okv[-1]], "X", color=_C_VESSEL, ms=7, label="end", zorder=6)

    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m] (earth frame)")
    ax.set_ylabel("y [m] (earth frame)")
    ax.grid(True, alpha=0.4, linewidth=0.6)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    _suptitle(fig, title, "path in the x-y plane")
    return _save(fig, out_dir, "path_xy.png")


def _fig_disturbance(ts, info, out_dir, title) -> pathlib.Path:
    t = _col(ts, "t")
    shape = str(info.get("tube_shape", "")).lower()
    w_bound = _vec3(info, "w_bound")
    w_norm_bound = _scalar(info, "w_norm_bound")
    fig, axs = plt.subplots(4, 1, figsize=(10, 9), sharex=True, constrained_layout=True)
    for i, (ax, a) in enumerate(zip(axs[:3], _AXES)):
        tex = _AXIS_TEX[a]
        ax.plot(t, _col(ts, f"w_{a}"), color=_C_VESSEL, lw=1.1, label=rf"$w_{{{tex}}}$")
        if shape == "box" and _finite(w_bound[i]):
            ax.axhline(w_bound[i], color=_C_LIMIT, ls="--", lw=1.3,
                       label=rf"$\pm$ bound {w_bound[i]:.3g} (tube sizing)")
            ax.axhline(-w_bound[i], color=_C_LIMIT, ls="--", lw=1.3)
        _style(ax, rf"$w_{{{tex}}}$ [{UNITS[a]}/s]")
    ax = axs[3]
    ax.plot(t, _col(ts, "w_norm"), color="k", lw=1.1, label=r"$\|w\|$")
    if shape != "box" and _finite(w_norm_bound):
        ax.axhline(w_norm_bound, color=_C_LIMIT, ls="--", lw=1.3,
                   label=f"bound {w_norm_bound:.3g} (tube sizing)")
    elif shape == "box" and _finite(w_norm_bound):
        ax.axhline(w_norm_bound, color=_C_LIMIT, ls=":", lw=1.0, alpha=0.6,
                   label=f"norm of box bound {w_norm_bound:.3g}")
    ax.set_ylim(bottom=0)
    _style(ax, r"$\|w\|$ [m, rad]")
    axs[-1].set_xlabel("t [s]")
    _suptitle(fig, title, f"lumped disturbance w seen ({shape or 'tube'} bound)")
    return _save(fig, out_dir, "disturbance.png")


def _fig_solve_time(ts, info, out_dir, title) -> pathlib.Path:
    st = _col(ts, "solve_time_us")
    k = np.arange(len(st))
    if "qp_status" in ts.columns:
        status = ts["qp_status"].astype(str).str.strip().str.lower().to_numpy()
        bad = status != "ok"
    else:
        bad = np.zeros(len(st), dtype=bool)

    fig, ax = plt.subplots(figsize=(10, 5), constrained_layout=True)
    fin = np.isfinite(st)
    ax.plot(k, st, color=_C_VESSEL, lw=0.8, marker=".", ms=3, label="solve time")
    pos = st[fin & (st > 0)]
    if pos.size and pos.max() / pos.min() > 10.0:
        ax.set_yscale("log")
    if fin.any():
        med = float(np.median(st[fin]))
        p95 = float(np.percentile(st[fin], 95))
        ax.axhline(med, color="tab:green", ls="--", lw=1.3, label=f"median {med:.4g} us")
        ax.axhline(p95, color="tab:orange", ls="--", lw=1.3, label=f"p95 {p95:.4g} us")
    nbad = int(bad.sum())
    if nbad:
        badfin = bad & fin
        if badfin.any():
            ax.plot(k[badfin], st[badfin], "o", color="red", ms=5, ls="none",
                    label=f"status != ok ({nbad} steps)")
        badnan = bad & ~fin
        if badnan.any():
            tr = blended_transform_factory(ax.transData, ax.transAxes)
            ax.plot(k[badnan], np.full(badnan.sum(), 0.02), "|", color="red", ms=10,
                    transform=tr, label=None if badfin.any() else f"status != ok ({nbad} steps)")
        if "qp_status" in ts.columns:
            kinds = sorted(set(ts["qp_status"].astype(str)[bad]))
            txt = "non-ok: " + ", ".join(kinds[:6]) + (" ..." if len(kinds) > 6 else "")
            ax.text(0.01, 0.97, txt, transform=ax.transAxes, va="top", fontsize=8, color="red")
    ax.set_xlabel("step k")
    _style(ax, "QP solve time [us]")
    _suptitle(fig, title, f"QP solve time per step ({nbad} of {len(st)} not ok)")
    return _save(fig, out_dir, "solve_time.png")


# --------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------
def write_plots(ts: "pandas.DataFrame", info: dict, out_dir) -> list[pathlib.Path]:  # noqa: F821
    """Draw the run's figures as PNG files into out_dir (created if missing); return the paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    info = dict(info or {})
    title = str(info.get("title", "") or "")
    ts = ts.reset_index(drop=True)
    paths = []
    for fn in (_fig_error, _fig_tracking, _fig_control, _fig_path, _fig_disturbance,
               _fig_solve_time):
        paths.append(fn(ts, info, out_dir, title))
    return paths


def draw_plots(exp, res, dest: pathlib.Path) -> list[pathlib.Path]:
    """A run's figures (exp: the Experiment, res: its RunResult) into dest/plots, drawn once the
    results are safe in dest."""
    return write_plots(res.timeseries, metrics_mod.plot_info(exp), pathlib.Path(dest) / "plots")
