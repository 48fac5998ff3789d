"""An FMU as the plant (docs/method.md section 6.2): the control law of eq. 27 around an FMU.

A Plant like the built-in one, so the experiment loop does not change. Each sampling interval is
split into `substeps` communication steps of h = dt / substeps: at each communication point t_i the pose is read from the FMU, the law
omega = omega_bar + K(t_i) (e - e_bar(t_i)) (- R(psi_bar(t_i + h/2))^T d_hat, offset-free) is evaluated and
nu = nu_bar(t_i + h/2) + omega is held over the step (the FMU sees piecewise-constant commands; taking the feedforward at the
midpoint keeps the hold second-order accurate in the fast-varying reference). e_bar(t) is propagated by RK4.
The lumped w over a step is estimated from the measured error by central differences:
w = (e_{i+1} - e_i) / h - A e_mid - B omega_i, at the step's midpoint.

The reference-dependent quantities (K, A, B at the points, e_bar*) are computed here per interval
and sent as one usvx.fmi.interval.IntervalRequest; the loop over the communication steps is the
session's `interval` (usvx.fmi.interval.run_interval). With `isolation: process` (the
default) the FMU and that loop run in a child process (usvx.fmi.isolated, one round trip per
sample): a crash, an exit() or a hang (longer than `step_timeout`) of the FMU raises FmuCrash, which ends the run with
its partial result; `isolation: none` calls the FMU in this process. Every failure of the FMU during
the run raises an FmuError naming the FMU file and the simulation time.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ..control.compiled import by_structure
from ..control.evaluate import Evaluator
from ..control.law import cancellation
from ..control.linearization import A_sym, K_sym
from ..control.velocity_loop import VelocityLoopDesign
from ..errors import FieldError
from ..fmi.interval import IntervalRequest
from ..fmi.isolated import FmuError, IsolatedSession
from ..fmi.session import FmuSession, read
from ..fmi.variables import check_mapping
from ..model.vessel import POSE_MAX, rotation, rotation_sym
from . import Interval
from .builtin import nominal_function


def _rows(log: list, n: int, width: int) -> np.ndarray:
    """The first n logged rows as an (n, width) array, NaN where nothing was logged."""
    out = np.full((n, width), np.nan)
    m = min(n, len(log))
    if m:
        out[:m] = np.asarray(log[:m])
    return out


def _reference(Lambda: tuple, dt: float, substeps: int) -> Evaluator:
    """reference_function for numeric calls: compiled where it can be (usvx.control.compiled), through
    its buffers."""
    return Evaluator(by_structure(("usv_fmu_reference", Lambda, dt, substeps),
                                  lambda: reference_function(Lambda, dt, substeps)))


def reference_function(Lambda: tuple, dt: float, substeps: int) -> ca.Function:
    """What an FMU interval's request takes from the reference alone (docs/method.md sections 3 and 6.2),
    as one CasADi Function of (e_bar0 (3), omega_bar (3), nodes (9 x 2S+1, as for
    usvx.plant.builtin.interval_function), d_hat (3, earth frame)), at the S+1 points t_i = i h and the S
    midpoints t_i + h/2 (the odd nodes):
    eta_bar (3 x S+1) at the points; nu_mid (3 x S+1): nu_bar at each step's midpoint, at the end the
    end's; K (9 x S+1): K(t_i) row by row; e_bar (3 x S+1): usvx.plant.builtin.nominal_function; A_mid,
    B_mid (9 x S): A and R(psi_bar) at the midpoints, row by row; comp (3 x S+1): R(psi_bar)^T d_hat
    (control.law.cancellation) where nu_mid is taken."""
    S = substeps
    ebar0, wbar, d_hat = ca.SX.sym("e_bar0", 3), ca.SX.sym("omega_bar", 3), ca.SX.sym("d_hat", 3)
    nodes = ca.SX.sym("nodes", 9, 2 * S + 1)
    held = [min(2 * i + 1, 2 * S) for i in range(S + 1)]
    psi, u, v = (nodes[k, :] for k in (2, 3, 4))

    def rows(M):  # a 3 x 3 matrix as a column of its rows
        return ca.vec(M.T)

    K = ca.horzcat(*[rows(K_sym(Lambda, psi[j], u[j], v[j])) for j in range(0, 2 * S + 1, 2)])
    A_mid = ca.horzcat(*[rows(A_sym(psi[j], u[j], v[j])) for j in range(1, 2 * S, 2)])
    B_mid = ca.horzcat(*[rows(rotation_sym(psi[j])) for j in range(1, 2 * S, 2)])
    comp = ca.horzcat(*[cancellation(rotation_sym(psi[j]), d_hat) for j in held])
    ebar = nominal_function(dt, S)(ebar0, wbar, nodes)
    outs = [nodes[0:3, 0:2 * S + 1:2], nodes[3:6, held], K, ebar, A_mid, B_mid, comp]
    return ca.Function("usv_fmu_reference", [ebar0, wbar, nodes, d_hat], outs,
                       ["e_bar0", "omega_bar", "nodes", "d_hat"],
                       ["eta_bar", "nu_mid", "K", "e_bar", "A_mid", "B_mid", "comp"])


def _init_failed(path: Path, err: Exception) -> str:
    # an FmuError names the FMU and the call already
    return f"initialization failed: {err}" if isinstance(err, FmuError) else f"{path}: initialization failed: {err}"


def _pose_values(pose_parameters, initial_pose) -> dict:
    """plant.pose_parameters {x, y, psi} -> {variable: the initial pose's value}."""
    if not pose_parameters:
        return {}
    return {pose_parameters[k]: float(initial_pose[i]) for i, k in enumerate(("x", "y", "psi"))}


@dataclass(frozen=True)
class VelocityLoopOptions:
    """The velocity loop of a force-driven plant (docs/method.md section 6.4)."""

    design: VelocityLoopDesign  # gains, saturation and frames
    forces: dict  # {X, Y, N} -> the plant's force inputs (N, N, N m)
    velocity: dict  # {u, v, r} -> its velocity outputs (m/s, m/s, rad/s, or earth-frame rates)


@dataclass(frozen=True, kw_only=True)
class PlantOptions:
    """What an FMU plant and a system plant share (the scenario's plant section)."""

    inputs: dict  # {u, v, r} -> input names of the velocity command (unused with a velocity loop)
    outputs: dict  # {x, y, psi} -> output names of the pose (m, m, rad)
    extra_outputs: tuple  # further outputs to log
    parameters: dict  # values set before initialization
    pose_parameters: dict | None  # {x, y, psi} -> parameters that take the initial pose
    fmi_version: str  # 'auto', '1', '2' or '3'
    isolation: str  # 'process' (a child process) or 'none'
    step_timeout: float  # isolation process: s a call may take before the child is killed
    velocity_loop: VelocityLoopOptions | None  # a force-driven plant's loop, or None


@dataclass(frozen=True, kw_only=True)
class FmuOptions(PlantOptions):
    """The options of one FMU (plant.kind: fmu)."""

    fmu: str  # the FMU file
    interface: str  # 'auto', 'cs' or 'me'
    me_solver: str  # Model Exchange: 'cvode' or 'rk4'
    me_rtol: float  # CVode's relative tolerance
    me_substeps: int  # RK4 steps per communication step


class FmuPlant:
    """An FMU plant for one run (a Plant). Raises FieldError before anything runs."""

    label_kind, field = "FMU", "plant.fmu"  # in messages: 'the FMU <path>'; the field of load failures

    def __init__(self, options: FmuOptions, *, initial_pose, Lambda, dt: float, substeps: int):
        """options: the plant section; initial_pose [x m, y m, psi rad]; Lambda: the diagonal of A + B K (1/s);
        the communication step is dt / substeps (s). With isolation 'process' the FMU runs in a child process,
        with a watchdog of step_timeout s per call."""
        o = options
        path = Path(o.fmu)
        self.path = path
        md = read(path)
        if o.fmi_version != "auto" and not md.fmiVersion.startswith(o.fmi_version):
            raise FieldError("plant.fmi_version", f"{path}: the FMU implements FMI {md.fmiVersion}, "
                             f"not FMI {o.fmi_version}")
        values = {**o.parameters, **_pose_values(o.pose_parameters, initial_pose)}
        vl = o.velocity_loop
        interface = check_mapping(md, path, o.interface, o.inputs, o.outputs, o.extra_outputs, values,
                                  vl.forces if vl else None, vl.velocity if vl else None)
        self._map(Lambda, dt, substeps, o.inputs, o.outputs, o.extra_outputs, vl.design if vl else None,
                  vl.forces if vl else None, vl.velocity if vl else None)
        me = dict(me_substeps=o.me_substeps, me_solver=o.me_solver, me_rtol=o.me_rtol)
        try:
            if o.isolation == "process":
                self.session = IsolatedSession(path, md, interface, step_timeout=o.step_timeout, **me)
            else:
                self.session = FmuSession(path, md, interface, **me)
        except FieldError:
            raise
        except FmuError as err:
            raise FieldError("plant.fmu", f"cannot load the FMU: {err}") from None
        except Exception as err:  # fmpy: a missing symbol, a binary that does not load, instantiate failing
            raise FieldError("plant.fmu", f"{path}: cannot load the FMU ({type(err).__name__}: {err})") from None
        self._start(values, initial_pose, self.loop, dt, substeps)

    def _map(self, Lambda, dt, substeps, inputs, outputs, extra_outputs, loop, forces, velocity) -> None:
        """The mapping's variable names and the communication step (after the mapping checks)."""
        self.loop = loop
        self.inputs = [forces[k] for k in ("X", "Y", "N")] if loop else [inputs[k] for k in ("u", "v", "r")]
        self.velocity = [velocity[k] for k in ("u", "v", "r")] if loop else []
        self.outputs = [outputs[k] for k in ("x", "y", "psi")]
        self.extra = list(extra_outputs)
        self.Lambda = np.asarray(Lambda, float)
        self.h = dt / substeps
        self.S = substeps

    @property
    def label(self) -> str:
        return f"the {self.label_kind} {self.path}"

    def _start(self, values: dict, initial_pose, loop, dt: float, substeps: int) -> None:
        """Set the values, initialize self.session, check the pose against initial_pose, start the loop;
        closes the session and raises FieldError if any of it fails."""
        path = self.path
        try:
            self.session.set(values)
            self.session.initialize()
            self.input_refs = self.session.refs(self.inputs)
            self.output_refs = self.session.refs(self.outputs)
            self.extra_refs = extra_refs = self.session.refs(self.extra)
            self.vel_refs = self.session.refs(self.velocity)
            eta0 = self.session.get_real(self.output_refs)
            if not np.allclose(eta0, initial_pose, atol=1e-6):
                raise FieldError("vessel.initial_pose", f"the {self.label_kind} starts at {np.round(eta0, 6).tolist()} but the "
                                 f"scenario at {list(initial_pose)}: set plant.pose_parameters (or the FMU's start "
                                 "values) to match")
            if loop is not None:
                self.session.set_loop(loop.as_dict(), self.vel_refs)
                self._nu0 = loop.body_velocity(self.session.get_real(self.vel_refs), eta0[2])
                self._nu = self._nu0.copy()  # the body velocity at the next sample (forces_interval)
            self._eta = np.asarray(eta0, float)  # the pose at the next sample, read with the last step
            self._extra = self.session.get_real(extra_refs) if self.extra else None
            self._reference = _reference(tuple(float(x) for x in self.Lambda), float(dt), int(substeps))
        except BaseException as err:
            self.session.close()
            if isinstance(err, FieldError) or not isinstance(err, Exception):
                raise
            raise FieldError(self.field, _init_failed(path, err)) from None
        self.extra_log: list[np.ndarray] = []
        self.loop_log: list[np.ndarray] = []  # with a velocity loop: the force at t_k (3) and nu at t_k+1 (3)

    def step(self, eta0, e_bar0, omega_bar, ancillary, nodes, d_hat=None) -> Interval:
        """One sampling interval; eta0 unused (the pose is read from the FMU), d in nodes unused (the FMU
        has its own disturbance). The S communication steps are one IntervalRequest to the session's
        `interval` (in the FMU's process for isolation: process: one round trip per sample). d_hat: the
        offset-free law's estimate, cancelled as R(psi_bar)^T d_hat with psi_bar where the feedforward is
        taken (each step's midpoint, held like it), or None."""
        S, h = self.S, self.h
        wbar = np.asarray(omega_bar, float)
        # everything that depends only on the reference, for the whole interval at once (one compiled call)
        d = np.zeros(3) if d_hat is None else np.asarray(d_hat, float)
        eta_even, nu_mid, K, ebar, A_mid, B_mid, comp = self._reference(np.asarray(e_bar0, float), wbar, nodes, d)
        K, A_mid, B_mid = K.T.reshape(S + 1, 3, 3), A_mid.T.reshape(S, 3, 3), B_mid.T.reshape(S, 3, 3)
        request = IntervalRequest(self.input_refs, self.output_refs, self.extra_refs, eta=self._eta,
                                  eta_bar=eta_even, nu_mid=nu_mid, K=K, e_bar=ebar, omega_bar=wbar,
                                  on=float(ancillary), A_mid=A_mid, B_mid=B_mid, h=h,
                                  comp=None if d_hat is None else comp)
        if self.extra:
            self.extra_log.append(self._extra)
        try:
            reply = self.session.interval(request)
        except FmuError:
            raise
        except FloatingPointError as err:  # in-process: a non-finite pose
            raise FmuError(f"{self.label} {err}") from None
        except Exception as err:  # in-process: fmpy's FMICallException, a ctypes error
            t = self.session.t  # the failing step's start: it advances only after a step succeeded
            raise FmuError(f"{self.label} failed in the step from t = {t:.6g} s to {t + h:.6g} s: "
                           f"{type(err).__name__}: {err}") from None
        far = np.abs(reply.eta) > POSE_MAX  # finite, but beyond any pose usvx takes: the plant diverged
        if far.any():
            axis, i = map(int, np.argwhere(far)[0])
            raise FmuError(f"{self.label} returned {self.outputs[axis]} = {reply.eta[axis, i]:.6g} at t = "
                           f"{self.session.t - (self.S - i) * h:.6g} s, beyond {POSE_MAX:g} (m, rad): the plant diverged")
        self._eta = reply.eta[:, -1].copy()
        if self.loop is not None:
            self.loop_log.append(np.concatenate([reply.tau0, reply.nu_meas]))
        if self.extra:
            self._extra = reply.extra
        return Interval(eta=reply.eta, e_bar=ebar, nu=reply.nu, omega=reply.omega, w=reply.w, held=True)

    def forces_interval(self, command) -> tuple[np.ndarray, np.ndarray]:
        """One sampling interval driven by forces (the ship's dynamic model, docs/method.md section 10): at each
        communication point t_i, command(i, eta_i, nu_i) gives the body-frame force held over [t_i, t_i + h]
        (rotated into the plant's force frame by the measured heading), from the measured pose eta_i and body
        velocity nu_i. One `advance` per step (a round trip each with isolation: process). Returns the pose and
        the body velocity at the S+1 points, (3, S+1) each."""
        S, h, loop = self.S, self.h, self.loop
        if loop is None:
            raise FieldError("controller.model", "the dynamic model drives force inputs: give plant.velocity_loop")
        etas, nus = np.zeros((3, S + 1)), np.zeros((3, S + 1))
        eta, nu = self._eta, self._nu
        step_refs = list(self.output_refs) + list(self.vel_refs)
        if self.extra:
            self.extra_log.append(self._extra)
        for i in range(S):
            etas[:, i], nus[:, i] = eta, nu
            tau = np.asarray(command(i, eta, nu), float)
            if loop.force_frame == "earth":
                tau = rotation(eta[2]) @ tau
            if i == 0:
                self.loop_log.append(np.concatenate([tau, np.zeros(3)]))
            last = i == S - 1
            refs = step_refs + list(self.extra_refs) if last else step_refs
            t = self.session.t
            try:
                y = self.session.advance(self.input_refs, tau, h, refs)
            except FmuError:
                raise
            except Exception as err:  # in-process: fmpy's FMICallException, a ctypes error
                raise FmuError(f"{self.label} failed in the step from t = {t:.6g} s to {t + h:.6g} s: "
                               f"{type(err).__name__}: {err}") from None
            eta = np.asarray(y[:3], float)
            if not np.all(np.isfinite(y)) or np.any(np.abs(eta) > POSE_MAX):
                raise FmuError(f"{self.label} returned a non-finite or diverged pose {eta.tolist()} at t = "
                               f"{self.session.t:.6g} s (beyond {POSE_MAX:g} m, rad: the plant diverged)")
            nu = loop.body_velocity(y[3:6], eta[2])
            if last and self.extra:
                self._extra = np.asarray(y[len(step_refs):], float)
        etas[:, S], nus[:, S] = eta, nu
        self.loop_log[-1][3:] = nu
        self._eta, self._nu = eta.copy(), nu.copy()
        return etas, nus

    def extra_columns(self, n: int) -> dict:
        """Logged extra outputs at the first n samples: {'fmu_<name>': array}; with a velocity loop also
        the force it demanded at each sample (tau_X, tau_Y, tau_N; N, N, N m in its force frame) and the
        measured body velocity (nu_meas_u, _v, _r; m/s, m/s, rad/s)."""
        cols = {}
        if self.extra:
            log = _rows(self.extra_log, n, len(self.extra))
            cols.update({f"fmu_{name}": log[:, i] for i, name in enumerate(self.extra)})
        if self.loop is not None:
            log = _rows(self.loop_log, n, 6)
            cols.update({f"tau_{a}": log[:, i] for i, a in enumerate(("X", "Y", "N"))})
            nu = np.full((n, 3), np.nan)  # the velocity measured at the end of interval k is sample k + 1's
            if n:
                nu[0] = self._nu0
                nu[1:] = log[:-1, 3:]
            cols.update({f"nu_meas_{a}": nu[:, i] for i, a in enumerate(("u", "v", "r"))})
        return cols

    def close(self):
        self.session.close()
