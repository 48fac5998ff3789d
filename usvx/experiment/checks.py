"""Consistency checks of a built pipeline (docs/method.md sections 4.3 and 5.2): each raises
FieldError naming the scenario field to change.

- the tube fits inside the state constraints E;
- the tightened input set V (-) K(t) Omega is not empty at any of the QP's nodes;
- the terminal set E_f lies inside the tightened state set E (-) Omega;
- every closed-loop mode is resolved by the step dt / substeps (Lambda, the observer's poles);
- the QP at t = 0 is feasible (first_step); if not, the message names the cause it can find: a reference
  faster than absolute velocity limits, or weights Q, R, P the QP solver cannot handle.

Findings decides what a failed check does: strict (usvx run) raises the first; collecting (usvx
validate) keeps every check's FieldError and raises them together as one Problems.

`numeric` runs one numerical stage of the build and turns a LinAlgError, OverflowError,
FloatingPointError or a non-finite result into a FieldError naming the field that feeds it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..control.linearization import K_matrix
from ..control.mpc import TubeMpc
from ..control.nmpc import Nmpc
from ..control.terminal import TERMINAL_FIT_TOL, terminal_extent
from ..errors import FieldError, Problems
from ..model.vessel import UNITS

NUMERICAL_ERRORS = (np.linalg.LinAlgError, OverflowError, FloatingPointError, ZeroDivisionError)


class Findings:
    """The consistency problems of one build. Strict (the default, `usvx run`) raises the first;
    collecting (`usvx validate`) keeps each FieldError of a check whose result the build can do
    without, goes on, and raises them all as one Problems at the end (done())."""

    def __init__(self, collect: bool = False):
        self.collect = collect
        self.errors: list[FieldError] = []

    def check(self, fn, *args, **kwargs):
        """fn(*args, **kwargs); its FieldError is raised (strict) or kept, and None returned."""
        try:
            return fn(*args, **kwargs)
        except FieldError as err:
            if not self.collect:
                raise
            self.errors.append(err)
            return None

    def done(self) -> None:
        """Raise Problems with every kept FieldError, if any."""
        if self.errors:
            raise Problems(self.errors)


def _finite(value) -> bool:
    """Whether every array or number in value (arrays, numbers, tuples, lists, dataclasses) is finite."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "fc" or bool(np.all(np.isfinite(value)))
    if isinstance(value, (float, int, np.number)):
        return bool(np.isfinite(value))
    if isinstance(value, (tuple, list)):
        return all(_finite(v) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return all(_finite(getattr(value, f.name)) for f in dataclasses.fields(value))
    return True


def numeric(field: str, what: str, fn, *args, finite: bool = True):
    """fn(*args) with numpy's floating-point warnings off; a numerical failure, or (finite) a result that
    is not finite, becomes FieldError(field) saying what failed."""
    try:
        with np.errstate(all="ignore"):
            out = fn(*args)
    except FieldError:
        raise
    except NUMERICAL_ERRORS as err:
        raise FieldError(field, f"{what} failed ({type(err).__name__}: {err}): the value is too extreme for the "
                         "computation; bring it closer to the shipped scenarios' values") from None
    except MemoryError:  # arrays on the run's time grid: its length is the cause, whatever the stage
        raise FieldError("mpc.dt", f"out of memory computing {what} on the run's time grid: raise mpc.dt, or "
                         "shorten simulation.duration or lower simulation.substeps") from None
    if finite and not _finite(out):
        raise FieldError(field, f"{what} is not finite (it overflows): the value is too extreme for the "
                         "computation; bring it closer to the shipped scenarios' values")
    return out


def tube_fits(tube, error_max: np.ndarray, field: str = "tube.w_max") -> None:
    if np.any(tube.halfwidth >= error_max):
        raise FieldError(field, f"the tube (half-widths {np.round(tube.halfwidth, 4).tolist()}) does not fit "
                         f"inside constraints.error_max {error_max.tolist()}: lower w_max or make Lambda faster")


def input_set(tube, ref, Lambda, vmin, vmax, bounds_on: str, idx: np.ndarray, dt: float, compensation=None,
              wn: float | None = None, step_command: bool = False):
    """Tightened input bounds V (-) K Omega (-) R^T D_hat at the grid indices idx (samples and mid-intervals);
    compensation: the offset-free law's bound D_hat on |d_hat_i|, or None; wn, step_command: for the advice
    when the reference itself leaves absolute limits (see Excess).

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
        if bounds_on == "absolute":
            found = reference_excess(ref.nu_bar[idx], vmin, vmax, dt / 2, wn, step_command)
            if found is not None and found.t_first <= k * dt / 2:  # the reference left the limits first: say so
                raise found.error(f"the tightened input set V (-) K Omega is empty for {'uvr'[j]} at "
                                  f"t = {k * dt / 2:g} s")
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
    ext = terminal_extent(P, level)
    if np.any(ext > state_bound + TERMINAL_FIT_TOL):
        raise FieldError("gains.terminal_level", f"the terminal set E_f (extent {np.round(ext, 4).tolist()}) is not "
                         f"inside the tightened state set E (-) Omega (limits {np.round(state_bound, 4).tolist()}): "
                         "lower gains.terminal_level or the tube")


@dataclass(frozen=True)
class Excess:
    """Where the reference nu_bar itself leaves absolute velocity limits (the worst point on one axis)."""

    axis: int  # 0 u, 1 v, 2 r
    side: str  # 'max' or 'min'
    value: float  # nu_bar on that axis at its worst
    limit: float
    t: float  # time of the worst excess, s
    t_first: float  # first time the limit is exceeded, s
    wn: float | None = None  # filter.wn, for the advice
    step_command: bool = False  # a set point or schedule: the reference's peak speed scales with wn

    @property
    def amount(self) -> float:
        return abs(self.value - self.limit)

    def error(self, context: str) -> FieldError:
        ax = "uvr"[self.axis]
        unit = UNITS[ax]
        field = f"constraints.velocity_{self.side}"
        where = "above" if self.side == "max" else "below"
        wn = "" if self.wn is None else f", now {self.wn:g} rad/s"
        if self.wn is not None and self.step_command and self.value * self.limit > 0:
            wn += f"; about wn <= {self.wn * abs(self.limit / self.value):.3g} keeps {ax}_bar inside"
        return FieldError(field, f"{context}: the reference itself exceeds the absolute limit on {ax}: {ax}_bar "
                          f"reaches {self.value:.4g} {unit} at t = {self.t:.4g} s, {self.amount:.4g} {unit} {where} "
                          f"velocity_{self.side}[{self.axis}] = {self.limit:g} (from t = {self.t_first:.4g} s); the "
                          f"vessel cannot follow it. Use a slower command filter (filter.wn{wn}) or a slower "
                          f"command, or widen velocity_{self.side}")


def reference_excess(nu_bar: np.ndarray, vmin, vmax, spacing: float, wn: float | None = None,
                     step_command: bool = False) -> Excess | None:
    """The axis on which nu_bar (n, 3), sampled every `spacing` s from t = 0, first leaves [vmin, vmax]
    (its worst point), or None if it never does."""
    over, under = nu_bar - np.asarray(vmax, float), np.asarray(vmin, float) - nu_bar
    out = np.maximum(over, under) > 0
    if not out.any():
        return None
    k, j = np.argwhere(out)[0]
    side = "max" if over[k, j] > 0 else "min"
    excess = over[:, j] if side == "max" else under[:, j]
    worst = int(np.argmax(excess))
    limit = float((vmax if side == "max" else vmin)[j])
    return Excess(int(j), side, float(nu_bar[worst, j]), limit, worst * spacing, k * spacing, wn, step_command)


def _weights_message(exp) -> FieldError | None:
    """If the first QP solves with the weights Q = R = P = I (same constraints, same terminal box), the
    solver failed on the weights: a FieldError naming the most extreme of gains.Q, R, P. Else None."""
    pb, mpc = exp.problem, exp.controller.mpc
    unit = dataclasses.replace(pb, Q=np.eye(3), R=np.eye(3), P=np.eye(3))
    try:
        other = (Nmpc(unit, exp.qp_solver, mpc.iterations) if isinstance(mpc, Nmpc) else TubeMpc(unit, exp.qp_solver))
        e0 = np.asarray(exp.scenario.vessel.initial_pose) - exp.ref.eta_bar[0]
        if other.solve(e0, exp.window(0)).status != "ok":
            return None
    except Exception:  # the diagnosis is a best effort: the plain message stays
        return None
    eig = {name: np.linalg.eigvalsh(getattr(pb, name)) for name in ("Q", "R", "P")}
    lo = min(eig, key=lambda n: eig[n].min())
    hi = max(eig, key=lambda n: eig[n].max())
    blame = lo if abs(np.log10(eig[lo].min())) >= abs(np.log10(eig[hi].max())) else hi
    return FieldError(f"gains.{blame}", f"the QP solver {exp.qp_solver} fails on the first MPC problem with these "
                      f"weights but solves it with Q = R = P = I: the eigenvalues of Q, R and P span "
                      f"{eig[lo].min():.3g} ({lo}) to {eig[hi].max():.3g} ({hi}), a ratio of "
                      f"{eig[hi].max() / eig[lo].min():.3g}; scale the weights closer together (within about 1e5) "
                      "or try another mpc.qp_solver")


def observer_field(sc) -> str:
    """The scenario field that sets the observer's poles: observer.gains where given, else observer.bandwidth."""
    return "observer.gains" if sc.observer.gains is not None else "observer.bandwidth"


STEP_LIMIT = 2.0  # |lambda| h above which a mode sampled (or integrated by RK4) every h seconds is not resolved


def resolved_by_the_step(sc, observer) -> None:
    """Raise FieldError if a closed-loop mode is too fast for the step h = dt / substeps at which the
    law of eq. 27 is applied and the built-in plant is integrated: |lambda| h must stay at most STEP_LIMIT
    (a sampled feedback e_{k+1} = (1 + lambda h) e_k is unstable beyond 2; RK4's real stability bound is
    2.79). Without it, values the schema accepts (gains.Lambda = -1000) overflow mid-run. `observer`: the
    continuous design (Observer) of the controller's observer, or None. The sampled observer (section 5.6)
    is stable for any stable design, but poles beyond the communication step's resolution are refused
    too: pole matching maps them all to z ~ 0, so their design no longer says what the observer does."""
    h = sc.mpc.dt / sc.simulation.substeps
    lam = np.abs(np.asarray(sc.gains.Lambda, float))
    if lam.max() * h > STEP_LIMIT:
        i = int(lam.argmax())
        raise FieldError(f"gains.Lambda.{i}", f"|Lambda_{i}{i}| = {lam[i]:g} 1/s is too fast for the step "
                         f"h = mpc.dt / simulation.substeps = {h:g} s (|Lambda| h = {lam[i] * h:.3g} > {STEP_LIMIT:g}): "
                         f"keep |Lambda_ii| <= {STEP_LIMIT / h:g} 1/s, or raise simulation.substeps")
    if observer is not None:
        fastest = [max(abs(r) for r in np.roots([1.0, a, b])) for a, b in zip(observer.L1, observer.L2)]
        i = int(np.argmax(fastest))
        if fastest[i] * h > STEP_LIMIT:
            raise FieldError(observer_field(sc), f"the observer's fastest pole on axis {i} ({fastest[i]:.4g} rad/s, from L1 = "
                             f"{observer.L1[i]:g}, L2 = {observer.L2[i]:g}) is too fast for the step h = "
                             f"mpc.dt / simulation.substeps = {h:g} s (|s| h = {fastest[i] * h:.3g} > {STEP_LIMIT:g}): "
                             f"keep its poles within {STEP_LIMIT / h:g} rad/s, or raise simulation.substeps")


def first_step(exp) -> None:
    """Raise FieldError if the QP at t = 0 is infeasible, naming the cause where it can tell."""
    if exp.controller.mpc is None:
        return
    e0 = np.asarray(exp.scenario.vessel.initial_pose) - exp.ref.eta_bar[0]
    plan = exp.controller.mpc.solve(e0, exp.window(0))
    if plan.status != "ok":
        pb, sc, S = exp.problem, exp.scenario, exp.substeps
        if pb.bounds_on == "absolute":  # the reference over the first horizon, at the QP's nodes
            nodes = np.arange(2 * pb.horizon + 1) * S
            found = reference_excess(exp.ref.nu_bar[nodes], pb.velocity_min, pb.velocity_max, pb.dt / 2,
                                     sc.filter.wn, sc.command.kind in ("setpoint", "schedule"))
            if found is not None:
                raise found.error("the first MPC problem is infeasible")
        weights = _weights_message(exp)
        if weights is not None:
            raise weights
        raise FieldError("vessel.initial_pose", f"the first MPC problem is infeasible ({plan.status}) from the "
                         f"initial error e(0) = {np.round(e0, 4).tolist()}: move the start, widen the constraints, "
                         "lengthen mpc.horizon or enlarge the terminal set")
