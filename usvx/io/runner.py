"""One experiment from a built pipeline to its files (docs/method.md section 6): the code path shared
by `usvx run` and sweeps."""
from __future__ import annotations

from pathlib import Path

from .. import experiment
from . import metrics as metrics_mod, outputs


def run_and_write(exp: experiment.Experiment, dest: Path | None, csv: bool = False, plots: bool = False):
    """Run the closed loop, compute the metrics and, if dest is given, write every output there.

    The resolved scenario is written before the run starts and the timeseries even when the
    run stopped early, so nothing computed is lost. Returns (metrics, RunResult).
    """
    if dest is not None:
        outputs.write_scenario(dest, exp.scenario)
    res = experiment.run(exp)
    m = metrics_mod.compute(exp, res)
    if dest is not None:
        outputs.write_timeseries(dest, res.timeseries, csv)
        outputs.write_metrics(dest, m)
        if plots:
            from .plots import write_plots

            write_plots(res.timeseries, metrics_mod.plot_info(exp), dest / "plots")
    return m, res
