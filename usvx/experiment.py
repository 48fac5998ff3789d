"""Resolve a scenario into the pipeline, check it, and run it.

build(scenario) -> Experiment: command filter, tube sizing, terminal ingredients, the MPC
(solver built once) and the plant interval function. Building and running are separate steps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .models import commands, disturbances
from .pipeline import command_filter, tube as tube_stage
from .pipeline.linearization import K_matrix
from .pipeline.mpc import Controller, InfeasibleStart, MpcProblem, TubeMpc
from .pipeline.simulator import interval_function
from .scenario import Scenario, as_matrix
from . import terminal


class DesignError(ValueError):
    """The scenario is valid field by field but inconsistent as a whole."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass
class Experiment:
    scenario: Scenario
    grid_t: np.ndarray  # fine grid, spacing dt / (2 substeps), s
    ref: command_filter.Reference
    d: np.ndarray  # disturbance on the grid (n, 3)
    tube: tube_stage.TubeDesign
    problem: MpcProblem
    P: np.ndarray
    controller: Controller
    interval: object  # CasADi Function of one sampling interval
    n_steps: int
    checks: list[terminal.Check] = field(default_factory=list)

    @property
    def S(self) -> int:
        return self.scenario.simulation.substeps

    def window(self, k: int) -> np.ndarray:
        """Reference (psi_bar, u_bar, v_bar, r_bar) at the MPC's nodes from sample k on."""
        return self._ref4[k * 2 * self.S + self._offsets]

    def nodes(self, k: int) -> np.ndarray:
        """Plant inputs (eta_bar, nu_bar, d) at the half-substep nodes of interval k: (9, 2S+1)."""
        i = k * 2 * self.S
        return self._nodes9[i:i + 2 * self.S + 1].T

    def __post_init__(self):
        self._ref4 = np.column_stack([self.ref.eta_bar[:, 2], self.ref.nu_bar])
        self._offsets = np.arange(2 * self.problem.horizon + 1) * self.S
        self._nodes9 = np.ascontiguousarray(np.column_stack([self.ref.eta_bar, self.ref.nu_bar, self.d]))


def _input_bounds(sc: Scenario, tube, ref: command_filter.Reference, Lambda, idx) -> tuple[np.ndarray, np.ndarray]:
    """Tightened input bounds V (-) K Omega at grid indices idx."""
    c = sc.constraints
    K = K_matrix(Lambda, ref.eta_bar[idx, 2], ref.nu_bar[idx, 0], ref.nu_bar[idx, 1])
    s = tube.support_K(K)
    nu_bar = ref.nu_bar[idx] if c.velocity_bounds_on == "absolute" else 0.0
    return np.asarray(c.velocity_min) - nu_bar + s, np.asarray(c.velocity_max) - nu_bar - s


def build(sc: Scenario, solver: str | None = None) -> Experiment:
    """Resolve the scenario into its pipeline. Raises DesignError on inconsistent settings."""
    m, S = sc.mpc, sc.simulation.substeps
    n_steps = int(round(sc.simulation.duration / m.dt))
    G = (n_steps + m.horizon) * 2 * S + 1
    t = np.arange(G) * (m.dt / (2 * S))
    eta0 = np.asarray(sc.vessel.initial_pose, float)
    eta_com = commands.evaluate(sc.command, t)
    start = eta0 if sc.filter.start == "vessel" else eta_com[0]
    ref = command_filter.filter_command(t, eta_com, sc.filter.zeta, sc.filter.wn, start)
    d = disturbances.evaluate(sc.disturbance, t)
    Lambda = np.asarray(sc.gains.Lambda, float)
    error_max = np.asarray(sc.constraints.error_max, float)
    e0 = eta0 - ref.eta_bar[0]

    try:
        if sc.tube.w_max == "auto":
            speed = float(np.linalg.norm(ref.nu_bar[:, :2], axis=1).max())
            tube = tube_stage.auto(sc.tube.shape, Lambda, sc.disturbance, speed, e0, error_max,
                                   sc.tube.auto_margin, sc.tube.epsilon)
        else:
            w_axes, w_norm = tube_stage.given_bounds(sc.tube.shape, sc.tube.w_max)
            tube = tube_stage.design(sc.tube.shape, Lambda, w_axes, w_norm, sc.tube.epsilon)
    except tube_stage.TubeError as err:
        raise DesignError(err.field, str(err)) from None

    is_tube = sc.controller.kind == "tube"
    if is_tube and np.any(tube.halfwidth >= error_max):
        raise DesignError("tube.w_max", f"the tube (half-widths {np.round(tube.halfwidth, 4).tolist()}) does not fit "
                          f"inside constraints.error_max {error_max.tolist()}: lower w_max or make Lambda faster")
    half_nodes = np.arange(2 * (n_steps + m.horizon) + 1) * S  # the QP's nodes: samples and mid-intervals
    no_tube = tube_stage.design("box", Lambda, np.zeros(3), 0.0)
    lo_h, hi_h = _input_bounds(sc, tube if is_tube else no_tube, ref, Lambda, half_nodes)
    bad = np.argwhere(lo_h > hi_h)
    if bad.size:
        k, j = bad[0]
        raise DesignError("constraints.velocity_min", f"the tightened input set V (-) K Omega is empty for "
                          f"{'uvr'[j]} at t = {k * m.dt / 2:g} s ({lo_h[k, j]:.3g} > {hi_h[k, j]:.3g}): the tube is "
                          "too large for the velocity limits, or the reference is faster than they allow")
    lo, hi = lo_h[::2], hi_h[::2]  # at the samples

    Q, R = as_matrix(sc.gains.Q), as_matrix(sc.gains.R)
    ref3 = np.column_stack([ref.eta_bar[half_nodes, 2], ref.nu_bar[half_nodes, :2]])
    P = (terminal.lyapunov_P(Q, R, Lambda, ref3, m.dt, m.discretization) if sc.gains.P == "lyapunov"
         else as_matrix(sc.gains.P))
    problem = MpcProblem(m.horizon, m.dt, Q, R, P, Lambda, error_max,
                         np.asarray(sc.constraints.velocity_min, float), np.asarray(sc.constraints.velocity_max, float),
                         sc.constraints.velocity_bounds_on, tube if is_tube else None,
                         terminal.terminal_box(P, sc.gains.terminal_level), m.discretization)
    state_bound = problem.state_bound
    ext = np.sqrt(sc.gains.terminal_level * np.diag(np.linalg.inv(P)))
    if is_tube and np.any(ext > state_bound + 1e-12):
        raise DesignError("gains.terminal_level", f"the terminal set E_f (extent {np.round(ext, 4).tolist()}) is not "
                          f"inside the tightened state set E (-) Omega (limits {np.round(state_bound, 4).tolist()}): "
                          "lower gains.terminal_level or the tube")
    checks = terminal.check(P, Q, R, Lambda, sc.gains.terminal_level, ref3, m.dt, m.discretization,
                            state_bound, lo, hi)
    kind = sc.controller.kind
    mpc = None if kind == "feedback" else TubeMpc(problem, solver or m.qp_solver)
    controller = Controller(kind, mpc, Lambda)
    return Experiment(sc, t, ref, d, tube, problem, P, controller, make_plant(sc, Lambda), n_steps, checks)


def make_plant(sc: Scenario, Lambda):
    """The plant stage: the built-in interval function, or an FMU driven through fmpy."""
    m, S = sc.mpc, sc.simulation.substeps
    if sc.plant.kind == "builtin":
        return interval_function(Lambda, m.dt, S)
    from .cosim.fmu import FmuError
    from .pipeline.fmu_plant import FmuPlant

    try:
        return FmuPlant(sc.plant, sc.vessel.initial_pose, Lambda, m.dt, S)
    except FmuError as err:
        raise DesignError(err.field, str(err)) from None


def close(exp: Experiment) -> None:
    """Release what the experiment holds outside Python (an FMU plant's instance)."""
    if hasattr(exp.interval, "close"):
        exp.interval.close()


def first_step(exp: Experiment) -> None:
    """Raise DesignError if the QP at t = 0 is infeasible."""
    if exp.controller.mpc is None:
        return
    e0 = np.asarray(exp.scenario.vessel.initial_pose) - exp.ref.eta_bar[0]
    plan = exp.controller.mpc.solve(e0, exp.window(0))
    if plan.status != "ok":
        raise DesignError("vessel.initial_pose", f"the first MPC problem is infeasible ({plan.status}) from the "
                          f"initial error e(0) = {np.round(e0, 4).tolist()}: move the start, widen the constraints, "
                          "lengthen mpc.horizon or enlarge the terminal set")


COLUMNS = {
    "eta": ("x", "y", "psi"), "eta_bar": ("x_bar", "y_bar", "psi_bar"), "eta_com": ("x_com", "y_com", "psi_com"),
    "e": ("e_x", "e_y", "e_psi"), "e_bar": ("ebar_x", "ebar_y", "ebar_psi"),
    "nu": ("u", "v", "r"), "nu_bar": ("u_bar", "v_bar", "r_bar"),
    "omega": ("omega_u", "omega_v", "omega_r"), "omega_bar": ("omegabar_u", "omegabar_v", "omegabar_r"),
    "w": ("w_x", "w_y", "w_psi"),
}


@dataclass
class RunResult:
    """Timeseries (one row per sample, plus the final state), substep traces and the run's outcome."""

    timeseries: pd.DataFrame
    substeps: dict  # 'z_ratio' and 'w' at every substep, (n_steps, S+1[, 3])
    plans: list  # (k, cost, stage cost of the first interval) for each solved step
    wall_time_s: float
    error: str | None = None  # set when the run stopped early


def run(exp: Experiment, progress=None) -> RunResult:
    """Simulate the closed loop. A failure mid-run ends it with the partial result and `error` set."""
    sc, S, K = exp.scenario, exp.S, exp.n_steps
    pb = exp.problem
    anc = 0.0 if sc.controller.kind == "nominal" else 1.0
    eta = np.asarray(sc.vessel.initial_pose, float).copy()
    carried = None
    rows = {k: np.full((K + 1, 3), np.nan) for k in COLUMNS}
    status, solve_us, cost = [""] * (K + 1), np.full(K + 1, np.nan), np.full(K + 1, np.nan)
    z_ratio, w_sub = np.full((K, S + 1), np.nan), np.full((K, S + 1, 3), np.nan)
    plans, error, done = [], None, 0
    t0 = time.perf_counter()
    try:
        for k in range(K):
            i = k * 2 * S
            e = eta - exp.ref.eta_bar[i]
            dec = exp.controller.decide(e, exp.window(k), carried)
            out = exp.interval(eta, dec.e_bar0, dec.omega_bar, anc, exp.nodes(k))
            eta_s, ebar_s, nu_s, om_s, w_s = (np.asarray(o) for o in out)
            if not np.all(np.isfinite(eta_s)):
                raise FloatingPointError(f"the plant state became non-finite in [{k * pb.dt:g}, {(k + 1) * pb.dt:g}] s")
            rows["eta"][k], rows["e"][k], rows["e_bar"][k] = eta, e, dec.e_bar0
            rows["nu"][k], rows["omega"][k], rows["omega_bar"][k], rows["w"][k] = nu_s[:, 0], om_s[:, 0], dec.omega_bar, w_s[:, 0]
            status[k], solve_us[k], cost[k] = dec.status, dec.solve_time_us, dec.cost
            e_sub = eta_s - exp.ref.eta_bar[i:i + 2 * S + 1:2].T
            z_ratio[k] = exp.tube.ratio((e_sub - ebar_s).T)
            w_sub[k] = w_s.T
            if dec.plan is not None:
                eb, ob = dec.plan.e_bar[0], dec.plan.omega_bar[0]
                plans.append((k, dec.plan.cost, pb.dt / 2 * float(eb @ pb.Q @ eb + ob @ pb.R @ ob)))
            eta, carried = eta_s[:, -1], ebar_s[:, -1]
            done = k + 1
            if progress:
                progress(done, K)
    except InfeasibleStart as err:
        error = str(err)
    except Exception as err:  # the run never crashes: keep what was computed
        error = f"{type(err).__name__}: {err}"
    # final state row
    iK = done * 2 * S
    rows["eta"][done] = eta
    rows["e"][done] = eta - exp.ref.eta_bar[iK]
    if carried is not None:
        rows["e_bar"][done] = carried
    status[done] = "end"
    n = done + 1
    idx = np.arange(n) * 2 * S
    data = {"t": exp.grid_t[idx]}
    rows["eta_bar"][:n], rows["eta_com"][:n] = exp.ref.eta_bar[idx], exp.ref.eta_com[idx]
    rows["nu_bar"][:n] = exp.ref.nu_bar[idx]
    for key, names in COLUMNS.items():
        for j, name in enumerate(names):
            data[name] = rows[key][:n, j]
    df = pd.DataFrame(data)
    df["w_norm"] = np.linalg.norm(df[list(COLUMNS["w"])].to_numpy(), axis=1)
    df["z_ratio"] = exp.tube.ratio(df[list(COLUMNS["e"])].to_numpy() - df[list(COLUMNS["e_bar"])].to_numpy())
    df["qp_status"] = status[:n]
    df["solve_time_us"] = solve_us[:n]
    df["cost"] = cost[:n]
    if hasattr(exp.interval, "extra_columns"):  # an FMU plant: its extra outputs, then release it
        for name, col in exp.interval.extra_columns(n).items():
            df[name] = col
    close(exp)
    return RunResult(df, {"z_ratio": z_ratio[:done], "w": w_sub[:done]}, plans, time.perf_counter() - t0, error)
