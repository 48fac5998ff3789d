"""A scenario with controller.model: dynamic, built and run (docs/method.md section 10): the ship's
dynamic model as the prediction model, on a plant with force inputs (plant.velocity_loop's variables).

build(sc) -> ShipExperiment: the grid, the third-order reference, the inverse dynamics along it, the
ship MPC, its controller (actuator model, bias observer) and the plant. run(exp) -> RunResult: the
closed loop, one sampling interval at a time; inside it the plant calls the controller's law at every
communication point (usvx.plant.fmu.FmuPlant.forces_interval). The timeseries has the columns of a
kinematic run (the pose, the error, the measured body velocity, w estimated from the pose as in
section 6.3), and the forces: tau_c (commanded, body frame), tau_hat (delivered, the actuator model),
tau_bar (the reference's), b_hat (the bias estimate). z_ratio is the ship tube's: the largest
|x~ - x~_nom|_j / h_j over the nine components.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..control import reference, tube as tube_stage
from ..control.kinds import KINDS
from ..control.linearization import A_matrix, lumped_w
from ..control.ship import ShipReference, ship_reference
from ..control.ship_mpc import BiasObserver, ShipController, ShipMpc, ShipMpcProblem
from ..errors import FieldError, Stopped
from ..model.dynamics import ModelError, ShipModel
from ..model.vessel import rotation
from ..plant import Plant
from ..spec.scenario import Scenario
from .build import make_plant, reference_on_grid, velocity_loop_design
from .checks import numeric
from .columns import COLUMNS
from .run import RunResult, _Interrupt, stop_message, table


@dataclass
class ShipExperiment:
    """A built ship pipeline. The fields that io reads (scenario, tube, problem.dt, P, checks, n_steps) mean
    what they mean for a kinematic Experiment; tube is the e-part of the ship's box (no w bound: inf)."""

    scenario: Scenario
    grid_t: np.ndarray
    ref: reference.Reference
    ship_ref: ShipReference
    tube: tube_stage.TubeDesign
    problem: ShipMpcProblem
    P: np.ndarray
    controller: ShipController
    plant: Plant
    n_steps: int
    checks: list = field(default_factory=list)
    qp_solver: str = "daqp"

    @property
    def substeps(self) -> int:
        return self.scenario.simulation.substeps

    def close(self) -> None:
        self.plant.close()


SHIP_KINDS = ("tube", "offset_free")  # the kinds built on the ship's dynamics: without and with the bias observer


def model_of(sc: Scenario) -> ShipModel:
    """The ShipModel of a scenario: M, D and force_max from plant.velocity_loop, the actuator from dynamics.
    With an earth force frame, the body-frame force limit is the box that fits the earth-frame limits at
    every heading: min(force_max_x, force_max_y) / sqrt(2) on X and Y."""
    vl = sc.plant.velocity_loop if sc.plant.kind != "builtin" else None
    if vl is None:
        raise FieldError("controller.model", "'dynamic' needs a plant with force inputs (plant.velocity_loop: "
                         "the force and velocity variables, M, D and force_max); the built-in plant is kinematic")
    if sc.dynamics is None:
        raise FieldError("dynamics", "missing: controller.model 'dynamic' needs the section dynamics "
                         "(actuator_lag, force_rate_max, weights, tube)")
    design = velocity_loop_design(vl)
    fmax = np.asarray(vl.force_max, float)
    if vl.force_frame == "earth":
        fmax = np.array([min(fmax[0], fmax[1]) / np.sqrt(2)] * 2 + [fmax[2]])
    dy = sc.dynamics
    try:
        return ShipModel.of(design.M, design.D, dy.actuator_lag, fmax, dy.force_rate_max)
    except ModelError as err:
        where = {"M": "plant.velocity_loop.M", "D": "plant.velocity_loop.D", "T": "dynamics.actuator_lag",
                 "force_max": "plant.velocity_loop.force_max", "force_rate_max": "dynamics.force_rate_max"}[err.name]
        raise FieldError(where, str(err)) from None


def build(sc: Scenario, solver: str | None = None, collect: bool = False) -> ShipExperiment:
    """Resolve a controller.model: dynamic scenario. FieldError on the first bad setting (collect is accepted
    for `usvx validate`'s call; the ship build has one check at a time)."""
    c, m, S = sc.constraints, sc.mpc, sc.simulation.substeps
    if sc.controller.kind not in SHIP_KINDS:
        raise FieldError("controller.kind", f"'{sc.controller.kind}' with controller.model 'dynamic': only "
                         f"{' and '.join(repr(k) for k in SHIP_KINDS)} are built on the ship's dynamics")
    if sc.filter.order < 3:
        raise FieldError("filter.order", "controller.model 'dynamic' needs filter.order 3 or 4 (the inverse "
                         "dynamics differentiate the reference's acceleration)")
    if c.velocity_bounds_on != "absolute":
        raise FieldError("constraints.velocity_bounds_on", "controller.model 'dynamic' bounds the body velocity "
                         "itself: use 'absolute'")
    model = model_of(sc)
    n_steps = int(round(sc.simulation.duration / m.dt))
    t, ref = reference_on_grid(sc, (n_steps + m.horizon) * 2 * S + 1)
    sref = numeric("filter.wn", "the inverse dynamics along the reference", ship_reference, model, ref)
    _check_reference(sref, model, t, m.horizon, m.dt)
    dy = sc.dynamics
    problem = ShipMpcProblem.of(model, m.horizon, m.dt, dy.Q, dy.R, c.error_max, c.velocity_min, c.velocity_max,
                                dy.tube, dy.bias_max)
    mpc = numeric("dynamics.Q", "the ship MPC (its LQR gain at rest, from dynamics.Q and dynamics.R)", ShipMpc,
                  problem, solver or m.qp_solver, finite=False)
    observer = None
    if KINDS[sc.controller.kind].observer:  # offset_free: the bias observer, its estimate cancelled by the law
        if dy.observer_bandwidth is None:
            raise FieldError("dynamics.observer_bandwidth", "missing: controller.kind 'offset_free' with "
                             "controller.model 'dynamic' estimates the force bias with this bandwidth (rad/s, a "
                             "number or per axis; 0.3 on the DP ship)")
        observer = BiasObserver(model, np.broadcast_to(np.asarray(dy.observer_bandwidth, float), 3).copy())
    controller = ShipController(mpc, sref, S, observer)
    h = np.asarray(dy.tube[:3], float)
    tube = tube_stage.TubeDesign("box", np.full(3, np.inf), float("inf"), h, h, "dynamics.tube (empirical)")
    x0 = controller.deviation(0, 0, np.asarray(sc.vessel.initial_pose, float), np.zeros(3))  # at rest
    window = sref.window(0, 2 * m.horizon + 1, S)
    plan = mpc.solve(x0, window)
    if plan.status != "ok":
        why = "; ".join(mpc.empty_rows(x0, window)) or "no bound pair is crossed, but no plan meets them all"
        raise FieldError("dynamics.tube", f"the first ship MPC problem is {plan.status}: {why}. The tube "
                         "(dynamics.tube, with the gain's |K| h, from dynamics.Q and dynamics.R) and "
                         "dynamics.bias_max take that room from the force and rate limits: shrink them, or "
                         "lower the gains")
    plant = make_plant(sc, np.full(3, -1.0))  # Lambda: unused by forces_interval
    return ShipExperiment(sc, t, ref, sref, tube, problem, mpc.P0, controller, plant, n_steps, [],
                          mpc.solver)


def _check_reference(sref: ShipReference, model: ShipModel, t: np.ndarray, horizon: int, dt: float) -> None:
    """The reference's forces and force rates within the actuators' limits, else FieldError naming the axis."""
    axes = ("X", "Y", "N")
    for name, values, limit, what in (("force", sref.tau_bar, model.force_max, "force_max"),
                                      ("command", sref.tau_c_bar, model.force_max, "force_max")):
        excess = np.abs(values) / limit
        i, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
        if excess[i, j] > 1:
            raise FieldError("filter.wn", f"the reference needs a {name} of {values[i, j]:.4g} on axis {axes[j]} at "
                             f"t = {t[i]:.4g} s, {excess[i, j]:.3g} times the actuators' {what} ({limit[j]:.4g}): "
                             "slow the command filter (lower filter.wn) or soften the command")
    rate = np.abs(sref.tau_c_bar - sref.tau_bar) / model.T / model.force_rate_max
    i, j = np.unravel_index(int(np.argmax(rate)), rate.shape)
    if rate[i, j] > 1:
        raise FieldError("filter.wn", f"the reference needs a force rate of {rate[i, j] * model.force_rate_max[j]:.4g} "
                         f"per s on axis {axes[j]} at t = {t[i]:.4g} s, {rate[i, j]:.3g} times "
                         f"dynamics.force_rate_max ({model.force_rate_max[j]:.4g}): lower filter.wn")


SHIP_SIGNALS = ("tau_c", "tau_hat", "tau_bar", "b_hat")


def run(exp: ShipExperiment, on_step=None) -> RunResult:
    """The closed loop on the ship's model; the plant is released at the end, on every path. on_step(k), if
    given, after each sample (progress)."""
    sc, S, n, pb = exp.scenario, exp.substeps, exp.n_steps, exp.problem
    ctl, sref, ref = exp.controller, exp.ship_ref, exp.ref
    h = pb.dt / S
    rows = {k: np.full((n + 1, 3), np.nan) for k in tuple(COLUMNS) + SHIP_SIGNALS}
    status, solve_us, cost = [""] * (n + 1), np.full(n + 1, np.nan), np.full(n + 1, np.nan)
    z_sub, w_sub = np.full((n, S + 1), np.nan), np.full((n, S + 1, 3), np.nan)
    z_ratio = np.full(n + 1, np.nan)
    dev_peak = np.full((n, 9), np.nan)  # max |x~ - x~_nom| per component over each interval's points
    plans, error, done, interrupted, stopped_by = [], None, 0, False, None
    eta = np.asarray(sc.vessel.initial_pose, float)
    nu = exp.plant._nu.copy()
    halfwidth = np.where(pb.tube > 0, pb.tube, np.inf)
    t0 = time.perf_counter()
    stop = _Interrupt()
    try:
        for k in range(n):
            if stop.requested:
                raise Stopped(stop.signal)
            g = 2 * S * k
            tau_hat0 = ctl.tau_hat.copy()
            plan = ctl.decide(k, eta, nu)
            dev = []

            def command(i, eta_i, nu_i):
                tau = ctl.command(k, i, eta_i, nu_i, h)
                dev.append(ctl.last_deviation)
                return tau

            etas, nus = exp.plant.forces_interval(command)
            x_end = ctl.deviation(k + 1, 0, etas[:, -1], nus[:, -1])
            dev.append(x_end - ctl.nominal_end)
            size = np.abs(np.asarray(dev))
            dev_peak[k] = size.max(axis=0)
            z = size / halfwidth
            z_sub[k] = np.where(np.isfinite(z), z, 0.0).max(axis=1)
            e_pts = etas.T - ref.eta_bar[g:g + 2 * S + 1:2]
            omega = nus.T - ref.nu_bar[g:g + 2 * S + 1:2]
            odd = np.arange(g + 1, g + 2 * S, 2)
            A_mid = A_matrix(ref.eta_bar[odd, 2], ref.nu_bar[odd, 0], ref.nu_bar[odd, 1])
            B_mid = rotation(ref.eta_bar[odd, 2])
            for i in range(S):
                w_sub[k, i] = lumped_w(e_pts[i], e_pts[i + 1], h, A_mid[i], B_mid[i], omega[i])
            w_sub[k, S] = w_sub[k, S - 1]
            rows["eta"][k], rows["e"][k], rows["nu"][k], rows["omega"][k] = eta, e_pts[0], nu, omega[0]
            rows["e_bar"][k], rows["omega_bar"][k] = ctl.nominal_start[:3], ctl.nominal_start[3:6]
            rows["w"][k] = w_sub[k, 0]
            rows["tau_c"][k], rows["tau_hat"][k], rows["tau_bar"][k] = ctl.first_command, tau_hat0, sref.tau_bar[g]
            rows["b_hat"][k] = np.zeros(3) if ctl.observer is None else ctl.first_b_hat
            status[k] = plan.status if plan.status == "ok" else f"fallback:{plan.status}"
            solve_us[k], cost[k], z_ratio[k] = plan.solve_time_us, plan.cost, z_sub[k, 0]
            if plan.status == "ok":
                x0, u0 = plan.x[0], plan.u[0]
                plans.append((k, plan.cost, pb.dt * float(x0 @ (pb.Q * x0) + u0 @ (pb.R * u0))))
            eta, nu = etas[:, -1], nus[:, -1]
            done = k + 1
            if on_step is not None:
                on_step(done)
    except KeyboardInterrupt as err:
        (stopped_by, error), interrupted = stop_message(err, done * pb.dt), True
    except Exception as err:  # the run never crashes: keep what was computed
        error = f"{type(err).__name__}: {err}"
    finally:
        stop.restore()
    g = done * 2 * S
    rows["eta"][done], rows["e"][done], rows["nu"][done] = eta, eta - ref.eta_bar[g], nu
    rows["tau_hat"][done], rows["tau_bar"][done] = ctl.tau_hat, sref.tau_bar[g]
    status[done] = "end"
    df = table(exp, rows, {"z_ratio": z_ratio, "qp_status": status, "solve_time_us": solve_us, "cost": cost}, done)
    traces = {"z_ratio": z_sub[:done], "w": w_sub[:done], "deviation": dev_peak[:done]}
    return RunResult(df, traces, plans, time.perf_counter() - t0, error,
                     interrupted, stopped_by)


__all__ = ["ShipExperiment", "build", "run"]
