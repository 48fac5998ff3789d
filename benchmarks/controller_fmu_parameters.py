"""What the controller FMU's tunable parameters and command inputs cost (docs/method.md section 7.2).

    python benchmarks/controller_fmu_parameters.py [SCENARIO]

Exports the scenario's controller twice (the tabulated reference, and `--reference inputs`), then in fmpy
prints: the median wall time of setting Q_x and error_max_x (each set runs every check, the input set's over
every interval of the table, then computes the QP's numbers and H's nonzeros), 50 sets each; and the median wall time
of a sample's doStep (the decision) and of a doStep between samples, with each reference, at usvx's step.
Figures only: nothing is asserted (tests/test_controller_fmu_parameters.py and _reference.py test behaviour).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="scenarios/paper.yaml")
    args = ap.parse_args()
    from test_controller_fmu import Slave

    from usvx.experiment.build import build
    from usvx.export.controller import export_controller
    from usvx.spec.scenario import load_scenario

    sc, _ = load_scenario(Path(args.scenario))
    exp = build(sc)
    h = sc.mpc.dt / sc.simulation.substeps
    with tempfile.TemporaryDirectory() as tmp:
        paths = {ref: export_controller(exp, Path(tmp) / f"{ref}.fmu", reference=ref) for ref in ("table", "inputs")}
        c = Slave(paths["table"], "c")
        try:
            for name, values in (("Q_x", (1.0, 2.0)), ("error_max_x", (2.5, 2.4))):
                times = []
                for i in range(50):
                    t0 = time.perf_counter()
                    c.set([name], [values[i % 2]])
                    times.append(time.perf_counter() - t0)
                print(f"{sc.name}: set {name}: median {np.median(times) * 1e6:.0f} us over 50 sets "
                      f"({exp.n_steps + exp.problem.horizon} intervals checked)")
        finally:
            c.close()
        for ref, path in paths.items():
            c = Slave(path, "c")
            at, between = [], []
            try:
                for i in range(int(round(min(sc.simulation.duration, 5.0) / h))):
                    if ref == "inputs":
                        c.set(["x_com", "y_com", "psi_com"], list(exp.ref.eta_com[0]))
                    t0 = time.perf_counter()
                    c.step(i * h, h)
                    (at if i % sc.simulation.substeps == 0 else between).append(time.perf_counter() - t0)
            finally:
                c.close()
            print(f"{sc.name} --reference {ref}: doStep at a sample median {np.median(at) * 1e6:.0f} us, "
                  f"between samples {np.median(between) * 1e6:.0f} us ({len(at)} samples)")


if __name__ == "__main__":
    main()
