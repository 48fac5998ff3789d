"""One experiment from a built pipeline to its files (docs/method.md section 6): the code path shared
by `usvx run` and sweeps."""
from __future__ import annotations

from pathlib import Path

from .. import experiment
from . import metrics as metrics_mod, outputs


def run_and_write(exp: experiment.Experiment, dest: Path | None, csv: bool = False, plots: bool = False):
    """Run the closed loop, compute the metrics and, if dest is given, write every output there.

    The outputs go into an outputs.RunFolder that replaces dest as a whole when the run ends,
    successful or not (an interrupted run included: its partial timeseries and metrics are written,
    then KeyboardInterrupt is raised again). Returns (metrics, RunResult).
    """
    folder = outputs.RunFolder(dest) if dest is not None else None
    try:
        if folder is not None:
            outputs.write_scenario(folder.path, exp.scenario)
        res = experiment.run(exp)
        m = metrics_mod.compute(exp, res)
        if folder is not None:
            outputs.write_timeseries(folder.path, res.timeseries, csv)
            outputs.write_metrics(folder.path, m)
            if plots and not res.interrupted:
                from .plots import write_plots

                write_plots(res.timeseries, metrics_mod.plot_info(exp), folder.path / "plots")
    finally:
        if folder is not None:
            folder.close()
    if res.interrupted:
        raise KeyboardInterrupt
    return m, res
