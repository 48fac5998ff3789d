"""Disturbance models d(t), earth frame, [m/s, m/s, rad/s], evaluated on a time grid."""
from __future__ import annotations

import numpy as np

from ..scenario import Current, NoDisturbance, RandomBounded, Sinusoid, SumOf


def evaluate(model, t: np.ndarray) -> np.ndarray:
    """d(t) for times t (s): array (len(t), 3)."""
    t = np.asarray(t, float)
    if isinstance(model, NoDisturbance):
        return np.zeros((t.size, 3))
    if isinstance(model, Sinusoid):
        a, w, ph = (np.asarray(x, float) for x in (model.amplitude, model.frequency, model.phase))
        return a * np.sin(np.outer(t, w) + ph)
    if isinstance(model, Current):
        drift = model.speed * np.array([np.cos(model.direction), np.sin(model.direction), 0.0])
        return np.tile(drift, (t.size, 1))
    if isinstance(model, RandomBounded):
        rng = np.random.default_rng(model.seed)
        n_knots = int(np.ceil(t.max() / model.interval)) + 2 if t.size else 2
        knots_t = np.arange(n_knots) * model.interval
        knots = rng.uniform(-1.0, 1.0, (n_knots, 3)) * np.asarray(model.amplitude, float)
        return np.column_stack([np.interp(t, knots_t, knots[:, i]) for i in range(3)])
    if isinstance(model, SumOf):
        return sum(evaluate(term, t) for term in model.terms)
    raise TypeError(f"unknown disturbance {model!r}")


def bound(model) -> tuple[np.ndarray, float]:
    """A priori bounds: (per-axis sup |d_i|, sup ||d||) over all time."""
    if isinstance(model, NoDisturbance):
        return np.zeros(3), 0.0
    if isinstance(model, (Sinusoid, RandomBounded)):
        a = np.abs(np.asarray(model.amplitude, float))
        return a, float(np.linalg.norm(a))
    if isinstance(model, Current):
        d = model.speed * np.abs([np.cos(model.direction), np.sin(model.direction), 0.0])
        return d, float(model.speed)
    if isinstance(model, SumOf):
        parts = [bound(term) for term in model.terms]
        return sum(p[0] for p in parts), float(sum(p[1] for p in parts))
    raise TypeError(f"unknown disturbance {model!r}")
