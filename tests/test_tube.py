"""Tests for usvx.control.tube (docs/method.md sections 4.1-4.4: Lemma 1, the box tube, tightening, `auto`).

The deviation z = e - e_bar obeys z_dot = Lambda z + w. The tubes are checked by simulation of
that linear system, integrated exactly for piecewise-constant w (zero-order hold from
scipy.linalg.expm of the augmented matrix), against bounded w including worst-case choices
(w aligned with z, pushing along the slowest axis), and against w beyond the bound (which must
be able to leave, so the invariance checks can fail). Also: the radius formula and its minimum
at eps = lambda, the QP's initial box inside the ball, support_K against brute-force maxima, and
linearization_error_bound against the actual remainder of the kinematics.
"""
from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from scipy.linalg import expm

from usvx.control.linearization import K_matrix
from usvx.control.tube import design, linearization_error_bound, support_sym as tube_support_sym
from usvx.errors import FieldError

lam_st = st.lists(st.floats(-3.0, -0.2), min_size=3, max_size=3)
seed_st = st.integers(0, 2**32 - 1)
TOL = 1 + 1e-9


def scaled_norm(v) -> float:
    """Euclidean norm without underflow or overflow: the vector is divided by its largest entry first."""
    v = np.abs(np.asarray(v, float))
    big = v.max()
    return float(big * np.sqrt(np.sum((v / big) ** 2))) if big > 0 else 0.0


def zoh(Lambda, h):
    """Exact discretization of z_dot = Lambda z + w with w held over h: z+ = F z + G w."""
    M = np.zeros((6, 6))
    M[:3, :3] = np.diag(Lambda)
    M[:3, 3:] = np.eye(3)
    E = expm(M * h)
    return E[:3, :3], E[:3, 3:]


def simulate(Lambda, z0, w_of, h=0.02, steps=400):
    """z at every step; w_of(k, z) is the input held over step k."""
    F, G = zoh(Lambda, h)
    z = np.empty((steps + 1, 3))
    z[0] = z0
    for k in range(steps):
        z[k + 1] = F @ z[k] + G @ w_of(k, z[k])
    return z


def unit(rng, n=None):
    x = rng.normal(size=(3,) if n is None else (n, 3))
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def ball_radius(Lambda, w_max, eps):
    lam = np.min(np.abs(Lambda))
    return w_max / np.sqrt(eps * (2 * lam - eps))


# ------------------------------------------------------------------ ball (Lemma 1)


def ball_disturbance(mode, rng, Lambda, w_max, hold):
    """Piecewise-constant w with ||w|| <= w_max, held over `hold` steps."""
    slow = np.argmin(np.abs(Lambda))
    cache = {}

    def w_of(k, z):
        if mode == "aligned":  # w = w_max z / ||z||: pushes outward as hard as allowed
            n = np.linalg.norm(z)
            return w_max * z / n if n > 0 else w_max * unit(rng)
        if mode == "slow":  # all of w along the slowest axis, with the sign of z there
            w = np.zeros(3)
            w[slow] = w_max * (1.0 if z[slow] >= 0 else -1.0)
            return w
        seg = k // hold
        if seg not in cache:  # random direction and magnitude, occasionally full
            mag = w_max * (1.0 if rng.random() < 0.3 else rng.random())
            cache[seg] = mag * unit(rng)
        return cache[seg]

    return w_of


@given(
    Lambda=lam_st,
    w_max=st.floats(0.01, 2.0),
    eps_frac=st.just(1.0) | st.floats(0.02, 1.98),  # eps = lambda: the smallest, sharpest ball
    r_frac=st.sampled_from([1.0, 1.0, 0.999, 0.5, 0.0]) | st.floats(0.0, 1.0),
    mode=st.sampled_from(["random", "aligned", "slow"]),
    on_slow_axis=st.booleans(),
    seed=seed_st,
)
# a start 1e-9 from the centre of the unit ball: the ratio must be 1e-9, not the 0 that the old
# |z| <= 1e-9 cut (then applied on every axis) made of it
@example(Lambda=[-1.0, -1.0, -1.0], w_max=1.0, eps_frac=1.0, r_frac=1e-9, mode="random", on_slow_axis=False, seed=0)
@example(Lambda=[-1.0, -1.0, -1.0], w_max=1.0, eps_frac=1.0, r_frac=1e-9, mode="slow", on_slow_axis=True, seed=0)
def test_ball_is_robustly_invariant(Lambda, w_max, eps_frac, r_frac, mode, on_slow_axis, seed):
    rng = np.random.default_rng(seed)
    Lambda = np.array(Lambda)
    lam = np.min(np.abs(Lambda))
    eps = eps_frac * lam
    tube = design("ball", Lambda, None, w_max, epsilon=eps)
    rho = ball_radius(Lambda, w_max, eps)
    np.testing.assert_allclose(tube.halfwidth, rho, rtol=1e-12)
    if on_slow_axis:
        z0 = np.zeros(3)
        z0[np.argmin(np.abs(Lambda))] = rho * r_frac * rng.choice([-1, 1])
    else:
        z0 = rho * r_frac * unit(rng)
    z = simulate(Lambda, z0, ball_disturbance(mode, rng, Lambda, w_max, hold=int(rng.integers(1, 20))))
    mine = np.linalg.norm(z, axis=1) / rho
    np.testing.assert_allclose(tube.ratio(z), mine, rtol=1e-12, atol=1e-15)
    assert mine.max() <= TOL


@given(Lambda=lam_st, w_max=st.floats(0.01, 2.0), excess=st.floats(1.02, 3.0))
def test_ball_can_be_left_by_a_larger_w(Lambda, w_max, excess):
    """With ||w|| = excess * w_max along the slowest axis, z leaves the eps = lambda ball."""
    Lambda = np.array(Lambda)
    tube = design("ball", Lambda, None, w_max)
    slow = np.argmin(np.abs(Lambda))
    z0 = np.zeros(3)
    z0[slow] = tube.halfwidth[0]

    def w_of(k, z):
        w = np.zeros(3)
        w[slow] = excess * w_max
        return w

    z = simulate(Lambda, z0, w_of, steps=600)
    r = tube.ratio(z)
    assert r.max() > 1 + 0.5 * (excess - 1) * (1 - np.exp(-np.abs(Lambda[slow]) * 12))


def test_ball_radius_sized_on_the_fastest_axis_would_fail():
    """The invariance check is sharp: a ball sized with max |a_ii| instead of min is left."""
    Lambda = np.array([-0.5, -2.0, -1.0])
    w_max = 0.3
    rho_wrong = w_max / 2.0
    z0 = np.array([rho_wrong, 0.0, 0.0])
    z = simulate(Lambda, z0, lambda k, z: np.array([w_max, 0.0, 0.0]))
    assert np.linalg.norm(z, axis=1).max() / rho_wrong > 2.0
    assert design("ball", Lambda, None, w_max).ratio(z).max() <= TOL


@given(Lambda=lam_st, w_max=st.floats(1e-3, 10.0), eps_frac=st.floats(0.01, 1.99))
def test_ball_radius_minimal_at_eps_equal_lambda(Lambda, w_max, eps_frac):
    lam = min(abs(x) for x in Lambda)
    best = design("ball", Lambda, None, w_max, epsilon=lam)
    default = design("ball", Lambda, None, w_max)
    np.testing.assert_allclose(best.halfwidth, w_max / lam, rtol=1e-12)
    np.testing.assert_allclose(default.halfwidth, best.halfwidth, rtol=1e-15)
    other = design("ball", Lambda, None, w_max, epsilon=eps_frac * lam)
    np.testing.assert_allclose(other.halfwidth, ball_radius(Lambda, w_max, eps_frac * lam), rtol=1e-12)
    assert other.halfwidth[0] >= best.halfwidth[0] * (1 - 1e-12)
    if abs(eps_frac - 1) > 1e-3:
        assert other.halfwidth[0] > best.halfwidth[0]
    assert other.shape == "ball" and other.w_norm == w_max
    np.testing.assert_allclose(other.radius, other.halfwidth[0])


@pytest.mark.parametrize("eps", [0.0, -0.1, 1.0, 1.5])
def test_ball_epsilon_out_of_range_is_rejected(eps):
    with pytest.raises(FieldError) as info:
        design("ball", [-0.5, -1.0, -2.0], None, 0.1, epsilon=eps)  # 2 lambda = 1
    assert info.value.field == "tube.epsilon"


@given(Lambda=lam_st, w_max=st.floats(1e-3, 10.0), eps_frac=st.floats(0.01, 1.99), seed=seed_st)
def test_initial_box_is_inside_the_ball(Lambda, w_max, eps_frac, seed):
    lam = min(abs(x) for x in Lambda)
    tube = design("ball", Lambda, None, w_max, epsilon=eps_frac * lam)
    b, rho = tube.initial_box, tube.halfwidth[0]
    corners = np.array(list(itertools.product([-1, 1], repeat=3))) * b
    assert np.all(np.linalg.norm(corners, axis=1) <= rho * (1 + 1e-12))
    # it is the largest such cube: its corners touch the sphere
    np.testing.assert_allclose(np.linalg.norm(corners, axis=1), rho, rtol=1e-12)
    inside = np.random.default_rng(seed).uniform(-1, 1, (1000, 3)) * b
    assert np.all(tube.ratio(inside) <= 1 + 1e-12)


# ------------------------------------------------------------------ box


@given(
    Lambda=lam_st,
    w_axes=st.lists(st.floats(0.01, 2.0), min_size=3, max_size=3),
    start=st.sampled_from(["vertex", "inside", "origin"]),
    mode=st.sampled_from(["random", "worst", "bang"]),
    seed=seed_st,
)
def test_box_is_robustly_invariant(Lambda, w_axes, start, mode, seed):
    rng = np.random.default_rng(seed)
    Lambda, w_axes = np.array(Lambda), np.array(w_axes)
    tube = design("box", Lambda, w_axes, float(np.linalg.norm(w_axes)))
    h = w_axes / np.abs(Lambda)
    np.testing.assert_allclose(tube.halfwidth, h, rtol=1e-12)
    np.testing.assert_allclose(tube.initial_box, h, rtol=1e-12)
    signs = rng.choice([-1.0, 1.0], 3)
    z0 = {"vertex": signs * h, "inside": rng.uniform(-1, 1, 3) * h, "origin": np.zeros(3)}[start]
    hold = int(rng.integers(1, 20))
    cache = {}

    def w_of(k, z):
        if mode == "worst":  # each channel pushes outward at its limit
            return w_axes * np.where(z >= 0, 1.0, -1.0)
        seg = k // hold
        if seg not in cache:
            cache[seg] = w_axes * (rng.uniform(-1, 1, 3) if mode == "random" else rng.choice([-1.0, 1.0], 3))
        return cache[seg]

    z = simulate(Lambda, z0, w_of)
    mine = np.max(np.abs(z) / h, axis=1)
    np.testing.assert_allclose(tube.ratio(z), mine, rtol=1e-12, atol=1e-15)
    assert mine.max() <= TOL


@given(Lambda=lam_st, w_axes=st.lists(st.floats(0.01, 2.0), min_size=3, max_size=3),
       axis=st.integers(0, 2), excess=st.floats(1.02, 3.0), seed=seed_st)
def test_box_can_be_left_by_a_larger_w(Lambda, w_axes, axis, excess, seed):
    Lambda, w_axes = np.array(Lambda), np.array(w_axes)
    tube = design("box", Lambda, w_axes, float(np.linalg.norm(w_axes)))
    z0 = np.random.default_rng(seed).choice([-1.0, 1.0], 3) * tube.halfwidth
    w = w_axes * np.sign(z0)
    w[axis] *= excess
    z = simulate(Lambda, z0, lambda k, z: w, steps=600)
    assert tube.ratio(z).max() > 1 + 0.5 * (excess - 1) * (1 - np.exp(-np.abs(Lambda[axis]) * 12))


@given(Lambda=lam_st, w_axes=st.lists(st.floats(0.0, 2.0), min_size=3, max_size=3))
@example(Lambda=[-3.0, -3.0, -3.0], w_axes=[0.0, 0.0, 2.0799558976563178e-158])  # found by the explore profile
def test_box_is_inside_the_ball_of_the_same_norm_bound(Lambda, w_axes):
    """|w_i| <= w_i_max implies ||w|| <= ||w_max||: the box fits in that ball (docs/method.md section 4.2).

    Norms in a scaled form (np.linalg.norm squares first: for w ~ 1e-158 the squares are subnormal
    and the norm comes out 1e-8 short, which made the ball look smaller than the box)."""
    w_axes = np.array(w_axes)
    box = design("box", Lambda, w_axes, scaled_norm(w_axes))
    ball = design("ball", Lambda, None, scaled_norm(w_axes))
    assert scaled_norm(box.halfwidth) <= ball.halfwidth[0] * (1 + 1e-12) + 1e-300
    if np.max(w_axes) > 1e-150:  # TubeDesign.radius uses np.linalg.norm: exact only above underflow
        np.testing.assert_allclose(box.radius, scaled_norm(box.halfwidth), rtol=1e-14)


@pytest.mark.parametrize("shape", ["ball", "box"])
@pytest.mark.parametrize("size", [1e-9, 1e-12, 1e-100])  # (below ~1e-154 the squares in a norm underflow)
def test_ratio_of_a_tiny_deviation_is_not_rounded_to_zero(shape, size):
    """On axes of non-zero width the ratio is |z| / rho (ball) or max |z_i| / h_i (box) however small
    z is: the 1e-9 cut belongs to zero-width axes only."""
    tube = design(shape, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], 1.0)  # ball rho = 1, box h = 1
    z = size * np.array([0.6, 0.0, 0.8])
    expected = size * (1.0 if shape == "ball" else 0.8)
    np.testing.assert_allclose(tube.ratio(z), expected, rtol=1e-12)
    np.testing.assert_allclose(tube.ratio(np.stack([z, -z, np.zeros(3)])), [expected, expected, 0.0], rtol=1e-12)


def test_box_ratio_with_a_zero_width_axis():
    tube = design("box", [-1.0, -1.0, -1.0], [0.1, 0.1, 0.0], 0.1 * np.sqrt(2))
    np.testing.assert_allclose(tube.ratio(np.array([0.05, -0.1, 0.0])), 1.0)
    np.testing.assert_allclose(tube.ratio(np.array([0.05, 0.0, 1e-12])), 0.5)
    assert tube.ratio(np.array([0.0, 0.0, 1e-6])) == np.inf
    point = design("ball", [-1.0, -1.0, -1.0], None, 0.0)  # a zero-radius ball: the same rule
    assert point.ratio(np.array([1e-12, 0.0, 0.0])) == 0.0 and point.ratio(np.array([1e-6, 0.0, 0.0])) == np.inf


# ------------------------------------------------------------------ support of K Omega

def fibonacci_sphere(n):
    """n nearly uniformly spread unit vectors (spacing ~ sqrt(4 pi / n))."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + np.sqrt(5)) * k
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


SPHERE = fibonacci_sphere(40_000)  # worst angular gap ~0.013 rad: 1 - cos < 1e-4
CUBE = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


def random_K(seed, Lambda):
    rng = np.random.default_rng(seed)
    if rng.random() < 0.5:
        return rng.normal(size=(3, 3)) * rng.uniform(0.1, 5)
    return K_matrix(np.array(Lambda), rng.uniform(-np.pi, np.pi), rng.uniform(-3, 3), rng.uniform(-3, 3))


def support_sym(tube, K):
    """The QP's symbolic support of K Omega (usvx.control.tube.support_sym, as the MPC calls it), evaluated."""
    k = ca.SX.sym("K", 3, 3)
    return np.array(ca.Function("support", [k], [tube_support_sym(tube.shape, ca.DM(tube.halfwidth), k)])(K)).ravel()


@given(Lambda=lam_st, w_max=st.floats(0.01, 2.0), eps_frac=st.floats(0.05, 1.95), seed=seed_st)
def test_support_K_ball_against_sampled_maximum(Lambda, w_max, eps_frac, seed):
    lam = min(abs(x) for x in Lambda)
    tube = design("ball", Lambda, None, w_max, epsilon=eps_frac * lam)
    K = random_K(seed, Lambda)
    points = tube.halfwidth[0] * SPHERE  # the maximum of a linear function is on the sphere
    brute = (points @ K.T).max(axis=0)
    s = tube.support_K(K)
    assert s.shape == (3,)
    assert np.all(brute <= s * (1 + 1e-12))
    assert np.all(brute >= s * (1 - 2e-4))
    np.testing.assert_allclose(support_sym(tube, K), s, rtol=1e-12)


@given(Lambda=lam_st, w_axes=st.lists(st.floats(0.0, 2.0), min_size=3, max_size=3), seed=seed_st)
def test_support_K_box_against_vertices(Lambda, w_axes, seed):
    tube = design("box", Lambda, np.array(w_axes), float(np.linalg.norm(w_axes)))
    K = random_K(seed, Lambda)
    brute = (CUBE * tube.halfwidth @ K.T).max(axis=0)
    s = tube.support_K(K)
    np.testing.assert_allclose(s, brute, rtol=1e-12, atol=1e-15)
    inner = np.random.default_rng(seed).uniform(-1, 1, (2000, 3)) * tube.halfwidth
    assert np.all((inner @ K.T).max(axis=0) <= s + 1e-15)
    np.testing.assert_allclose(support_sym(tube, K), s, rtol=1e-12, atol=1e-15)


def test_support_K_broadcasts():
    rng = np.random.default_rng(3)
    Ks = rng.normal(size=(4, 5, 3, 3))
    for tube in (design("ball", [-1, -2, -3], None, 0.2), design("box", [-1, -2, -3], [0.1, 0.2, 0.3], 0.4)):
        s = tube.support_K(Ks)
        assert s.shape == (4, 5, 3)
        for i, j in itertools.product(range(4), range(5)):
            np.testing.assert_allclose(s[i, j], tube.support_K(Ks[i, j]), rtol=1e-14)


# ------------------------------------------------------------------ linearization error bound


def R(psi):
    c, s = np.cos(psi), np.sin(psi)
    out = np.zeros(np.shape(psi) + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def remainder(psi, e, nu_bar, omega):
    """R(psi + e_psi)(nu_bar + omega) - R(psi) nu_bar - A e - R(psi) omega, vectorized over rows."""
    u, v = nu_bar[:, 0], nu_bar[:, 1]
    Ae = np.zeros_like(e)
    Ae[:, 0] = (-u * np.sin(psi) - v * np.cos(psi)) * e[:, 2]
    Ae[:, 1] = (u * np.cos(psi) - v * np.sin(psi)) * e[:, 2]
    mv = lambda M, x: np.einsum("nij,nj->ni", M, x)  # noqa: E731
    return mv(R(psi + e[:, 2]), nu_bar + omega) - mv(R(psi), nu_bar) - Ae - mv(R(psi), omega)


def disk(rng, n, radius):
    """n points in the plane with norm <= radius, a third of them on the circle."""
    ang = rng.uniform(0, 2 * np.pi, n)
    r = radius * np.where(rng.random(n) < 1 / 3, 1.0, np.sqrt(rng.random(n)))
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


@given(
    eps=st.floats(0.0, 1.5), speed=st.floats(0.0, 5.0), lam_xy=st.floats(0.0, 5.0),
    e_xy=st.floats(0.0, 3.0), seed=seed_st,
)
# a speed whose square is subnormal: np.linalg.norm of nu_bar came out up to 10% short there, so
# the "unit" adversarial direction was longer than 1 and omega broke the bound the lemma assumes
@example(eps=1.0, speed=1e-160, lam_xy=5.0, e_xy=3.0, seed=0)
@example(eps=1.5, speed=5e-324, lam_xy=0.0, e_xy=0.0, seed=1)  # the smallest subnormal speed
def test_linearization_error_bound_holds(eps, speed, lam_xy, e_xy, seed):
    """The remainder of section 3 against the bound of section 4.4, at any scale of the speed.

    Norms of planar vectors are taken with np.hypot (scaled internally, no underflow), and the
    rounding allowance is relative to the size of the terms (speed, lam_xy e_xy), so the check
    keeps its meaning for speeds down to the subnormal range instead of vanishing into an
    absolute tolerance."""
    rng = np.random.default_rng(seed)
    n = 2000
    psi = rng.uniform(-np.pi, np.pi, n)
    e = np.zeros((n, 3))
    e[:, :2] = disk(rng, n, e_xy)
    e[:, 2] = eps * rng.choice([-1.0, 1.0], n) * np.where(rng.random(n) < 0.5, 1.0, rng.random(n))
    nu_bar = np.zeros((n, 3))
    nu_bar[:, :2] = disk(rng, n, speed)
    nu_bar[:, 2] = rng.uniform(-2, 2, n)
    omega = np.zeros((n, 3))
    omega[:, :2] = disk(rng, n, 1.0) * (lam_xy * e_xy + speed * np.abs(e[:, 2]))[:, None]
    # adversarial third: omega = |omega| J nu_bar / |nu_bar| adds in phase with the nu_bar term
    adv = slice(0, n // 3)
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    # unit vectors in a scaled form: divide by the largest component first, so that neither the
    # square (underflow) nor the rounding of a subnormal norm can make them longer than 1
    big = np.abs(nu_bar[adv, :2]).max(axis=1, keepdims=True)
    nb = nu_bar[adv, :2] / np.where(big > 0, big, 1.0)
    nrm = np.hypot(nb[:, 0], nb[:, 1])[:, None]
    dirs = np.where(nrm > 0, nb @ J.T / np.where(nrm > 0, nrm, 1), 0.0)
    assert np.all(np.hypot(dirs[:, 0], dirs[:, 1]) <= 1 + 1e-15)  # omega within the lemma's assumption
    omega[adv, :2] = dirs * (lam_xy * e_xy + speed * np.abs(e[adv, 2]))[:, None]
    omega[:, 2] = rng.uniform(-2, 2, n)
    rem = remainder(psi, e, nu_bar, omega)
    bound = linearization_error_bound(eps, speed, lam_xy, e_xy)
    np.testing.assert_allclose(rem[:, 2], 0.0, atol=1e-12)  # the heading channel is linear
    # rounding in remainder(): a few ulps of the terms it subtracts, |nu_bar| + |omega|
    rounding = 1e-14 * (speed * (1 + eps) + lam_xy * e_xy) + 1e-300
    assert np.all(np.hypot(rem[:, 0], rem[:, 1]) <= bound * (1 + 1e-9) + rounding)


def test_linearization_error_bound_is_tight_for_small_heading_error():
    """At the worst alignment the remainder approaches 1.5 speed eps^2 + lam e_xy eps as eps -> 0."""
    speed, lam_xy, e_xy, psi = 2.0, 0.5, 0.3, 0.4
    nu = np.array([[speed * np.cos(0.3), speed * np.sin(0.3), 0.1]])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    for eps in (1e-2, 1e-3):
        e = np.array([[0.0, 0.0, eps]])
        omega = np.zeros((1, 3))
        omega[0, :2] = J @ nu[0, :2] / speed * (lam_xy * e_xy + speed * eps)
        rem = np.linalg.norm(remainder(np.array([psi]), e, nu, omega)[0, :2])
        bound = linearization_error_bound(eps, speed, lam_xy, e_xy)
        assert 0.98 * bound <= rem <= bound
