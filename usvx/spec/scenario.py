"""Scenario schema: the plain, serializable description of one experiment (each section's meaning:
docs/method.md sections 1-6).

Units are SI throughout: metres, seconds, radians, m/s, rad/s. Poses are
earth-frame ``[x, y, psi]``; velocities are body-frame ``[u, v, r]``.
Defaults are the values of the paper's simulation (Wang, Sun, Yu 2016, section 5)
where the paper gives one. Nothing here computes anything numerical beyond
cheap consistency checks of the description itself.

Every number is finite and never a boolean (YAML's yes/no/true/false are refused where a number
is expected), and lies in a range that cannot overflow the computations (the limits below, also
stated in the fields' descriptions). The sizes the experiment will allocate are checked here
before anything is built: the time grid (MAX_GRID_POINTS) and a random disturbance's knots
(MAX_KNOTS).
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator,
                      model_validator)
from pydantic_core import PydanticCustomError

from ..control.kinds import KINDS, described
from ..errors import FieldError, InputError
from .loader import NAME_PATTERN, LineMap, field_error, load_yaml, validate
from .sweep import SweepFile

# Ranges that keep every computation finite (documented in the fields' descriptions)
POSITION_MAX = 1e8  # |x|, |y|, |psi| of poses, centres, waypoints [m, rad]; also angles [rad]
SPEED_MAX = 1e3  # command speeds, current speed, disturbance amplitudes [m/s, rad/s]
VELOCITY_MAX = 1e8  # |limits| on u, v, r [m/s, rad/s] (the QP's stand-in for no bound is 1e9)
WN_MAX = 1e3  # filter.wn and observer.bandwidth [rad/s]
ZETA_MAX = 1e2  # filter.zeta and observer.damping
LAMBDA_MIN, LAMBDA_MAX = 1e-6, 1e3  # |a_ii| of gains.Lambda [1/s]
WEIGHT_MIN, WEIGHT_MAX = 1e-12, 1e12  # eigenvalues of gains.Q, R, P
WEIGHT_SPREAD = 1e12  # largest over smallest eigenvalue of Q, R and P taken together
MAX_GRID_POINTS = 20_000_000  # fine time grid (about 240 bytes each at build time: 4.8 GB at the limit): (duration / dt + horizon) * 2 substeps + 1 points
MAX_KNOTS = 10_000_000  # knots of a random disturbance: about duration / interval


def _no_bool(value):
    """YAML's true/false/yes/no/on/off are not numbers here (pydantic would take true as 1)."""
    if isinstance(value, bool):
        raise PydanticCustomError("bool_not_number", "expected a number, not a boolean (true/false, yes/no, on/off)")
    return value


def num(**limits):
    """A finite number (an int is taken too, a boolean never) within `limits` (pydantic's gt, ge, lt, le).
    The bool check wraps the constrained type, so the JSON schema keeps minimum / maximum."""
    return Annotated[float, Field(allow_inf_nan=False, **limits), BeforeValidator(_no_bool)]


Float = num()
Int = Annotated[int, BeforeValidator(_no_bool)]


def _vec(n: int, **limits):
    """A list of n finite numbers, each within `limits` (pydantic's gt, ge, lt, le)."""
    return Annotated[list[num(**limits)], Field(min_length=n, max_length=n)]


Vec3 = _vec(3, ge=-POSITION_MAX, le=POSITION_MAX)
Vec2 = _vec(2, ge=-POSITION_MAX, le=POSITION_MAX)
PositiveVec3 = _vec(3, gt=0, le=POSITION_MAX)
NegativeVec3 = _vec(3, lt=0, ge=-LAMBDA_MAX)
SpeedVec3 = _vec(3, ge=-SPEED_MAX, le=SPEED_MAX)
VelocityVec3 = _vec(3, ge=-VELOCITY_MAX, le=VELOCITY_MAX)
Angle = num(ge=-POSITION_MAX, le=POSITION_MAX)
Speed = num(gt=0, le=SPEED_MAX)


class Strict(BaseModel):
    """Base: unknown keys are errors, values are validated on assignment too."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------- vessel
class Vessel(Strict):
    """The vessel's initial state."""

    initial_pose: Vec3 = Field(
        default=[0.0, 0.0, 0.0],
        description="Initial pose [x m, y m, psi rad], earth frame (each within +-1e8).",
    )


# ---------------------------------------------------------------------- constraints
class Constraints(Strict):
    """State set E (on the tracking error e) and input set V (paper eq. 16-17)."""

    error_max: PositiveVec3 = Field(
        default=[2.5, 2.5, 1.2],
        description="Limits |e_x| m, |e_y| m, |e_psi| rad on the tracking error e = eta - eta_bar (each <= 1e8).",
    )
    velocity_min: VelocityVec3 = Field(
        default=[-1.0, -1.0, -1.0], description="Lower limits on [u m/s, v m/s, r rad/s] (each within +-1e8)."
    )
    velocity_max: VelocityVec3 = Field(
        default=[6.0, 3.0, 1.0], description="Upper limits on [u m/s, v m/s, r rad/s] (each within +-1e8)."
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
class NoDisturbanceSpec(Strict):
    kind: Literal["none"] = "none"


class SinusoidSpec(Strict):
    """d_i(t) = amplitude_i sin(frequency_i t + phase_i), earth frame (the paper's w)."""

    kind: Literal["sinusoid"] = "sinusoid"
    amplitude: SpeedVec3 = Field(default=[0.1, 0.1, 0.05],
                                 description="Amplitude per axis [m/s, m/s, rad/s] (each within +-1000).")
    frequency: Vec3 = Field(default=[0.1, 0.1, 0.1], description="Angular frequency per axis, rad/s.")
    phase: Vec3 = Field(default=[0.0, 0.0, 0.0], description="Phase per axis, rad.")


class CurrentSpec(Strict):
    """Constant current: earth-frame drift [Vc cos beta, Vc sin beta, 0]."""

    kind: Literal["current"] = "current"
    speed: Float = Field(ge=0, le=SPEED_MAX, description="Current speed Vc, m/s (0 to 1000).")
    direction: Angle = Field(default=0.0, description="Direction beta the current flows towards, rad (earth frame).")


class RandomBoundedSpec(Strict):
    """Seeded random disturbance, |d_i| <= amplitude_i: uniform values at knots every
    `interval` seconds, linearly interpolated in between."""

    kind: Literal["random"] = "random"
    amplitude: SpeedVec3 = Field(description="Bound per axis [m/s, m/s, rad/s] (each within +-1000).")
    interval: Float = Field(default=1.0, gt=0, description="Time between knots, s (at most 1e7 knots over the run).")
    seed: Int = Field(default=0, ge=0, description="Seed of the random generator.")


class SumOfSpec(Strict):
    """The sum of several disturbance terms."""

    kind: Literal["sum"] = "sum"
    terms: list[Annotated[Union[NoDisturbanceSpec, SinusoidSpec, CurrentSpec, RandomBoundedSpec], Field(discriminator="kind")]] = Field(
        min_length=1
    )


Disturbance = Annotated[Union[NoDisturbanceSpec, SinusoidSpec, CurrentSpec, RandomBoundedSpec, SumOfSpec], Field(discriminator="kind")]


# -------------------------------------------------------------------------- command
class SetpointSpec(Strict):
    """Constant set point eta_com."""

    kind: Literal["setpoint"] = "setpoint"
    pose: Vec3 = Field(default=[2.0, 2.0, math.pi / 4], description="[x m, y m, psi rad].")


class ScheduleItem(Strict):
    t: Float = Field(ge=0, le=POSITION_MAX, description="Switching time, s.")
    pose: Vec3 = Field(description="[x m, y m, psi rad] from time t on.")


class ScheduleSpec(Strict):
    """Piecewise-constant set points, each from its time t on (the first must start at 0)."""

    kind: Literal["schedule"] = "schedule"
    points: list[ScheduleItem] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self):
        ts = [p.t for p in self.points]
        if ts[0] != 0:
            raise field_error("points.0.t", "the first point must have t = 0")
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise field_error("points", "times must be strictly increasing")
        return self


class WaypointsSpec(Strict):
    """Straight legs between points at constant speed; heading along each leg."""

    kind: Literal["waypoints"] = "waypoints"
    points: list[Vec2] = Field(
        min_length=2, description="[x m, y m] waypoints, earth frame."
    )
    speed: Speed = Field(default=1.0, description="Speed along the legs, m/s (at most 1000).")

    @model_validator(mode="after")
    def _check(self):
        p = np.asarray(self.points, float)
        if np.any(np.linalg.norm(np.diff(p, axis=0), axis=1) == 0):
            raise field_error("points", "consecutive waypoints must differ")
        return self


class LineSpec(Strict):
    """Straight line from `start` along `heading` at `speed`."""

    kind: Literal["line"] = "line"
    start: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    heading: Angle = Field(default=0.0, description="Direction of travel, rad.")
    speed: Speed = Field(default=1.0, description="m/s (at most 1000).")


class CircleSpec(Strict):
    """Circle of `radius` about `center` at `speed`; heading tangent to the path."""

    kind: Literal["circle"] = "circle"
    center: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    radius: Float = Field(default=5.0, ge=1e-6, le=POSITION_MAX, description="m (1e-6 to 1e8).")
    speed: Speed = Field(default=1.0, description="m/s (at most 1000).")
    start_angle: Angle = Field(default=-math.pi / 2, description="Polar angle of the start point about the center, rad.")
    clockwise: bool = Field(default=False, description="Direction of travel.")


class LemniscateSpec(Strict):
    """Figure-eight (lemniscate of Gerono): x = a sin(w t), y = a sin(w t) cos(w t), w = 2 pi / period."""

    kind: Literal["lemniscate"] = "lemniscate"
    center: Vec2 = Field(default=[0.0, 0.0], description="[x m, y m].")
    size: Float = Field(default=5.0, gt=0, le=POSITION_MAX, description="Half-width a, m.")
    period: Float = Field(default=40.0, ge=1e-6, le=POSITION_MAX, description="Time for one figure-eight, s (1e-6 to 1e8).")


Command = Annotated[Union[SetpointSpec, ScheduleSpec, WaypointsSpec, LineSpec, CircleSpec, LemniscateSpec], Field(discriminator="kind")]


# ---------------------------------------------------------------- filter and gains
class Filter(Strict):
    """Command filter per channel: second order (paper eq. 3), or third order for the ship's dynamics."""

    zeta: Float = Field(default=0.5, gt=0, le=ZETA_MAX, description="Damping ratio (0 < zeta <= 100).")
    wn: Float = Field(default=4.0, gt=0, le=WN_MAX, description="Natural frequency, rad/s (0 < wn <= 1000).")
    start: Literal["vessel", "command"] = Field(
        default="vessel",
        description="Filter initial state: at the vessel's initial pose ('vessel') or at the command's initial value, "
        "both with zero rate.",
    )
    order: Literal[2, 3, 4] = Field(
        default=2, description="2: the paper's filter; 3 or 4: the same poles and one or two more at -wn (3: a "
        "continuous acceleration and a bounded jerk, the least controller.model 'dynamic' needs; 4: a continuous jerk "
        "that starts at 0, for actuators with a rate limit; docs/method.md section 10.2).")


def _matrix_shape(value):
    """A 3-list or a 3x3 nested list; any other list shape gets one message saying so."""
    if not isinstance(value, list):
        return value  # a number, a string ...: the union's own errors
    if len(value) == 3 and not any(isinstance(v, list) for v in value):
        return value
    if len(value) == 3 and all(isinstance(v, list) and len(v) == 3 for v in value):
        return value
    if value and all(isinstance(v, list) for v in value):
        cols = sorted({len(v) for v in value})
        got = f"a {len(value)}x{cols[0]} nested list" if len(cols) == 1 else "rows of unequal length"
    elif any(isinstance(v, list) for v in value):
        got = "a list mixing numbers and lists"
    else:
        got = f"a {len(value)}-list"
    raise ValueError(f"expected a 3-list (the diagonal) or a 3x3 nested list (the full matrix), got {got}")


def _matrix_kind(value) -> str:
    """Which form a matrix is given in: 'full' (nested lists), 'lyapunov' (a string: gains.P only), else 'diag'."""
    if isinstance(value, list) and value and isinstance(value[0], list):
        return "full"
    return "lyapunov" if isinstance(value, str) else "diag"


_Entry = num(ge=-WEIGHT_MAX, le=WEIGHT_MAX)
_Diag = Annotated[list[_Entry], Field(min_length=3, max_length=3), Tag("diag")]
_Full = Annotated[list[Annotated[list[_Entry], Field(min_length=3, max_length=3)]], Field(min_length=3, max_length=3),
                  Tag("full")]
# one form per value (chosen by its shape): errors come from that form only
Matrix3 = Annotated[Union[_Diag, _Full], Discriminator(lambda v: "full" if _matrix_kind(v) == "full" else "diag"),
                    BeforeValidator(_matrix_shape)]
MatrixOrLyapunov = Annotated[Union[_Diag, _Full, Annotated[Literal["lyapunov"], Tag("lyapunov")]],
                             Discriminator(_matrix_kind), BeforeValidator(_matrix_shape)]


def as_matrix(m) -> np.ndarray:
    """A diagonal given as a 3-list, or a full 3x3 nested list, as a 3x3 array."""
    a = np.asarray(m, dtype=float)
    return np.diag(a) if a.ndim == 1 else a


class Gains(Strict):
    """Ancillary feedback and MPC weights (paper section 5)."""

    Lambda: NegativeVec3 = Field(
        default=[-0.5, -0.5, -0.5],
        description="Diagonal of Lambda = A + B K (each < 0, 1e-6 <= |a_ii| <= 1000), 1/s. The paper's 'K = -0.5 I' "
        "read as Lambda = -0.5 I.",
    )
    Q: Matrix3 = Field(default=[1.0, 1.0, 1.0], description="State weight (diagonal or 3x3), positive definite.")
    R: Matrix3 = Field(default=[0.2, 0.2, 0.2], description="Input weight (diagonal or 3x3), positive definite.")
    P: MatrixOrLyapunov = Field(
        default=[0.5, 0.5, 0.5],
        description="Terminal weight (diagonal or 3x3), or 'lyapunov': computed so that the terminal "
        "conditions (eq. 21-22) hold along the reference. Q, R and P: eigenvalues between 1e-12 and 1e12, "
        "the largest at most 1e12 times the smallest over the three.",
    )
    terminal_level: Float = Field(default=0.06, gt=0, le=POSITION_MAX, description="Terminal set E_f = {e : e' P e <= level}.")

    @field_validator("Lambda")
    @classmethod
    def _not_too_slow(cls, v):
        for i, a in enumerate(v):
            if abs(a) < LAMBDA_MIN:
                raise ValueError(f"Lambda[{i}] = {a:g} is too slow: |a_ii| must be at least {LAMBDA_MIN:g} 1/s "
                                 "(the tube's size grows as 1 / |a_ii|)")
        return v

    @model_validator(mode="after")
    def _pd(self):
        eigs = {}
        for name in ("Q", "R") + (("P",) if self.P != "lyapunov" else ()):
            m = as_matrix(getattr(self, name))
            if not np.allclose(m, m.T) or np.linalg.eigvalsh(m).min() <= 0:
                raise field_error(name, f"{name} must be symmetric positive definite")
            ev = np.linalg.eigvalsh(m)
            if ev.min() < WEIGHT_MIN or ev.max() > WEIGHT_MAX:
                raise field_error(name, f"eigenvalues of {name} from {ev.min():.3g} to {ev.max():.3g}: each must be "
                                  f"between {WEIGHT_MIN:g} and {WEIGHT_MAX:g}")
            eigs[name] = ev
        lo, hi = min(eigs, key=lambda n: eigs[n].min()), max(eigs, key=lambda n: eigs[n].max())
        if eigs[hi].max() > WEIGHT_SPREAD * eigs[lo].min():
            name = lo if abs(math.log10(eigs[lo].min())) >= abs(math.log10(eigs[hi].max())) else hi
            raise field_error(name, f"the weights span eigenvalues from {eigs[lo].min():.3g} ({lo}) to "
                              f"{eigs[hi].max():.3g} ({hi}), more than a factor {WEIGHT_SPREAD:g}, too much for a QP "
                              "solver's accuracy: scale them closer together")
        return self


# ----------------------------------------------------------------------------- tube
class Tube(Strict):
    """Robust invariant tube Omega around the nominal error (Lemma 1, docs/method.md section 4)."""

    shape: Literal["ball", "box"] = Field(
        default="ball",
        description="'ball': Lemma 1 with ||w|| <= w_max; 'box': |z_i| <= w_i_max/|a_ii| with |w_i| <= w_i_max.",
    )
    w_max: Union[Literal["auto"], num(ge=0, le=POSITION_MAX), _vec(3, ge=0, le=POSITION_MAX)] = Field(
        default="auto",
        description="Bound on the lumped w: a number (ball: the norm bound; box: the same bound on every axis), "
        "a 3-list (box: per axis [m/s, m/s, rad/s]; ball: its norm is used), or 'auto': the disturbance "
        "model's bound plus a bound on the linearization error along the reference.",
    )
    epsilon: Union[num(gt=0), None] = Field(
        default=None,
        description="Ball only: epsilon of Lemma 1, 0 < eps < 2 lambda; default lambda (the smallest tube).",
    )
    auto_margin: Float = Field(default=1.1, ge=1.0, le=1e3,
                               description="With w_max: auto, the bound is multiplied by this (1 to 1000).")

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

    horizon: Int = Field(default=20, ge=1, le=400, description="Number of intervals N; T_p = N * dt.")
    dt: Float = Field(default=0.1, gt=0, description="Sampling time delta, s (the run's time grid: at most 2e7 "
                      "points of dt / (2 substeps)).")
    qp_solver: Literal["auto", "daqp", "hpipm", "osqp", "proxqp", "qpoases"] = Field(
        default="auto", description="CasADi conic plugin solving the QP; 'auto': DAQP up to horizon 25, PROXQP "
        "above (the measured crossover, README 'Benchmarks')."
    )
    discretization: Literal["exact", "euler"] = Field(
        default="exact",
        description="'exact': zero-order hold on omega_bar with the exact LTV transition over each interval "
        "(Simpson quadrature of the reference); 'euler': A and B frozen at the interval start, forward Euler.",
    )
    nmpc_iterations: Int = Field(
        default=2, ge=1, le=50,
        description="controller.kind: nmpc: Gauss-Newton SQP iterations per sample (multiple shooting, one RK4 step "
        "per interval, warm-started from the shifted previous plan; three times as many at a cold start).",
    )
    nmpc_scheme: Literal["sqp", "rti"] = Field(
        default="sqp",
        description="controller.kind: nmpc: 'sqp' (mpc.nmpc_iterations Gauss-Newton iterations per sample) or 'rti' "
        "(real-time iteration: one QP per sample on the shifted plan, linearized before the measurement arrives; "
        "docs/method.md section 5.7).",
    )


class ControllerSpec(Strict):
    kind: Literal[tuple(KINDS)] = Field(default="tube", description=described())
    model: Literal["kinematic", "dynamic"] = Field(
        default="kinematic", description="The prediction model: 'kinematic' (the paper's, eq. 1), or 'dynamic' (the "
        "ship's 3-DOF dynamics with its actuators, section `dynamics`, docs/method.md section 10; a plant with force "
        "inputs, plant.velocity_loop, whose M, D, force_max, variables and frames it uses; kind 'tube', or "
        "'offset_free' with the bias observer).")


class DynamicsSpec(Strict):
    """The ship's dynamics as the prediction model (controller.model: dynamic; docs/method.md section 10). M, D,
    force_max, the force and velocity variables and their frames are plant.velocity_loop's."""

    actuator_lag: Union[num(gt=0, le=1e4), _vec(3, gt=0, le=1e4)] = Field(
        description="Time constant T_i of each axis' first-order actuator lag, s (a number or per axis).")
    force_rate_max: _vec(3, gt=0, le=1e15) = Field(
        description="Actuator rate limit |d tau_i / dt| [N/s, N/s, N m/s], body frame.")
    Q: _vec(9, ge=0, le=WEIGHT_MAX) = Field(
        default=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], description="Diagonal state weight on the "
        "deviation [e_x, e_y, e_psi, u, v, r, X, Y, N] (SI units).")
    R: _vec(3, gt=0, le=WEIGHT_MAX) = Field(default=[1.0, 1.0, 1.0], description="Diagonal weight on the "
                                            "commanded-force deviation [X, Y, N].")
    tube: _vec(9, ge=0, le=1e15) = Field(
        default=[0.0] * 9, description="Half-widths of the box tube on the deviation from the nominal plan "
        "[m, m, rad, m/s, m/s, rad/s, N, N, N m]: an empirical bound (given, or calibrated on runs); zeros: none.")
    observer_bandwidth: Union[num(gt=0, le=WN_MAX), _vec(3, gt=0, le=WN_MAX), None] = Field(
        default=None, description="Bandwidth wo (rad/s) of the bias observer per axis (section 10.7), which "
        "controller.kind 'offset_free' runs and 'tube' does not.")
    bias_max: Union[num(ge=0, le=1e15), _vec(3, ge=0, le=1e15)] = Field(
        default=0.0, description="Largest |b_hat_i| the law cancels [N, N, N m]; the force limits reserve it.")


BandwidthVec = Union[num(gt=0, le=WN_MAX), _vec(3, gt=0, le=WN_MAX)]
DampingVec = Union[num(gt=0, le=ZETA_MAX), _vec(3, gt=0, le=ZETA_MAX)]
ObserverBound = Union[Literal["auto"], num(ge=0, le=POSITION_MAX), _vec(3, ge=0, le=POSITION_MAX)]


class ObserverGains(Strict):
    """Explicit observer gains per earth-frame axis: eta_hat_dot = R nu + d_hat + L1 (eta - eta_hat),
    d_hat_dot = L2 (eta - eta_hat). Stable if and only if L1 > 0 and L2 > 0 on every axis."""

    L1: _vec(3, ge=-1e6, le=1e6) = Field(description="Gain on the pose innovation in eta_hat_dot [1/s] (each within +-1e6).")
    L2: _vec(3, ge=-1e6, le=1e6) = Field(description="Gain on the pose innovation in d_hat_dot [1/s^2] (each within +-1e6).")


class ObserverSpec(Strict):
    """The disturbance observer of controller.kind: offset_free (docs/method.md section 5.6)."""

    bandwidth: BandwidthVec = Field(default=4.0, description="Observer bandwidth wo, rad/s (a number or per axis, "
                                    "each 0 < wo <= 1000): L1 = 2 damping wo, L2 = wo^2.")
    damping: DampingVec = Field(default=1.0, description="Damping of the observer poles (a number or per axis, "
                                "each 0 < damping <= 100).")
    gains: Union[ObserverGains, None] = Field(default=None, description="Explicit L1, L2 instead of bandwidth and damping.")
    rate_bound: ObserverBound = Field(
        default="auto", description="Bound on |d_dot_i| [m/s^2, m/s^2, rad/s^2] the tube is sized for; 'auto': from "
        "the disturbance model (sinusoid a w, current 0, random 2 a / interval).")
    initial_estimate: SpeedVec3 = Field(default=[0.0, 0.0, 0.0],
                                        description="d_hat(0) [m/s, m/s, rad/s], earth frame (each within +-1000).")
    compensation_bound: ObserverBound = Field(
        default="auto", description="Bound on |d_hat_i| used to tighten the input set [m/s, m/s, rad/s]; 'auto': the "
        "disturbance bound plus the estimation-error bound.")

    @field_validator("rate_bound", "compensation_bound")
    @classmethod
    def _nonnegative(cls, v):
        if isinstance(v, list) and any(x < 0 for x in v):
            raise ValueError("bounds must be >= 0")
        return v


class Simulation(Strict):
    duration: Float = Field(default=20.0, gt=0, le=1e5, description="Simulated time, s.")
    substeps: Int = Field(default=10, ge=1, le=1000, description="RK4 steps of the plant per sampling interval.")
    steady_window: Float = Field(default=20.0, gt=0,
                                 description="The metric steady_error_xy is taken over the last steady_window s "
                                 "(at most the whole run).")


MatrixOrDiag3 = Union[_vec(3, ge=-1e15, le=1e15), Annotated[list[_vec(3, ge=-1e15, le=1e15)], Field(min_length=3, max_length=3)]]
GainVec = Union[num(ge=0, le=1e6), _vec(3, ge=0, le=1e6)]


class Identify(Strict):
    """Step experiments of `usvx identify` (docs/method.md section 6.4): one force step per axis."""

    amplitude: _vec(3, gt=0, le=1e12) = Field(description="Step force per axis [N, N, N m] (body frame), each > 0.")
    duration: num(gt=0, le=1e5) = Field(default=60.0, description="Length of each step experiment, s.")
    max_fit_error: num(gt=0, le=100) = Field(
        default=0.1, description="Fit error (relative RMS residual) per axis above which `usvx identify` warns "
        "(and with --strict exits 2): the linear model does not describe that axis.")
    max_condition: num(ge=1, le=1e7) = Field(
        default=1e4, description="Condition number of the scaled regressors above which `usvx identify` warns "
        "(above 1e7 it refuses the fit).")


class VelocityLoopSpec(Strict):
    """usvx's velocity loop for a force-driven plant (docs/method.md section 6.4): the MPC's velocity command
    nu_c becomes a force tau = M nu_c_dot + D nu_c + Kp e + Ki int(e) + Kd e_dot, e = nu_c - nu, saturated at
    force_max with anti-windup (the integrator is frozen while it would push further into saturation)."""

    forces: dict[Literal["X", "Y", "N"], str] = Field(
        description="The plant's force inputs: surge X, sway Y (N) and yaw moment N (N m) -> input names.")
    force_frame: Literal["body", "earth"] = Field(
        default="body", description="Frame of the force inputs: 'body' [X, Y, N] or 'earth' [north/x, east/y, N].")
    velocity: dict[Literal["u", "v", "r"], str] = Field(
        description="The plant's velocity outputs -> output names (body velocities u, v, r, or with "
        "velocity_frame: earth the earth-frame rates x_dot, y_dot, psi_dot).")
    velocity_frame: Literal["body", "earth"] = Field(
        default="body", description="'body': the outputs are u, v, r; 'earth': they are x_dot, y_dot, psi_dot.")
    M: Union[MatrixOrDiag3, None] = Field(
        default=None, description="Inertia matrix incl. added mass (3x3, or its diagonal) [kg, kg, kg m^2]; "
        "`usvx identify` estimates it.")
    D: Union[MatrixOrDiag3, None] = Field(
        default=None, description="Linear damping matrix (3x3, or its diagonal) [kg/s, kg/s, kg m^2/s]; "
        "`usvx identify` estimates it.")
    bandwidth: GainVec = Field(default=1.0, description="Velocity-loop bandwidth wb per axis, rad/s: Kp = M_ii wb "
                               "(a number or per axis, 0 to 1e6).")
    integral_time: Union[num(gt=0, le=1e6), _vec(3, gt=0, le=1e6), None] = Field(
        default=None, description="Integral time Ti per axis, s: Ki = Kp / Ti; null: no integral action (P).")
    derivative_time: GainVec = Field(default=0.0, description="Derivative time Td per axis, s: Kd = Kp Td (0: PI).")
    force_max: _vec(3, gt=0, le=1e15) = Field(description="Saturation |tau_i| <= force_max_i [N, N, N m], in "
                                              "force_frame.")
    force_rate_max: Union[_vec(3, gt=0, le=1e15), None] = Field(
        default=None, description="Slew limit |d tau_i / dt| <= force_rate_max_i [N/s, N/s, N m/s], in force_frame "
        "(the rate a thrust allocation realises force changes at); null: none.")
    identify: Union[Identify, None] = Field(default=None, description="Step experiments for `usvx identify`.")
    realised_forces: Union[dict[Literal["X", "Y", "N"], str], None] = Field(
        default=None, description="The plant's outputs of the force it realised (force_frame; e.g. a thrust "
        "allocation's): X, Y, N -> output names, each also in plant.extra_outputs; plotted against the demand.")


class _MappedPlantSpec(Strict):
    """What an FMU plant and a system plant share: the mapping of usvx's signals to the plant's variables,
    its parameters, the FMI version and the isolation (docs/method.md sections 6.2-6.5)."""

    kind: Literal["fmu", "system"]  # each kind's own Literal below; declared here to come first
    velocity_loop: Union[VelocityLoopSpec, None] = Field(
        default=None, description="For a plant whose inputs are forces: usvx's velocity loop turns the velocity "
        "command into forces (plant.inputs is then unused).")
    fmi_version: Literal["auto", "1", "2", "3"] = Field(
        default="auto", description="FMI version the FMU must implement: '1' (1.0), '2' (2.0), '3' (3.x) or 'auto' "
        "(whichever it has; usvx runs all three)."
    )
    inputs: dict[Literal["u", "v", "r"], str] = Field(
        default={"u": "u", "v": "v", "r": "r"}, description="usvx's velocity commands -> FMU input names."
    )
    outputs: dict[Literal["x", "y", "psi"], str] = Field(
        default={"x": "x", "y": "y", "psi": "psi"}, description="usvx's pose measurements -> FMU output names."
    )
    extra_outputs: list[str] = Field(default=[], description="Further FMU outputs to log (columns fmu_<name>).")
    true_pose: Union[dict[Literal["x", "y", "psi"], str], None] = Field(
        default=None, description="Where plant.outputs are an estimate (an observer's): the outputs of the true "
        "pose, x, y, psi -> output names, each also in extra_outputs; plotted beside the estimate.")
    parameters: dict[str, Union[float, int, bool, str]] = Field(
        default={}, description="Parameter and start values set before initialization."
    )
    pose_parameters: Union[dict[Literal["x", "y", "psi"], str], None] = Field(
        default=None, description="FMU parameters that take vessel.initial_pose (e.g. {x: x0, y: y0, psi: psi0})."
    )
    isolation: Literal["process", "none"] = Field(
        default="process", description="'process': the FMU (or the system's libcosim execution) runs in a child "
        "process, so a crash, an exit() or a hang of an FMU ends the run with its partial results (exit 1); 'none': "
        "in usvx's own process (a little faster)."
    )
    step_timeout: float = Field(
        default=30.0, gt=0, le=86400, allow_inf_nan=False, strict=True,
        description="isolation: process: seconds an FMU call (a communication step, initialization) may take "
        "before the child process is killed and the run ends (loading the FMU may take at least 120 s)."
    )

    @model_validator(mode="after")
    def _check_mapping(self):
        if self.velocity_loop is not None:
            for group, keys in (("forces", ("X", "Y", "N")), ("velocity", "uvr")):
                missing = [k for k in keys if k not in getattr(self.velocity_loop, group)]
                if missing:
                    raise field_error(f"velocity_loop.{group}", f"must map {', '.join(missing)} as well")
        logged = [("true_pose", self.true_pose, ("x", "y", "psi"))]
        if self.velocity_loop is not None:
            logged.append(("velocity_loop.realised_forces", self.velocity_loop.realised_forces, ("X", "Y", "N")))
        for group, names, keys in logged:
            if names is None:
                continue
            missing = [k for k in keys if k not in names]
            if missing:
                raise field_error(group, f"must map {', '.join(missing)} as well")
            unlogged = [n for n in names.values() if n not in self.extra_outputs]
            if unlogged:
                raise field_error(group, f"{', '.join(map(repr, unlogged))} must also be in plant.extra_outputs "
                                  "(to be logged)")
        for group, keys in (("inputs", "uvr"), ("outputs", ("x", "y", "psi"))):
            missing = [k for k in keys if k not in getattr(self, group)]
            if missing:
                raise ValueError(f"plant.{group} must map {', '.join(missing)} as well")
        return self


class BuiltinPlantSpec(Strict):
    """usvx's built-in kinematics (eq. 1, docs/method.md section 6.1): nothing to set."""

    kind: Literal["builtin"] = Field(default="builtin", description="'builtin' (eq. 1), 'fmu' (one FMU, fmpy) or "
                                     "'system' (an OspSystemStructure.xml run by libcosim; variables are named "
                                     "'instance.variable').")

    @model_validator(mode="before")
    @classmethod
    def _no_velocity_loop(cls, data):
        if isinstance(data, dict) and data.get("velocity_loop") is not None:
            raise field_error("velocity_loop", "the built-in plant takes velocities (eq. 1): a velocity loop "
                              "needs a force-driven plant (kind: fmu or system)")
        return data


class FmuPlantSpec(_MappedPlantSpec):
    """One FMU stepped through fmpy at dt / substeps (docs/method.md section 6.2)."""

    kind: Literal["fmu"]
    fmu: Union[str, None] = Field(default=None, description="FMU file (relative to the scenario file), for kind: fmu.")
    interface: Literal["auto", "cs", "me"] = Field(
        default="auto", description="'cs' (Co-Simulation), 'me' (Model Exchange, integrated by usvx with me_solver) or 'auto' "
        "(CS if present). An FMI 1.0 FMU has one of the two (CS and ME are separate archives)."
    )
    me_solver: Literal["cvode", "rk4"] = Field(
        default="cvode", description="Model Exchange integrator: fmpy's CVode (rtol me_rtol) or RK4 (me_substeps per step)."
    )
    me_rtol: float = Field(default=1e-8, gt=0, lt=1, description="Model Exchange with CVode: relative tolerance.")
    me_substeps: int = Field(default=4, ge=1, le=1000, description="Model Exchange with RK4: steps per communication step.")

    @model_validator(mode="after")
    def _check(self):
        if not self.fmu:
            raise ValueError("kind: fmu needs the FMU file in plant.fmu")
        return self


class SystemPlantSpec(_MappedPlantSpec):
    """A system of FMUs (an OSP system structure) stepped by libcosim (docs/method.md section 6.5)."""

    kind: Literal["system"]
    structure: Union[str, None] = Field(
        default=None, description="kind: system: the OspSystemStructure.xml file or the SSP 1.0 archive (.ssp), "
        "relative to the scenario file.")
    fmu_dir: Union[str, None] = Field(
        default=None, description="kind: system: the folder the structure's FMU sources are found in (instead of the "
        "structure's own folder); relative to the scenario file; ${NAME} takes the environment variable NAME, ${NAME:-default} falls back to default.")
    interface: Literal["auto", "cs"] = Field(
        default="auto", description="libcosim runs the system's FMUs as Co-Simulation slaves: 'auto' or 'cs'.")
    command_delay: Literal["none", "one_step"] = Field(
        default="none", description="'one_step': the command computed at each communication point t_i (eq. 27, "
        "or the velocity loop's force) is applied from t_i+1 on, as a Jacobi master (libcosim, ecos) running "
        "usvx's exported controller FMU applies it (docs/method.md section 7.3); 'none': from t_i, usvx's own loop.")

    @field_validator("interface", mode="before")
    @classmethod
    def _co_simulation(cls, v):
        if v == "me":
            raise ValueError("libcosim runs the FMUs of a system as Co-Simulation slaves: use plant.interface: auto "
                             "or cs")
        return v

    @model_validator(mode="after")
    def _check(self):
        if not self.structure:
            raise ValueError("kind: system needs the system structure file in plant.structure")
        return self


def _builtin_by_default(data):
    """A plant section without `kind` is the built-in plant (kind's default)."""
    return {**data, "kind": "builtin"} if isinstance(data, dict) and "kind" not in data else data


# The plant: usvx's built-in kinematics (eq. 1), an FMU stepped through fmpy at dt / substeps, or a system of
# FMUs (an OSP system structure) stepped by libcosim; chosen by `kind` (default 'builtin').
PlantSpec = Annotated[Union[BuiltinPlantSpec, FmuPlantSpec, SystemPlantSpec], Field(discriminator="kind"),
                      BeforeValidator(_builtin_by_default)]


class CalibrationSpec(Strict):
    """The runs of `usvx calibrate` (docs/method.md section 4.5): the scenario over seeds, drawn fields and axes
    (the form of a sweep file's repeat, seed, random, axes and combine), on its own plant."""

    repeat: Int = Field(default=1, ge=1, le=10000, description="Runs per axis combination, with seeds seed, seed+1, "
                        "... (written into every 'seed' field and used to draw the random fields).")
    seed: Int = Field(default=0, ge=0, lt=2**63, description="First seed; verify on other seeds.")
    random: dict[str, Any] = Field(default_factory=dict, description="Fields drawn per run: {path: {uniform: [low, "
                                   "high]}}, as in a sweep file.")
    axes: dict[str, Any] = Field(default_factory=dict, description="Dotted field path -> values (e.g. command: "
                                 "[{kind: ...}, ...]), as in a sweep file.")
    combine: Literal["product", "zip"] = "product"
    margin: num(ge=1, le=100) = Field(default=1.2, description="The calibrated bound is the largest w seen times "
                                      "this (1 to 100).")
    rounds: Int = Field(default=3, ge=1, le=20, description="Re-run with the calibrated tube until the largest w "
                        "seen is within the bound, at most this many rounds.")

    @model_validator(mode="after")
    def _check(self):
        try:
            SweepFile.model_validate({"base": "scenario", "repeat": max(self.repeat, 2) if not (self.axes or self.random)
                                      else self.repeat, "seed": self.seed, "random": self.random, "axes": self.axes,
                                      "combine": self.combine})
        except ValidationError as err:
            e = err.errors()[0]
            raise field_error(".".join(str(x) for x in e["loc"]), e["msg"]) from None
        return self


class Output(Strict):
    dir: str = Field(default="runs/{name}", description="Output folder; '{name}' is replaced by the scenario name.")
    csv: bool = Field(default=False, description="Also write timeseries.csv.")
    plots: bool = Field(default=True, description="Draw the figures into DIR/plots.")



def _random_terms(spec, field: str):
    """(dotted field, term) of every random term of a disturbance section."""
    if spec.kind == "random":
        yield field, spec
    elif spec.kind == "sum":
        for i, term in enumerate(spec.terms):
            yield from _random_terms(term, f"{field}.terms.{i}")


class Scenario(Strict):
    """One experiment: vessel, constraints, disturbance, command, filter, gains, tube, MPC, controller."""

    name: str = Field(default="scenario", max_length=100, json_schema_extra={"pattern": NAME_PATTERN},
                      description="Short name, used in paths: letters, digits, '_', '-' and '.', not first "
                      "(so never '.' or '..'), at most 100 characters.")
    description: str = Field(default="", description="Free text.")
    vessel: Vessel = Vessel()
    constraints: Constraints = Constraints()
    disturbance: Disturbance = Field(default_factory=SinusoidSpec)
    command: Command = Field(default_factory=SetpointSpec)
    filter: Filter = Filter()
    gains: Gains = Gains()
    tube: Tube = Tube()
    mpc: Mpc = Mpc()
    controller: ControllerSpec = ControllerSpec()
    dynamics: Union[DynamicsSpec, None] = Field(default=None, description="The ship's dynamics, for "
                                                "controller.model: dynamic (docs/method.md section 10).")
    observer: ObserverSpec = ObserverSpec()
    simulation: Simulation = Simulation()
    plant: PlantSpec = Field(default_factory=BuiltinPlantSpec)
    calibration: Union[CalibrationSpec, None] = Field(default=None, description="The runs `usvx calibrate` sizes the "
                                                   "tube from (docs/method.md section 4.5).")
    output: Output = Output()

    @field_validator("name")
    @classmethod
    def _folder_name(cls, v):
        if not re.fullmatch(NAME_PATTERN, v):
            raise ValueError("the name becomes a folder name (output.dir runs/{name}): use letters, digits, '_', "
                             "'-' and '.', not '.' first (so never '.' or '..') and no '/'")
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.simulation.duration < self.mpc.dt:
            raise field_error("simulation.duration", f"must be at least one sampling time mpc.dt "
                              f"({self.simulation.duration:g} s < {self.mpc.dt:g} s)")
        duration, dt, S, N = self.simulation.duration, self.mpc.dt, self.simulation.substeps, self.mpc.horizon
        points = (duration / dt + N) * 2 * S + 1  # the fine grid build() allocates (float: no overflow)
        if points > MAX_GRID_POINTS:
            raise field_error("mpc.dt", f"the run's time grid would have {points:.3g} points ((simulation.duration "
                              f"{duration:g} s / mpc.dt {dt:g} s + mpc.horizon {N}) x 2 x simulation.substeps {S}), "
                              f"more than the limit {MAX_GRID_POINTS:.0e}: raise mpc.dt, or shorten simulation.duration "
                              "or lower simulation.substeps")
        t_end = (duration / dt + N) * dt
        for field, term in _random_terms(self.disturbance, "disturbance"):
            knots = t_end / term.interval + 2
            if knots > MAX_KNOTS:
                raise field_error(f"{field}.interval", f"the random disturbance would have {knots:.3g} knots "
                                  f"({t_end:g} s of reference / interval {term.interval:g} s), more than the limit "
                                  f"{MAX_KNOTS:.0e}: raise the interval")
        n = self.simulation.duration / self.mpc.dt
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise field_error("simulation.duration", f"simulation.duration ({self.simulation.duration:g} s) must be "
                              f"a whole number of sampling times mpc.dt ({self.mpc.dt:g} s)")
        return self


def with_paths_from(sc: Scenario, folder) -> Scenario:
    """Resolve the scenario's relative file paths (plant.fmu, plant.structure, plant.fmu_dir) against the
    scenario file's folder; plant.fmu_dir's ${NAME} takes the environment variable NAME."""
    for name in ("fmu", "structure", "fmu_dir"):
        value = getattr(sc.plant, name, None)  # only the plant kinds that have the field
        if not value:
            continue
        if name == "fmu_dir":
            value = _expand(value)
        if not Path(value).is_absolute():
            value = str((Path(folder) / value).resolve())
        setattr(sc.plant, name, value)
    return sc


def _expand(value: str) -> str:
    """${NAME} -> the environment variable NAME (FieldError naming plant.fmu_dir if it is not set);
    ${NAME:-default} -> NAME if set and not empty, else default."""
    def sub(m):
        name, default = m.group(1), m.group(3)
        if os.environ.get(name):
            return os.environ[name]
        if default is not None:
            return default
        raise FieldError("plant.fmu_dir", f"{value}: the environment variable {name} is not set")

    return re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(:-([^}]*))?\}", sub, value)


def load_scenario(path, edit=None, origin=None) -> tuple[Scenario, LineMap]:
    """Read, validate and resolve a scenario file; InputError (file, line, field) on bad input.
    edit(data), if given, changes the file's data before validation (the CLI's --set), and
    origin(loc) names where such a changed value came from (loader.validate)."""
    data, lines = load_yaml(path)
    if edit is not None:
        edit(data)
    try:
        return with_paths_from(validate(path, Scenario, data, lines, origin=origin), Path(path).parent), lines
    except FieldError as err:  # a path that cannot be resolved (plant.fmu_dir's ${NAME})
        line = lines.line(tuple(err.field.split(".")))
        raise InputError(f"{path}{':' + str(line) if line else ''}: {err.field}: {err}") from None
