"""The FMU plant against the built-in plant per sample (docs/method.md sections 6.1 and 6.2): the closed
loop of scenarios/paper.yaml run with its built-in plant, and with the same plant exported by usvx as
an FMI 2.0 Co-Simulation FMU stepped through fmpy, in this process (`isolation: none`) and in a child
process (`isolation: process`, the default), the runs interleaved (built-in, in-process, child, and
again) so that a change of the machine's load falls on all three.

    python benchmarks/fmu_plant.py [rounds]    (default 15 rounds)

Prints, per plant, the run time (build excluded) per sample: the minimum and the median over the
rounds, and each FMU plant's ratio to the built-in plant (of the minima and of the medians); then
the same for the CPU time of this process during the run, which a loaded machine changes less than
the wall time (for the plants in this process only: an isolated child's CPU time is only known with
its start-up, about 0.3 s). A benchmark,
not a test: figures depend on the machine and its load (the minimum is the least loaded).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from usvx.experiment.build import build
from usvx.experiment.run import run
from usvx.export.plant import export_fmu
from usvx.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def scenarios(folder: Path) -> dict:
    """paper.yaml, and paper_fmu.yaml on an FMU exported into folder, in process and isolated."""
    builtin, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    fmu = export_fmu(builtin, folder / "paper_fmi2.fmu", fmi_version=2)
    text = (ROOT / "scenarios" / "paper_fmu.yaml").read_text().replace("../build/fmu/paper_fmi2.fmu", str(fmu))
    out = {"builtin": builtin}
    for isolation in ("none", "process"):
        path = folder / f"paper_fmu_{isolation}.yaml"
        path.write_text(text.replace("interface: cs", f"interface: cs\n  isolation: {isolation}"))
        out[f"fmu {isolation}"] = load_scenario(path)[0]
    return out


def main(rounds: int = 15) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        runs = scenarios(Path(tmp))
        per_sample = {name: [] for name in runs}
        cpu = {name: [] for name in runs if name != "fmu process"}
        for name, sc in runs.items():  # warm: compiled Functions and libraries cached, imports done
            run(build(sc))
        for _ in range(rounds):
            for name, sc in runs.items():
                exp = build(sc)
                c0 = time.process_time()
                res = run(exp)
                c1 = time.process_time()
                if res.error:
                    raise SystemExit(f"{name}: the run stopped early: {res.error}")
                per_sample[name].append(1e6 * res.wall_time_s / exp.n_steps)
                if name != "fmu process":
                    cpu[name].append(1e6 * (c1 - c0) / exp.n_steps)
    for what, figures in (("wall", per_sample), ("cpu", cpu)):
        base = figures["builtin"]
        print(f"{what + ' us/sample':<18} {'min':>8} {'median':>8} {'ratio of min':>13} {'ratio of median':>16}")
        for name, t in figures.items():
            print(f"{name:<18} {min(t):>8.1f} {np.median(t):>8.1f} {min(t) / min(base):>13.2f} "
                  f"{np.median(t) / np.median(base):>16.2f}")
    print(f"{rounds} interleaved rounds of scenarios/paper.yaml, {exp.n_steps} samples each")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 15)
