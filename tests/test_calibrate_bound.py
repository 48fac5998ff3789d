"""`usvx calibrate`'s bound against what its runs saw (docs/method.md section 4.5).

The claim: the calibrated tube.w_max is at least the largest w seen over *all* the runs of the round it
comes from (per axis for a box, in norm for a ball): it is margin >= 1 times that maximum, rounded up, or
the bound the last round ran with and stayed within. Here the runs are replaced by a stand-in for
usvx.sweep.execute.run_point that returns drawn metrics (per round and run) and records them, so the
maximum is taken independently, from what was handed out, over every run of the last round, not only the
last one (1e-9: the relative slack calibrate allows when it compares w with a bound). Hypothesis draws the runs' w (the `ci` profile of tests/conftest.py: derandomized).
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import example, given
from hypothesis import strategies as st

from usvx.studies.calibrate import calibrate
from usvx.spec.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / "scenarios" / "paper_random.yaml").read_text())


class FakeRuns:
    """run_point's stand-in: the k-th call of a round returns runs[round][k]'s w, and records what it returned."""

    def __init__(self, w_per_round: list[list[list[float]]], n_points: int):
        self.w, self.n, self.calls = w_per_round, n_points, []

    def __call__(self, task: dict) -> dict:
        i = len(self.calls)
        rnd, k = divmod(i, self.n)
        axes = np.asarray(self.w[min(rnd, len(self.w) - 1)][k], float)
        # the largest ||w(t)|| lies between the largest component and the norm of the per-axis maxima
        norm = float(max(axes.max(), 0.8 * np.linalg.norm(axes)))
        self.calls.append((rnd, task["id"], axes, norm))
        metrics = {"w_max_seen": axes.tolist(), "w_norm_max_seen": norm, "tube_max_ratio": 0.5,
                   "constraint_violations": 0, "completed": True, "error": None}
        return {"id": task["id"], "status": "ok", "error": None, "metrics": metrics}


def _scenario(shape: str, repeat: int, rounds: int, margin: float) -> tuple[Scenario, dict]:
    data = copy.deepcopy(BASE)
    data["tube"] = {"shape": shape, "w_max": [0.12, 0.12, 0.06] if shape == "box" else 0.15}
    data["calibration"] = {"repeat": repeat, "seed": 3, "rounds": rounds, "margin": margin}
    return Scenario.model_validate(data), data


w_axis = st.floats(1e-4, 0.5)
w_run = st.lists(w_axis, min_size=3, max_size=3)


@st.composite
def campaigns(draw):
    repeat = draw(st.integers(2, 5))
    rounds = draw(st.integers(1, 4))
    w = draw(st.lists(st.lists(w_run, min_size=repeat, max_size=repeat), min_size=rounds, max_size=rounds))
    return repeat, rounds, w


@given(campaign=campaigns(), shape=st.sampled_from(["box", "ball"]), margin=st.floats(1.0, 3.0))
@example(campaign=(3, 2, [[[0.3, 0.02, 0.01], [0.01, 0.25, 0.01], [0.01, 0.01, 0.001]]] * 2), shape="box", margin=1.0)
@example(campaign=(3, 1, [[[0.3, 0.3, 0.1], [0.01, 0.01, 0.01], [0.02, 0.01, 0.01]]]), shape="ball", margin=1.2)
def test_the_calibrated_bound_covers_every_run_of_its_round(campaign, shape, margin):
    import usvx.studies.calibrate as calibrate_mod
    import usvx.sweep.execute as execute

    repeat, rounds, w = campaign
    sc, data = _scenario(shape, repeat, rounds, margin)
    fake = FakeRuns(w, repeat)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(execute, "run_point", fake)  # for the workers' pool
        mp.setattr(calibrate_mod, "run_point", fake)  # what calibrate calls in process
        cal = calibrate(sc, data, "s.yaml", workers=1)
    assert fake.calls, "calibrate ran no runs"
    last = max(r for r, *_ in fake.calls)
    seen = [c for c in fake.calls if c[0] == last]
    assert len(seen) == repeat and len({c[1] for c in seen}) == repeat  # every run of the round, once
    if shape == "box":
        largest = np.max([c[2] for c in seen], axis=0)
        assert np.all(largest <= np.asarray(cal.w_max, float) * (1 + 1e-9)), (cal.w_max, largest)
        if not cal.consistent:  # the bound is margin x that maximum, rounded up (4 digits): not far above it
            assert np.all(np.asarray(cal.w_max, float) <= largest * margin * (1 + 1e-3))
    else:
        largest = max(c[3] for c in seen)
        assert largest <= float(cal.w_max) * (1 + 1e-9), (cal.w_max, largest)
        if not cal.consistent:
            assert float(cal.w_max) <= largest * margin * (1 + 1e-3)
