"""Stage 4, the receding-horizon logic (docs/method.md sections 5.4-5.6): what the controller
applies over each interval, with Theorem 1's shifted plan as the fallback when a QP fails, and, for a
kind with an observer (offset_free), the disturbance estimate the law cancels over the interval: the
controller's own observer, advanced from the measured trace of each interval (`observe`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import Failure
from .kinds import KINDS
from .linearization import K_matrix
from .mpc import Plan, TubeMpc
from .nmpc import Nmpc
from .observer import Estimator


@dataclass
class Decision:
    """What the controller applies over one interval, and how it got there."""

    e_bar0: np.ndarray
    omega_bar: np.ndarray
    status: str  # 'ok', 'fallback:<reason>' or 'feedback'
    cost: float
    solve_time_us: float
    plan: Plan | None = None
    d_hat: np.ndarray | None = None  # offset_free: the estimate the law cancels over the interval (earth frame)


@dataclass
class Controller:
    """Receding-horizon logic around a TubeMpc: the feasible fallback of Theorem 1.

    kind: a key of usvx.control.kinds.KINDS; mpc None: no MPC (e_bar = omega_bar = 0). If a QP fails, the shifted
    previous plan is applied (its omega_bar beyond the horizon is the terminal law K(t) e_bar), starting from the
    nominal state e_bar*(t_k) that the simulator carried over from the last interval (a kind without a tube: from e).

    observer: the running disturbance observer (usvx.control.observer.Estimator) of a kind with one, else None.
    Each decision carries its current d_hat; `observe` advances it from the trace of the interval just run.
    """

    kind: str
    mpc: TubeMpc | Nmpc | None
    Lambda: np.ndarray
    observer: Estimator | None = None
    _plan: Plan | None = field(default=None, repr=False)
    _shift: int = 0

    def decide(self, e: np.ndarray, window: np.ndarray, e_bar_carried: np.ndarray | None) -> Decision:
        dec = self._decide(e, window, e_bar_carried)
        if self.observer is not None:
            dec.d_hat = self.observer.d_hat.copy()
        return dec

    def observe(self, eta: np.ndarray, nu: np.ndarray, held: bool) -> None:
        """The measured pose and the applied body velocity (3, S+1) at the communication points of the interval
        just run (held: nu[:, i] held over each step): the observer's update for the next decision."""
        if self.observer is not None:
            self.observer.update(eta, nu, held)

    def _decide(self, e: np.ndarray, window: np.ndarray, e_bar_carried: np.ndarray | None) -> Decision:
        if self.mpc is None:
            return Decision(np.zeros(3), np.zeros(3), "feedback", np.nan, 0.0)
        plan = self.mpc.solve(e, window)
        if plan.status == "ok":
            self._plan, self._shift = plan, 0
            return Decision(plan.e_bar[0], plan.omega_bar[0], "ok", plan.cost, plan.solve_time_us, plan)
        reason = plan.status
        if self._plan is None or e_bar_carried is None:
            raise InfeasibleStart(f"the first MPC problem is {reason}")
        self._shift += 1
        N = self.mpc.problem.horizon
        e_bar0 = e_bar_carried if KINDS[self.kind].tube else e
        if self._shift < N:
            omega = self._plan.omega_bar[self._shift]
        else:
            K = K_matrix(self.Lambda, window[0, 0], window[0, 1], window[0, 2])
            omega = K @ e_bar0
        return Decision(e_bar0, omega, f"fallback:{reason}", np.nan, plan.solve_time_us)


class InfeasibleStart(Failure, RuntimeError):
    """The QP at t = 0 has no solution: there is no feasible plan to fall back on."""
