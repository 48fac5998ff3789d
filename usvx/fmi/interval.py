"""The plant interval as one typed message (docs/method.md sections 6.2 and 6.4).

One sampling interval of an FMU or system plant is S communication steps of h = dt / S under the
law of eq. 27 (section 6.2), through the velocity loop of section 6.4 for a force-driven plant. It
is one call on every `Session`: `interval(IntervalRequest) -> IntervalReply`. In this process
(usvx.fmi.session.FmuSession, usvx.fmi.system.SystemSession) it is `run_interval`, shared through
`IntervalRunner`; usvx.fmi.isolated.IsolatedSession sends `request.pack()` to its child process and
reads `IntervalReply.unpack(...)` back. `OPERATIONS` lists the protocol's methods, in one place.

Frames and units: eta, eta_bar, e_bar earth frame (m, m, rad); w earth frame (m/s, m/s, rad/s);
nu, nu_mid, omega, omega_bar body frame (m/s, m/s, rad/s); t, h in s; tau0 in the velocity loop's
force frame (N, N, N m); nu_meas body frame.

Both messages are frozen: their arrays are read-only float64 copies whose shapes are checked at
construction (ValueError), and two messages are equal when every field is, arrays bit for bit.
`pack()` is the flat form of the isolated child's pipe: a header of uint32 counts, the value
references as uint32, then float64 numbers, little-endian; `unpack` raises MessageError unless the
bytes are exactly what their header announces.
"""
from __future__ import annotations

import ctypes
import inspect
import math
import operator
import struct
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Protocol

import numpy as np
from fmpy.fmi1 import FMICallException

from ..control.compiled import c_library
from ..control.law import ancillary as ancillary_law
from ..control.linearization import lumped_w
from ..control.velocity_loop import VelocityLoop, VelocityLoopDesign
from ..errors import Failure

FMU_INTERVAL_C = Path(__file__).parent / "c" / "fmu_interval.c"  # the compiled loop of CompiledInterval
_REQUEST = struct.Struct("<IIII")  # len(in_refs), len(out_refs), len(extra_refs), S
_REPLY = struct.Struct("<III")  # S, len(extra), 1 with a velocity loop (tau0, nu_meas), else 0


class MessageError(Failure, ValueError):
    """Bytes that are not a packed IntervalRequest or IntervalReply (a wrong size for their header)."""


def _request_shapes(S: int) -> dict:
    """The arrays of a request of S communication steps and their shapes, in the order pack writes them."""
    return {"eta": (3,), "omega_bar": (3,), "eta_bar": (3, S + 1), "nu_mid": (3, S + 1), "K": (S + 1, 3, 3),
            "e_bar": (3, S + 1), "A_mid": (S, 3, 3), "B_mid": (S, 3, 3), "comp": (3, S + 1)}


def _reply_shapes(S: int, n_extra: int, loop: bool) -> dict:
    """The arrays of a reply and their shapes, in the order pack writes them."""
    shapes = {"eta": (3, S + 1), "nu": (3, S + 1), "omega": (3, S + 1), "w": (3, S + 1), "extra": (n_extra,)}
    if loop:
        shapes.update(tau0=(3,), nu_meas=(3,))
    return shapes


def _bits(value):
    """A field's value for equality: arrays by shape and float64 bits, floats by their bits."""
    if isinstance(value, np.ndarray):
        return value.shape, value.tobytes()
    if isinstance(value, float):
        return struct.pack("<d", value)
    return value


class _Message:
    """Equality of two messages of one class: every field equal (arrays bit for bit)."""

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(_bits(getattr(self, f.name)) == _bits(getattr(other, f.name)) for f in fields(self))

    __hash__ = None  # the arrays are values, not keys

    def _freeze(self, shapes: dict) -> None:
        """Replace the array fields named in shapes by read-only float64 copies (ValueError on a wrong shape)."""
        for name, shape in shapes.items():
            a = np.array(getattr(self, name), dtype=float, order="C")  # a copy: the caller's array stays its own
            if a.shape != shape:
                raise ValueError(f"{type(self).__name__}.{name} has shape {a.shape}, expected {shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def _scalar(self, name: str, positive: bool = False) -> None:
        x = float(getattr(self, name))
        if not math.isfinite(x) or (positive and x <= 0):
            kind = "a positive finite number" if positive else "a finite number"
            raise ValueError(f"{type(self).__name__}.{name} is {x!r}: it must be {kind}")
        object.__setattr__(self, name, x)


def _refs(cls: str, name: str, refs) -> tuple[int, ...]:
    out = tuple(map(operator.index, refs))
    if out and (min(out) < 0 or max(out) >= 1 << 32):
        bad = [r for r in out if not 0 <= r < 1 << 32]
        raise ValueError(f"{cls}.{name}: {bad} are not value references (0 <= ref < 2**32)")
    return out


def _count(data, header: struct.Struct, what: str) -> tuple:
    if len(data) < header.size:
        raise MessageError(f"a packed interval {what} of {len(data)} bytes: shorter than its {header.size}-byte header")
    return header.unpack_from(data, 0)


def _reals(data, at: int, n_scalars: int, shapes: dict, what: str) -> tuple[list, dict]:
    """The float64 part of a packed message from byte `at`: its leading scalars and its arrays."""
    n = n_scalars + sum(math.prod(s) for s in shapes.values())
    if len(data) != at + 8 * n:
        raise MessageError(f"a packed interval {what} of {len(data)} bytes, but its header announces "
                           f"{at + 8 * n} bytes ({at} of header and value references, {n} float64 numbers)")
    x = np.frombuffer(data, "<f8", count=n, offset=at).astype(float)  # a copy: aligned, native order
    arrays, k = {}, n_scalars
    for name, shape in shapes.items():
        size = math.prod(shape)
        arrays[name] = x[k:k + size].reshape(shape)
        k += size
    return [float(v) for v in x[:n_scalars]], arrays


def _flat(scalars: list, message, shapes: dict) -> bytes:
    parts = [np.asarray(scalars, float)] + [np.ravel(getattr(message, name)) for name in shapes]
    return np.concatenate(parts).astype("<f8").tobytes()


@dataclass(frozen=True, eq=False)
class IntervalRequest(_Message):
    """One sampling interval to run: S >= 1 communication steps of h s from the pose eta at t_0.

    in_refs: the real inputs set at each step (the body velocity u, v, r; with a velocity loop the
    forces X, Y, N); out_refs: the pose x, y, psi read after each step; extra_refs: read after the
    last one. eta_bar, nu_mid, e_bar (3, S+1): the reference pose, the feedforward held from each
    point and the nominal error e_bar* at the points; K (S+1, 3, 3): the ancillary gain there;
    omega_bar (3): the decision; on: 1 applies K (e - e_bar), 0 holds omega_bar; A_mid, B_mid
    (S, 3, 3): the error model at the steps' midpoints; comp (3, S+1): the offset-free law's
    compensation R(psi_bar)^T d_hat subtracted from omega at each point (None: zeros, no compensation).
    """

    in_refs: tuple[int, ...]
    out_refs: tuple[int, ...]
    extra_refs: tuple[int, ...]
    eta: np.ndarray
    eta_bar: np.ndarray
    nu_mid: np.ndarray
    K: np.ndarray
    e_bar: np.ndarray
    omega_bar: np.ndarray
    on: float
    A_mid: np.ndarray
    B_mid: np.ndarray
    h: float
    comp: np.ndarray | None = None

    def __post_init__(self):
        for name in ("in_refs", "out_refs", "extra_refs"):
            object.__setattr__(self, name, _refs("IntervalRequest", name, getattr(self, name)))
        shape = np.shape(self.e_bar)
        if len(shape) != 2 or shape[0] != 3 or shape[1] < 2:
            raise ValueError(f"IntervalRequest.e_bar has shape {shape}, expected (3, S+1) with S >= 1 "
                             "communication steps")
        if self.comp is None:
            object.__setattr__(self, "comp", np.zeros(shape))
        self._freeze(_request_shapes(shape[1] - 1))
        self._scalar("on")
        self._scalar("h", positive=True)

    @property
    def S(self) -> int:
        """The number of communication steps."""
        return self.e_bar.shape[1] - 1

    def pack(self) -> bytes:
        refs = self.in_refs + self.out_refs + self.extra_refs
        head = _REQUEST.pack(len(self.in_refs), len(self.out_refs), len(self.extra_refs), self.S)
        return head + struct.pack(f"<{len(refs)}I", *refs) + _flat([self.h, self.on], self, _request_shapes(self.S))

    @classmethod
    def unpack(cls, data) -> IntervalRequest:
        """The request packed into data (bytes or a memoryview); MessageError if data is not one."""
        ni, no, ne, S = _count(data, _REQUEST, "request")
        n = ni + no + ne
        at = _REQUEST.size + 4 * n
        (h, on), arrays = _reals(data, at, 2, _request_shapes(S), "request")
        refs = struct.unpack_from(f"<{n}I", data, _REQUEST.size)
        return cls(refs[:ni], refs[ni:ni + no], refs[ni + no:], h=h, on=on, **arrays)


@dataclass(frozen=True, eq=False)
class IntervalReply(_Message):
    """What an interval did. t: the session's time after it (s); eta, nu, omega, w (3, S+1) at the
    points (w's last column repeats the one before); extra: the extra_refs after the last step. With
    a velocity loop, tau0: the force held over the first step (3, force frame) and nu_meas: the
    measured body velocity at the interval's end (3); without one, both None."""

    t: float
    eta: np.ndarray
    nu: np.ndarray
    omega: np.ndarray
    w: np.ndarray
    extra: np.ndarray
    tau0: np.ndarray | None = None
    nu_meas: np.ndarray | None = None

    def __post_init__(self):
        shape = np.shape(self.eta)
        if len(shape) != 2 or shape[0] != 3 or shape[1] < 2:
            raise ValueError(f"IntervalReply.eta has shape {shape}, expected (3, S+1) with S >= 1")
        if (self.tau0 is None) != (self.nu_meas is None):
            raise ValueError("IntervalReply: tau0 and nu_meas come together (a velocity loop) or not at all")
        self._freeze(_reply_shapes(shape[1] - 1, np.size(self.extra), self.tau0 is not None))
        self._scalar("t")

    def pack(self) -> bytes:
        S, loop = self.eta.shape[1] - 1, self.tau0 is not None
        shapes = _reply_shapes(S, self.extra.size, loop)
        return _REPLY.pack(S, self.extra.size, int(loop)) + _flat([self.t], self, shapes)

    @classmethod
    def unpack(cls, data) -> IntervalReply:
        """The reply packed into data (bytes or a memoryview); MessageError if data is not one."""
        S, n_extra, loop = _count(data, _REPLY, "reply")
        if loop not in (0, 1):
            raise MessageError(f"a packed interval reply whose velocity-loop flag is {loop}, not 0 or 1")
        (t,), arrays = _reals(data, _REPLY.size, 1, _reply_shapes(S, n_extra, bool(loop)), "reply")
        return cls(t, **arrays)


class Session(Protocol):
    """What usvx.plant.fmu.FmuPlant drives: an FMU or a system of FMUs stepped from t = 0 (s).
    Variables by name or by the integer references `refs` returns; real values as float64."""

    t: float  # the simulation time reached, s

    def set(self, values: dict) -> None:
        """Set variables by name (any FMI type), before or after initialize()."""

    def refs(self, names: list[str]) -> list[int]:
        """The references of the named variables, for set_reals, get_real, advance and requests."""

    def set_reals(self, refs: list[int], values) -> None:
        """Set real inputs by reference."""

    def get_real(self, names) -> np.ndarray:
        """Real values by names or references."""

    def initialize(self) -> None:
        """Enter and leave initialization at t = 0."""

    def step(self, h: float) -> None:
        """Advance by h s."""

    def advance(self, in_refs: list[int], values, h: float, out_refs: list[int]) -> np.ndarray:
        """One communication step: set the real inputs, step by h s, read out_refs."""

    def set_loop(self, design: dict | None, vel_refs: list[int]) -> None:
        """Drive the inputs through usvx's velocity loop (VelocityLoopDesign.as_dict(); None: no loop)."""

    def interval(self, request: IntervalRequest) -> IntervalReply:
        """The S communication steps of one sampling interval (run_interval)."""

    def close(self) -> None:
        """Free the instance (idempotent)."""


OPERATIONS = tuple(name for name, member in vars(Session).items() if inspect.isfunction(member)
                   and not name.startswith("_"))  # the Session methods, in the protocol's order


class IntervalRunner:
    """`set_loop` and `interval` of a session that holds its FMU in this process (FmuSession,
    SystemSession): the velocity loop's state lives with the session, and run_interval drives its
    `advance`, `get_real` and `t`."""

    loop = None  # a usvx.control.velocity_loop.VelocityLoop after set_loop(design)
    compiled = None  # a CompiledInterval: run_interval's loop in C (no velocity loop), or None
    vel_refs: tuple = ()  # the velocity outputs the loop reads at every communication point
    vel0 = np.zeros(0)  # their values at the next interval's start

    def set_loop(self, design: dict | None, vel_refs: list[int]) -> None:
        """Drive force inputs through usvx's velocity loop (usvx.control.velocity_loop): design as
        VelocityLoopDesign.as_dict(), vel_refs the velocity outputs read at every communication point.
        Call after initialize()."""
        self.loop = None if design is None else VelocityLoop(VelocityLoopDesign.from_dict(design))
        self.vel_refs = list(vel_refs)
        self.vel0 = self.get_real(self.vel_refs) if self.vel_refs else np.zeros(0)  # after initialize()

    def interval(self, request: IntervalRequest, progress=None) -> IntervalReply:
        """run_interval on this session."""
        return run_interval(self, request, progress)


def run_interval(session, request: IntervalRequest, progress=None) -> IntervalReply:
    """The S communication steps of one sampling interval under the law of eq. 27 (docs/method.md
    sections 6.2, 6.4, 5.6), on an IntervalRunner: at each point t_i, omega_i = omega_bar + on K_i (e_i -
    e_bar_i) - comp_i with e_i = eta_i - eta_bar_i, the command nu_i = nu_mid_i + omega_i held over [t_i, t_i +
    h] (or, with a velocity loop, the force that loop computes from nu_i and the measured velocity),
    and the lumped disturbance w_i = (e_{i+1} - e_i) / h - A_i (e_i + e_{i+1}) / 2 - B_i omega_i at
    the step's midpoint.

    progress: a 1-element array set to the time of each step before it is taken (usvx.fmi.isolated
    reads it after a crash).
    """
    r = request
    loop = session.loop
    compiled = getattr(session, "compiled", None) if loop is None else None
    if compiled is not None:
        return compiled.run(session, r, progress)
    S, h, eta = r.S, r.h, r.eta
    out = np.zeros((4, 3, S + 1))  # eta, nu, omega, w
    vel_refs = session.vel_refs if loop is not None else []
    step_refs = list(r.out_refs) + list(vel_refs)
    last_refs = step_refs + list(r.extra_refs)
    extra = np.zeros(0)
    tau0 = None
    vel = session.vel0 if loop is not None else None
    for i in range(S + 1):
        e = eta - r.eta_bar[:, i]
        omega = ancillary_law(r.omega_bar, r.K[i], e, r.e_bar[:, i], r.on) - r.comp[:, i]
        nu = r.nu_mid[:, i] + omega
        out[0, :, i], out[1, :, i], out[2, :, i] = eta, nu, omega
        if i == S:
            break
        if progress is not None:
            progress[0] = session.t
        if loop is None:
            values = nu
        else:
            nu_dot = (r.nu_mid[:, i + 1] - r.nu_mid[:, i]) / h
            values = loop.force(nu, nu_dot, loop.body_velocity(vel, eta[2]), eta[2], h)
            if tau0 is None:
                tau0 = values
        y = session.advance(r.in_refs, values, h, last_refs if i == S - 1 else step_refs)
        eta_next = y[:3]
        if loop is not None:
            vel = y[3:3 + len(vel_refs)]
        if i == S - 1:
            extra = y[len(step_refs):]
        if not np.all(np.isfinite(eta_next)):
            raise FloatingPointError(f"returned a non-finite pose {eta_next.tolist()} at t = {session.t:.6g} s")
        e_next = eta_next - r.eta_bar[:, i + 1]
        out[3, :, i] = lumped_w(e, e_next, h, r.A_mid[i], r.B_mid[i], omega)
        eta = eta_next
    out[3, :, S] = out[3, :, S - 1]
    nu_meas = None
    if loop is not None:
        session.vel0 = vel
        nu_meas = loop.body_velocity(vel, eta[2])
    return IntervalReply(session.t, out[0], out[1], out[2], out[3], extra, tau0, nu_meas)


def lumped_w_columns(e: np.ndarray, omega: np.ndarray, h: float, A_mid: np.ndarray, B_mid: np.ndarray) -> np.ndarray:
    """w (3, S+1) of lumped_w at every step at once, from the errors e and omega (3, S+1) at the points
    (earth frame, m/s, m/s, rad/s); the last column repeats the one before, as run_interval's does."""
    E, W = e.T[:, :, None], omega.T[:, :, None]
    w = np.empty_like(e)
    w[:, :-1] = lumped_w(E[:-1], E[1:], h, A_mid, B_mid, W[:-1])[:, :, 0].T
    w[:, -1] = w[:, -2]
    return w


_P = ctypes.c_void_p
_CALLS = ("set", "step", "get")


class CompiledInterval:
    """run_interval without a velocity loop for a Co-Simulation FMU held in this process, its S
    communication steps in one call of usvx/fmi/c/fmu_interval.c (the same law, the same FMI calls in the
    same order; the FMU's functions called through the pointers fmpy loaded). w is lumped_w over all the
    steps at once. The output buffers are kept between intervals (one set per S)."""

    def __init__(self, lib, version: int, component: int, functions: tuple, names: tuple):
        """functions: the addresses of the FMU's set-real, do-step and get-real functions; names: theirs."""
        self.lib, self.version, self.component = lib, version, component
        self.functions, self.names = functions, names
        self._buffers: dict = {}
        self._t, self._fail = np.zeros(1), np.zeros(3, np.intc)
        self._scratch = np.zeros(1)  # the progress of an interval run without a progress array
        self._at = (self._t.ctypes.data, self._scratch.ctypes.data, self._fail.ctypes.data)

    @classmethod
    def of(cls, fmu, version: int, identifier: str) -> "CompiledInterval | None":
        """The compiled loop for fmpy's Co-Simulation instance `fmu` of FMI `version` (1, 2 or 3; FMI 1.0's
        functions carry the model identifier), or None where fmu_interval.c cannot be compiled here or the
        FMU's library does not export the functions under their standard names."""
        lib = c_library(FMU_INTERVAL_C)
        if lib is None:
            return None
        lib.usvx_fmu_interval.argtypes = [ctypes.c_int, _P, _P, _P, _P, ctypes.c_int, ctypes.c_double, ctypes.c_double,
                                          _P, _P, _P, ctypes.c_int, _P, _P, _P, _P]
        lib.usvx_fmu_interval.restype = ctypes.c_int
        names = {1: ("fmi1SetReal", "fmi1DoStep", "fmi1GetReal"), 2: ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal"),
                 3: ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64")}[version]  # as fmpy names them
        symbols = [f"{identifier}_{n.replace('fmi1', 'fmi')}" if version == 1 else n for n in names]
        try:
            functions = tuple(ctypes.cast(getattr(fmu.dll, n), _P).value for n in symbols)
        except AttributeError:  # fmpy found them under other names: its calls, run_interval's loop
            return None
        return cls(lib, version, fmu.component, functions, names)

    def _buffer(self, S: int, n_refs: int) -> tuple:
        """The arrays of an interval of S steps reading n_refs outputs after the last: the request's numbers,
        the references, out and y (fmu_interval.c), with their addresses."""
        key = (S, n_refs)
        if key not in self._buffers:
            arrays = (np.zeros(6 + 21 * (S + 1)), np.zeros(3 + n_refs, np.uint32), np.zeros((3, 3, S + 1)),
                      np.zeros(n_refs))
            self._buffers[key] = arrays, tuple(a.ctypes.data for a in arrays)
        return self._buffers[key]

    def run(self, session, r: IntervalRequest, progress=None) -> IntervalReply:
        """The interval on `session` (its `t` advanced by the steps that succeeded)."""
        S = r.S
        n_last = len(r.out_refs) + len(r.extra_refs)
        (req, refs, out, y), at = self._buffer(S, n_last)
        np.concatenate((r.eta, r.omega_bar, r.eta_bar.ravel(), r.nu_mid.ravel(), r.K.ravel(), r.e_bar.ravel(),
                        r.comp.ravel()), out=req)
        refs[:] = r.in_refs + r.out_refs + r.extra_refs
        self._t[0] = session.t
        f = self.functions
        code = self.lib.usvx_fmu_interval(
            self.version, self.component, f[0], f[1], f[2], S, r.h, r.on, self._at[0],
            self._at[1] if progress is None else progress.ctypes.data, at[1], n_last, at[0], at[2], at[3], self._at[2])
        session.t = float(self._t[0])
        if code == 1:
            raise FMICallException(self.names[self._fail[1]], int(self._fail[2]))
        if code == 2:
            raise FloatingPointError(f"returned a non-finite pose {y[:3].tolist()} at t = {session.t:.6g} s")
        eta, nu, omega = out
        w = lumped_w_columns(eta - r.eta_bar, omega, r.h, r.A_mid, r.B_mid)
        return IntervalReply(session.t, eta, nu, omega, w, y[3:].copy())
