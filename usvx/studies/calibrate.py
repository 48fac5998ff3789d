"""A tube sized on the plant it runs on (docs/method.md section 4.5): `usvx calibrate`.

The scenario's `calibration` section names runs (seeds, drawn fields, axes: the form of a sweep).
Each round runs them all on the scenario's own plant and records the largest lumped w seen (for
`offset_free`: the largest estimation error w_tilde = d - d_hat), per axis and in norm, over every
substep of every run. The calibrated bound is that value times `margin`, written into tube.w_max
(box: per axis; ball: the norm). The next round re-runs with the calibrated tube (a tighter or
looser tube changes the plan and with it the w seen), until the largest w seen is within the bound
or `rounds` is reached. The bound is empirical: it holds on the runs it was taken from; other seeds
verify it (a Monte-Carlo sweep).

With controller.model: dynamic the runs record the largest deviation from the nominal plan of each of
the nine components [e_x, e_y, e_psi, u, v, r, X, Y, N] (docs/method.md section 10.6) at every
communication point, and the bound, margin times that, is written into dynamics.tube.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..control.kinds import KINDS, named
from ..errors import InputError
from ..spec.scenario import Scenario
from ..spec.sweep import SweepFile
from ..sweep.execute import run_local, run_point, tasks_for
from ..sweep.grid import expand


@dataclass
class Round:
    """One round: the w_max it ran with, and what the runs saw."""

    w_max: object  # the tube.w_max of this round ('auto', a number or a 3-list), or its dynamics.tube
    w_axes_seen: np.ndarray  # max |w_i| over runs and substeps [m/s, m/s, rad/s]; the nine deviations' maxima
    w_norm_seen: float  # max ||w|| over runs and substeps (the dynamic model: 0, unused)
    tube_max_ratio: float  # the largest tube ratio of the round's runs
    violations: int  # constraint violations, summed over the runs
    failed: list[str] = field(default_factory=list)  # 'label: error' of runs that did not complete


@dataclass
class Calibration:
    """The result: the calibrated tube.w_max, the rounds, and whether the last round stayed within it."""

    w_max: object  # a 3-list (box) or a number (ball); the dynamic model: its nine half-widths
    signal: str  # 'w' or 'w_tilde' (a kind with an observer: offset_free); the dynamic model: 'deviation'
    field: str  # the field it sizes: 'tube.w_max', or 'dynamics.tube' (controller.model: dynamic)
    margin: float
    runs: list[str]  # the runs' labels (seeds and drawn values)
    seeds: list  # each run's seed (None: no seed)
    varied: list[str]  # the fields the runs vary (axes and random draws)
    rounds: list[Round]
    consistent: bool  # the last round's w seen is within the calibrated bound


def calibration_points(data: dict, path: str | Path = "scenario"):
    """The calibration runs of the scenario data (plain, as loaded): sweep points over it."""

    cal = data.get("calibration") or {}
    base = copy.deepcopy(data)
    base.pop("calibration", None)
    fields = {k: cal[k] for k in ("repeat", "seed", "random", "axes", "combine") if k in cal}
    if fields.get("axes") or fields.get("random") or fields.get("repeat", 1) > 1:
        sw = SweepFile.model_validate({"base": "scenario", **fields})
    else:  # one run: the scenario itself (a sweep file would refuse a grid of one)
        sw = SweepFile.model_construct(name="calibration", description="", base="scenario", axes={}, combine="product",
                                       repeat=1, seed=0, seed_fields=None, random={}, sort_by="iae")
    return expand(sw, base, path)


def _up(x: float, digits: int = 4) -> float:
    """x rounded up to `digits` significant digits (a bound stays a bound)."""
    if x <= 0 or not np.isfinite(x):
        return float(x)
    q = 10.0 ** (np.floor(np.log10(x)) - digits + 1)
    return float(f"{np.ceil(x / q - 1e-9) * q:.{digits}g}")


def _bound(shape: str, axes: np.ndarray, norm: float, margin: float):
    """margin times the largest w seen, rounded up: per axis (box) or the norm (ball)."""
    if shape == "box":
        return [_up(float(x) * margin) for x in np.asarray(axes)]
    return _up(float(norm) * margin)


def _within(shape: str, w_max, axes: np.ndarray, norm: float) -> bool:
    if shape == "box":
        return bool(np.all(axes <= np.asarray(w_max, float) * (1 + 1e-9)))
    return bool(norm <= float(w_max) * (1 + 1e-9))


def calibrate(sc: Scenario, data: dict, path: str | Path = "scenario", workers: int = 1,
              on_round: Callable[[int, Round], None] | None = None,
              on_run: Callable[[int, int, int], None] | None = None) -> Calibration:
    """Run the rounds (data: the scenario file's plain data; sc: its validated, resolved form).
    on_round(k, round) after round k; on_run(k, done, total) after each run of round k."""

    if sc.calibration is None:
        raise InputError(f"{path}: calibration: missing: `usvx calibrate` needs a calibration section naming "
                         "the runs (repeat, seed, random, axes) and the margin")
    kind = KINDS[sc.controller.kind]
    if not kind.tube:
        raise InputError(f"{path}: controller.kind: {sc.controller.kind} has no tube to calibrate "
                         f"({' or '.join(named(tube=True))})")
    cal = sc.calibration
    resolved = sc.model_dump(mode="json")  # the paths resolved: the points run from anywhere
    points = calibration_points(resolved, path)
    if sc.controller.model == "dynamic":  # the box on the nine deviations from the plan (section 10.6)
        signal, shape, w_max, section, key = "deviation", "box", list(sc.dynamics.tube), "dynamics", "tube"
    else:  # an observer's tube is sized for w - d_hat
        signal, shape, w_max = "w_tilde" if kind.observer else "w", sc.tube.shape, sc.tube.w_max
        section, key = "tube", "w_max"
    rounds: list[Round] = []
    for k in range(cal.rounds):
        for p in points:
            p.scenario[section][key] = w_max
        results: dict = {}
        tasks = tasks_for(points, keep_runs=False)

        def finished(point, r, k=k):
            results[point.index] = r
            if on_run is not None:
                on_run(k, len(results), len(tasks))

        if workers > 1 and len(tasks) > 1:
            run_local(tasks, workers, finished)
        else:
            for point, task in tasks:
                finished(point, run_point(task))
        axes, norm, ratio, viol, failed = np.zeros(len(w_max) if signal == "deviation" else 3), 0.0, 0.0, 0, []
        for point in points:
            r = results[point.index]
            m = r.get("metrics")
            if r["status"] != "ok" or m is None:
                failed.append(f"{point.label()}: {r['error']}")
                if m is None:
                    continue
            axes = np.maximum(axes, np.asarray(m[f"{signal}_max_seen"], float))
            if signal != "deviation":  # the nine deviations have no norm of one unit
                norm = max(norm, float(m[f"{signal}_norm_max_seen"]))
            ratio = max(ratio, float(m["tube_max_ratio"]))
            viol += int(m["constraint_violations"])
        rnd = Round(w_max, axes, norm, ratio, viol, failed)
        rounds.append(rnd)
        if on_round is not None:
            on_round(k, rnd)
        if failed:
            break
        if k > 0 and _within(shape, w_max, axes, norm):
            break
        w_max = _bound(shape, axes, norm, cal.margin)
    last = rounds[-1]
    consistent = not last.failed and len(rounds) > 1 and _within(shape, last.w_max, last.w_axes_seen, last.w_norm_seen)
    final = last.w_max if consistent else _bound(shape, last.w_axes_seen, last.w_norm_seen, cal.margin)
    return Calibration(final, signal, f"{section}.{key}", cal.margin, [p.label() for p in points], [p.seed for p in points],
                       list(cal.axes) + list(cal.random), rounds, consistent)
