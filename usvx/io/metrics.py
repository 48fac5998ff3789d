"""Metrics of one run, from its timeseries and substep traces (README "Outputs"; docs/method.md
sections 5 and 6.3 for the tube ratio, the lumped w and the cost decrease)."""
from __future__ import annotations

import numpy as np

from ..experiment import Experiment, RunResult
from ..experiment.columns import columns

TOL = 1e-9


def _violation(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per-row largest excursion outside [lo, hi] (0 inside)."""
    return np.nan_to_num(np.maximum(values - hi, lo - values).max(axis=1).clip(min=0.0), nan=0.0)


def compute(exp: Experiment, res: RunResult) -> dict:
    """The run's metrics as a JSON-ready dict."""
    sc, ts, tube = exp.scenario, res.timeseries, exp.tube
    dt = exp.problem.dt
    e = ts[columns("e")].to_numpy()
    c = sc.constraints
    emax = np.asarray(c.error_max, float)
    state_v = _violation(e, -emax, emax)
    controlled = ts["qp_status"].to_numpy() != "end"
    inputs = ts[columns("omega" if c.velocity_bounds_on == "deviation" else "nu")].to_numpy()[controlled]
    input_v = _violation(inputs, np.asarray(c.velocity_min), np.asarray(c.velocity_max))
    viol = np.concatenate([np.maximum(state_v[controlled], input_v), state_v[~controlled]])
    w_axes_seen, w_norm_seen = _peak(res.substeps["w"])
    # the signal the tube was sized for: w, or for the offset-free law w - d_hat
    sized = "w_tilde" if "w_tilde" in res.substeps else "w"
    s_axes, s_norm = _peak(res.substeps[sized])
    if tube.shape == "ball":
        exceeded = s_norm > tube.w_norm * (1 + 1e-9)
    else:
        exceeded = bool(np.any(s_axes > tube.w_axes * (1 + 1e-9)))
    t = ts["t"].to_numpy()
    window = min(sc.simulation.steady_window, float(t[-1]))
    in_window = t >= t[-1] - window - 1e-9
    steady = np.linalg.norm(e[in_window, :2], axis=1)
    true_steady = _true_planar_error(ts, sc.plant)
    true_steady = None if true_steady is None else true_steady[in_window]
    status = ts["qp_status"].to_numpy()[controlled]
    st = ts["solve_time_us"].to_numpy()[controlled]
    st = st[np.isfinite(st) & (st > 0)]
    z = res.substeps["z_ratio"]
    costs = np.array([p[1] for p in res.plans])
    stage = np.array([p[2] for p in res.plans])
    steps = np.array([p[0] for p in res.plans])
    consecutive = np.diff(steps) == 1 if len(steps) > 1 else np.zeros(0, bool)
    decrease = (np.diff(costs) + stage[:-1])[consecutive] if len(costs) > 1 else np.zeros(0)
    return {
        "scenario": sc.name,
        "controller": sc.controller.kind,
        "model": sc.controller.model,
        "completed": res.error is None,
        "error": res.error,
        "stopped_by": res.stopped_by,  # the stop signal (SIGINT, SIGTERM, SIGHUP) that ended the run, if one did
        "steps": int(controlled.sum()),
        "duration_s": float(ts["t"].iloc[-1]),
        "rms_error": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "max_abs_error": np.abs(e).max(axis=0).tolist(),
        "final_error": e[-1].tolist(),
        "iae": float(np.sum(np.abs(e[:-1]).sum(axis=1)) * dt),
        "iae_axes": (np.abs(e[:-1]).sum(axis=0) * dt).tolist(),
        "constraint_violations": int(np.sum(viol > TOL)),
        "max_constraint_violation": float(viol.max(initial=0.0)),
        "tube_max_ratio": float(np.nanmax(z)) if z.size else float("nan"),
        "final_error_in_tube": bool(tube.ratio(e[-1]) <= 1.0),
        "w_max_seen": w_axes_seen.tolist(),
        "w_norm_max_seen": w_norm_seen,
        "w_tilde_max_seen": s_axes.tolist() if sized == "w_tilde" else None,
        "w_tilde_norm_max_seen": s_norm if sized == "w_tilde" else None,
        "w_bound_exceeded": bool(exceeded),
        "steady_error_xy": float(steady.max()),
        "steady_rms_xy": float(np.sqrt(np.mean(steady**2))),
        "true_steady_rms_xy": None if true_steady is None else float(np.sqrt(np.nanmean(true_steady**2))),
        "true_steady_max_xy": None if true_steady is None else float(np.nanmax(true_steady)),
        "steady_window_s": window,
        "peak_force": _peak_force(ts, sc.plant),
        "deviation_max_seen": (np.nanmax(res.substeps["deviation"].reshape(-1, 9), axis=0).tolist()
                               if "deviation" in res.substeps and res.substeps["deviation"].size else None),
        "infeasible_steps": int(np.sum([s.startswith("fallback") for s in status])),
        "solve_time_us": {
            "median": float(np.median(st)) if st.size else 0.0,
            "p95": float(np.percentile(st, 95)) if st.size else 0.0,
            "max": float(st.max()) if st.size else 0.0,
        },
        "cost_decrease_violations": int(np.sum(decrease > 1e-8)),
        "tube_size": {
            "shape": tube.shape,
            "halfwidth": tube.halfwidth.tolist(),
            "radius": tube.radius,
            "w_bound": tube.w_axes.tolist() if tube.shape == "box" else tube.w_norm,
            "w_bound_source": tube.source,
        },
        "terminal_P": exp.P.tolist(),
        "terminal_conditions": {ch.name: bool(ch.holds) for ch in exp.checks},
        "wall_time_s": res.wall_time_s,
    }


def _true_planar_error(ts, plant) -> np.ndarray | None:
    """|(x, y)_true - (x_bar, y_bar)| per row [m] where the scenario names the plant's true pose
    (plant.true_pose: outputs that are an estimate), else None."""
    true_pose = getattr(plant, "true_pose", None)
    if not true_pose:
        return None
    q = np.column_stack([ts[f"fmu_{true_pose[k]}"].to_numpy(float) for k in ("x", "y")])
    return np.linalg.norm(q - ts[columns("eta_bar")[:2]].to_numpy(float), axis=1)


def _peak_force(ts, plant) -> list | None:
    """max |force| per axis [N, N, N m] in the plant's force frame, over the run: the force the plant realised
    where plant.velocity_loop.realised_forces names it, else the demand (the velocity loop's tau_*, the dynamic
    model's tau_c in the body frame); None for a velocity-driven plant."""
    loop = getattr(plant, "velocity_loop", None)
    if loop is None:
        return None
    if loop.realised_forces:
        names = [f"fmu_{loop.realised_forces[k]}" for k in ("X", "Y", "N")]
    else:
        names = ["tau_X", "tau_Y", "tau_N"] if "tau_X" in ts.columns else columns("tau_c")
    return np.nanmax(np.abs(ts[names].to_numpy(float)), axis=0).tolist()


def _peak(W: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-axis sup |w_i| and sup ||w|| over every substep of a (n, S+1, 3) trace."""
    W = W.reshape(-1, 3)
    if not W.size:
        return np.zeros(3), 0.0
    return np.nanmax(np.abs(W), axis=0), float(np.nanmax(np.linalg.norm(W, axis=1)))


def plot_info(exp: Experiment) -> dict:
    """What plots.write_plots needs besides the timeseries."""
    sc, tube = exp.scenario, exp.tube
    return {
        "title": sc.name,
        "e_max": list(sc.constraints.error_max),
        "input_lower": list(sc.constraints.velocity_min),
        "input_upper": list(sc.constraints.velocity_max),
        "input_bounds_on": sc.constraints.velocity_bounds_on,
        "tube_shape": tube.shape,
        "tube_halfwidth": tube.halfwidth.tolist(),
        "w_bound": tube.w_axes.tolist(),
        "w_norm_bound": tube.w_norm,
        **_plant_info(sc.plant),
    }


def _plant_info(plant) -> dict:
    """A force-driven plant's force limits and frame, and the columns of the realised force and the true
    pose when the scenario names them (plant.velocity_loop.realised_forces, plant.true_pose)."""
    info = {}
    loop = getattr(plant, "velocity_loop", None)
    if loop is not None:
        info.update(force_max=list(loop.force_max), force_frame=loop.force_frame)
        if loop.realised_forces:
            info["realised_force_columns"] = [f"fmu_{loop.realised_forces[k]}" for k in ("X", "Y", "N")]
    true_pose = getattr(plant, "true_pose", None)
    if true_pose:
        info["true_pose_columns"] = [f"fmu_{true_pose[k]}" for k in ("x", "y", "psi")]
    return info
