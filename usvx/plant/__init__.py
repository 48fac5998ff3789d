"""Stage 5, the plant: the one seam between the controller and the vessel (docs/method.md section 6).

The experiment loop sees only the `Plant` protocol: at each sample it hands the plant the
controller's decision (e_bar*_0, omega_bar*_0) and the reference over the interval, and gets back
the `Interval` trace. Implementations: `builtin.BuiltinPlant` (eq. 1 integrated by RK4) and
`fmu.FmuPlant` (an FMU stepped through fmpy). Both apply the control law of eq. 27 between samples
(usvx.control.law).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Interval:
    """One sampling interval at its S+1 substep instants t_k + i dt/S: arrays (3, S+1).

    eta: pose (earth frame); e_bar: nominal error e_bar*(t); nu: applied body velocity;
    omega = nu - nu_bar; w: lumped disturbance e_dot - A e - B omega (earth frame); d_hat: the
    observer's disturbance estimate (earth frame), for the offset-free law only.
    """

    eta: np.ndarray
    e_bar: np.ndarray
    nu: np.ndarray
    omega: np.ndarray
    w: np.ndarray
    d_hat: np.ndarray | None = None


class Plant(Protocol):
    """One sampling interval of the closed loop at a time, from t = 0 on."""

    def step(self, eta0: np.ndarray, e_bar0: np.ndarray, omega_bar: np.ndarray, ancillary: float,
             nodes: np.ndarray) -> Interval:
        """Advance one interval. eta0: pose at t_k (the built-in plant's state; an FMU reads its own);
        e_bar0, omega_bar: the decision; ancillary: 1 applies K(t) (e - e_bar), 0 holds omega_bar;
        nodes (9, 2S+1): eta_bar, nu_bar, d at the half-substep instants of the interval."""
        ...

    def extra_columns(self, n: int) -> dict[str, np.ndarray]:
        """Further logged signals at the first n samples, as timeseries columns."""
        ...

    def close(self) -> None:
        """Release what the plant holds outside Python (idempotent)."""
        ...
