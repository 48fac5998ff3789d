"""The controller FMU's cost per sample against usvx's own controller step (docs/method.md section 7.2).

    python benchmarks/controller_fmu.py [SCENARIO] [--repeats 3]

Exports the scenario's controller (FMI 2.0), drives it through fmpy with the pose of usvx's own run, and
prints, per sample (the communication steps that solve the QP): the wall time of doStep as fmpy calls it
(set the pose, doStep; ctypes overhead included), the FMU's own `solve_time` output (data + DAQP, timed in
C), and the time between samples; next to usvx's in-process step (`usvx bench`: data + QP through CasADi
from Python). Figures only: nothing is asserted.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="scenarios/paper.yaml")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import fmpy
    from fmpy.fmi2 import FMU2Slave

    from usvx.studies.bench import bench_controller
    from usvx.experiment.build import build
    from usvx.experiment.run import run
    from usvx.export.controller import export_controller
    from usvx.spec.scenario import load_scenario

    sc, _ = load_scenario(Path(args.scenario))
    exp = build(sc)
    S, N = sc.simulation.substeps, sc.mpc.horizon
    h = sc.mpc.dt / S
    with tempfile.TemporaryDirectory() as tmp:
        path = export_controller(exp, Path(tmp) / "controller.fmu")
        exp.close()
        poses = run(build(sc)).timeseries[["x", "y", "psi"]].to_numpy()
        md = fmpy.read_model_description(str(path))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        pose_refs, out_refs = [vr[a] for a in ("x", "y", "psi")], [vr[a] for a in ("u", "v", "r", "status")]
        at_sample, between, solve, solved = [], [], [], []
        for _ in range(args.repeats):
            s = FMU2Slave(guid=md.guid, unzipDirectory=fmpy.extract(str(path), unzipdir=str(Path(tmp) / "unzipped")),
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c")
            s.instantiate()
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
            s.exitInitializationMode()
            for i in range((len(poses) - 1) * S):
                t0 = time.perf_counter()
                s.setReal(pose_refs, list(poses[i // S]))
                s.doStep(i * h, h)
                dt = time.perf_counter() - t0
                s.getReal(out_refs)
                (at_sample if i % S == 0 else between).append(dt)
                if i % S == 0:
                    t_solve, cost = s.getReal([vr["solve_time"], vr["cost"]])
                    solve.append(t_solve)
                    solved.append(cost != 0.0)  # x = 0 (found feasible, no solver) has cost 0 exactly
            s.terminate()
            s.freeInstance()
    ours = bench_controller(sc, N, "daqp")
    us = 1e6
    print(f"{sc.name}: N = {N}, dt = {sc.mpc.dt:g} s, {S} communication steps per sample, {args.repeats} runs")
    print(f"{'':44} {'median us':>10} {'p95 us':>10}")
    mask = np.asarray(solved, bool)
    rows = [("FMU doStep at a sample (fmpy, ctypes incl.)", at_sample), ("FMU solve_time output (in C)", solve),
            ("  the samples that ran DAQP: doStep", np.asarray(at_sample)[mask]),
            ("  the samples that ran DAQP: solve_time", np.asarray(solve)[mask]),
            ("FMU doStep between samples", between)]
    for label, v in rows:
        print(f"{label:44} {us * np.median(v):>10.1f} {us * np.percentile(v, 95):>10.1f}")
    print(f"{'usvx step in process (usvx bench, DAQP)':44} {ours['median_us']:>10.1f} {ours['p95_us']:>10.1f}")
    print(f"{'  the steps that ran DAQP':44} {ours['solved_median_us']:>10.1f}")
    print(f"ratio usvx / FMU doStep at a sample: {ours['median_us'] / (us * np.median(at_sample)):.2f}")


if __name__ == "__main__":
    main()
