"""Scenario schema: the plain, serializable description of one experiment (each section's meaning:
docs/method.md sections 1-6).

Units are SI throughout: metres, seconds, radians, m/s, rad/s. Poses are
earth-frame ``[x, y, psi]``; velocities are body-frame ``[u, v, r]``.
Defaults are the values of the paper's simulation (Wang, Sun, Yu 2016, section 5)
where the paper gives one. Nothing here computes anything numerical beyond
cheap consistency checks of the description itself.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .loader import LineMap, load_yaml, validate

Vec3 = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)]
PositiveVec3 = Annotated[list[Annotated[float, Field(gt=0, allow_inf_nan=False)]], Field(min_length=3, max_length=3)]
NegativeVec3 = Annotated[list[Annotated[float, Field(lt=0, allow_inf_nan=False)]], Field(min_length=3, max_length=3)]


class Strict(BaseModel):
    """Base: unknown keys are errors, values are validated on assignment too."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------- vessel
class Vessel(Strict):
    """The vessel's initial state."""

    initial_pose: Vec3 = Field(
        default=[0.0, 0.0, 0.0],
        description="Initial pose [x m, y m, psi rad], earth frame.",
    )


# ---------------------------------------------------------------------- constraints
class Constraints(Strict):
    """State set E (on the tracking error e) and input set V (paper eq. 16-17)."""

    error_max: PositiveVec3 = Field(
        default=[2.5, 2.5, 1.2],
        description="Limits |e_x| m, |e_y| m, |e_psi| rad on the tracking error e = eta - eta_bar.",
    )
    velocity_min: Vec3 = Field(
        default=[-1.0, -1.0, -1.0], description="Lower limits on [u m/s, v m/s, r rad/s]."
    )
    velocity_max: Vec3 = Field(
        default=[6.0, 3.0, 1.0], description="Upper limits on [u m/s, v m/s, r rad/s]."
    )
    velocity_bounds_on: Literal["deviation", "absolute"] = Field(
        default="deviation",
        description="'deviation': the limits bound omega = nu - nu_bar (the paper's reading); "
        "'absolute': they bound the body velocity nu itself (a vessel's real limits).",
    )

    @field_validator("velocity_max")
    @classmethod
    def _above_min(cls, v, info):
        lo = info.data.get("velocity_min")
        for i, ax in enumerate("uvr"):
            if lo is not None and not lo[i] < v[i]:
                raise ValueError(f"the limit on {ax} ({v[i]:g}) must be above velocity_min[{i}] = {lo[i]:g}")
        return v

    @field_validator("velocity_bounds_on")
    @classmethod
    def _contains_zero(cls, v, info):
        lo, hi = info.data.get("velocity_min"), info.data.get("velocity_max")
        if v == "deviation" and lo is not None and hi is not None and not max(lo) < 0 < min(hi):
            raise ValueError("with 'deviation' the limits bound omega, so velocity_min must be < 0 < velocity_max "
                             "on every axis (or use 'absolute')")
        return v


# ---------------------------------------------------------------------- disturbance
class NoDisturbance(Strict):
    kind: Literal["none"] = "none"


class Sinusoid(Strict):
    """d_i(t) = amplitude_i sin(frequency_i t + phase_i), earth frame (the paper's w)."""

    kind: Literal["sinusoid"] = "sinusoid"
    amplitude: Vec3 = Field(default=[0.1, 0.1, 0.05], description="Amplitude per axis [m/s, m/s, rad/s].")
    frequency: Vec3 = Field(default=[0.1, 0.1, 0.1], description="Angular frequency per axis, rad/s.")
    phase: Vec3 = Field(default=[0.0, 0.0, 0.0], description="Phase per axis, rad.")


class Current(Strict):
    """Constant current: earth-frame drift [Vc cos beta, Vc sin beta, 0]."""

    kind: Literal["current"] = "current"
    speed: float = Field(ge=0, description="Current speed Vc, m/s.")
    direction: float = Field(default=0.0, description="Direction beta the current flows towards, rad (earth frame).")


class RandomBounded(Strict):
    """Seeded random disturbance, |d_i| <= amplitude_i: uniform values at knots every
    `interval` seconds, linearly interpolated in between."""

    kind: Literal["random"] = "random"
    amplitude: Vec3 = Field(description="Bound per axis [m/s, m/s, rad/s].")
    interval: float = Field(default=1.0, gt=0, description="Time between knots, s.")
    seed: int = Field(default=0, ge=0, description="Seed of the random generator.")


class SumOf(Strict):
    """The sum of several disturbance terms."""

    kind: Literal["sum"] = "sum"
    terms: list[Annotated[Union[NoDisturbance, Sinusoid, Current, RandomBounded], Field(discriminator="kind")]] = Field(
        min_length=1
    )


Disturbance = Annotated[Union[NoDisturbance, Sinusoid, Current, RandomBounded, SumOf], Field(discriminator="kind")]


# -------------------------------------------------------------------------- command
class Setpoint(Strict):
    """Constant set point eta_com."""

    kind: Literal["setpoint"] = "setpoint"
    pose: Vec3 = Field(default=[2.0, 2.0, math.pi / 4], description="[x m, y m, psi rad].")


class ScheduleItem(Strict):
    t: float = Field(ge=0, description="Switching time, s.")
    pose: Vec3 = Field(description="[x m, y m, psi rad] from time t on.")


class Schedule(Strict):
    """Piecewise-constant set points, each from its time t on (the first must start at 0)."""

    kind: Literal["schedule"] = "schedule"
    points: list[ScheduleItem] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self):
        ts = [p.t for p in self.points]
        if ts[0] != 0:
            raise ValueError("points: the first point must have t = 0")
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError("points: times must be strictly increasing")
        return self


class Waypoints(Strict):
    """Straight legs between points at constant speed; heading along each leg."""

    kind: Literal["waypoints"] = "waypoints"
    points: list[Vec2] = Field(
        min_length=2, description="[x m, y m] waypoints, earth frame."
    )
    speed: float = Field(default=1.0, gt=0, description="Speed along the legs, m/s.")

    @model_validator(mode="after")
    def _check(self):
        p = np.asarray(self.points, float)
        if np.any(np.linalg.norm(np.diff(p, axis=0), axis=1) == 0):
            raise ValueError("points: consecutive waypoints must differ")
        return self


class Line(Strict):
    """Straight line from `start` along `heading` at `speed`."""

    kind: Literal["line"] = "line"
    start: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    heading: float = Field(default=0.0, description="Direction of travel, rad.")
    speed: float = Field(default=1.0, gt=0, description="m/s.")


class Circle(Strict):
    """Circle of `radius` about `center` at `speed`; heading tangent to the path."""

    kind: Literal["circle"] = "circle"
    center: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    radius: float = Field(default=5.0, gt=0, description="m.")
    speed: float = Field(default=1.0, gt=0, description="m/s.")
    start_angle: float = Field(default=-math.pi / 2, description="Polar angle of the start point about the center, rad.")
    clockwise: bool = Field(default=False, description="Direction of travel.")


class Lemniscate(Strict):
    """Figure-eight (lemniscate of Gerono): x = a sin(w t), y = a sin(w t) cos(w t), w = 2 pi / period."""

    kind: Literal["lemniscate"] = "lemniscate"
    center: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    size: float = Field(default=5.0, gt=0, description="Half-width a, m.")
    period: float = Field(default=40.0, gt=0, description="Time for one figure-eight, s.")


Command = Annotated[Union[Setpoint, Schedule, Waypoints, Line, Circle, Lemniscate], Field(discriminator="kind")]


# ---------------------------------------------------------------- filter and gains
class Filter(Strict):
    """Second-order command filter per channel (paper eq. 3)."""

    zeta: float = Field(default=0.5, gt=0, description="Damping ratio.")
    wn: float = Field(default=4.0, gt=0, description="Natural frequency, rad/s.")
    start: Literal["vessel", "command"] = Field(
        default="vessel",
        description="Filter initial state: at the vessel's initial pose ('vessel') or at the command's initial value, "
        "both with zero rate.",
    )


Matrix3 = Union[Vec3, Annotated[list[Vec3], Field(min_length=3, max_length=3)]]


def as_matrix(m) -> np.ndarray:
    """A diagonal given as a 3-list, or a full 3x3 nested list, as a 3x3 array."""
    a = np.asarray(m, dtype=float)
    return np.diag(a) if a.ndim == 1 else a


class Gains(Strict):
    """Ancillary feedback and MPC weights (paper section 5)."""

    Lambda: NegativeVec3 = Field(
        default=[-0.5, -0.5, -0.5],
        description="Diagonal of Lambda = A + B K (each < 0), 1/s. The paper's 'K = -0.5 I' read as Lambda = -0.5 I.",
    )
    Q: Matrix3 = Field(default=[1.0, 1.0, 1.0], description="State weight (diagonal or 3x3), positive definite.")
    R: Matrix3 = Field(default=[0.2, 0.2, 0.2], description="Input weight (diagonal or 3x3), positive definite.")
    P: Union[Matrix3, Literal["lyapunov"]] = Field(
        default=[0.5, 0.5, 0.5],
        description="Terminal weight (diagonal or 3x3), or 'lyapunov': computed so that the terminal "
        "conditions (eq. 21-22) hold along the reference.",
    )
    terminal_level: float = Field(default=0.06, gt=0, description="Terminal set E_f = {e : e' P e <= level}.")

    @model_validator(mode="after")
    def _pd(self):
        for name in ("Q", "R") + (("P",) if self.P != "lyapunov" else ()):
            m = as_matrix(getattr(self, name))
            if not np.allclose(m, m.T) or np.linalg.eigvalsh(m).min() <= 0:
                raise ValueError(f"{name} must be symmetric positive definite")
        return self


# ----------------------------------------------------------------------------- tube
class Tube(Strict):
    """Robust invariant tube Omega around the nominal error (Lemma 1, docs/method.md section 4)."""

    shape: Literal["ball", "box"] = Field(
        default="ball",
        description="'ball': Lemma 1 with ||w|| <= w_max; 'box': |z_i| <= w_i_max/|a_ii| with |w_i| <= w_i_max.",
    )
    w_max: Union[Literal["auto"], float, Vec3] = Field(
        default="auto",
        description="Bound on the lumped w: a number (ball: the norm bound; box: the same bound on every axis), "
        "a 3-list (box: per axis [m/s, m/s, rad/s]; ball: its norm is used), or 'auto': the disturbance "
        "model's bound plus a bound on the linearization error along the reference.",
    )
    epsilon: Union[float, None] = Field(
        default=None,
        gt=0,
        description="Ball only: epsilon of Lemma 1, 0 < eps < 2 lambda; default lambda (the smallest tube).",
    )
    auto_margin: float = Field(default=1.1, ge=1.0, description="With w_max: auto, the bound is multiplied by this.")

    @field_validator("w_max")
    @classmethod
    def _pos(cls, v):
        vals = [v] if isinstance(v, float) else (v if isinstance(v, list) else [])
        if any(not math.isfinite(x) or x < 0 for x in vals):
            raise ValueError("w_max must be >= 0")
        return v


# ------------------------------------------------------------------------------ mpc
class Mpc(Strict):
    """Receding-horizon problem and its QP solver."""

    horizon: int = Field(default=20, ge=1, le=400, description="Number of intervals N; T_p = N * dt.")
    dt: float = Field(default=0.1, gt=0, description="Sampling time delta, s.")
    qp_solver: Literal["daqp", "hpipm", "osqp", "qpoases"] = Field(
        default="daqp", description="CasADi conic plugin solving the QP."
    )
    discretization: Literal["exact", "euler"] = Field(
        default="exact",
        description="'exact': zero-order hold on omega_bar with the exact LTV transition over each interval "
        "(Simpson quadrature of the reference); 'euler': A and B frozen at the interval start, forward Euler.",
    )
    nmpc_iterations: int = Field(
        default=2, ge=1, le=50,
        description="controller.kind: nmpc: Gauss-Newton SQP iterations per sample (multiple shooting, one RK4 step "
        "per interval, warm-started from the shifted previous plan; three times as many at a cold start).",
    )


class Controller(Strict):
    kind: Literal["tube", "offset_free", "nominal", "nmpc", "feedback"] = Field(
        default="tube",
        description="'tube': the paper's tube MPC; 'offset_free': the tube MPC with a disturbance observer whose "
        "estimate the ancillary law cancels (section `observer`); 'nominal': the same LTV MPC with e_bar_0 = e, no "
        "tightening, omega_bar held over each interval; 'nmpc': nonlinear MPC of the kinematic model, same cost and "
        "constraints, by SQP (mpc.nmpc_iterations) on mpc.qp_solver; 'feedback': the ancillary law omega = K(t) e alone.",
    )


ObserverVec = Union[Annotated[float, Field(gt=0, allow_inf_nan=False)], PositiveVec3]


class ObserverGains(Strict):
    """Explicit observer gains per earth-frame axis: eta_hat_dot = R nu + d_hat + L1 (eta - eta_hat),
    d_hat_dot = L2 (eta - eta_hat). Stable if and only if L1 > 0 and L2 > 0 on every axis."""

    L1: Vec3 = Field(description="Gain on the pose innovation in eta_hat_dot [1/s].")
    L2: Vec3 = Field(description="Gain on the pose innovation in d_hat_dot [1/s^2].")


class Observer(Strict):
    """The disturbance observer of controller.kind: offset_free (docs/method.md section 5.6)."""

    bandwidth: ObserverVec = Field(default=4.0, description="Observer bandwidth wo, rad/s (a number or per axis): "
                                   "L1 = 2 damping wo, L2 = wo^2.")
    damping: ObserverVec = Field(default=1.0, description="Damping of the observer poles (a number or per axis).")
    gains: Union[ObserverGains, None] = Field(default=None, description="Explicit L1, L2 instead of bandwidth and damping.")
    rate_bound: Union[Literal["auto"], Annotated[float, Field(ge=0, allow_inf_nan=False)], Vec3] = Field(
        default="auto", description="Bound on |d_dot_i| [m/s^2, m/s^2, rad/s^2] the tube is sized for; 'auto': from "
        "the disturbance model (sinusoid a w, current 0, random 2 a / interval).")
    initial_estimate: Vec3 = Field(default=[0.0, 0.0, 0.0], description="d_hat(0) [m/s, m/s, rad/s], earth frame.")
    compensation_bound: Union[Literal["auto"], Annotated[float, Field(ge=0, allow_inf_nan=False)], Vec3] = Field(
        default="auto", description="Bound on |d_hat_i| used to tighten the input set [m/s, m/s, rad/s]; 'auto': the "
        "disturbance bound plus the estimation-error bound.")

    @field_validator("rate_bound", "compensation_bound")
    @classmethod
    def _nonnegative(cls, v):
        if isinstance(v, list) and any(x < 0 for x in v):
            raise ValueError("bounds must be >= 0")
        return v


class Simulation(Strict):
    duration: float = Field(default=20.0, gt=0, le=1e5, description="Simulated time, s.")
    substeps: int = Field(default=10, ge=1, le=1000, description="RK4 steps of the plant per sampling interval.")
    steady_window: float = Field(default=20.0, gt=0, allow_inf_nan=False,
                                 description="The metric steady_error_xy is taken over the last steady_window s "
                                 "(at most the whole run).")


class Plant(Strict):
    """The plant: usvx's built-in kinematics (eq. 1), or an FMU stepped through fmpy at dt / substeps."""

    kind: Literal["builtin", "fmu"] = Field(default="builtin", description="'builtin' (eq. 1) or 'fmu'.")
    fmu: Union[str, None] = Field(default=None, description="FMU file (relative to the scenario file), for kind: fmu.")
    fmi_version: Literal["auto", "2", "3"] = Field(
        default="auto", description="FMI version the FMU must implement ('auto': whichever it has)."
    )
    interface: Literal["auto", "cs", "me"] = Field(
        default="auto", description="'cs' (Co-Simulation), 'me' (Model Exchange, integrated by usvx with me_solver) or 'auto' "
        "(CS if present)."
    )
    inputs: dict[Literal["u", "v", "r"], str] = Field(
        default={"u": "u", "v": "v", "r": "r"}, description="usvx's velocity commands -> FMU input names."
    )
    outputs: dict[Literal["x", "y", "psi"], str] = Field(
        default={"x": "x", "y": "y", "psi": "psi"}, description="usvx's pose measurements -> FMU output names."
    )
    extra_outputs: list[str] = Field(default=[], description="Further FMU outputs to log (columns fmu_<name>).")
    parameters: dict[str, Union[float, int, bool, str]] = Field(
        default={}, description="Parameter and start values set before initialization."
    )
    pose_parameters: Union[dict[Literal["x", "y", "psi"], str], None] = Field(
        default=None, description="FMU parameters that take vessel.initial_pose (e.g. {x: x0, y: y0, psi: psi0})."
    )
    me_solver: Literal["cvode", "rk4"] = Field(
        default="cvode", description="Model Exchange integrator: fmpy's CVode (rtol me_rtol) or RK4 (me_substeps per step)."
    )
    me_rtol: float = Field(default=1e-8, gt=0, lt=1, description="Model Exchange with CVode: relative tolerance.")
    me_substeps: int = Field(default=4, ge=1, le=1000, description="Model Exchange with RK4: steps per communication step.")

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "fmu" and not self.fmu:
            raise ValueError("kind: fmu needs the FMU file in plant.fmu")
        for group, keys in (("inputs", "uvr"), ("outputs", ("x", "y", "psi"))):
            missing = [k for k in keys if k not in getattr(self, group)]
            if missing:
                raise ValueError(f"plant.{group} must map {', '.join(missing)} as well")
        return self


class Output(Strict):
    dir: str = Field(default="runs/{name}", description="Output folder; '{name}' is replaced by the scenario name.")
    csv: bool = Field(default=False, description="Also write timeseries.csv.")
    plots: bool = Field(default=True, description="Draw the figures into DIR/plots.")


class Scenario(Strict):
    """One experiment: vessel, constraints, disturbance, command, filter, gains, tube, MPC, controller."""

    name: str = Field(default="scenario", pattern=r"^[A-Za-z0-9_.-]+$", description="Short name, used in paths.")
    description: str = Field(default="", description="Free text.")
    vessel: Vessel = Vessel()
    constraints: Constraints = Constraints()
    disturbance: Disturbance = Field(default_factory=Sinusoid)
    command: Command = Field(default_factory=Setpoint)
    filter: Filter = Filter()
    gains: Gains = Gains()
    tube: Tube = Tube()
    mpc: Mpc = Mpc()
    controller: Controller = Controller()
    observer: Observer = Observer()
    simulation: Simulation = Simulation()
    plant: Plant = Plant()
    output: Output = Output()

    @model_validator(mode="after")
    def _check(self):
        if self.simulation.duration < self.mpc.dt:
            raise ValueError("simulation.duration must be at least one sampling time mpc.dt")
        n = self.simulation.duration / self.mpc.dt
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise ValueError(f"simulation.duration ({self.simulation.duration:g} s) must be a whole number of "
                             f"sampling times mpc.dt ({self.mpc.dt:g} s)")
        return self


def with_paths_from(sc: Scenario, folder) -> Scenario:
    """Resolve the scenario's relative file paths (plant.fmu) against the scenario file's folder."""
    if sc.plant.fmu and not Path(sc.plant.fmu).is_absolute():
        sc.plant.fmu = str((Path(folder) / sc.plant.fmu).resolve())
    return sc


def load_scenario(path) -> tuple[Scenario, LineMap]:
    """Read, validate and resolve a scenario file; InputError (file, line, field) on bad input."""
    data, lines = load_yaml(path)
    return with_paths_from(validate(path, Scenario, data, lines), Path(path).parent), lines
