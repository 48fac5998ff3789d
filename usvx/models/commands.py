"""Commands eta_com(t) = [x_com, y_com, psi_com], earth frame (m, m, rad).

Path commands carry the path's tangent as the heading command, unwrapped so
that psi_com is continuous.
"""
from __future__ import annotations

import numpy as np

from ..scenario import Circle, Lemniscate, Line, Schedule, Setpoint, Waypoints


def evaluate(cmd, t: np.ndarray) -> np.ndarray:
    """eta_com at times t (s): array (len(t), 3)."""
    t = np.asarray(t, float)
    if isinstance(cmd, Setpoint):
        return np.tile(np.asarray(cmd.pose, float), (t.size, 1))
    if isinstance(cmd, Schedule):
        times = np.array([p.t for p in cmd.points])
        poses = np.array([p.pose for p in cmd.points], float)
        return poses[np.searchsorted(times, t, side="right") - 1]
    if isinstance(cmd, Line):
        h = cmd.heading
        xy = np.asarray(cmd.start, float) + np.outer(cmd.speed * t, [np.cos(h), np.sin(h)])
        return np.column_stack([xy, np.full(t.size, h)])
    if isinstance(cmd, Circle):
        sign = -1.0 if cmd.clockwise else 1.0
        ang = cmd.start_angle + sign * cmd.speed / cmd.radius * t
        x = cmd.center[0] + cmd.radius * np.cos(ang)
        y = cmd.center[1] + cmd.radius * np.sin(ang)
        return np.column_stack([x, y, ang + sign * np.pi / 2])
    if isinstance(cmd, Lemniscate):
        w = 2 * np.pi / cmd.period
        s = w * t
        x = cmd.center[0] + cmd.size * np.sin(s)
        y = cmd.center[1] + cmd.size * np.sin(s) * np.cos(s)
        dx, dy = cmd.size * np.cos(s), cmd.size * np.cos(2 * s)
        return np.column_stack([x, y, np.unwrap(np.arctan2(dy, dx))])
    if isinstance(cmd, Waypoints):
        return _waypoints(np.asarray(cmd.points, float), cmd.speed, t)
    raise TypeError(f"unknown command {cmd!r}")


def _waypoints(p: np.ndarray, speed: float, t: np.ndarray) -> np.ndarray:
    """Constant-speed travel along the legs; stays at the last point afterwards."""
    legs = np.diff(p, axis=0)
    lengths = np.linalg.norm(legs, axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.clip(speed * t, 0.0, s_knots[-1])
    x = np.interp(s, s_knots, p[:, 0])
    y = np.interp(s, s_knots, p[:, 1])
    heading = np.unwrap(np.arctan2(legs[:, 1], legs[:, 0]))
    leg = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(legs) - 1)
    return np.column_stack([x, y, heading[leg]])
