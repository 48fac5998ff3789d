"""The names and shapes of a run's metrics (usvx.io.metrics.compute's dict; README "Outputs"; their
meaning: docs/method.md sections 5 and 6.3), without
importing what computes them: `usvx sweep` checks sort_by against them before any point runs."""
from __future__ import annotations


# The shape of compute()'s dict, for the names of a sweep summary's columns before any point has run
# (`usvx sweep` checks sort_by against them): "one" a scalar or text, "axes" a [x, y, psi] list, "nine" the
# nine components of the dynamic model's deviation, a tuple the keys of a mapping of such;
# tests/test_cli_ux.py checks it against a real run's metrics.
SHAPE = {
    "scenario": "one", "controller": "one", "model": "one", "completed": "one", "error": "one", "stopped_by": "one",
    "steps": "one", "duration_s": "one", "rms_error": "axes", "max_abs_error": "axes", "final_error": "axes", "iae": "one",
    "iae_axes": "axes", "constraint_violations": "one", "max_constraint_violation": "one", "tube_max_ratio": "one",
    "final_error_in_tube": "one", "w_max_seen": "axes", "w_norm_max_seen": "one", "w_tilde_max_seen": "axes",
    "w_tilde_norm_max_seen": "one", "w_bound_exceeded": "one", "steady_error_xy": "one", "steady_rms_xy": "one",
    "true_steady_rms_xy": "one", "true_steady_max_xy": "one", "steady_window_s": "one", "peak_force": "axes",
    "deviation_max_seen": "nine",
    "infeasible_steps": "one", "solve_time_us": {"median": "one", "p95": "one", "max": "one"},
    "cost_decrease_violations": "one",
    "tube_size": {"shape": "one", "halfwidth": "axes", "radius": "one", "w_bound": "axes", "w_bound_source": "one"},
    "terminal_P": "matrix", "terminal_conditions": "names", "wall_time_s": "one",
}


def example(shape: dict = SHAPE, null: bool = False) -> dict:
    """A dict shaped as compute()'s (zeros for numbers; with null, None for each [x, y, psi] list and
    scalar where a metric does not apply: w_tilde without the offset-free law, a ball's w bound),
    naming every metric without a run. The terminal conditions (named by a scenario's checks) are left empty."""
    out = {}
    for key, kind in shape.items():
        if isinstance(kind, dict):
            out[key] = example(kind, null)
        else:
            axes = None if null else [0.0, 0.0, 0.0]
            out[key] = {"one": 0.0, "axes": axes, "nine": None if null else [0.0] * 9, "matrix": [[0.0] * 3] * 3,
                        "names": {}}[kind]
    return out
