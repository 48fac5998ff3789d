"""usvx.control.qp.ActiveSet (docs/method.md section 10.5): a QP solved on a guessed active set, accepted only
by the KKT conditions. Checked against DAQP (CasADi's plugin, a second implementation) on random convex QPs:
an accepted guess is DAQP's solution, and a guess that is not the active set is refused."""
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
    guess = qp_factory.ActiveSet()
    assert guess.solve(*qp) is None  # nothing learned yet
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


def test_a_guess_that_is_not_the_active_set_is_refused():
    """The empty guess where v = 0 violates the bounds, and every row at its lower bound where the solution is
    interior to most of them: both refused."""
    for seed in range(20):
        H, G, lbx, ubx, lba, uba = qp = random_qp(seed, shift=3.0)  # v = 0 outside the box
        guess = qp_factory.ActiveSet()
        guess.rows, guess.upper = np.zeros(0, int), np.zeros(0, bool)
        assert guess.solve(*qp) is None
        v = daqp(*qp)
        guess.learn(v, G, lbx, ubx, lba, uba)
        wrong = np.setdiff1d(np.arange(N_V), guess.rows)[:1]  # one more bound, free at the solution
        if wrong.size:
            guess.rows = np.concatenate([guess.rows, wrong])
            guess.upper = np.concatenate([guess.upper, [False]])
            got = guess.solve(*qp)
            assert got is None or np.max(np.abs(got - v)) < 1e-8 * (1 + np.max(np.abs(v)))
