"""Resolve a scenario into its pipeline (docs/method.md sections 2-6): the only place that turns the
scenario schema (usvx.spec) into the typed arguments of the model, control and plant layers.

build(scenario) -> Experiment: the time grid, the reference (command filter), the disturbance on
the grid, the tube, the terminal weight P, the MPC (its solver built once), the controller and the
plant. The consistency checks run here too (usvx.experiment.checks); building and running are
separate steps (usvx.experiment.run). A numerical failure that a scenario value can still cause
(LinAlgError, OverflowError, a non-finite result) is turned into a FieldError naming that value's field.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..control import qp as qp_solvers, reference, terminal, tube as tube_stage
from ..control.controller import Controller
from ..control.kinds import KINDS
from ..control.mpc import MpcProblem, TubeMpc
from ..control.observer import Observer, SampledObserver
from ..control.velocity_loop import VelocityLoopDesign
from ..errors import FieldError
from ..model import commands as cm, disturbances as dm
from ..plant import Plant
from ..plant.builtin import BuiltinPlant
from ..plant.fmu import FmuOptions, FmuPlant, VelocityLoopOptions
from ..plant.system import SystemOptions, SystemPlant
from ..spec.scenario import MAX_GRID_POINTS, FmuPlantSpec, Scenario, SystemPlantSpec, as_matrix
from . import checks
from .checks import numeric


@dataclass
class Experiment:
    """A built pipeline, ready to run. Times in s; arrays on the fine grid of dt / (2 substeps)."""

    scenario: Scenario
    grid_t: np.ndarray  # fine grid, spacing dt / (2 substeps), s
    ref: reference.Reference
    d: np.ndarray  # disturbance on the grid (n, 3), earth frame
    tube: tube_stage.TubeDesign
    problem: MpcProblem
    P: np.ndarray
    controller: Controller
    plant: Plant
    n_steps: int
    checks: list[terminal.Check] = field(default_factory=list)
    observer: SampledObserver | None = None  # kinds with an observer (offset_free) only: the controller's design
    w_tilde_bound: np.ndarray | None = None  # with an observer: the a priori bound on |d - d_hat| per axis
    qp_solver: str = "daqp"  # the QP plugin the MPC was built with

    @property
    def substeps(self) -> int:
        return self.scenario.simulation.substeps

    def window(self, k: int) -> np.ndarray:
        """Reference (psi_bar, u_bar, v_bar, r_bar) at the MPC's nodes from sample k on."""
        return self._ref4[k * 2 * self.substeps + self._offsets]

    def nodes(self, k: int) -> np.ndarray:
        """Plant inputs (eta_bar, nu_bar, d) at the half-substep nodes of interval k: (9, 2S+1)."""
        i = k * 2 * self.substeps
        return self._nodes9[i:i + 2 * self.substeps + 1].T

    def __post_init__(self):
        self._ref4 = np.column_stack([self.ref.eta_bar[:, 2], self.ref.nu_bar])
        self._offsets = np.arange(2 * self.problem.horizon + 1) * self.substeps
        self._nodes9 = np.ascontiguousarray(np.column_stack([self.ref.eta_bar, self.ref.nu_bar, self.d]))

    def close(self) -> None:
        """Release what the plant holds outside Python (an FMU instance)."""
        self.plant.close()


# ------------------------------------------------------------- schema -> model objects
COMMANDS = {"setpoint": cm.Setpoint, "schedule": cm.Schedule, "waypoints": cm.Waypoints, "line": cm.Line,
            "circle": cm.Circle, "lemniscate": cm.Lemniscate}
DISTURBANCES = {"none": dm.NoDisturbance, "sinusoid": dm.Sinusoid, "current": dm.Current,
                "random": dm.RandomBounded}


def _fields(spec) -> dict:
    return {k: v for k, v in spec.model_dump().items() if k != "kind"}


def command_model(spec):
    """The model of a scenario's `command` section."""
    return COMMANDS[spec.kind](**_fields(spec))


def disturbance_model(spec):
    """The model of a scenario's `disturbance` section."""
    if spec.kind == "sum":
        return dm.SumOf(tuple(disturbance_model(term) for term in spec.terms))
    return DISTURBANCES[spec.kind](**_fields(spec))


# ----------------------------------------------------------------------------- build
def build(sc: Scenario, solver: str | None = None, collect: bool = False) -> Experiment:
    """Resolve the scenario into its pipeline. Raises FieldError on the first inconsistent setting, or
    with `collect` Problems holding every check's FieldError (a check whose result later stages need,
    such as sizing the tube, still stops the build at its error)."""
    found = checks.Findings(collect)
    m, S = sc.mpc, sc.simulation.substeps
    n_steps = int(round(sc.simulation.duration / m.dt))
    G = (n_steps + m.horizon) * 2 * S + 1
    if G > MAX_GRID_POINTS:  # the schema refuses it too; checked again before allocating
        raise FieldError("mpc.dt", f"the run's time grid would have {G:.3g} points, more than the limit "
                         f"{MAX_GRID_POINTS:.0e}: raise mpc.dt, or shorten simulation.duration")
    eta0 = np.asarray(sc.vessel.initial_pose, float)
    t, ref = reference_on_grid(sc, G)
    disturbance = disturbance_model(sc.disturbance)
    d = numeric("disturbance", "the disturbance on the time grid", disturbance.evaluate, t)
    Lambda = np.asarray(sc.gains.Lambda, float)
    error_max = np.asarray(sc.constraints.error_max, float)
    kind = KINDS[sc.controller.kind]
    is_tube, observed = kind.tube, kind.observer

    observer = w_tilde = compensation = None
    d_bound = disturbance.bound()
    if observed:  # the tube is sized for the estimation error, not for d (docs/method.md section 5.6)
        observer, w_tilde, compensation = numeric("observer.bandwidth", "the observer's error bound", _observer, sc,
                                                  disturbance)
        d_bound = (w_tilde, float(np.linalg.norm(w_tilde)))
    found.check(checks.resolved_by_the_step, sc, None if observer is None else observer.continuous)
    if sc.tube.w_max == "auto":
        speed = float(np.linalg.norm(ref.nu_bar[:, :2], axis=1).max())
        extra = float(np.linalg.norm(compensation[:2])) if observed else 0.0
        try:
            tube = numeric("tube.w_max", "sizing the tube ('auto')", tube_stage.auto, sc.tube.shape, Lambda, d_bound,
                           speed, eta0 - ref.eta_bar[0], error_max, sc.tube.auto_margin, sc.tube.epsilon, extra)
        except FieldError as err:
            if not observed:
                raise
            raise FieldError("observer.rate_bound", f"{err} The tube is sized for the observer's estimation-error "
                             f"bound {np.round(w_tilde, 4).tolist()}, from observer.rate_bound and the disturbance "
                             "bound: lower the rate bound or raise observer.bandwidth.") from None
    else:
        w_axes, w_norm = tube_stage.given_bounds(sc.tube.shape, sc.tube.w_max)
        tube = numeric("tube.w_max", "sizing the tube", tube_stage.design, sc.tube.shape, Lambda, w_axes, w_norm,
                       sc.tube.epsilon)
    if is_tube:
        found.check(checks.tube_fits, tube, error_max,
                    "observer.rate_bound" if observed and sc.tube.w_max == "auto" else "tube.w_max")
    c = sc.constraints
    vmin, vmax = np.asarray(c.velocity_min, float), np.asarray(c.velocity_max, float)
    half_nodes = np.arange(2 * (n_steps + m.horizon) + 1) * S  # the QP's nodes: samples and mid-intervals
    tightening = tube if is_tube else tube_stage.design("box", Lambda, np.zeros(3), 0.0)
    bounds = found.check(checks.input_set, tightening, ref, Lambda, vmin, vmax, c.velocity_bounds_on, half_nodes,
                         m.dt, compensation, sc.filter.wn, sc.command.kind in ("setpoint", "schedule"))

    Q, R = as_matrix(sc.gains.Q), as_matrix(sc.gains.R)
    ref3 = np.column_stack([ref.eta_bar[half_nodes, 2], ref.nu_bar[half_nodes, :2]])
    if sc.gains.P == "lyapunov":
        P = numeric("gains.P", "P = 'lyapunov' (from gains.Q, gains.R and gains.Lambda along the reference)",
                    terminal.lyapunov_P, Q, R, Lambda, ref3, m.dt, m.discretization)
    else:
        P = as_matrix(sc.gains.P)
    box = numeric("gains.P", "the terminal set's box (from gains.P and gains.terminal_level)", terminal.terminal_box,
                  P, sc.gains.terminal_level)
    problem = MpcProblem(m.horizon, m.dt, Q, R, P, Lambda, error_max, vmin, vmax, c.velocity_bounds_on,
                         tube if is_tube else None, box, m.discretization, compensation)
    if is_tube:
        found.check(numeric, "gains.P", "the terminal set's extent", checks.terminal_set_fits, P,
                    sc.gains.terminal_level, problem.state_bound)
    conditions = [] if bounds is None else numeric(
        "gains.P", "checking the terminal conditions 20-22 (gains.P, gains.Q, gains.R, gains.Lambda)",
        terminal.check, P, Q, R, Lambda, sc.gains.terminal_level, ref3, m.dt, m.discretization, problem.state_bound,
        *bounds)
    solver = qp_solvers.resolve(solver or m.qp_solver, m.horizon, tube=kind.mpc is TubeMpc)
    controller = Controller(sc.controller.kind, kind.make_mpc(problem, solver, m.nmpc_iterations, m.nmpc_scheme), Lambda,
                            None if observer is None else observer.start())
    plant = found.check(make_plant, sc, Lambda, observer is not None)
    if found.errors and plant is not None:
        plant.close()
    found.done()
    return Experiment(sc, t, ref, d, tube, problem, P, controller, plant, n_steps, conditions, observer, w_tilde,
                      solver)


_REFERENCES: dict = {}  # (command, filter, start pose, grid) -> (t, Reference), arrays read-only
_REFERENCES_SIZE = 16


def reference_on_grid(sc: Scenario, G: int):
    """The time grid of G points and the filtered reference, computed once per command, filter, start and
    grid in this process (a sweep over other numbers reuses them)."""
    m, S = sc.mpc, sc.simulation.substeps
    key = (sc.command.model_dump_json(), sc.filter.model_dump_json(), tuple(sc.vessel.initial_pose), m.dt, S, G)
    if key not in _REFERENCES:
        t = numeric("mpc.dt", "the time grid", lambda: np.arange(G) * (m.dt / (2 * S)))
        eta_com = numeric("command", "the command on the time grid", command_model(sc.command).evaluate, t)
        start = np.asarray(sc.vessel.initial_pose, float) if sc.filter.start == "vessel" else eta_com[0]
        ref = numeric("filter.wn", "the command filter (the reference)", reference.filter_command, t, eta_com,
                      sc.filter.zeta, sc.filter.wn, start, sc.filter.order)
        for a in (t, ref.t, ref.eta_com, ref.eta_bar, ref.eta_bar_dot, ref.nu_bar, ref.eta_bar_ddot, ref.eta_bar_dddot):
            if a is not None:
                a.flags.writeable = False
        if len(_REFERENCES) >= _REFERENCES_SIZE:
            _REFERENCES.pop(next(iter(_REFERENCES)))
        _REFERENCES[key] = (t, ref)
    return _REFERENCES[key]


def _observer(sc: Scenario, disturbance) -> tuple[SampledObserver, np.ndarray, np.ndarray]:
    """The controller's sampled observer, the bound W on the estimation error |d(t) - d_hat_k| (d_hat held over
    each interval) and the compensation bound on |d_hat| (docs/method.md section 5.6)."""
    o = sc.observer
    if o.gains is not None:
        observer = Observer(np.asarray(o.gains.L1, float), np.asarray(o.gains.L2, float),
                            np.asarray(o.initial_estimate, float))
        for name, g in (("L1", observer.L1), ("L2", observer.L2)):
            if np.any(g <= 0):
                raise FieldError(f"observer.gains.{name}", f"the observer is unstable with {name} = {g.tolist()}: "
                                 "its error obeys s^2 + L1 s + L2 = 0 per axis, stable only if L1 > 0 and L2 > 0")
    else:
        observer = Observer.from_bandwidth(o.bandwidth, o.damping, o.initial_estimate)
    rate = disturbance.rate_bound() if o.rate_bound == "auto" else np.broadcast_to(np.asarray(o.rate_bound, float), 3)
    d_axes = disturbance.bound()[0]
    sampled = observer.sampled(sc.mpc.dt)
    quadrature = np.zeros(3)  # assumed exact (docs/method.md section 5.6, assumption A4)
    w_tilde = sampled.error_bound(rate, d_axes + np.abs(sampled.d_hat0) + quadrature, quadrature)
    if not np.all(np.isfinite(w_tilde)):
        raise FieldError(checks.observer_field(sc), f"the observer's poles (L1 = {observer.L1.tolist()}, L2 = {observer.L2.tolist()}) are "
                         f"too slow for mpc.dt = {sc.mpc.dt:g} s: the sampled observer's error bound is not finite "
                         "in floating point; raise its bandwidth")
    compensation = (d_axes + w_tilde if o.compensation_bound == "auto"
                    else np.broadcast_to(np.asarray(o.compensation_bound, float), 3).copy())
    return sampled, w_tilde, compensation


def make_plant(sc: Scenario, Lambda, compensated: bool = False, identify: bool = False) -> Plant:
    """The plant stage: the built-in kinematics, an FMU driven through fmpy, or a system of FMUs on
    libcosim; with plant.velocity_loop, through usvx's velocity loop (identify: M and D may be missing).
    compensated: the law cancels the controller's d_hat (offset_free; the built-in plant builds its graph
    for it, the FMU and system plants take d_hat at each step)."""
    m, S = sc.mpc, sc.simulation.substeps
    if sc.plant.kind == "builtin":
        return BuiltinPlant(Lambda, m.dt, S, compensated)
    run = dict(initial_pose=sc.vessel.initial_pose, Lambda=Lambda, dt=m.dt, substeps=S)
    if sc.plant.kind == "system":
        return SystemPlant(system_options(sc.plant, identify), **run)
    return FmuPlant(fmu_options(sc.plant, identify), **run)


def _shared_options(p, identify: bool) -> dict:
    """The PlantOptions fields of an FMU or system plant section (FmuPlantSpec, SystemPlantSpec)."""
    vl = p.velocity_loop
    loop = None if vl is None else VelocityLoopOptions(velocity_loop_design(vl, identify), vl.forces, vl.velocity)
    return dict(inputs=p.inputs, outputs=p.outputs, extra_outputs=tuple(p.extra_outputs), parameters=p.parameters,
                pose_parameters=p.pose_parameters, fmi_version=p.fmi_version, isolation=p.isolation,
                step_timeout=p.step_timeout, velocity_loop=loop)


def fmu_options(p: FmuPlantSpec, identify: bool = False) -> FmuOptions:
    """plant (kind: fmu) -> FmuOptions."""
    return FmuOptions(fmu=p.fmu, interface=p.interface, me_solver=p.me_solver, me_rtol=p.me_rtol,
                      me_substeps=p.me_substeps, **_shared_options(p, identify))


def system_options(p: SystemPlantSpec, identify: bool = False) -> SystemOptions:
    """plant (kind: system) -> SystemOptions."""
    return SystemOptions(structure=p.structure, fmu_dir=p.fmu_dir, command_delay=p.command_delay,
                         **_shared_options(p, identify))


def velocity_loop_design(vl, identify: bool = False) -> VelocityLoopDesign:
    """plant.velocity_loop -> VelocityLoopDesign; M and D are required unless identify (`usvx identify`
    drives the forces itself and estimates them)."""
    M, D = vl.M, vl.D
    for name, value in (("M", M), ("D", D)):
        if value is None and not identify:
            raise FieldError(f"plant.velocity_loop.{name}", f"missing: the velocity loop's feedforward needs the "
                             f"{'inertia' if name == 'M' else 'damping'} matrix {name} (3x3 or its diagonal); "
                             "`usvx identify SCENARIO` estimates M and D from step responses of the plant")
    M = np.eye(3) if M is None else M
    D = np.zeros(3) if D is None else D
    design = VelocityLoopDesign.from_bandwidth(M, D, vl.bandwidth, vl.integral_time, vl.derivative_time,
                                               vl.force_max, vl.force_frame, vl.velocity_frame, vl.force_rate_max)
    if not identify and np.any(np.diag(design.M) <= 0):
        raise FieldError("plant.velocity_loop.M", f"the diagonal of M must be positive (inertia), got "
                         f"{np.diag(design.M).tolist()}")
    return design


__all__ = ["Experiment", "FieldError", "build", "command_model", "disturbance_model", "make_plant"]
