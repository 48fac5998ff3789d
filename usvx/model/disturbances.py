"""Disturbance models d(t), earth frame [m/s, m/s, rad/s] (docs/method.md section 1).

Each model evaluates d on a time grid (`evaluate`) and gives its a priori bounds on d (`bound`)
and on its rate d_dot (`rate_bound`, per axis, [m/s^2, m/s^2, rad/s^2]).
The closed-form terms (sinusoid, current) are written once, for numpy and CasADi alike: the
exported plant FMU uses the same formulas with its parameters as symbols.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


def _symbolic(*xs) -> bool:
    return any(isinstance(x, (ca.SX, ca.MX)) for x in xs)


def sinusoid(t, amplitude, frequency, phase):
    """d_i(t) = a_i sin(w_i t + phi_i). numpy: t (n, 1) -> (n, 3); CasADi: scalar t -> 3-vector."""
    sin = ca.sin if _symbolic(t, amplitude, frequency, phase) else np.sin
    return amplitude * sin(frequency * t + phase)


def current(speed, direction):
    """Constant drift [Vc cos beta, Vc sin beta, 0] (numpy (3,) or a CasADi 3-vector)."""
    if _symbolic(speed, direction):
        return ca.vertcat(speed * ca.cos(direction), speed * ca.sin(direction), 0)
    return speed * np.array([np.cos(direction), np.sin(direction), 0.0])


def _amplitude_bound(amplitude) -> tuple[np.ndarray, float]:
    """(|a_i|, ||a||): the bounds of a term that never exceeds its amplitude on any axis."""
    a = np.abs(np.asarray(amplitude, float))
    return a, float(np.linalg.norm(a))


@dataclass(frozen=True)
class NoDisturbance:
    def evaluate(self, t):
        return np.zeros((np.size(t), 3))

    def bound(self):
        return np.zeros(3), 0.0

    def rate_bound(self):
        return np.zeros(3)


@dataclass(frozen=True)
class Sinusoid:
    """d_i(t) = amplitude_i sin(frequency_i t + phase_i): [m/s, m/s, rad/s], rad/s, rad."""

    amplitude: tuple
    frequency: tuple
    phase: tuple

    def evaluate(self, t):
        a, w, ph = (np.asarray(x, float) for x in (self.amplitude, self.frequency, self.phase))
        return sinusoid(np.asarray(t, float)[:, None], a, w, ph)

    def bound(self):
        return _amplitude_bound(self.amplitude)

    def rate_bound(self):
        return np.abs(np.asarray(self.amplitude, float) * np.asarray(self.frequency, float))


@dataclass(frozen=True)
class Current:
    """Constant drift of `speed` m/s towards `direction` rad (earth frame)."""

    speed: float
    direction: float

    def evaluate(self, t):
        return np.tile(current(self.speed, self.direction), (np.size(t), 1))

    def bound(self):
        return np.abs(current(self.speed, self.direction)), float(self.speed)

    def rate_bound(self):
        return np.zeros(3)


@dataclass(frozen=True)
class RandomBounded:
    """|d_i| <= amplitude_i: seeded uniform values at knots every `interval` s, linear in between."""

    amplitude: tuple
    interval: float
    seed: int

    def evaluate(self, t):
        t = np.asarray(t, float)
        rng = np.random.default_rng(self.seed)
        n_knots = int(np.ceil(t.max() / self.interval)) + 2 if t.size else 2
        knots_t = np.arange(n_knots) * self.interval
        knots = rng.uniform(-1.0, 1.0, (n_knots, 3)) * np.asarray(self.amplitude, float)
        return np.column_stack([np.interp(t, knots_t, knots[:, i]) for i in range(3)])

    def bound(self):
        return _amplitude_bound(self.amplitude)

    def rate_bound(self):
        """Linear between knots of values in [-a, a] spaced `interval` apart: slope <= 2 a / interval."""
        return 2 * np.abs(np.asarray(self.amplitude, float)) / self.interval


@dataclass(frozen=True)
class SumOf:
    """The sum of several terms; its bounds are the sums of theirs."""

    terms: tuple

    def evaluate(self, t):
        return sum(term.evaluate(t) for term in self.terms)

    def bound(self):
        parts = [term.bound() for term in self.terms]
        return sum(p[0] for p in parts), float(sum(p[1] for p in parts))

    def rate_bound(self):
        return sum(term.rate_bound() for term in self.terms)
