"""Benchmarks (docs/method.md section 5.1 for the QP timed): the controller's time per step
(linearization, tightening and QP together) and the
run time of a whole closed loop. Figures are printed by `usvx bench`, never asserted by tests."""
from __future__ import annotations

import numpy as np

from .build import build
from .run import run


def bench_controller(sc, horizon: int, solver: str, repeats: int = 3) -> dict:
    """Run the closed loop `repeats` times at the given horizon; time every controller call (us)."""
    sc = sc.model_copy(deep=True)
    sc.mpc.horizon = horizon
    sc.mpc.qp_solver = solver
    times, ok = [], 0
    for _ in range(repeats):
        exp = build(sc)
        res = run(exp)
        ts = res.timeseries
        sel = ts["qp_status"] != "end"
        times.append(ts.loc[sel, "solve_time_us"].to_numpy())
        ok += int((ts.loc[sel, "qp_status"] == "ok").sum())
    t = np.concatenate(times)
    return {"median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)), "steps": int(len(t)), "ok": ok}


def bench_run(sc, repeats: int = 7) -> dict:
    """Wall time of the closed-loop run alone (build excluded), median over repeats (s)."""
    times = []
    for _ in range(repeats):
        exp = build(sc)
        times.append(run(exp).wall_time_s)
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times)), "steps": exp.n_steps}
