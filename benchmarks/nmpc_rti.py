"""The NMPC's real-time iteration against its SQP, and against the tube MPC's solved step (docs/method.md 5.7).

    python benchmarks/nmpc_rti.py [scenario ...] [--repeats 3]

For each scenario (default: paper, circle_current, lemniscate_current, paper_random), with
controller.kind nmpc: the closed loop with the SQP (mpc.nmpc_iterations per sample, as built) and with
`Nmpc(..., scheme="rti")` in its place, the same problem and QP solver; and the scenario's tube MPC
(controller.kind tube). The runs alternate, `repeats` times. Printed: the rms error of each scheme
(the metric rms_error, per axis) and its change, the median controller step of the warm samples (RTI:
preparation + feedback, and the feedback phase alone), the median tube step of the samples that ran a
QP solver, and the ratios. A benchmark, not a test: the timings depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ("paper", "circle_current", "lemniscate_current", "paper_random")


def closed_loop(sc, kind: str, scheme: str | None = None) -> dict:
    """One run: rms error, the controller's time per step (us) and, for RTI, the feedback phases."""
    from usvx.control.nmpc import Nmpc
    from usvx.experiment.build import build
    from usvx.experiment.run import run
    from usvx.io.metrics import compute

    sc = sc.model_copy(deep=True)
    sc.controller.kind = kind
    exp = build(sc)
    mpc = exp.controller.mpc
    if scheme == "rti":
        mpc = exp.controller.mpc = Nmpc(mpc.problem, exp.qp_solver, mpc.iterations, scheme="rti")
    feedback, solved = [], []
    inner = mpc.solve

    def solve(e, window):
        warm = getattr(mpc, "_guess", None) is not None
        plan = inner(e, window)
        if scheme == "rti" and warm:
            feedback.append(mpc.feedback_us)
        solved.append(getattr(plan, "solver_called", True) and (warm or kind == "tube"))
        return plan

    mpc.solve = solve
    res = run(exp)
    ts = res.timeseries
    sel = (ts["qp_status"] != "end").to_numpy()
    t = ts.loc[sel, "solve_time_us"].to_numpy()
    m = compute(exp, res)
    flags = np.asarray(solved, bool)
    return {"rms": np.asarray(m["rms_error"]), "step_us": t[flags] if len(flags) == len(t) else t,
            "feedback_us": np.asarray(feedback), "ok": int((ts.loc[sel, "qp_status"] == "ok").sum()), "steps": int(sel.sum()),
            "fallbacks": getattr(mpc, "fallbacks", 0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=[str(ROOT / "scenarios" / f"{n}.yaml") for n in DEFAULT])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    from usvx.spec.scenario import load_scenario

    for path in args.scenarios:
        sc, _ = load_scenario(path)
        runs = {"sqp": [], "rti": [], "tube": []}
        for _ in range(args.repeats):
            runs["sqp"].append(closed_loop(sc, "nmpc"))
            runs["rti"].append(closed_loop(sc, "nmpc", "rti"))
            runs["tube"].append(closed_loop(sc, "tube"))
        steps = {k: np.concatenate([r["step_us"] for r in v]) for k, v in runs.items()}
        med = {k: float(np.median(t)) if len(t) else float("nan") for k, t in steps.items()}
        fb = float(np.median(np.concatenate([r["feedback_us"] for r in runs["rti"]])))
        sqp, rti = runs["sqp"][0], runs["rti"][0]
        change = (rti["rms"] - sqp["rms"]) / sqp["rms"] * 100
        print(f"{Path(path).name} (N = {sc.mpc.horizon}, {args.repeats} runs of each, alternating):")
        print(f"  rms error  SQP {np.round(sqp['rms'], 4).tolist()}  RTI {np.round(rti['rms'], 4).tolist()}  "
              f"change {np.round(change, 2).tolist()} %;  ok steps SQP {sqp['ok']}/{sqp['steps']}, RTI {rti['ok']}/{rti['steps']}"
              f" (RTI's QPs through the plugin: {rti['fallbacks']})")
        tube = (f"tube MPC's solved step {med['tube']:.1f} us" if len(steps["tube"]) else
                "the tube MPC solved no QP here (x = 0 at every sample)")
        print(f"  median step (warm samples): SQP {med['sqp']:.1f} us, RTI {med['rti']:.1f} us (feedback phase {fb:.1f} us); "
              f"{tube}")
        ratios = f"  ratios: RTI / SQP {med['rti'] / med['sqp']:.3f}"
        if len(steps["tube"]):
            ratios += (f"; RTI / tube solved step {med['rti'] / med['tube']:.2f}; RTI feedback / tube solved step "
                       f"{fb / med['tube']:.2f}")
        print(ratios)
    return 0


if __name__ == "__main__":
    sys.exit(main())
