"""Figures of one tube-MPC run (after Wang, Sun, Yu 2016; docs/method.md sections 4-6).

:func:`write_plots` draws the run's figures as PNG files (:func:`draw_plots`: those of a
run's Experiment and RunResult, once its folder is in place):

* ``fig1_error.png``    -- tracking error e = eta - eta_bar, the nominal error e_bar* and the
  tube around it, zoomed to the tube (left) and against the state limits (right) (paper Fig. 1);
* ``fig2_tracking.png`` -- command, filtered reference and vessel pose (Fig. 2);
* ``fig3_control.png``  -- the constrained control signal against its limits, one axis per
  signal (Fig. 3);
* ``path_xy.png``       -- the paths in the x-y plane with the tube's outline around the
  nominal path;
* ``disturbance.png``   -- the lumped disturbance seen per axis and the bound the tube was
  sized for;
* ``solve_time.png``    -- QP solve time per control step, failed solves in red;
* ``forces.png``, ``velocity.png`` -- a force-driven plant (section 6.4): the demanded (and the
  realised) force against force_max, the commanded body velocity against the measured one;
* ``true_pose.png``     -- where the plant's pose outputs are an estimate (plant.true_pose): the
  true pose beside it.
"""

from __future__ import annotations

import math
import pathlib

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.transforms import blended_transform_factory  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from ..model.vessel import UNITS  # noqa: E402
from . import metrics as metrics_mod  # noqa: E402

__all__ = ["write_plots", "draw_plots"]

_DPI = 110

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
            ax.legend(loc="upper right", fontsize=8, framealpha=0.85)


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
def _pad(lo: float, hi: float, frac: float = 0.08) -> tuple[float, float]:
    span = hi - lo
    if not (math.isfinite(span) and span > 0):
        mid = lo if math.isfinite(lo) else 0.0
        span = max(abs(mid), 1e-9)
        return mid - frac * span, mid + frac * span
    return lo - frac * span, hi + frac * span


def _fig_error(ts, info, title):
    """Per axis three views of e and e_bar*: zoomed to them (left), with the tube at its scale (middle),
    and against the state limits +-e_max (right)."""
    t = _col(ts, "t")
    e_max = _vec3(info, "e_max")
    half = _vec3(info, "tube_halfwidth")
    shape = str(info.get("tube_shape", "")).lower()
    fig, axs = plt.subplots(3, 3, figsize=(16, 8.5), sharex=True, constrained_layout=True)
    for i, a in enumerate(_AXES):
        e = _col(ts, f"e_{a}")
        eb = _col(ts, f"ebar_{a}")
        tex = _AXIS_TEX[a]
        unit = UNITS[a]
        tube = _finite(half[i]) and np.any(np.isfinite(eb))
        for j, ax in enumerate(axs[i]):
            if tube:
                band = rf"tube $\bar e^*_{{{tex}}} \pm {half[i]:.3g}$ {unit}" + (f" ({shape})" if shape else "")
                ax.fill_between(t, eb - half[i], eb + half[i], color=_C_TUBE, alpha=0.18, linewidth=0,
                                label=band)
            ax.plot(t, e, color=_C_VESSEL, lw=1.3, label=rf"$e_{{{tex}}}$ (actual)")
            ax.plot(t, eb, color=_C_NOMINAL, lw=1.2, ls="--", label=rf"$\bar e^*_{{{tex}}}$ (nominal)")
            if j == 2 and _finite(e_max[i]):
                ax.axhline(e_max[i], color=_C_LIMIT, ls=":", lw=1.4,
                           label=rf"$\pm e_{{\max,{tex}}}$ = {e_max[i]:.3g} {unit}")
                ax.axhline(-e_max[i], color=_C_LIMIT, ls=":", lw=1.4)
            if j < 2:  # zoomed to the error, or to the error and the tube
                parts = [e, eb] + ([eb - half[i], eb + half[i]] if tube and j == 1 else [])
                vals = np.concatenate([p[np.isfinite(p)] for p in parts])
                if vals.size:
                    ax.set_ylim(*_pad(float(vals.min()), float(vals.max())))
            _style(ax, rf"$e_{{{tex}}}$ [{unit}]", legend=(j == 1 or (i == 0 and j == 2)))
    axs[0, 0].set_title("zoomed to the error", fontsize=10)
    axs[0, 1].set_title("with the tube", fontsize=10)
    axs[0, 2].set_title(r"against the state limits $\pm e_{\max}$", fontsize=10)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    z = _col(ts, "z_ratio")
    what = r"tracking error $e = \eta - \bar\eta$ (earth frame)"
    if np.any(np.isfinite(z)):
        what += rf"  (max $|e - \bar e^*|$ / tube = {np.nanmax(z):.2f})"
    _suptitle(fig, title, what)
    return fig


def _fig_tracking(ts, info, title):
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
    return fig


def _limits(ax, lo: float, hi: float, what: str, unit: str) -> None:
    """The two limits of one signal as dotted red lines on its own axis."""
    if _finite(hi):
        ax.axhline(hi, color=_C_LIMIT, ls=":", lw=1.4,
                   label=f"limits on {what}: [{lo:.3g}, {hi:.3g}] {unit}" if _finite(lo) else
                   f"upper limit on {what}: {hi:.3g} {unit}")
    if _finite(lo):
        ax.axhline(lo, color=_C_LIMIT, ls=":", lw=1.4,
                   label=None if _finite(hi) else f"lower limit on {what}: {lo:.3g} {unit}")


def _fig_control(ts, info, title):
    """The constrained control signal against its limits, one axis per signal: the deviation
    omega = nu - nu_bar (input_bounds_on: deviation; the applied nu beside it, without limits) or the
    applied body velocity nu (absolute)."""
    t = _col(ts, "t")
    lo = _vec3(info, "input_lower")
    hi = _vec3(info, "input_upper")
    deviation = str(info.get("input_bounds_on", "deviation")).lower() != "absolute"
    fig, axs = plt.subplots(3, 2 if deviation else 1, figsize=(13 if deviation else 10, 8), sharex=True,
                            squeeze=False, constrained_layout=True)
    for i, a in enumerate(_VEL):
        unit = UNITS[a]
        ax = axs[i, 0]
        if deviation:
            om_b = _col(ts, f"omegabar_{a}")
            if np.any(np.isfinite(om_b)):
                ax.plot(t, om_b, color=_C_NOMINAL, lw=1.1, ls="--", label=rf"$\bar\omega_{a}$ (nominal)")
            ax.plot(t, _col(ts, f"omega_{a}"), color="tab:purple", lw=1.5,
                    label=rf"$\omega_{a} = {a} - \bar {a}$ (applied)")
            _limits(ax, lo[i], hi[i], rf"$\omega_{a}$", unit)
            _style(ax, rf"$\omega_{a}$ [{unit}]")
            axn = axs[i, 1]
            axn.plot(t, _col(ts, f"{a}_bar"), color=_C_REF, lw=1.1, ls="--", label=rf"$\bar {a}$ (reference)")
            axn.plot(t, _col(ts, a), color=_C_VESSEL, lw=1.4, label=rf"${a}$ (applied)")
            _style(axn, rf"${a}$ [{unit}]", legend=(i == 0))
        else:
            ax.plot(t, _col(ts, f"{a}_bar"), color=_C_REF, lw=1.1, ls="--", label=rf"$\bar {a}$ (reference)")
            ax.plot(t, _col(ts, a), color=_C_VESSEL, lw=1.5, label=rf"${a}$ (applied)")
            _limits(ax, lo[i], hi[i], rf"${a}$", unit)
            _style(ax, rf"${a}$ [{unit}]")
    if deviation:
        axs[0, 0].set_title(r"deviation $\omega$ against its limits", fontsize=10)
        axs[0, 1].set_title(r"applied body velocity $\nu = \bar\nu + \omega$", fontsize=10)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    what = (r"control: deviation $\omega = \nu - \bar\nu$ against its limits (body frame)" if deviation
            else r"control: body velocity $\nu$ against its limits (body frame)")
    _suptitle(fig, title, what)
    return fig


_OUTLINE_CELLS = 700  # grid cells per side at most for the tube outline


def _tube_outline(ax, xn, yn, hx: float, hy: float, shape: str) -> bool:
    """The tube around the nominal path as one outline: the boundary of the union of its cross sections
    (ball: discs of radius hx; box: hx x hy rectangles along the earth axes) at the samples and linearly
    between them, as the level 1 of the tube-norm distance to the path on a grid. False if nothing to draw."""
    ok = np.isfinite(xn) & np.isfinite(yn)
    if not ok.any() or not (hx > 0 and hy > 0):
        return False
    p = np.column_stack([xn[ok] / hx, yn[ok] / hy])  # in tube units: the cross section is the unit ball
    if len(p) > 1:  # points along each segment at most 1/4 apart (tube units)
        seg = np.diff(p, axis=0)
        n = np.clip(np.ceil(np.abs(seg).max(axis=1) * 4).astype(int), 1, None)
        if n.sum() > 200_000:
            n = np.maximum(1, (n * 200_000 / n.sum()).astype(int))
        frac = np.concatenate([np.arange(k) / k for k in n])
        start = np.repeat(np.arange(len(seg)), n)
        p = np.vstack([p[start] + frac[:, None] * seg[start], p[-1:]])
    lo, hi = p.min(axis=0) - 1.6, p.max(axis=0) + 1.6
    step = max((hi - lo).max() / _OUTLINE_CELLS, 0.08)
    gx = np.arange(lo[0], hi[0] + step, step)
    gy = np.arange(lo[1], hi[1] + step, step)
    G = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    dist, _ = cKDTree(p).query(G, p=2 if shape == "ball" else np.inf, distance_upper_bound=1.5)
    D = np.minimum(dist, 1.5).reshape(len(gy), len(gx))
    X, Y = np.meshgrid(gx * hx, gy * hy)
    ax.contourf(X, Y, D, levels=[-1.0, 1.0], colors=[_C_TUBE], alpha=0.15, zorder=1)
    ax.contour(X, Y, D, levels=[1.0], colors=[_C_TUBE], linewidths=1.1, zorder=2)
    return True


def _fig_path(ts, info, title):
    x_bar, y_bar = _col(ts, "x_bar"), _col(ts, "y_bar")
    x_nom = x_bar + _col(ts, "ebar_x")
    y_nom = y_bar + _col(ts, "ebar_y")
    half = _vec3(info, "tube_halfwidth")
    shape = str(info.get("tube_shape", "ball")).lower()

    fig, ax = plt.subplots(figsize=(9, 8), constrained_layout=True)
    hx = half[0]
    hy = half[0] if shape == "ball" else half[1]
    if _finite(hx) and _finite(hy) and _tube_outline(ax, x_nom, y_nom, hx, hy, shape):
        label = (f"tube outline (box, half-widths {hx:.3g} m x {hy:.3g} m)" if shape == "box"
                 else f"tube outline (ball, radius {hx:.3g} m)")
        ax.add_patch(Rectangle((np.nan, np.nan), 0, 0, facecolor=_C_TUBE, alpha=0.3, edgecolor=_C_TUBE,
                               label=label))  # legend proxy

    # the command: its points where it changes (few), or its path (a command that moves every sample)
    x_c, y_c = _col(ts, "x_com"), _col(ts, "y_com")
    okc = np.isfinite(x_c) & np.isfinite(y_c)
    if okc.any():
        xc, yc = x_c[okc], y_c[okc]
        change = np.ones(xc.size, dtype=bool)
        change[1:] = (np.abs(np.diff(xc)) > 1e-12) | (np.abs(np.diff(yc)) > 1e-12)
        if change.sum() <= 30:
            ax.plot(xc[change], yc[change], color=_C_CMD, lw=0.8, ls=":", marker="s", ms=6, mfc="none",
                    label=r"command points $\eta_{com}$", zorder=3)
        else:
            ax.plot(xc, yc, color=_C_CMD, lw=0.9, ls=":", label=r"command $\eta_{com}$", zorder=3)

    ax.plot(x_bar, y_bar, color=_C_REF, lw=1.4, ls="--", label=r"reference $\bar\eta$", zorder=4)
    ax.plot(x_nom, y_nom, color=_C_NOMINAL, lw=1.2, ls="-.", label=r"nominal $\bar\eta + \bar e^*$", zorder=4)
    x, y = _col(ts, "x"), _col(ts, "y")
    true = info.get("true_pose_columns") or []
    if true and all(c in ts.columns for c in true[:2]):  # the plant's outputs are an estimate of the pose
        ax.plot(_col(ts, true[0]), _col(ts, true[1]), color="k", lw=1.0, alpha=0.7, zorder=5,
                label=f"true path ({true[0].removeprefix('fmu_')}, {true[1].removeprefix('fmu_')})")
    ax.plot(x, y, color=_C_VESSEL, lw=1.6, label="vessel (estimate)" if true else "vessel", zorder=5)
    okv = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    if okv.size:
        ax.plot(x[okv[0]], y[okv[0]], "o", color=_C_VESSEL, ms=7, mec="k", label="start", zorder=6)
        ax.plot(x[okv[-1]], y[okv[-1]], "X", color="tab:red", ms=9, mec="k", label="end", zorder=7)

    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m] (earth frame)")
    ax.set_ylabel("y [m] (earth frame)")
    ax.grid(True, alpha=0.4, linewidth=0.6)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    _suptitle(fig, title, "path in the x-y plane")
    return fig


def _fig_disturbance(ts, info, title):
    """The lumped w per axis (m/s, m/s, rad/s) with the box bound; for a ball tube also ||w|| (a norm over
    mixed units, as the tube was sized on it) with its bound."""
    t = _col(ts, "t")
    shape = str(info.get("tube_shape", "")).lower()
    w_bound = _vec3(info, "w_bound")
    w_norm_bound = _scalar(info, "w_norm_bound")
    rows = 3 if shape == "box" else 4
    fig, axs = plt.subplots(rows, 1, figsize=(10, 2.3 * rows), sharex=True, constrained_layout=True)
    for i, (ax, a) in enumerate(zip(axs[:3], _AXES)):
        tex = _AXIS_TEX[a]
        ax.plot(t, _col(ts, f"w_{a}"), color=_C_VESSEL, lw=1.1, label=rf"$w_{{{tex}}}$")
        if shape == "box" and _finite(w_bound[i]):
            ax.axhline(w_bound[i], color=_C_LIMIT, ls="--", lw=1.3,
                       label=rf"$\pm$ bound {w_bound[i]:.3g} {UNITS[a]}/s (tube sizing)")
            ax.axhline(-w_bound[i], color=_C_LIMIT, ls="--", lw=1.3)
        _style(ax, rf"$w_{{{tex}}}$ [{UNITS[a]}/s]")
    if rows == 4:
        ax = axs[3]
        ax.plot(t, _col(ts, "w_norm"), color="k", lw=1.1, label=r"$\|w\|$")
        if _finite(w_norm_bound):
            ax.axhline(w_norm_bound, color=_C_LIMIT, ls="--", lw=1.3,
                       label=f"bound {w_norm_bound:.3g} (tube sizing)")
        ax.set_ylim(bottom=0)
        _style(ax, r"$\|w\|$ [m/s, m/s, rad/s mixed]")
    axs[-1].set_xlabel("t [s]")
    _suptitle(fig, title, f"lumped disturbance w seen (earth frame; {shape or 'tube'} bound)")
    return fig


def _fig_solve_time(ts, info, title):
    """QP solve time per control step; the final row (qp_status 'end': the state at the end, no solve)
    is not a step."""
    status = (ts["qp_status"].astype(str).str.strip().str.lower().to_numpy() if "qp_status" in ts.columns
              else np.full(len(ts), "ok"))
    steps = status != "end"
    st = _col(ts, "solve_time_us")[steps]
    status = status[steps]
    k = np.arange(len(st))
    bad = status != "ok"

    fig, ax = plt.subplots(figsize=(10, 5), constrained_layout=True)
    fin = np.isfinite(st)
    ax.plot(k, st, color=_C_VESSEL, lw=0.8, marker=".", ms=3, label="solve time")
    pos = st[fin & (st > 0)]
    if pos.size and pos.max() / pos.min() > 10.0:
        ax.set_yscale("log")
    if fin.any():
        med = float(np.median(st[fin]))
        p95 = float(np.percentile(st[fin], 95))
        ax.axhline(med, color="tab:green", ls="--", lw=1.3, label=rf"median {med:.4g} $\mu$s")
        ax.axhline(p95, color="tab:orange", ls="--", lw=1.3, label=rf"p95 {p95:.4g} $\mu$s")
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
        kinds = sorted(set(status[bad]))
        txt = "non-ok: " + ", ".join(kinds[:6]) + (" ..." if len(kinds) > 6 else "")
        ax.text(0.01, 0.97, txt, transform=ax.transAxes, va="top", fontsize=8, color="red")
    ax.set_xlabel("control step k [-]")
    _style(ax, r"QP solve time [$\mu$s]")
    _suptitle(fig, title, f"QP solve time per step ({nbad} of {len(st)} steps not ok)")
    return fig


_FORCE = ("X", "Y", "N")
_FORCE_UNITS = {"X": "N", "Y": "N", "N": "N m"}


def _fig_forces(ts, info, title):
    """A force-driven plant: the velocity loop's force demand (held from each sample) and the force the
    plant realised where the scenario names its outputs (velocity_loop.realised_forces), zoomed to them
    (left) and against +-force_max (right)."""
    t = _col(ts, "t")
    fmax = _vec3(info, "force_max")
    earth = str(info.get("force_frame", "body")) == "earth"
    realised = info.get("realised_force_columns") or []
    names = {"X": "north x", "Y": "east y", "N": "yaw"} if earth else {"X": "surge", "Y": "sway", "N": "yaw"}
    fig, axs = plt.subplots(3, 2, figsize=(14, 8), sharex=True, constrained_layout=True)
    for i, a in enumerate(_FORCE):
        unit = _FORCE_UNITS[a]
        for j, ax in enumerate(axs[i]):
            ax.step(t, _col(ts, f"tau_{a}"), where="post", color="tab:purple", lw=1.3,
                    label=rf"demanded $\tau_{a}$ (velocity loop, first substep after each sample)")
            if realised:
                col = realised[i]
                ax.plot(t, _col(ts, col), color=_C_VESSEL, lw=1.1, alpha=0.85,
                        label=f"realised ({col.removeprefix('fmu_')} at each sample)")
            if j == 1 and _finite(fmax[i]):
                ax.axhline(fmax[i], color=_C_LIMIT, ls=":", lw=1.4,
                           label=rf"$\pm$force_max = {fmax[i]:.3g} {unit}")
                ax.axhline(-fmax[i], color=_C_LIMIT, ls=":", lw=1.4)
            _style(ax, rf"$\tau_{a}$ ({names[a]}) [{unit}]", legend=(i == 0))
    axs[0, 0].set_title("demanded and realised", fontsize=10)
    axs[0, 1].set_title(r"against the saturation $\pm$force_max", fontsize=10)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    _suptitle(fig, title, f"forces ({'earth' if earth else 'body'} force frame)")
    return fig


def _fig_velocity(ts, info, title):
    """A force-driven plant: the commanded body velocity nu against the one measured (nu_meas)."""
    t = _col(ts, "t")
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    for ax, a in zip(axs, _VEL):
        ax.plot(t, _col(ts, a), color="tab:purple", lw=1.3, label=rf"commanded ${a}$")
        ax.plot(t, _col(ts, f"nu_meas_{a}"), color=_C_VESSEL, lw=1.1, ls="--", label=rf"measured ${a}$")
        _style(ax, rf"${a}$ [{UNITS[a]}]")
    axs[-1].set_xlabel("t [s]")
    _suptitle(fig, title, "body velocity: commanded against measured (velocity loop)")
    return fig


def _fig_true_pose(ts, info, title):
    """Where the plant's pose outputs are an estimate: the estimate (what the controller saw) beside the
    true pose (plant.true_pose), and their difference."""
    t = _col(ts, "t")
    cols = info["true_pose_columns"]
    fig, axs = plt.subplots(3, 2, figsize=(13, 8), sharex=True, constrained_layout=True)
    for i, a in enumerate(_AXES):
        tex, unit = _AXIS_TEX[a], UNITS[a]
        est, true = _col(ts, a), _col(ts, cols[i])
        ax = axs[i, 0]
        ax.plot(t, true, color="k", lw=1.3, label=f"true ${tex}$ ({cols[i].removeprefix('fmu_')})")
        ax.plot(t, est, color=_C_VESSEL, lw=1.1, ls="--", label=rf"estimate ${tex}$ (plant output)")
        _style(ax, rf"${tex}$ [{unit}]")
        ax = axs[i, 1]
        ax.plot(t, est - true, color="tab:brown", lw=1.1, label=rf"estimate $-$ true")
        _style(ax, rf"$\Delta {tex}$ [{unit}]", legend=(i == 0))
    axs[0, 0].set_title("true pose and the estimate the controller saw", fontsize=10)
    axs[0, 1].set_title("estimation error", fontsize=10)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    _suptitle(fig, title, "true pose against its estimate (earth frame)")
    return fig


# --------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------
def figures(ts: "pandas.DataFrame", info: dict) -> dict:  # noqa: F821
    """The run's figures, file name -> matplotlib Figure (the caller closes them): the six of every run,
    forces.png and velocity.png for a force-driven plant (its tau_* columns), true_pose.png where
    info names the true pose's columns."""
    return {name: fn(ts, info, title) for name, fn, ts, info, title in _which(ts, info)}


def _which(ts, info):
    info = dict(info or {})
    title = str(info.get("title", "") or "")
    ts = ts.reset_index(drop=True)
    chosen = [("fig1_error.png", _fig_error), ("fig2_tracking.png", _fig_tracking), ("fig3_control.png", _fig_control),
              ("path_xy.png", _fig_path), ("disturbance.png", _fig_disturbance), ("solve_time.png", _fig_solve_time)]
    if "tau_X" in ts.columns:  # a force-driven plant (its velocity loop's columns)
        chosen += [("forces.png", _fig_forces), ("velocity.png", _fig_velocity)]
    if info.get("true_pose_columns") and all(c in ts.columns for c in info["true_pose_columns"]):
        chosen.append(("true_pose.png", _fig_true_pose))
    return [(name, fn, ts, info, title) for name, fn in chosen]


def write_plots(ts: "pandas.DataFrame", info: dict, out_dir) -> list[pathlib.Path]:  # noqa: F821
    """Draw the run's figures (see `figures`) as PNG files into out_dir (created if missing), one at a time;
    return the paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [_save(fn(ts, info, title), out_dir, name) for name, fn, ts, info, title in _which(ts, info)]


def draw_plots(exp, res, dest: pathlib.Path) -> list[pathlib.Path]:
    """A run's figures (exp: the Experiment, res: its RunResult) into dest/plots, drawn once the
    results are safe in dest."""
    return write_plots(res.timeseries, metrics_mod.plot_info(exp), pathlib.Path(dest) / "plots")
