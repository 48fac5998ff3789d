"""Tests for usvx.control.observer (docs/method.md section 5.6: the offset-free tube's disturbance observer).

Per earth-frame axis the observer's errors obey the linear system

    eps_dot = d_tilde - L1 eps,    d_tilde_dot = d_dot - L2 eps

and section 5.6 derives |d_tilde(t)| <= |g(t)| c + rho ||g||_1 <= W = Observer.error_bound(rho, c).
The derivation is checked here against an independent simulation: exact integration of that
system (and of the tube deviation z_dot = a z + d_tilde coupled to it) for piecewise-constant
d_dot, by the matrix exponential of the system augmented with the held input (scipy.linalg.expm),
sampled on a grid fine against the fastest pole. usvx's impulse_response and norms never enter a
simulation; g is the simulated free response of d_tilde from d_tilde(0) = 1. Checked: the bound
under admissible d_dot (random, bang-bang, constant), its tightness (the worst-case d_dot reaches
it), invariance of the box tube h = W / |a| sized with it, that a faster ramp leaves the tube,
stable() against Routh-Hurwitz and the growth of unstable errors, and impulse_response against
scipy.signal.impulse.

Sections 7-8: the observer the controller runs, sampled once per interval dt with d_hat held (section
5.6's SampledObserver, Estimator): its bound W against an exact drift simulation through usvx's own
update (held, tight for real discrete poles, the initial error exactly), the pole matching, W -> the
continuous bound as dt -> 0, the tail bound of a slow observer; and the two kinematic quadratures
(exact for a linear heading with nu held, order 3 for nu applied continuously).
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.optimize import brentq
from scipy.signal import impulse

from usvx.control.observer import Observer, impulse_response

RTOL = 1e-9
ATOL = 1e-15  # m/s: only for bounds that are (nearly) zero
SAMPLES_PER_FAST = 50  # grid step h = 1 / (50 * fastest pole rate)
MAX_STEPS = 100_000  # cap on the grid (the horizon shrinks, the step never grows)
seed_st = st.integers(0, 2**32 - 1)

# Observer gains per axis: (L1, L2). From a bandwidth and damping (from_bandwidth's parametrization),
# or explicit, with L2 = q L1^2 (q > 1/4 underdamped, q = 1/4 a double pole, q < 1/4 overdamped;
# q in [1/60, 3] is damping 3.9 down to 0.29).
bw_gains_st = st.tuples(st.floats(0.3, 10.0), st.floats(0.3, 2.0)).map(lambda p: (2 * p[1] * p[0], p[0] ** 2))
explicit_gains_st = st.tuples(st.floats(0.2, 20.0), st.floats(1 / 60, 3.0) | st.just(0.25)).map(
    lambda p: (p[0], p[1] * p[0] ** 2))
gains_st = bw_gains_st | explicit_gains_st
axes_gains_st = st.lists(gains_st, min_size=3, max_size=3)
rho_st = st.lists(st.just(0.0) | st.floats(0.0, 2.0), min_size=3, max_size=3)
c_st = st.lists(st.just(0.0) | st.floats(0.0, 2.0), min_size=3, max_size=3)


def make_observer(gains) -> Observer:
    L1, L2 = (np.array(x, float) for x in zip(*gains))
    return Observer(L1=L1, L2=L2, d_hat0=np.zeros(3))


# ------------------------------------------------------------------ the independent simulation


def error_system(L1, L2, a=None):
    """(A, B) of x = [eps, d_tilde] (and z when a is given) with input d_dot."""
    if a is None:
        return np.array([[-L1, 1.0], [-L2, 0.0]]), np.array([0.0, 1.0])
    return np.array([[-L1, 1.0, 0.0], [-L2, 0.0, 0.0], [0.0, 1.0, a]]), np.array([0.0, 1.0, 0.0])


def pole_rates(A):
    """(slowest, fastest) |Re| and |lambda| of A's eigenvalues (numpy's eig, not usvx)."""
    lam = np.linalg.eigvals(A)
    return float(np.min(np.abs(lam.real))), float(np.max(np.abs(lam)))


class ExactSim:
    """x_dot = A x + B u with u held over segments, integrated exactly: the augmented state [x, u]
    evolves by expm([[A, B], [0, 0]] t). Samples on the grid t0 + j h of each segment (the powers
    of expm(M h), by doubling) and at every segment's end (expm of the remainder)."""

    def __init__(self, A, B, h, horizon):
        n = len(B)
        self.n, self.h = n, h
        self.M = np.zeros((n + 1, n + 1))
        self.M[:n, :n], self.M[:n, n] = A, B
        k = int(np.ceil(horizon / h)) + 1
        P = np.empty((k + 1, n + 1, n + 1))
        P[0], P[1] = np.eye(n + 1), expm(self.M * h)
        filled = 1
        while filled < k:  # P[filled + j] = P[j] P[filled]
            m = min(filled, k - filled)
            P[filled + 1:filled + 1 + m] = P[1:1 + m] @ P[filled]
            filled += m
        self.P = P

    def run(self, x0, policy, horizon):
        """policy(t, x) -> (duration, u). Returns the sample times and states (rows)."""
        t, x = 0.0, np.asarray(x0, float)
        ts, xs = [np.array([0.0])], [x[None, :]]
        while t < horizon * (1 - 1e-12):
            dur, u = policy(t, x)
            dur = min(dur, horizon - t)
            k = min(int(np.floor(dur / self.h * (1 + 1e-12))), len(self.P) - 1)
            xa = np.append(x, u)
            if k:
                seg = self.P[1:k + 1] @ xa
                ts.append(t + self.h * np.arange(1, k + 1))
                xs.append(seg[:, :self.n])
                xa = seg[-1]
            rem = dur - k * self.h
            if rem > 1e-9 * self.h:
                xa = expm(self.M * rem) @ xa
                ts.append(np.array([t + dur]))
                xs.append(xa[None, :self.n])
            x, t = xa[:self.n], t + dur
        return np.concatenate(ts), np.concatenate(xs)


def schedule(segments):
    """A policy that plays a fixed list of (duration, u)."""
    it = iter(segments)
    return lambda t, x: next(it, (np.inf, 0.0))


def random_rates(rng, rho, h, horizon, slow, values="uniform"):
    """Piecewise-constant d_dot with |d_dot| <= rho, switching at random times (on the sample grid:
    each segment is a whole number of steps h, so no extra matrix exponential is needed)."""
    mean = rng.uniform(0.05, 3.0) / slow
    out, t = [], 0.0
    while t < horizon:
        dur = h * max(1, int(round(rng.exponential(mean) / h)))
        if values == "bang" or rng.random() < 0.3:
            u = rho * rng.choice([-1.0, 1.0])
        else:
            u = rho * rng.uniform(-1.0, 1.0)
        out.append((dur, u))
        t += dur
    return out


def grid(A, periods=8.0):
    """(h, horizon, slowest rate): h fine against the fastest pole, the horizon a whole number of
    steps, about `periods` slowest time constants (fewer if that would take more than MAX_STEPS)."""
    slow, fast = pole_rates(A)
    h = 1.0 / (SAMPLES_PER_FAST * fast)
    return h, h * min(int(np.ceil(periods / slow / h)), MAX_STEPS), slow


def free_response(L1, L2, horizon, steps):
    """g on a uniform grid of `steps` intervals over [0, horizon]: d_tilde from d_tilde(0) = 1."""
    A, B = error_system(L1, L2)
    sim = ExactSim(A, B, horizon / steps, horizon)
    t, x = sim.run([0.0, 1.0], schedule([(horizon, 0.0)]), horizon)
    return t, x[:, 1]


def g_exact(L1, L2, t):
    """g(t) by one matrix exponential (for root finding)."""
    A, _ = error_system(L1, L2)
    return float(expm(A * t)[1, 1])


def worst_case_rates(L1, L2, rho, T, steps):
    """The d_dot on [0, T] that maximizes d_tilde(T): rho sign(g(T - t)), with the zero crossings of g
    located by brentq on g_exact. Returns (segments, g(T), trapezoid of |g| on [0, T], t, g)."""
    t, g = free_response(L1, L2, T, steps)
    idx = np.nonzero(np.sign(g[:-1]) * np.sign(g[1:]) < 0)[0]
    zeros = [brentq(lambda s: g_exact(L1, L2, s), t[i], t[i + 1], xtol=1e-15) for i in idx]
    knots = np.array([0.0] + zeros + [T])  # in s = T - t
    segs = []
    for lo, hi in zip(knots[:-1][::-1], knots[1:][::-1]):  # t from 0: s from T down to 0
        sign = 1.0 if g_exact(L1, L2, 0.5 * (lo + hi)) >= 0 else -1.0
        segs.append((hi - lo, rho * sign))
    a = np.abs(g)
    l1 = float(np.sum(0.5 * (a[1:] + a[:-1]) * np.diff(t)))
    return segs, float(g[-1]), l1, t, g


def below(value, bound):
    return value <= bound * (1 + RTOL) + ATOL


# ------------------------------------------------------------------ 1. the estimation-error bound


@given(gains=axes_gains_st, rho=rho_st, c=c_st,
       start=st.sampled_from(["+c", "-c", "inside", "zero"]),
       mode=st.sampled_from(["random", "bang", "constant"]), seed=seed_st)
@example(gains=[(2.0, 1.0)] * 3, rho=[1.0] * 3, c=[1.0] * 3, start="+c", mode="constant", seed=0)  # double pole
@example(gains=[(0.6, 1.0), (1.0, 10.0), (10.0, 1.0)], rho=[1.0] * 3, c=[0.5] * 3, start="+c", mode="bang", seed=1)
@example(gains=[(20.0, 20.0**2 / 60)] * 3, rho=[2.0] * 3, c=[0.0] * 3, start="zero", mode="constant", seed=2)
def test_estimation_error_bound_holds(gains, rho, c, start, mode, seed):
    """max_t |d_tilde(t)| <= error_bound(rho, c) for eps(0) = 0, |d_tilde(0)| <= c, |d_dot| <= rho.

    `constant` (d_dot = rho with the sign of d_tilde(0), or +rho) is the worst case when g >= 0
    (damping >= 1): d_tilde then creeps up to rho ||g||_1 = rho L1 / L2 from below."""
    rng = np.random.default_rng(seed)
    obs = make_observer(gains)
    W = obs.error_bound(np.array(rho), np.array(c))
    assert W.shape == (3,)
    for i, (L1, L2) in enumerate(gains):
        A, B = error_system(L1, L2)
        h, T, slow = grid(A, periods=40.0 if mode == "constant" else 8.0)  # constant: to within e^-40
        d0 = {"+c": c[i], "-c": -c[i], "inside": c[i] * rng.uniform(-1, 1), "zero": 0.0}[start]
        if mode == "constant":
            segs = [(T, rho[i] * (1.0 if d0 >= 0 else -1.0))]
        else:
            segs = random_rates(rng, rho[i], h, T, slow, values="bang" if mode == "bang" else "uniform")
        assert all(abs(u) <= rho[i] for _, u in segs)
        _, x = ExactSim(A, B, h, T).run([0.0, d0], schedule(segs), T)
        peak = np.abs(x[:, 1]).max()
        assert below(peak, W[i]), (i, peak, W[i], peak / W[i] - 1 if W[i] else None)


# ------------------------------------------------------------------ 2. the bound is tight


@given(gains=gains_st, rho=st.floats(0.01, 2.0), c=st.just(0.0) | st.floats(0.0, 2.0),
       periods=st.floats(0.1, 10.0), axis=st.integers(0, 2))
@example(gains=(0.6, 1.0), rho=1.0, c=1.0, periods=3.0, axis=0)  # damping 0.3: many sign changes of g
@example(gains=(2.0, 1.0), rho=1.0, c=0.5, periods=5.0, axis=1)  # double pole
def test_bound_is_reached_by_the_worst_case(gains, rho, c, periods, axis):
    """d_dot = rho sign(g(T - t)), d_tilde(0) = c sign(g(T)) reach |g(T)| c + rho int_0^T |g|, and for
    a long T (c = 0) the rho ||g||_1 part of error_bound to within 1%."""
    L1, L2 = gains
    A, B = error_system(L1, L2)
    slow, fast = pole_rates(A)
    T = periods / slow
    steps = min(int(np.ceil(T * fast * SAMPLES_PER_FAST)), MAX_STEPS)
    segs, gT, l1_T, t, g = worst_case_rates(L1, L2, rho, T, steps)
    assert abs(g[0] - 1.0) <= 1e-15
    d0 = c * (1.0 if gT >= 0 else -1.0)
    _, x = ExactSim(A, B, T / steps, T).run([0.0, d0], schedule(segs), T)
    target = abs(gT) * c + rho * l1_T
    assert x[-1, 1] >= 0.99 * target
    others = [(1.0, 1.0)] * 3  # the axis under test among other gains: error_bound is per axis
    others[axis] = gains
    W = make_observer(others).error_bound(np.full(3, rho), np.full(3, c))
    assert below(np.abs(x[:, 1]).max(), W[axis])

    T_long = 12.0 / slow  # int_T^inf |g| ~ e^-12 of ||g||_1
    steps = min(int(np.ceil(T_long * fast * SAMPLES_PER_FAST)), MAX_STEPS)
    segs, _, l1_long, _, _ = worst_case_rates(L1, L2, rho, T_long, steps)
    _, x = ExactSim(A, B, T_long / steps, T_long).run([0.0, 0.0], schedule(segs), T_long)
    W_rho = make_observer(others).error_bound(np.full(3, rho), np.zeros(3))[axis]
    assert abs(x[-1, 1] / W_rho - 1) <= 0.01, (x[-1, 1], W_rho)
    assert abs(rho * l1_long / W_rho - 1) <= 0.01


def test_exact_worst_case_underdamped_stays_within_the_bound():
    """The worst case of section 5.6 with its switching times at the zero crossings of g (brentq),
    integrated exactly over 60 slowest time constants, against error_bound at the test's 1e-9.
    It reaches 2.36661927365675; the closed-form ||g||_1 of error_bound is 2.36661927365672 (a
    quadrature of it, used before, gave 2.36661926714051: 2.8e-9 short, caught by this test)."""
    L1, L2 = 0.6, 1.0  # from_bandwidth(1.0, 0.3)
    obs = Observer.from_bandwidth(1.0, 0.3, np.zeros(3))
    np.testing.assert_allclose([obs.L1[0], obs.L2[0]], [L1, L2], rtol=1e-15)
    A, B = error_system(L1, L2)
    slow, fast = pole_rates(A)
    T = 60.0 / slow  # int_T^inf |g| ~ e^-60: negligible
    segs, _, _, _, _ = worst_case_rates(L1, L2, 1.0, T, 40_000)
    _, x = ExactSim(A, B, T / 40_000, T).run([0.0, 0.0], schedule(segs), T)
    W = obs.error_bound(1.0, 0.0)[0]
    reached = x[-1, 1]
    assert below(reached, W), f"d_tilde(T) = {reached!r} > W = {W!r} (relative excess {reached / W - 1:.3e})"


# ------------------------------------------------------------------ 3. the offset-free tube is invariant


@given(gains=axes_gains_st, Lambda=st.lists(st.floats(-3.0, -0.1), min_size=3, max_size=3), rho=rho_st, c=c_st,
       start=st.sampled_from(["vertex", "inside", "origin"]),
       mode=st.sampled_from(["random", "bang", "outward", "push"]), seed=seed_st)
@example(gains=[(2.0, 1.0)] * 3, Lambda=[-3.0, -1.0, -0.1], rho=[1.0] * 3, c=[1.0] * 3, start="vertex",
         mode="outward", seed=0)
@example(gains=[(0.6, 1.0)] * 3, Lambda=[-3.0, -1.0, -0.1], rho=[0.0] * 3, c=[1.0] * 3, start="vertex",
         mode="outward", seed=0)  # rho = 0: z starts on the boundary with z_dot = -W + c = 0
def test_offset_free_box_tube_is_invariant(gains, Lambda, rho, c, start, mode, seed):
    """z_dot = a_ii z + d_tilde, d_tilde from the observer error system: |z_i| <= W_i / |a_ii|."""
    rng = np.random.default_rng(seed)
    W = make_observer(gains).error_bound(np.array(rho), np.array(c))
    h_tube = W / np.abs(np.array(Lambda))
    for i, ((L1, L2), a) in enumerate(zip(gains, Lambda)):
        A, B = error_system(L1, L2, a)
        h, T, slow = grid(A)
        s = rng.choice([-1.0, 1.0])
        z0 = {"vertex": s * h_tube[i], "inside": rng.uniform(-1, 1) * h_tube[i], "origin": 0.0}[start]
        d0 = c[i] * rng.uniform(-1, 1) if start == "inside" else s * c[i]
        if mode == "push":  # d_dot = rho sign(z), held over a few steps (piecewise constant, admissible)
            hold = int(rng.integers(5, 50)) * h
            policy = lambda t, x, r=rho[i]: (hold, r * (1.0 if x[2] >= 0 else -1.0))  # noqa: E731
        elif mode == "outward":
            policy = schedule([(T, s * rho[i])])
        else:
            policy = schedule(random_rates(rng, rho[i], h, T, slow, values="bang" if mode == "bang" else "uniform"))
        _, x = ExactSim(A, B, h, T).run([0.0, d0, z0], policy, T)
        assert below(np.abs(x[:, 1]).max(), W[i])
        z_max = np.abs(x[:, 2]).max()
        assert below(z_max, h_tube[i]), (i, z_max, h_tube[i])


# ------------------------------------------------------------------ 4. beyond the bound the tube is left


@given(wo=st.floats(0.3, 10.0), damping=st.floats(1.0, 2.0), a=st.floats(-3.0, -0.1),
       rho=st.floats(0.01, 2.0), axis=st.integers(0, 2))
@example(wo=1.0, damping=1.0, a=-1.0, rho=1.0, axis=0)
def test_a_faster_ramp_leaves_the_tube(wo, damping, a, rho, axis):
    """A ramp of rate 3 rho drives d_tilde to 3 rho L1 / L2 = 3 W (damping >= 1: ||g||_1 = G(0)) and
    z to 3 h; at rate exactly rho z stays inside."""
    obs = Observer.from_bandwidth(wo, damping, np.zeros(3))
    L1, L2 = float(obs.L1[axis]), float(obs.L2[axis])
    rates = np.full(3, rho)
    W = obs.error_bound(rates, np.zeros(3))[axis]
    np.testing.assert_allclose(W, rho * L1 / L2, rtol=1e-9)
    h_tube = W / abs(a)
    A, B = error_system(L1, L2, a)
    slow, fast = pole_rates(A)
    T = 10.0 / slow
    h = T / min(int(np.ceil(T * fast * SAMPLES_PER_FAST)), MAX_STEPS)
    sim = ExactSim(A, B, h, T)
    _, fast_ramp = sim.run([0.0, 0.0, 0.0], schedule([(T, 3 * rho)]), T)
    assert np.abs(fast_ramp[:, 2]).max() / h_tube > 1.5
    np.testing.assert_allclose(fast_ramp[-1, 1], 3 * rho * L1 / L2, rtol=1e-3)
    _, ramp = sim.run([0.0, 0.0, 0.0], schedule([(T, rho)]), T)
    assert np.abs(ramp[:, 2]).max() / h_tube <= 1.0


# ------------------------------------------------------------------ 5. unstable gains

gain_any_st = st.floats(-5.0, 5.0) | st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-300])


@given(L1=st.lists(gain_any_st, min_size=3, max_size=3), L2=st.lists(gain_any_st, min_size=3, max_size=3))
@example(L1=[1.0, 1.0, 1.0], L2=[1.0, 1.0, 0.0])
@example(L1=[1.0, -0.0, 1.0], L2=[1.0, 1.0, 1.0])
@example(L1=[5e-324] * 3, L2=[5e-324] * 3)
def test_stable_iff_all_gains_positive(L1, L2):
    obs = Observer(L1=np.array(L1), L2=np.array(L2), d_hat0=np.zeros(3))
    assert obs.stable() is (all(x > 0 for x in L1) and all(x > 0 for x in L2))


@given(wo=st.floats(0.3, 10.0), damping=st.floats(0.3, 2.0))
def test_from_bandwidth_is_stable(wo, damping):
    obs = Observer.from_bandwidth(wo, damping, np.zeros(3))
    assert obs.stable()
    np.testing.assert_allclose(obs.L1, 2 * damping * wo, rtol=1e-15)
    np.testing.assert_allclose(obs.L2, wo**2, rtol=1e-15)


@given(L1=st.floats(0.05, 5.0), L2=st.floats(0.05, 5.0), which=st.sampled_from(["L1<0", "L2<0", "both<0"]),
       c=st.floats(0.01, 2.0))
def test_unstable_error_grows(L1, L2, which, c):
    """An unstable pair: the free error from |d_tilde(0)| = c grows past 10 c within 20 growth times."""
    L1 = -L1 if which in ("L1<0", "both<0") else L1
    L2 = -L2 if which in ("L2<0", "both<0") else L2
    assert not Observer(L1=np.full(3, L1), L2=np.full(3, L2), d_hat0=np.zeros(3)).stable()
    growth = float(np.max(np.roots([1.0, L1, L2]).real))  # the right-half-plane pole's rate
    assert growth > 0
    T = 20.0 / (abs(L1) if which == "L1<0" else growth)
    A, B = error_system(L1, L2)
    _, x = ExactSim(A, B, T / 2000, T).run([0.0, c], schedule([(T, 0.0)]), T)
    assert np.abs(x[:, 1]).max() > 10 * c


# ------------------------------------------------------------------ 6. impulse_response


@pytest.mark.parametrize("config", ["real", "double", "complex", "near_double_real", "near_double_complex"])
@given(scale=st.floats(0.3, 10.0), frac=st.floats(0.0, 1.0))
@example(scale=1.0, frac=0.0)
@example(scale=1.0, frac=1.0)
def test_impulse_response_against_scipy(config, scale, frac):
    """g of (s + L1) / (s^2 + L1 s + L2) against scipy.signal.impulse and the simulated free response,
    for each pole configuration; near_double: damping 1 +- 10^-14..10^-4, on both sides of the
    double-pole branch's threshold |disc| <= 1e-12 L1^2."""
    near = 10.0 ** (-14 + 10 * frac)
    zeta = {"real": 1.05 + 1.95 * frac, "double": 1.0, "complex": 0.1 + 0.85 * frac,
            "near_double_real": 1 + near, "near_double_complex": 1 - near}[config]
    L1 = 2 * zeta * scale
    L2 = L1 * L1 / 4 if config == "double" else scale**2
    disc = L1 * L1 - 4 * L2
    if config in ("real", "near_double_real"):
        assert disc > 0
    elif config == "complex":
        assert disc < 0
    A, _ = error_system(L1, L2)
    slow, fast = pole_rates(A)
    T = 15.0 / slow
    t = np.linspace(0.0, T, min(int(np.ceil(T * fast * 20)), 20_000) + 1)
    g = impulse_response(L1, L2, t)
    _, ref = impulse(([1.0, L1], [1.0, L1, L2]), T=t)
    np.testing.assert_allclose(g, ref, rtol=0, atol=1e-9)
    _, sim = free_response(L1, L2, T, len(t) - 1)
    np.testing.assert_allclose(g, sim, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ 7. the sampled observer (the controller's)
#
# docs/method.md section 5.6: the controller runs the observer once per sampling interval dt on the increment
# model eta_k+1 = eta_k + Q_k + dt a_k, holding d_hat_k over [t_k, t_k+1), and sizes the tube for
#     W = sup|h| c + ||h||_1 (rho dt + 2 q) + rho dt / 2 + q        (SampledObserver.error_bound)
# Checked here against an independent simulation: the vessel at rest (nu = 0, so the kinematic quadrature is
# exactly 0 and q = 0) drifting with a d(t) whose rate is piecewise constant on a fine grid, so that the pose
# increments are exact (the trapezoid is exact on each linear piece) and the largest |d(t) - d_hat_k| over
# an interval sits on the grid. The estimator under test is usvx's own (Estimator.update, fed the poses).

from usvx.control.observer import SampledObserver, kinematic_increment, quadrature_weights  # noqa: E402

FINE = 8  # grid points per sampling interval of the drift simulation


def drift(rng, rho, dt, n_intervals, d0, mode):
    """d on the fine grid (n_intervals * FINE + 1, 3) with |d_dot_i| <= rho_i, and the pose of a vessel at rest
    drifting with it (exact: d is linear on each fine step)."""
    n, tau = n_intervals * FINE, dt / FINE
    rho = np.asarray(rho, float)
    if mode == "ramp":
        u = np.tile(rho, (n, 1))
    elif mode == "constant":
        u = np.zeros((n, 3))
    else:  # random switching, bang-bang or uniform, held over random whole numbers of fine steps
        u = np.empty((n, 3))
        j = 0
        while j < n:
            k = int(rng.integers(1, 6 * FINE))
            value = rng.choice([-1.0, 1.0], 3) if mode == "bang" else rng.uniform(-1, 1, 3)
            u[j:j + k] = value * rho
            j += k
    d = np.vstack([d0, np.asarray(d0, float) + np.cumsum(u * tau, axis=0)])
    eta = np.vstack([np.zeros(3), np.cumsum(0.5 * tau * (d[1:] + d[:-1]), axis=0)])
    return d, eta


def estimation_errors(design: SampledObserver, d, eta, dt):
    """max over each interval k of |d(t) - d_hat_k| per axis, d_hat_k from usvx's Estimator fed the poses
    (and nu = 0) of each interval's FINE + 1 points."""
    est = design.start()
    n = (len(d) - 1) // FINE
    worst = np.zeros((n, 3))
    for k in range(n):
        seg = slice(k * FINE, (k + 1) * FINE + 1)
        worst[k] = np.abs(d[seg] - est.d_hat).max(axis=0)
        est.update(eta[seg].T, np.zeros((3, FINE + 1)), held=bool(k % 2))  # either quadrature: Q = 0 at rest
    return worst


def sampled(gains, dt, d_hat0=(0.0, 0.0, 0.0)) -> SampledObserver:
    L1, L2 = (np.array(x, float) for x in zip(*gains))
    return Observer(L1, L2, np.asarray(d_hat0, float)).sampled(dt)


def intervals_for(design: SampledObserver, periods: float = 12.0) -> int:
    """Enough intervals for the slowest discrete pole to decay by e^-periods (at most 6000)."""
    r = max(abs(np.linalg.eigvals(design.F(i))).max() for i in range(3))
    return int(min(6000, np.ceil(periods / max(-np.log(r), 1e-9))))


# sampled gains: continuous poles whose |s| dt lies in [0.02, 2] (the resolvable range) and damping 0.3..3
dt_st = st.sampled_from([0.05, 0.1, 0.2])
sgains_st = st.tuples(st.floats(0.2, 10.0), st.floats(0.3, 3.0)).map(lambda p: (2 * p[1] * p[0], p[0] ** 2))


@given(gains=st.lists(sgains_st, min_size=3, max_size=3), dt=dt_st, rho=rho_st, d0=c_st,
       d_hat0=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
       mode=st.sampled_from(["random", "bang", "ramp", "constant"]), seed=seed_st)
@example(gains=[(2.0, 1.0)] * 3, dt=0.1, rho=[1.0] * 3, d0=[1.0] * 3, d_hat0=[0.0] * 3, mode="ramp", seed=0)
@example(gains=[(0.6, 1.0), (8.0, 16.0), (20.0, 1.0)], dt=0.2, rho=[1.0] * 3, d0=[0.5] * 3, d_hat0=[-0.5] * 3,
         mode="bang", seed=1)
def test_sampled_estimation_error_bound_holds(gains, dt, rho, d0, d_hat0, mode, seed):
    """max over t of |d(t) - d_hat_k| (t in [t_k, t_k+1)) <= W = error_bound(rho, c) for |d_dot| <= rho,
    |a_0 - d_hat0| <= c, no quadrature error."""
    rng = np.random.default_rng(seed)
    design = sampled(gains, dt, d_hat0)
    n = min(intervals_for(design), 1500)
    d, eta = drift(rng, rho, dt, n, d0, mode)
    c = np.abs(d[:FINE + 1]).max(axis=0) + np.abs(d_hat0)  # bounds |a_0 - d_hat0|: a_0 is d's first mean
    W = design.error_bound(np.array(rho), c)
    worst = estimation_errors(design, d, eta, dt).max(axis=0)
    assert np.all(worst <= W * (1 + RTOL) + ATOL), (worst, W)


@given(gains=sgains_st, dt=dt_st, rho=st.floats(0.01, 2.0))
@example(gains=(2.0, 1.0), dt=0.1, rho=1.0)  # a double pole
@example(gains=(8.0, 16.0), dt=0.1, rho=1.0)  # the default observer: bandwidth 4, damping 1
def test_sampled_bound_is_reached_by_a_ramp_when_h_is_positive(gains, dt, rho):
    """With h_k >= 0 for all k (real discrete poles here) the ramp d = rho t is the worst case: the error at
    an interval's end tends to rho dt ||h||_1 + rho dt / 2, W's rate part, from below (to 1%)."""
    design = sampled([gains] * 3, dt)
    F = design.F(0)
    v, hs = np.array([0.0, 1.0]), []
    for _ in range(intervals_for(design, 30.0)):
        hs.append(v[1])
        v = F @ v
    if np.min(hs) < 0:
        return  # h changes sign (complex poles): the ramp is not the worst case, and no d reaches every term
    n = intervals_for(design, 30.0)
    d, eta = drift(None, [rho] * 3, dt, n, np.zeros(3), "ramp")
    reached = estimation_errors(design, d, eta, dt)[-1, 0]
    W = design.error_bound(np.full(3, rho), np.zeros(3))[0]
    assert reached <= W * (1 + RTOL)
    assert reached >= 0.99 * W, (reached, W)


def test_sampled_initial_error_is_reached_and_decays():
    """A constant d: |d - d_hat_k| = |h_k| c exactly, the first interval's c is W (sup|h| = h_0 = 1)."""
    design = sampled([(8.0, 16.0)] * 3, 0.1)
    c = np.array([0.3, -0.2, 0.05])
    d, eta = drift(None, np.zeros(3), 0.1, 200, c, "constant")
    worst = estimation_errors(design, d, eta, 0.1)
    np.testing.assert_allclose(worst[0], np.abs(c), rtol=1e-15)
    np.testing.assert_allclose(design.error_bound(np.zeros(3), np.abs(c)), np.abs(c), rtol=1e-12)
    assert np.all(worst[-1] < 1e-12)
    F, v = design.F(0), np.array([0.0, 1.0])  # the sequence is h_k c
    for k in range(20):
        np.testing.assert_allclose(worst[k], np.abs(v[1] * c), rtol=1e-9, atol=1e-16)
        v = F @ v


@given(L1=st.floats(0.05, 50.0), q=st.floats(1 / 60, 3.0), dt=st.floats(0.001, 0.5))
def test_pole_matching(L1, q, dt):
    """The eigenvalues of the error matrix F are exp(s dt), s the roots of s^2 + L1 s + L2 (L2 = q L1^2)."""
    L2 = q * L1 * L1
    design = Observer(np.full(3, L1), np.full(3, L2), np.zeros(3)).sampled(dt)
    z = np.sort_complex(np.linalg.eigvals(design.F(0)).astype(complex))
    want = np.sort_complex(np.exp(np.roots([1.0, L1, L2]).astype(complex) * dt))
    assert np.allclose(np.sort(z.real), np.sort(want.real), atol=1e-7) and np.allclose(
        np.sort(np.abs(z.imag)), np.sort(np.abs(want.imag)), atol=1e-7)  # a double pole splits by ~sqrt(eps)


@pytest.mark.parametrize("gains", [(8.0, 16.0), (0.6, 1.0), (2.0, 0.5)])
def test_sampled_bound_tends_to_the_continuous_one(gains):
    """dt -> 0: dt ||h||_1 -> ||g||_1 and W_sampled -> W_continuous (the hold's drift rho dt / 2 vanishes)."""
    obs = Observer(np.full(3, gains[0]), np.full(3, gains[1]), np.zeros(3))
    W_c = obs.error_bound(1.0, 0.5)[0]
    gaps = [abs(obs.sampled(dt).error_bound(1.0, 0.5)[0] - W_c) for dt in (0.1, 0.01, 0.001)]
    assert gaps[2] < gaps[1] < gaps[0] and gaps[2] < 1e-2 * W_c, gaps


def test_sampled_norms_of_a_slow_observer_are_bounded_not_truncated():
    """Where the sum stops early (MAX_STEPS), the rest is bounded: the result is >= the true norm."""
    from usvx.control import observer as om
    design = sampled([(0.02, 1e-4)] * 3, 0.1)  # s ~ -0.01: 1 - |z| ~ 1e-3
    peak, l1 = design.norms()[0]
    assert peak == 1.0 and np.isfinite(l1)
    old = om.MAX_STEPS
    try:
        om.MAX_STEPS = om.BLOCK  # stop after one block: the tail bound takes over
        om._sampled_norms.cache_clear()
        peak_cut, l1_cut = design.norms()[0]
    finally:
        om.MAX_STEPS = old
        om._sampled_norms.cache_clear()
    assert peak_cut >= peak and l1_cut >= l1 * (1 - 1e-12)


# ------------------------------------------------------------------ 8. the kinematic quadrature


@given(psi0=st.floats(-4.0, 4.0), r=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4),
       uv=st.lists(st.floats(-6.0, 6.0), min_size=8, max_size=8), dt=st.floats(0.01, 0.5))
def test_held_quadrature_is_exact_for_a_linear_heading(psi0, r, uv, dt):
    """nu held over each step, the heading linear in between (d_psi constant): the increment equals the
    integral of R(psi) nu (scipy's quad on cos and sin)."""
    from scipy.integrate import quad
    S, h = 4, dt / 4
    psi = psi0 + np.concatenate([[0.0], np.cumsum(np.array(r) * h)])
    nu = np.zeros((3, S + 1))
    nu[0, :S], nu[1, :S], nu[2, :S] = uv[:4], uv[4:], r
    eta = np.zeros((3, S + 1))
    eta[2] = psi
    want = np.zeros(3)
    for i in range(S):
        ph = lambda t, i=i: psi[i] + r[i] * t  # noqa: E731
        c = quad(lambda t: np.cos(ph(t)), 0, h, epsabs=1e-15, epsrel=1e-13)[0]
        s = quad(lambda t: np.sin(ph(t)), 0, h, epsabs=1e-15, epsrel=1e-13)[0]
        want += [c * nu[0, i] - s * nu[1, i], s * nu[0, i] + c * nu[1, i], r[i] * h]
    got = kinematic_increment(eta, nu, dt, held=True)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("S", [1, 2, 3, 4, 5, 7, 10])
def test_continuous_quadrature_order(S):
    """The weights integrate polynomials exactly up to degree 3 (S >= 2; degree 1 for S = 1), on [0, 1]."""
    t = np.linspace(0.0, 1.0, S + 1)
    w = quadrature_weights(S) / S
    assert abs(w.sum() - 1.0) < 1e-15
    for p in range(4 if S >= 2 else 2):
        assert abs(w @ t**p - 1.0 / (p + 1)) < 1e-14, p
    # through kinematic_increment with psi = 0 (R = I): nu a cubic in t
    eta = np.zeros((3, S + 1))
    nu = np.vstack([1 + t, t**2, t**3]) if S >= 2 else np.vstack([1 + t, 2 * t, -t])
    want = [1.5, 1 / 3, 0.25] if S >= 2 else [1.5, 1.0, -0.5]
    np.testing.assert_allclose(kinematic_increment(eta, nu, 1.0, held=False), want, rtol=1e-14)
