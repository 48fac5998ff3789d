"""Consistency checks of a built pipeline (docs/method.md sections 4.3 and 5.2): each raises
FieldError naming the scenario field to change.

- the tube fits inside the state constraints E;
- the tightened input set V (-) K(t) Omega is not empty at any of the QP's nodes;
- the terminal set E_f lies inside the tightened state set E (-) Omega;
- the QP at t = 0 is feasible (first_step).
"""
from __future__ import annotations

import numpy as np

from ..control.linearization import K_matrix
from ..errors import FieldError


def tube_fits(tube, error_max: np.ndarray, field: str = "tube.w_max") -> None:
    if np.any(tube.halfwidth >= error_max):
        raise FieldError(field, f"the tube (half-widths {np.round(tube.halfwidth, 4).tolist()}) does not fit "
                         f"inside constraints.error_max {error_max.tolist()}: lower w_max or make Lambda faster")


def input_set(tube, ref, Lambda, vmin, vmax, bounds_on: str, idx: np.ndarray, dt: float, compensation=None):
    """Tightened input bounds V (-) K Omega (-) R^T D_hat at the grid indices idx (samples and mid-intervals);
    compensation: the offset-free law's bound D_hat on |d_hat_i|, or None.

    Raises FieldError where the set is empty; returns (lo, hi) at the samples (every other index).
    """
    psi = ref.eta_bar[idx, 2]
    K = K_matrix(Lambda, psi, ref.nu_bar[idx, 0], ref.nu_bar[idx, 1])
    s = tube.support_K(K)
    if compensation is not None:
        c, n = np.abs(np.cos(psi)), np.abs(np.sin(psi))
        s = s + np.column_stack([c * compensation[0] + n * compensation[1], n * compensation[0] + c * compensation[1],
                                 np.full_like(psi, compensation[2])])
    nu_bar = ref.nu_bar[idx] if bounds_on == "absolute" else 0.0
    lo, hi = vmin - nu_bar + s, vmax - nu_bar - s
    bad = np.argwhere(lo > hi)
    if bad.size:
        k, j = bad[0]
        if compensation is not None:
            raise FieldError("observer.compensation_bound", f"the tightened input set V (-) K Omega (-) R^T D_hat is "
                             f"empty for {'uvr'[j]} at t = {k * dt / 2:g} s ({lo[k, j]:.3g} > {hi[k, j]:.3g}): the "
                             f"bound on the compensated disturbance ({np.round(compensation, 4).tolist()}) and the "
                             "tube leave no room inside the velocity limits")
        raise FieldError("constraints.velocity_min", f"the tightened input set V (-) K Omega is empty for "
                         f"{'uvr'[j]} at t = {k * dt / 2:g} s ({lo[k, j]:.3g} > {hi[k, j]:.3g}): the tube is "
                         "too large for the velocity limits, or the reference is faster than they allow")
    return lo[::2], hi[::2]


def terminal_set_fits(P: np.ndarray, level: float, state_bound: np.ndarray) -> None:
    ext = np.sqrt(level * np.diag(np.linalg.inv(P)))
    if np.any(ext > state_bound + 1e-12):
        raise FieldError("gains.terminal_level", f"the terminal set E_f (extent {np.round(ext, 4).tolist()}) is not "
                         f"inside the tightened state set E (-) Omega (limits {np.round(state_bound, 4).tolist()}): "
                         "lower gains.terminal_level or the tube")


def first_step(exp) -> None:
    """Raise FieldError if the QP at t = 0 is infeasible."""
    if exp.controller.mpc is None:
        return
    e0 = np.asarray(exp.scenario.vessel.initial_pose) - exp.ref.eta_bar[0]
    plan = exp.controller.mpc.solve(e0, exp.window(0))
    if plan.status != "ok":
        raise FieldError("vessel.initial_pose", f"the first MPC problem is infeasible ({plan.status}) from the "
                         f"initial error e(0) = {np.round(e0, 4).tolist()}: move the start, widen the constraints, "
                         "lengthen mpc.horizon or enlarge the terminal set")
