"""The plant interval as one message (usvx.fmi.interval; docs/method.md sections 6.2 and 6.4).

- unpack(pack(x)) == x for every field of IntervalRequest and IntervalReply, the velocity loop's
  columns included (Hypothesis, derandomized by the `ci` profile of conftest.py), and bytes that
  are not a message raise MessageError;
- FakeSession, a Session in this process without an FMU (a point vessel), drives the tests of
  run_interval, of the isolated child's dispatch (usvx.fmi.isolated._serve_interval, _serve_call)
  and of FmuPlant.step, in this process and through the child's encoding (as `isolation: process`
  runs it, without the process): both give the same numbers, bit for bit;
- every session class has every operation of the protocol, with its parameters.
"""
from __future__ import annotations

import inspect
import math
import pickle
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from usvx.control.velocity_loop import VelocityLoopDesign
from usvx.fmi import isolated
from usvx.fmi.interval import (OPERATIONS, IntervalReply, IntervalRequest, IntervalRunner, MessageError, Session,
                               run_interval)
from usvx.fmi.isolated import CALLS, IsolatedSession
from usvx.fmi.session import FmuSession
from usvx.fmi.system import SystemSession
from usvx.model.vessel import rotation
from usvx.plant.fmu import FmuPlant

NAMES = ("x", "y", "psi", "u", "v", "r", "X", "Y", "N", "speed")
M, D = np.array([25.8, 33.8, 2.76]), np.array([0.7225, 0.8612, 1.9])  # the fake's M nu_dot + D nu = tau


class FakeSession(IntervalRunner):
    """A Session without an FMU: a point vessel, eta_dot = R(psi) nu by explicit Euler over each step.
    Its inputs are the body velocity u, v, r, or with forces=True the body forces X, Y, N of
    M nu_dot + D nu = tau (diagonal; nu then an output); `speed` = |(u, v)| an extra output."""

    def __init__(self, pose=(0.0, 0.0, 0.0), forces: bool = False):
        self.values = dict.fromkeys(NAMES, 0.0)
        self.values.update(zip(("x", "y", "psi"), map(float, pose)))
        self.forces, self.t, self.inputs, self.closed = forces, 0.0, [], False

    def set(self, values: dict) -> None:
        self.values.update({k: float(v) for k, v in values.items()})

    def refs(self, names: list[str]) -> list[int]:
        return [NAMES.index(n) for n in names]

    def set_reals(self, refs: list[int], values) -> None:
        self.values.update({NAMES[r]: float(x) for r, x in zip(refs, values)})

    def get_real(self, names) -> np.ndarray:
        return np.array([self.values[NAMES[n] if isinstance(n, (int, np.integer)) else n] for n in names])

    def initialize(self) -> None:
        pass

    def step(self, h: float) -> None:
        v = self.values
        if self.forces:
            for k, (a, f) in enumerate(zip("uvr", "XYN")):
                v[a] += h * (v[f] - D[k] * v[a]) / M[k]
        nu = np.array([v["u"], v["v"], v["r"]])
        v["x"], v["y"], v["psi"] = np.array([v["x"], v["y"], v["psi"]]) + h * rotation(v["psi"]) @ nu
        v["speed"] = math.hypot(v["u"], v["v"])
        self.t += h

    def advance(self, in_refs: list[int], values, h: float, out_refs: list[int]) -> np.ndarray:
        self.inputs.append(np.array(values, float))
        self.set_reals(in_refs, values)
        self.step(h)
        return self.get_real(out_refs)

    def close(self) -> None:
        self.closed = True


class ThroughTheChild:
    """A session as FmuPlant sees an isolated one, without the process: each interval is packed, answered
    by the isolated child's dispatch on the session inside, and the answer unpacked."""

    def __init__(self, inner):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def interval(self, request: IntervalRequest) -> IntervalReply:
        answer = isolated._serve_interval(self.inner, isolated._INTERVAL + request.pack(), np.zeros(1))
        assert answer[:1] == isolated._REPLY
        return IntervalReply.unpack(memoryview(answer)[1:])


def _design(force_frame: str = "body") -> VelocityLoopDesign:
    return VelocityLoopDesign.from_bandwidth(M, D, 1.0, 5.0, 0.0, [5.0, 5.0, 2.0], force_frame=force_frame)


def _request(S: int = 4, h: float = 0.05, on: float = 1.0, forces: bool = False, extra=("speed",),
             seed: int = 0) -> IntervalRequest:
    """A request for a FakeSession at rest at the origin: a reference along x at 0.5 m/s."""
    rng = np.random.default_rng(seed)
    t = h * np.arange(S + 1)
    eta_bar = np.stack([0.5 * t, np.zeros(S + 1), np.zeros(S + 1)])
    refs = FakeSession().refs
    return IntervalRequest(refs(["X", "Y", "N"] if forces else ["u", "v", "r"]), refs(["x", "y", "psi"]),
                           refs(list(extra)), eta=[0.01, -0.02, 0.03], eta_bar=eta_bar,
                           nu_mid=np.tile([[0.5], [0.0], [0.0]], S + 1), K=-0.5 * np.tile(np.eye(3), (S + 1, 1, 1)),
                           e_bar=0.001 * rng.standard_normal((3, S + 1)), omega_bar=[0.01, 0.0, -0.02], on=on,
                           A_mid=0.1 * rng.standard_normal((S, 3, 3)), B_mid=rotation(np.zeros(S)), h=h)


def _started(session: FakeSession, request: IntervalRequest, loop: bool) -> FakeSession:
    session.set(dict(zip(("x", "y", "psi"), request.eta)))
    if loop:
        session.set_loop(_design().as_dict(), session.refs(["u", "v", "r"]))
    return session


def _bits(a) -> tuple:
    return np.shape(a), np.asarray(a, float).tobytes()


def _assert_same(a, b) -> None:
    """Every field of two messages equal, arrays bit for bit (without the messages' own __eq__)."""
    assert type(a) is type(b)
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is None and y is None, f.name
        elif isinstance(x, tuple):
            assert x == y, f.name
        else:
            assert _bits(x) == _bits(y), f.name
    assert a == b


# ------------------------------------------------------------------ pack / unpack
_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)  # any float64: pack keeps its bits
_refs = st.lists(st.integers(0, 2 ** 32 - 1), max_size=5)


def _array(shape):
    return hnp.arrays(np.float64, shape, elements=_floats)


@st.composite
def requests(draw) -> IntervalRequest:
    S = draw(st.integers(1, 6))
    finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
    return IntervalRequest(draw(_refs), draw(_refs), draw(_refs), eta=draw(_array(3)), eta_bar=draw(_array((3, S + 1))),
                           nu_mid=draw(_array((3, S + 1))), K=draw(_array((S + 1, 3, 3))),
                           e_bar=draw(_array((3, S + 1))), omega_bar=draw(_array(3)), on=draw(finite),
                           A_mid=draw(_array((S, 3, 3))), B_mid=draw(_array((S, 3, 3))),
                           h=draw(st.floats(min_value=1e-300, max_value=1e300)))


@st.composite
def replies(draw) -> IntervalReply:
    S, n_extra, loop = draw(st.integers(1, 6)), draw(st.integers(0, 5)), draw(st.booleans())
    point = _array((3, S + 1))
    return IntervalReply(draw(st.floats(allow_nan=False, allow_infinity=False)), draw(point), draw(point), draw(point),
                         draw(point), draw(_array(n_extra)), draw(_array(3)) if loop else None,
                         draw(_array(3)) if loop else None)


@given(requests())
def test_a_request_survives_pack_and_unpack_field_by_field(request):
    _assert_same(IntervalRequest.unpack(request.pack()), request)


@given(replies())
def test_a_reply_survives_pack_and_unpack_field_by_field_velocity_loop_included(reply):
    _assert_same(IntervalReply.unpack(reply.pack()), reply)
    _assert_same(IntervalReply.unpack(memoryview(b"R" + reply.pack())[1:]), reply)  # as the parent reads it


def test_the_roundtrip_tests_see_the_velocity_loop_columns():
    reply = IntervalReply(1.0, *np.zeros((4, 3, 3)), np.zeros(2), np.ones(3), 2 * np.ones(3))
    back = IntervalReply.unpack(reply.pack())
    assert back.tau0.tolist() == [1.0] * 3 and back.nu_meas.tolist() == [2.0] * 3
    assert IntervalReply.unpack(replace(reply, tau0=None, nu_meas=None).pack()).tau0 is None


@pytest.mark.parametrize("message", [_request(), IntervalReply(0.2, *np.zeros((4, 3, 5)), np.zeros(1), np.ones(3),
                                                                np.ones(3))], ids=["request", "reply"])
def test_equality_sees_every_field(message):
    """Changing any one field makes the messages differ: the roundtrip's == compares them all."""
    for f in fields(message):
        value = getattr(message, f.name)
        if isinstance(value, tuple):
            other = value + (7,)
        elif isinstance(value, float):
            other = value + 1.0
        else:
            other = np.array(value)
            other.flat[-1] = np.nextafter(other.flat[-1], np.inf)  # one bit of one number
        assert replace(message, **{f.name: other}) != message, f.name
    assert replace(message) == message


@pytest.mark.parametrize("cut", [1, 8, -1, -8])
def test_bytes_that_are_not_a_message_raise_message_error(cut):
    for message in (_request(), IntervalReply(0.2, *np.zeros((4, 3, 5)), np.zeros(1), np.ones(3), np.ones(3))):
        data = message.pack()
        broken = data[:cut] if cut > 0 else data + bytes(-cut)
        with pytest.raises(MessageError, match="packed interval"):
            type(message).unpack(broken)
    with pytest.raises(MessageError, match="velocity-loop flag"):
        IntervalReply.unpack(b"\x01\0\0\0" + bytes(4) + b"\x02\0\0\0")


def test_messages_are_frozen_and_checked_at_construction():
    request = _request()
    with pytest.raises(AttributeError):
        request.h = 1.0
    with pytest.raises(ValueError, match="read-only"):
        request.K[0, 0, 0] = 1.0
    for change, needle in [(dict(K=np.zeros((3, 3, 3))), r"K has shape \(3, 3, 3\), expected \(5, 3, 3\)"),
                           (dict(e_bar=np.zeros((3, 1))), "S >= 1"), (dict(h=0.0), "positive finite"),
                           (dict(on=math.nan), "finite"), (dict(in_refs=[-1, 2, 3]), "value references"),
                           (dict(omega_bar=np.zeros(2)), "omega_bar has shape")]:
        with pytest.raises(ValueError, match=needle):
            replace(request, **change)
    with pytest.raises(ValueError, match="tau0 and nu_meas"):
        IntervalReply(0.0, *np.zeros((4, 3, 2)), np.zeros(0), np.zeros(3), None)


# ------------------------------------------------------------------ the protocol
@pytest.mark.parametrize("cls", [FmuSession, SystemSession, IsolatedSession, FakeSession])
def test_every_session_has_every_operation_of_the_protocol(cls):
    for op in OPERATIONS:
        want = list(inspect.signature(getattr(Session, op)).parameters)
        have = list(inspect.signature(getattr(cls, op)).parameters)
        assert have[:len(want)] == want, f"{cls.__name__}.{op}{have} is not Session.{op}{want}"


def test_the_child_answers_exactly_the_protocol():
    assert OPERATIONS == ("set", "refs", "set_reals", "get_real", "initialize", "step", "advance", "set_loop",
                          "interval", "close")
    assert CALLS == tuple(op for op in OPERATIONS if op not in ("interval", "close"))


# ------------------------------------------------------------------ run_interval
def test_run_interval_applies_the_law_and_measures_w():
    """eq. 27 at every point, the command held over the step, w by central differences (section 6.2)."""
    request = _request(S=4)
    session = _started(FakeSession(), request, loop=False)
    progress = np.zeros(1)
    reply = run_interval(session, request, progress)
    S, h = request.S, request.h
    assert reply.t == session.t == pytest.approx(S * h)
    assert progress[0] == pytest.approx((S - 1) * h)  # the start of the last step
    e = reply.eta - request.eta_bar
    for i in range(S + 1):
        omega = request.omega_bar + request.K[i] @ (e[:, i] - request.e_bar[:, i])
        np.testing.assert_array_equal(reply.omega[:, i], omega)
        np.testing.assert_array_equal(reply.nu[:, i], request.nu_mid[:, i] + omega)
    for i in range(S):
        np.testing.assert_array_equal(session.inputs[i], reply.nu[:, i])  # the command held over step i
        w = (e[:, i + 1] - e[:, i]) / h - request.A_mid[i] @ (0.5 * (e[:, i] + e[:, i + 1])) \
            - request.B_mid[i] @ reply.omega[:, i]
        np.testing.assert_allclose(reply.w[:, i], w, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(reply.w[:, S], reply.w[:, S - 1])
    np.testing.assert_array_equal(reply.eta[:, 0], request.eta)
    np.testing.assert_array_equal(reply.eta[:, -1], session.get_real(["x", "y", "psi"]))
    assert reply.extra.tolist() == [session.values["speed"]] and reply.tau0 is None and reply.nu_meas is None


def test_run_interval_without_the_ancillary_law_holds_omega_bar():
    request = _request(on=0.0)
    reply = run_interval(_started(FakeSession(), request, loop=False), request)
    np.testing.assert_array_equal(reply.omega, np.tile(request.omega_bar[:, None], (1, request.S + 1)))


def test_run_interval_with_a_velocity_loop_returns_its_force_and_velocity():
    request = _request(forces=True)
    session = _started(FakeSession(forces=True), request, loop=True)
    reply = run_interval(session, request)
    np.testing.assert_array_equal(reply.tau0, session.inputs[0])  # the force held over the first step
    assert np.any(reply.tau0 != 0)
    np.testing.assert_array_equal(reply.nu_meas, session.get_real(["u", "v", "r"]))
    np.testing.assert_array_equal(session.vel0, reply.nu_meas)  # where the next interval starts


def test_run_interval_refuses_a_non_finite_pose():
    request = _request()
    session = _started(FakeSession(), request, loop=False)
    session.values["x"] = math.nan
    with pytest.raises(FloatingPointError, match="non-finite pose"):
        run_interval(session, request)


# ------------------------------------------------------------------ the isolated child's dispatch
@pytest.mark.parametrize("loop", [False, True], ids=["velocity", "forces"])
def test_the_child_answers_an_interval_as_the_session_does_bit_for_bit(loop):
    request = _request(forces=loop, extra=("speed", "u"))
    here, there = (_started(FakeSession(forces=loop), request, loop) for _ in range(2))
    progress = np.zeros(1)
    answer = isolated._serve_interval(there, isolated._INTERVAL + request.pack(), progress)
    assert answer[:1] == isolated._REPLY
    got = IntervalReply.unpack(memoryview(answer)[1:])
    _assert_same(got, here.interval(request))
    assert (got.tau0 is not None) == loop
    assert progress[0] == pytest.approx(there.t - request.h)


def test_the_child_dispatches_every_call_of_the_protocol_by_name():
    seen = []

    class Recording:
        def __getattr__(self, name):
            return lambda *args: seen.append((name, args)) or np.array([1.0, 2.0])

    for op in CALLS:
        answer = isolated._serve_call(Recording(), op, (3, "a"))
        assert pickle.loads(answer[1:]) == ("ok", [1.0, 2.0])  # arrays go back as lists
        assert seen[-1] == (op, (3, "a"))
    for op in ("interval", "close", "open", "__class__"):
        with pytest.raises(RuntimeError, match="unknown request"):
            isolated._serve_call(Recording(), op, ())
    with pytest.raises(RuntimeError, match="not loaded"):
        isolated._serve_call(None, "step", (0.1,))


def test_the_child_answers_calls_on_the_fake_as_the_fake_does():
    session = FakeSession(pose=(1.0, 2.0, 0.3))
    answer = isolated._serve_call(session, "advance", ([3, 4, 5], [0.2, 0.0, 0.1], 0.1, [0, 1, 2]))
    twin = FakeSession(pose=(1.0, 2.0, 0.3))
    assert pickle.loads(answer[1:]) == ("ok", twin.advance([3, 4, 5], [0.2, 0.0, 0.1], 0.1, [0, 1, 2]).tolist())


def test_the_child_refuses_bytes_that_are_no_request():
    data = isolated._INTERVAL + _request().pack()
    with pytest.raises(MessageError):
        isolated._serve_interval(FakeSession(), data[:-8], None)
    with pytest.raises(RuntimeError, match="not loaded"):
        isolated._serve_interval(None, data, None)


# ------------------------------------------------------------------ FmuPlant over the fake
SUBSTEPS, DT = 5, 0.5


def _plant(session, loop: bool) -> FmuPlant:
    """An FmuPlant on a session (FmuPlant.__init__ without reading an FMU): extra output `speed`."""
    plant = FmuPlant.__new__(FmuPlant)
    plant.path, plant.session = "fake.fmu", session
    design = _design("earth") if loop else None
    plant._map([-0.5, -0.5, -0.5], DT, SUBSTEPS, dict(zip("uvr", "uvr")), dict(zip(("x", "y", "psi"), ("x", "y", "psi"))),
               ["speed"], design, dict(zip("XYN", "XYN")), dict(zip("uvr", "uvr")))
    plant._start({}, [0.0, 0.0, 0.0], design, DT, SUBSTEPS)
    return plant


def _nodes(k: int) -> np.ndarray:
    """The reference over interval k at its 2S+1 half-substep instants: a turn at 0.4 m/s, 0.1 rad/s."""
    n = 2 * SUBSTEPS + 1
    psi = 0.1 * (DT * k + DT / (n - 1) * np.arange(n))
    eta_bar = np.stack([4 * np.sin(psi), 4 * (1 - np.cos(psi)), psi])
    return np.vstack([eta_bar, np.tile([[0.4], [0.0], [0.1]], n), np.zeros((3, n))])


@pytest.mark.parametrize("loop", [False, True], ids=["velocity", "forces"])
def test_fmu_plant_gives_the_same_run_in_process_and_through_the_child(loop):
    """What `isolation: none` computes, `isolation: process` must too: the same intervals, bit for bit,
    the extra outputs and the velocity loop's columns included."""
    here = _plant(FakeSession(forces=loop), loop)
    there = _plant(ThroughTheChild(FakeSession(forces=loop)), loop)
    for k in range(4):
        decision = ([0.01 * k, -0.02, 0.0], [0.02, -0.01, 0.005], 1.0 if k % 2 else 0.0, _nodes(k))
        a, b = here.step(np.zeros(3), *decision), there.step(np.zeros(3), *decision)
        for name in ("eta", "e_bar", "nu", "omega", "w"):
            assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name
    cols_a, cols_b = here.extra_columns(5), there.extra_columns(5)
    loop_columns = {f"tau_{a}" for a in "XYN"} | {f"nu_meas_{a}" for a in "uvr"}
    assert cols_a.keys() == cols_b.keys() == {"fmu_speed"} | (loop_columns if loop else set())
    for name in cols_a:
        assert _bits(cols_a[name]) == _bits(cols_b[name]), name


def test_fmu_plant_sends_one_request_per_interval_and_logs_the_reply():
    sent = []

    class Spy(FakeSession):
        def interval(self, request, progress=None):
            sent.append(request)
            answered.append(super().interval(request, progress))
            return answered[-1]

    answered: list[IntervalReply] = []
    session = Spy(forces=True)
    plant = _plant(session, loop=True)
    outs = [plant.step(np.zeros(3), [0.0, 0.01, 0.0], [0.02, 0.0, 0.0], 1.0, _nodes(k)) for k in range(3)]
    assert len(sent) == 3
    for k, request in enumerate(sent):
        assert request.in_refs == tuple(session.refs(["X", "Y", "N"]))
        assert request.out_refs == tuple(session.refs(["x", "y", "psi"])) and request.extra_refs == (NAMES.index("speed"),)
        assert request.S == SUBSTEPS and request.h == DT / SUBSTEPS and request.on == 1.0
        np.testing.assert_array_equal(request.eta, np.zeros(3) if k == 0 else answered[k - 1].eta[:, -1])
        np.testing.assert_array_equal(outs[k].eta, answered[k].eta)
    cols = plant.extra_columns(4)
    for k in range(3):
        assert [cols[f"tau_{a}"][k] for a in "XYN"] == answered[k].tau0.tolist()
        assert [cols[f"nu_meas_{a}"][k + 1] for a in "uvr"] == answered[k].nu_meas.tolist()
    assert cols["fmu_speed"][1:3].tolist() == [answered[0].extra[0], answered[1].extra[0]]
    assert np.isnan(cols["tau_X"][3]) and cols["fmu_speed"][0] == 0.0
    plant.close()
    assert session.closed
