"""The plant interval as one message (usvx.fmi.interval; docs/method.md sections 6.2 and 6.4).

unpack(pack(x)) == x for every field of IntervalRequest and IntervalReply, the velocity loop's
columns included (Hypothesis, derandomized by the `ci` profile of conftest.py); bytes that are not
a message raise MessageError; the messages are frozen and checked at construction.
"""
from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from usvx.fmi.interval import IntervalReply, IntervalRequest, MessageError
from usvx.model.vessel import rotation

NAMES = ("x", "y", "psi", "u", "v", "r", "X", "Y", "N", "speed")


def _request(S: int = 4, h: float = 0.05, on: float = 1.0, forces: bool = False, extra=("speed",),
             seed: int = 0) -> IntervalRequest:
    """A request for a FakeSession at rest at the origin: a reference along x at 0.5 m/s."""
    rng = np.random.default_rng(seed)
    t = h * np.arange(S + 1)
    eta_bar = np.stack([0.5 * t, np.zeros(S + 1), np.zeros(S + 1)])
    refs = lambda names: [NAMES.index(n) for n in names]  # noqa: E731
    return IntervalRequest(refs(["X", "Y", "N"] if forces else ["u", "v", "r"]), refs(["x", "y", "psi"]),
                           refs(list(extra)), eta=[0.01, -0.02, 0.03], eta_bar=eta_bar,
                           nu_mid=np.tile([[0.5], [0.0], [0.0]], S + 1), K=-0.5 * np.tile(np.eye(3), (S + 1, 1, 1)),
                           e_bar=0.001 * rng.standard_normal((3, S + 1)), omega_bar=[0.01, 0.0, -0.02], on=on,
                           A_mid=0.1 * rng.standard_normal((S, 3, 3)), B_mid=rotation(np.zeros(S)), h=h)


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
