"""Stage 5, the plant: the one seam between the controller and the vessel (docs/method.md section 6).

The experiment loop sees only the `Plant` protocol: at each sample it hands the plant the
controller's decision (e_bar*_0, omega_bar*_0) and the reference over the interval, and gets back
the `Interval` trace. Implementations: `builtin.BuiltinPlant` (eq. 1 integrated by RK4) and
`fmu.FmuPlant` (an FMU stepped through fmpy). Both apply the control law of eq. 27 between samples
(usvx.control.law), with the offset-free law's compensation of the controller's d_hat when given; no plant
estimates anything: the observer is the controller's (usvx.control.observer), fed from the trace.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Interval:
    """One sampling interval at its S+1 substep instants t_k + i dt/S: arrays (3, S+1).

    eta: pose (earth frame); e_bar: nominal error e_bar*(t); nu: applied body velocity;
    omega = nu - nu_bar; w: lumped disturbance e_dot - A e - B omega (earth frame). held: how nu was
    applied, what the controller's observer needs to integrate R(psi) nu: True, nu[:, i] was held over
    [t_i, t_i+1] (a sampled plant: an FMU, a system); False, nu(t) was applied continuously and nu[:, i]
    is its value at t_i (the built-in plant).
    """

    eta: np.ndarray
    e_bar: np.ndarray
    nu: np.ndarray
    omega: np.ndarray
    w: np.ndarray
    held: bool = False


class Plant(Protocol):
    """One sampling interval of the closed loop at a time, from t = 0 on."""

    def step(self, eta0: np.ndarray, e_bar0: np.ndarray, omega_bar: np.ndarray, ancillary: float,
             nodes: np.ndarray, d_hat: np.ndarray | None = None) -> Interval:
        """Advance one interval. eta0: pose at t_k (the built-in plant's state; an FMU reads its own);
        e_bar0, omega_bar: the decision; ancillary: 1 applies K(t) (e - e_bar), 0 holds omega_bar;
        nodes (9, 2S+1): eta_bar, nu_bar, d at the half-substep instants of the interval; d_hat: the
        offset-free law's estimate (earth frame), held over the interval and cancelled as
        omega -= R(psi_bar)^T d_hat (docs/method.md section 5.6), or None: no compensation (the built-in
        plant's graph for the offset-free law is built with `compensated`; without it a d_hat is refused)."""
        ...

    def extra_columns(self, n: int) -> dict[str, np.ndarray]:
        """Further logged signals at the first n samples, as timeseries columns."""
        ...

    def close(self) -> None:
        """Release what the plant holds outside Python (idempotent)."""
        ...
