"""One experiment from a built pipeline to its files (docs/method.md section 6): the code path shared
by `usvx run` and sweeps."""
from __future__ import annotations

from pathlib import Path

from .. import experiment
from ..errors import Stopped, UsvxError
from . import metrics as metrics_mod, outputs


class NotSaved(UsvxError):
    """The new run could not be put in place (its cause: an OSError, a second stop signal, ...).
    The destination holds what it held before, unless `kept` is the destination itself (there was
    nothing to replace); `kept` is where what was written is, or None if nothing was."""

    def __init__(self, cause: BaseException, kept: Path | None):
        super().__init__(str(cause))
        self.cause, self.kept = cause, kept


def run_only(exp: experiment.Experiment, on_step=None):
    """Run the closed loop and compute the metrics; nothing is written. Returns (metrics, RunResult).
    on_step(k): experiment.run's progress callback."""
    res = experiment.run(exp, on_step)
    return metrics_mod.compute(exp, res), res


def run_and_write(exp: experiment.Experiment, dest: Path, csv: bool = False, on_step=None):
    """Run the closed loop, compute the metrics and write the run folder dest (outputs.RunFolder).

    The new folder replaces dest only once it is completely written and synced; a run stopped in the
    loop (its partial timeseries and metrics) counts as complete, and KeyboardInterrupt is raised
    again after it is in place. Any failure before that (a full disk, a second signal) raises
    NotSaved, with dest as it was and the partial run kept beside it. Returns (metrics, RunResult).
    on_step(k): experiment.run's progress callback.
    """
    folder = outputs.RunFolder(dest)
    try:
        folder.write({outputs.MARKER: outputs.scenario_text(exp.scenario)})
        m, res = run_only(exp, on_step)
        folder.write(outputs.run_files(exp.scenario, res.timeseries, m, csv))
        folder.commit()
    except BaseException as err:
        exp.close()
        while True:  # a further stop signal must not cut the keeping short: it is quick, and then said
            try:
                kept = folder.keep()
                break
            except KeyboardInterrupt:
                continue
        raise NotSaved(err, kept) from err
    if res.interrupted:
        raise Stopped(res.stopped_by or "SIGINT")
    return m, res
