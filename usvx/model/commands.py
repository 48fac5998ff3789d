"""Commands eta_com(t) = [x_com, y_com, psi_com], earth frame (m, m, rad) (docs/method.md section 2).

Each command evaluates on a time grid (s): `evaluate(t) -> (len(t), 3)`. Path commands carry
the path's tangent as the heading command, unwrapped so that psi_com is continuous.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Setpoint:
    pose: tuple

    def evaluate(self, t):
        return np.tile(np.asarray(self.pose, float), (np.size(t), 1))


@dataclass(frozen=True)
class Schedule:
    """Piecewise-constant poses, each from its time on: points [{t, pose}, ...]."""

    points: tuple

    def evaluate(self, t):
        times = np.array([p["t"] for p in self.points])
        poses = np.array([p["pose"] for p in self.points], float)
        return poses[np.searchsorted(times, np.asarray(t, float), side="right") - 1]


@dataclass(frozen=True)
class Line:
    start: tuple
    heading: float
    speed: float

    def evaluate(self, t):
        t, h = np.asarray(t, float), self.heading
        xy = np.asarray(self.start, float) + np.outer(self.speed * t, [np.cos(h), np.sin(h)])
        return np.column_stack([xy, np.full(t.size, h)])


@dataclass(frozen=True)
class Circle:
    center: tuple
    radius: float
    speed: float
    start_angle: float
    clockwise: bool

    def evaluate(self, t):
        sign = -1.0 if self.clockwise else 1.0
        ang = self.start_angle + sign * self.speed / self.radius * np.asarray(t, float)
        x = self.center[0] + self.radius * np.cos(ang)
        y = self.center[1] + self.radius * np.sin(ang)
        return np.column_stack([x, y, ang + sign * np.pi / 2])


@dataclass(frozen=True)
class Lemniscate:
    """Lemniscate of Gerono: x = a sin(w t), y = a sin(w t) cos(w t), w = 2 pi / period."""

    center: tuple
    size: float
    period: float

    def evaluate(self, t):
        s = 2 * np.pi / self.period * np.asarray(t, float)
        x = self.center[0] + self.size * np.sin(s)
        y = self.center[1] + self.size * np.sin(s) * np.cos(s)
        dx, dy = self.size * np.cos(s), self.size * np.cos(2 * s)
        return np.column_stack([x, y, np.unwrap(np.arctan2(dy, dx))])


@dataclass(frozen=True)
class Waypoints:
    """Constant-speed travel along straight legs; stays at the last point afterwards."""

    points: tuple
    speed: float

    def evaluate(self, t):
        p = np.asarray(self.points, float)
        legs = np.diff(p, axis=0)
        lengths = np.linalg.norm(legs, axis=1)
        s_knots = np.concatenate([[0.0], np.cumsum(lengths)])
        s = np.clip(self.speed * np.asarray(t, float), 0.0, s_knots[-1])
        x = np.interp(s, s_knots, p[:, 0])
        y = np.interp(s, s_knots, p[:, 1])
        heading = np.unwrap(np.arctan2(legs[:, 1], legs[:, 0]))
        leg = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(legs) - 1)
        return np.column_stack([x, y, heading[leg]])
