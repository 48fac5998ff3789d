"""The terminal set's box (docs/method.md section 5.2, paper eq. 18 and 20).

- `terminal_box(P, level)`: the box, scaled along P's diagonal, inscribed in E_f = {e : e'Pe <= level}.
  Checked against a closed form for a P with one off-diagonal term (the worst corner is then not
  (+, +, +) when that term is negative), and, for full P of every sign pattern (Hypothesis), against the
  definition: E_f is convex and the box is the hull of its 8 corners, so the box lies in E_f exactly when
  its corners do; and it is the largest box of its shape (grown by 1e-6, a corner leaves E_f).
- The QP's terminal constraint is e_bar_N in E_f's box *and* in the tightened state set E (-) Omega
  (eq. 16 holds at every node, the last included; condition 20 asks E_f inside it). A terminal box wider
  than the state set must not loosen the state constraint at the last node.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from usvx.control.mpc import MpcProblem, TubeMpc
from usvx.control.terminal import terminal_box

CORNERS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))  # the 8 sign patterns, rows


def _worst_corner(P: np.ndarray, half: np.ndarray) -> float:
    """max over the box's corners of c'Pc (= the max of e'Pe over the box: a convex function on a polytope)."""
    c = CORNERS * half
    return float(np.max(np.einsum("ki,ij,kj->k", c, P, c)))


@pytest.mark.parametrize("a", [-0.4, 0.4, -0.9])
@pytest.mark.parametrize("level", [1.0, 0.3])
def test_terminal_box_of_a_coupled_P_is_the_closed_form(a, level):
    """P = [[1, a, 0], [a, 1, 0], [0, 0, 1]]: along P's diagonal the box is c (1, 1, 1), and over it
    e'Pe = c^2 (s1^2 + s2^2 + s3^2 + 2 a s1 s2) is largest at s1 s2 = sign(a): c = sqrt(level / (3 + 2|a|))."""
    P = np.array([[1.0, a, 0.0], [a, 1.0, 0.0], [0.0, 0.0, 1.0]])
    half = terminal_box(P, level)
    np.testing.assert_allclose(half, np.full(3, np.sqrt(level / (3.0 + 2.0 * abs(a)))), rtol=1e-12)


def _spd(entries: list[float], scales: list[float]) -> np.ndarray:
    """A full symmetric positive definite P: L L' + 0.05 I (L lower triangular), then scaled by D P D."""
    L = np.zeros((3, 3))
    L[np.tril_indices(3)] = entries
    D = np.diag(scales)
    return D @ (L @ L.T + 0.05 * np.eye(3)) @ D


@given(entries=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
       scales=st.lists(st.floats(0.2, 5.0), min_size=3, max_size=3),
       level=st.floats(0.01, 10.0))
@example(entries=[1.0, -0.8, 1.0, 0.3, 0.6, 1.0], scales=[1.0, 1.0, 1.0], level=1.0)  # corner (+, -, +) is the worst
def test_terminal_box_is_inscribed_in_E_f_and_the_largest_of_its_shape(entries, scales, level):
    P = _spd(entries, scales)
    half = terminal_box(P, level)
    assert np.all(half > 0)
    # its shape: proportional to 1 / sqrt(diag P)
    np.testing.assert_allclose(half * np.sqrt(np.diag(P)), half[0] * np.sqrt(P[0, 0]), rtol=1e-9)
    # inscribed: every corner (hence, by convexity, every point of the box) in E_f
    assert _worst_corner(P, half) <= level * (1 + 1e-9)
    rng = np.random.default_rng(0)
    inside = rng.uniform(-1.0, 1.0, (200, 3)) * half
    assert np.all(np.einsum("ki,ij,kj->k", inside, P, inside) <= level * (1 + 1e-9))
    # the largest: grown by 1e-6, some corner leaves E_f
    assert _worst_corner(P, half * (1 + 1e-6)) > level


# ------------------------------------------------------------------ the terminal constraint of the QP

def _one_step_problem(error_max, terminal: float, P_scale: float) -> MpcProblem:
    """The nominal MPC (no tube) over one interval: e_bar_1 is the terminal node, bounded by the state set
    and the terminal box only; the velocity limits are wide."""
    return MpcProblem(horizon=1, dt=0.1, Q=np.eye(3), R=0.2 * np.eye(3), P=P_scale * np.eye(3),
                      Lambda=np.array([-0.5, -0.5, -0.5]), error_max=np.asarray(error_max, float),
                      velocity_min=np.full(3, -1.0), velocity_max=np.full(3, 1.0), bounds_on="deviation", tube=None,
                      terminal_box=np.full(3, terminal))


def test_a_wide_terminal_box_does_not_loosen_the_state_constraint_at_the_last_node():
    window = np.tile([0.3, 0.5, 0.0, 0.0], (3, 1))  # psi_bar, u_bar, v_bar, r_bar at the interval's 3 nodes
    e = np.array([0.27, -0.27, 0.27])  # outside E = 0.25: the nominal MPC starts from it (e_bar_0 = e)
    # a light terminal weight: with E out of the way, the optimum barely moves e (e_bar_1 stays beyond 0.25)
    free = TubeMpc(_one_step_problem([5.0, 5.0, 5.0], 1.0, 0.05), "daqp").solve(e, window)
    assert free.status == "ok" and np.abs(free.e_bar[1]).max() > 0.25 + 0.01
    # with E = 0.25 and the same terminal box (wider than E): the last node is inside E
    plan = TubeMpc(_one_step_problem([0.25, 0.25, 0.25], 1.0, 0.05), "daqp").solve(e, window)
    assert plan.status == "ok"
    assert np.all(np.abs(plan.e_bar[1]) <= 0.25 + 1e-9), plan.e_bar
    # and when the terminal box is the narrower set, it is the one that binds
    narrow = TubeMpc(_one_step_problem([0.25, 0.25, 0.25], 0.2, 0.05), "daqp").solve(e, window)
    assert narrow.status == "ok" and np.all(np.abs(narrow.e_bar[1]) <= 0.2 + 1e-9)
