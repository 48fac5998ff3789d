"""Run a built experiment (docs/method.md section 6): the closed loop, one sampling interval at a time.

At each sample t_k the controller decides (e_bar*_0, omega_bar*_0) (and, offset-free, its estimate d_hat_k)
from the measured error e = eta - eta_bar, the plant (the Plant protocol) runs the interval under the law
of eq. 27, and the controller's observer takes the interval's measured trace (section 5.6).
A failure mid-run ends the run with the partial result and `error` set: nothing computed is lost.
"""
from __future__ import annotations

import signal
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..control.controller import InfeasibleStart
from ..control.kinds import KINDS
from ..errors import STOP_EXIT, Stopped
from .columns import COLUMNS, timeseries
from .build import Experiment


@dataclass
class RunResult:
    """Timeseries (one row per sample, plus the final state), substep traces and the run's outcome."""

    timeseries: pd.DataFrame
    substeps: dict  # 'z_ratio', 'w' (and 'w_tilde' = w - d_hat, offset-free) at every substep, (n_steps, S+1[, 3])
    plans: list  # (k, cost, stage cost of the first interval) for each solved step
    wall_time_s: float
    error: str | None = None  # set when the run stopped early
    interrupted: bool = False  # stopped by a signal (Ctrl-C, SIGTERM, SIGHUP): the result is partial
    stopped_by: str | None = None  # that signal's name


class _Interrupt:
    """A stop signal (SIGINT, SIGTERM, SIGHUP) during the loop only records its name, checked between
    samples: a signal that arrives inside a CasADi call would otherwise be taken by the solver as an
    interruption of that solve (a failed QP)."""

    def __init__(self):
        self.signal, self._old = None, {}
        for name in STOP_EXIT:
            sig = getattr(signal, name, None)
            if sig is None:
                continue
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (e.g. a Dask worker): leave signals alone
                break

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def _handle(self, signum, frame):
        self.signal = self.signal or signal.Signals(signum).name

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def table(exp, rows: dict, scalars: dict, done: int) -> pd.DataFrame:
    """The timeseries of a run that computed `done` samples (rows and scalars hold samples 0..done, the
    final state's row included): the reference's columns filled in, the plant's extra columns read, and the
    plant released, on every path. exp: an Experiment or a usvx.experiment.ship.ShipExperiment."""
    n = done + 1
    idx = np.arange(n) * 2 * exp.substeps
    ref = exp.ref
    rows["eta_bar"][:n], rows["eta_com"][:n], rows["nu_bar"][:n] = ref.eta_bar[idx], ref.eta_com[idx], ref.nu_bar[idx]
    try:
        extra = exp.plant.extra_columns(n)
    finally:
        exp.close()
    return timeseries(exp.grid_t[idx], {k: v[:n] for k, v in rows.items()}, {k: v[:n] for k, v in scalars.items()},
                      extra)


def stop_message(err: KeyboardInterrupt, t: float) -> tuple[str, str]:
    """(the stop signal's name, the run's error text) of a run stopped at t s by err (Ctrl-C: SIGINT)."""
    stopped_by = getattr(err, "signal", "SIGINT")
    how = "Ctrl-C" if stopped_by == "SIGINT" else stopped_by
    return stopped_by, f"interrupted ({how}) at t = {t:g} s"


def run(exp: Experiment, on_step=None) -> RunResult:
    """Simulate the closed loop; the plant is released at the end, on every path. on_step(k), if
    given, is called after each of the exp.n_steps sampling intervals (k of them done)."""
    sc, S, n_steps = exp.scenario, exp.substeps, exp.n_steps
    pb = exp.problem
    anc = 1.0 if KINDS[sc.controller.kind].ancillary else 0.0  # else omega_bar is held over the interval
    eta = np.asarray(sc.vessel.initial_pose, float).copy()
    carried = None
    rows = {k: np.full((n_steps + 1, 3), np.nan) for k in COLUMNS}
    observed = exp.observer is not None
    if observed:
        rows["d_hat"] = np.full((n_steps + 1, 3), np.nan)
        w_tilde = np.full((n_steps, S + 1, 3), np.nan)
    status, solve_us, cost = [""] * (n_steps + 1), np.full(n_steps + 1, np.nan), np.full(n_steps + 1, np.nan)
    z_sub, w_sub = np.full((n_steps, S + 1, 3), np.nan), np.full((n_steps, S + 1, 3), np.nan)  # z = e - e_bar*
    plans, error, done, interrupted, stopped_by = [], None, 0, False, None
    t0 = time.perf_counter()
    stop = _Interrupt()
    try:
        for k in range(n_steps):
            if stop.requested:
                raise Stopped(stop.signal)
            i = k * 2 * S
            e = eta - exp.ref.eta_bar[i]
            dec = exp.controller.decide(e, exp.window(k), carried)
            out = exp.plant.step(eta, dec.e_bar0, dec.omega_bar, anc, exp.nodes(k), dec.d_hat)
            if not np.all(np.isfinite(out.eta)):
                raise FloatingPointError(f"the plant state became non-finite in [{k * pb.dt:g}, {(k + 1) * pb.dt:g}] s")
            exp.controller.observe(out.eta, out.nu, out.held)
            rows["eta"][k], rows["e"][k], rows["e_bar"][k] = eta, e, dec.e_bar0
            rows["nu"][k], rows["omega"][k] = out.nu[:, 0], out.omega[:, 0]
            rows["omega_bar"][k], rows["w"][k] = dec.omega_bar, out.w[:, 0]
            status[k], solve_us[k], cost[k] = dec.status, dec.solve_time_us, dec.cost
            z_sub[k] = (out.eta - exp.ref.eta_bar[i:i + 2 * S + 1:2].T - out.e_bar).T
            w_sub[k] = out.w.T
            if observed:  # d_hat_k, held over the interval
                rows["d_hat"][k] = dec.d_hat
                w_tilde[k] = out.w.T - dec.d_hat
            if dec.plan is not None:
                eb, ob = dec.plan.e_bar[0], dec.plan.omega_bar[0]
                plans.append((k, dec.plan.cost, pb.dt / 2 * float(eb @ pb.Q @ eb + ob @ pb.R @ ob)))
            eta, carried = out.eta[:, -1], out.e_bar[:, -1]
            done = k + 1
            if on_step is not None:
                on_step(done)
    except InfeasibleStart as err:
        error = str(err)
    except KeyboardInterrupt as err:  # keep what was computed; the caller re-raises after writing it
        (stopped_by, error), interrupted = stop_message(err, done * pb.dt), True
    except Exception as err:  # the run never crashes: keep what was computed
        error = f"{type(err).__name__}: {err}"
    finally:
        stop.restore()
    # final state row
    rows["eta"][done] = eta
    rows["e"][done] = eta - exp.ref.eta_bar[done * 2 * S]
    if carried is not None:
        rows["e_bar"][done] = carried
    status[done] = "end"
    n = done + 1
    z_ratio = exp.tube.ratio(rows["e"][:n] - rows["e_bar"][:n])
    df = table(exp, rows, {"z_ratio": z_ratio, "qp_status": status, "solve_time_us": solve_us, "cost": cost}, done)
    subs = {"z_ratio": exp.tube.ratio(z_sub[:done]), "w": w_sub[:done]}
    if observed:
        subs["w_tilde"] = w_tilde[:done]
    return RunResult(df, subs, plans, time.perf_counter() - t0, error, interrupted, stopped_by)
