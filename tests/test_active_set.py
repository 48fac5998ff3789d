"""usvx.control.qp.ActiveSet (docs/method.md section 10.5): a QP solved by active-set iterations from a guessed
active set, each answer accepted only by the KKT conditions. Checked against DAQP (CasADi's plugin, a second
implementation) on random convex QPs: every answer is DAQP's solution, from the right guess, from the previous
QP's, from none and from a wrong one."""
import casadi as ca
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from usvx.control import qp as qp_factory

N_V, N_G = 8, 5


def random_qp(seed: int, shift: float = 0.0):
    """min 1/2 v'Hv, H positive definite, bounds and rows that exclude v = 0 (so some are active)."""
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(N_V, N_V))
    H = L @ L.T + 0.1 * np.eye(N_V)
    G = rng.normal(size=(N_G, N_V))
    c = rng.normal(size=N_V) + shift  # the box centred away from 0
    lbx, ubx = c - rng.uniform(0.2, 1.0, N_V), c + rng.uniform(0.2, 1.0, N_V)
    mid = G @ c
    lba, uba = mid - rng.uniform(0.5, 2.0, N_G), mid + rng.uniform(0.5, 2.0, N_G)
    return H, G, lbx, ubx, lba, uba


_DAQP = qp_factory.make("daqp", ca.Sparsity.dense(N_V, N_V), ca.Sparsity.dense(N_G, N_V), 1, 1, 1)


def daqp(H, G, lbx, ubx, lba, uba):
    return np.asarray(_DAQP(h=H, a=G, lbx=lbx, ubx=ubx, lba=lba, uba=uba)["x"]).ravel()


@given(st.integers(0, 2**31 - 1))
def test_the_learned_active_set_solves_the_same_qp_as_daqp(seed):
    qp = random_qp(seed)
    v = daqp(*qp)
    guess = qp_factory.ActiveSet(iterations=1)  # the right guess: solved in its first round
    guess.learn(v, *qp[1:])
    got = guess.solve(*qp)
    assert got is not None
    assert np.max(np.abs(got - v)) < 1e-8 * (1 + np.max(np.abs(v)))


@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.3))
def test_an_accepted_guess_on_a_changed_qp_is_its_solution(seed, change):
    """The previous QP's active set on a QP whose bounds moved: accepted only when it is the new solution."""
    qp = random_qp(seed)
    guess = qp_factory.ActiveSet()
    guess.learn(daqp(*qp), *qp[1:])
    H, G, lbx, ubx, lba, uba = qp
    moved = (H, G, lbx + change, ubx + change, lba - change, uba + change)
    got = guess.solve(*moved)
    if got is not None:
        v = daqp(*moved)
        assert np.max(np.abs(got - v)) < 1e-8 * (1 + np.max(np.abs(v)))


def test_from_the_previous_qps_set_most_moved_qps_are_solved_and_every_answer_is_daqps():
    """The receding-horizon use: the previous QP's active set on a QP whose bounds moved by 0.1. The iteration
    finds the new solution on most of them within its 10 rounds, and every answer is DAQP's; from the empty
    set (v = 0 outside the box) and from a wrong set (a bound that is free at the solution added) an answer,
    where one comes, is DAQP's too."""
    solved = 0
    for seed in range(40):
        H, G, lbx, ubx, lba, uba = qp = random_qp(seed, shift=1.0)
        previous = qp_factory.ActiveSet()
        previous.learn(daqp(*qp), *qp[1:])
        moved = (H, G, lbx + 0.1, ubx + 0.1, lba - 0.1, uba + 0.1)
        v = daqp(*moved)
        wrong = qp_factory.ActiveSet()
        wrong.learn(v, G, *moved[2:])
        extra = np.setdiff1d(np.arange(N_V), wrong.rows)[:1]
        wrong.rows, wrong.upper = np.append(wrong.rows, extra), np.append(wrong.upper, [False] * extra.size)
        for k, guess in enumerate((previous, qp_factory.ActiveSet(), wrong)):
            got = guess.solve(*moved)
            if got is not None:
                solved += k == 0
                assert np.max(np.abs(got - v)) < 1e-8 * (1 + np.max(np.abs(v))), (seed, k)
    assert solved >= 32, solved


def test_a_guess_with_too_few_rounds_gives_up():
    """One round from the empty set, where v = 0 violates the box: no answer (the caller's solver runs)."""
    qp = random_qp(0, shift=3.0)
    assert qp_factory.ActiveSet(iterations=1).solve(*qp) is None
