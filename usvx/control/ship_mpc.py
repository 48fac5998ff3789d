"""The tube MPC on the ship's dynamics (docs/method.md section 10.5-10.6), construct and execute.

Variables z = [x~_0, u~_0, x~_1, ..., u~_{N-1}, x~_N] (deviation state 9, input 3, section 10.2):
    min  sum_k dt (x~_k' Q x~_k + u~_k' R u~_k) + x~_N' P(psi_bar_N) x~_N
    s.t. x~_{k+1} = Ad_k x~_k + Bd_k u~_k                      (the linearization along the reference)
         |x~(t_k) - x~_0| <= h                                  (the measured deviation in the box tube)
         |e_k| <= E - h_e                                       (error limits)
         velocity_min + h_nu <= nu_bar + nu~_k <= velocity_max - h_nu
         |tau_bar + tau~_k| <= force_max - h_tau - b_max        (what the actuators deliver)
         |tau_c_bar + u~_k| <= force_max - |K| h - b_max        (what they are told)
         |tau_c_bar - tau_bar + u~_k - tau~_k| <= T force_rate_max - |K - E_tau| h   (the rate, T tau_dot)
with the input rows' reference terms taken at the interval's three nodes (the tightest). With a bias
estimate b_hat the force in the deviation is the net one, tau~ = tau + b_hat - tau_bar and
u~ = tau_c + b_hat - tau_c_bar (the model has no b; b_hat cancels in the rate row), and |b_hat| <= b_max
is reserved in the two force rows. The box h is
the tube: given, or calibrated on the plant (an empirical bound, section 10.6). P(psi) = F' P0 F with P0
the LQR cost at rest (section 10.4). No linear cost term and homogeneous dynamics: z = 0 is the
solution whenever it is feasible, and then no solver runs.

Between samples the law is tau_c(t) = tau_c_bar(t) + u~_0 + K(t) (x~(t) - x~_nom(t)) - b_hat, x~_nom the
plan's deviation propagated over the interval, saturated at force_max; b_max bounds the b_hat it may
cancel. The delivered force, not measured on most ships, is the controller's actuator model
(ShipModel.actuator_step) run on the commands it sent. The bias b (current, wave drift, model error)
is estimated from the measured body velocity by BiasObserver (section 10.7).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..model.dynamics import ShipModel
from . import qp as qp_factory
from .mpc import EMPTY_TOL, VIOLATION_TOL
from .ship import NU, NX, ShipReference, discretize, frame, gain, input_matrix, jacobians, lqr_at_rest


REGULARIZATION = 1e-4  # added to the scaled Hessian's diagonal: DAQP needs it positive definite (1e-8 and 0: it
# reports the DP ship's QPs infeasible; 1e-4 moves their cost by 4e-7 relative), and a state with
# no weight (dynamics.Q's zeros) would leave it semidefinite; relative to the scaled weights (order 1 and above)


@dataclass(frozen=True)
class ShipMpcProblem:
    """The receding-horizon problem on a ShipModel (numbers only; SI units, frames as in section 10).
    Q (9) and R (3): diagonal weights; error_max (3, earth frame); velocity_min/max (3, body frame,
    absolute); tube (9): the box's half-widths on [e, nu~, tau~] (zeros: the nominal MPC)."""

    model: ShipModel
    horizon: int
    dt: float
    Q: np.ndarray
    R: np.ndarray
    error_max: np.ndarray
    velocity_min: np.ndarray
    velocity_max: np.ndarray
    tube: np.ndarray
    bias_max: np.ndarray  # |b_hat_i| the law may cancel (body frame, N, N, N m): tightens the force rows

    @classmethod
    def of(cls, model: ShipModel, horizon: int, dt: float, Q, R, error_max, velocity_min, velocity_max,
           tube=None, bias_max=None) -> "ShipMpcProblem":
        def vec(v, n):
            return np.broadcast_to(np.asarray(v, float), (n,)).copy()

        return cls(model, int(horizon), float(dt), vec(Q, NX), vec(R, NU), vec(error_max, 3), vec(velocity_min, 3),
                   vec(velocity_max, 3), vec(0.0 if tube is None else tube, NX),
                   vec(0.0 if bias_max is None else bias_max, NU))

    def lqr(self) -> tuple[np.ndarray, np.ndarray]:
        """(K0, P0) of the model at rest (usvx.control.ship.lqr_at_rest)."""
        return lqr_at_rest(self.model, self.Q, self.R, self.dt)


@dataclass
class ShipPlan:
    """One solution: deviations x~ (N+1, 9), inputs u~ (N, 3)."""

    x: np.ndarray
    u: np.ndarray
    cost: float
    status: str
    solve_time_us: float = 0.0
    solver_called: bool = True


class ShipMpc:
    """construct: ShipMpc(problem, solver); execute: solve(x~, window) per sample.

    window: REF_ROWS x (2N+1), the reference (ShipReference.window) at t_k + j dt/2.

    The QP is solved condensed: the dynamics rows eliminate x~_1..N, leaving v = [x~_0, u~_0, ..., u~_{N-1}]
    (9 + 3N variables, each scaled by its range: errors by error_max, velocities by the velocity limits,
    forces by force_max) under bounds on v and general rows for the states' bounds and the rate. Each
    sample: A(t) at the 2N+1 nodes (one mapped CasADi call), (Ad, Bd) of the N intervals (batched RK4),
    the prediction matrix S (x~ = S v), H = S' Q S + R, then the QP plugin (dense).
    """

    def __init__(self, problem: ShipMpcProblem, solver: str = "daqp"):
        self.problem = pb = problem
        m, N = pb.model, pb.horizon
        self.K0, self.P0 = problem.lqr()
        self.solver = qp_factory.resolve(solver, N)
        self.nv = NX + NU * N
        xs = np.concatenate([pb.error_max, np.maximum(np.abs(pb.velocity_min), np.abs(pb.velocity_max)), m.force_max])
        self._d = np.concatenate([xs, np.tile(m.force_max, N)])  # variable scales
        self._r = np.concatenate([np.tile(xs, N), np.tile(m.force_max, N)])  # row scales: state rows, rate rows
        self._Qs = np.concatenate([np.tile(pb.dt * pb.Q, N), np.zeros(NX)])  # the stage weights of x~ = S v
        self._R2 = 2 * np.diag(np.tile(pb.dt * pb.R, N))  # the inputs' block of the Hessian
        self._B = input_matrix(m)
        self._E = np.zeros((NU, NX))
        self._E[:, 6:9] = np.eye(NU)
        rows = NX * N + NU * N
        self._qp = qp_factory.make(self.solver, ca.Sparsity.dense(self.nv, self.nv), ca.Sparsity.dense(rows, self.nv),
                                   N, NX, NU)
        # DAQP's path first tries the previous sample's active set, accepted by its KKT conditions (exact)
        self._guess = qp_factory.ActiveSet() if qp_factory.structured(self.solver) else None

    def gain(self, psi) -> np.ndarray:
        """K(t) at the reference heading(s) psi: (..., 3, 9)."""
        return gain(self.K0, psi)

    def prediction(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad (N, 9, 9), Bd (N, 9, 3), S ((N+1) 9, 9 + 3N)): x~_k = S_k v over the window."""
        N = self.problem.horizon
        Ad, Bd = discretize(jacobians(self.problem.model, window[0], window[1:4].T), self._B, self.problem.dt)
        S = np.zeros(((N + 1) * NX, self.nv))
        S[:NX, :NX] = np.eye(NX)
        for k in range(N):
            S[(k + 1) * NX:(k + 2) * NX] = Ad[k] @ S[k * NX:(k + 1) * NX]
            S[(k + 1) * NX:(k + 2) * NX, NX + NU * k:NX + NU * (k + 1)] += Bd[k]
        return Ad, Bd, S

    def bounds(self, x: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, ...]:
        """(lo_x, hi_x) ((N+1), 9) on the states (x~_0's already within the tube around x), (lo_u, hi_u) (N, 3),
        (lo_g, hi_g) (N, 3) on the rate rows u~_k - tau~_k, from the window (section 10.5)."""
        pb, m, N = self.problem, self.problem.model, self.problem.horizon
        h, bmax, Fmax = pb.tube, pb.bias_max, m.force_max
        nodes = window[:, 0::2]  # the samples
        nu_bar, tau_bar = nodes[1:4].T, nodes[4:7].T
        lo_x = np.concatenate([np.broadcast_to(-pb.error_max + h[0:3], (N + 1, 3)), pb.velocity_min - nu_bar + h[3:6],
                               -Fmax - tau_bar + h[6:9] + bmax], axis=1)
        hi_x = np.concatenate([np.broadcast_to(pb.error_max - h[0:3], (N + 1, 3)), pb.velocity_max - nu_bar - h[3:6],
                               Fmax - tau_bar - h[6:9] - bmax], axis=1)
        lo_x[0], hi_x[0] = np.maximum(lo_x[0], x - h), np.minimum(hi_x[0], x + h)
        K = self.gain(window[0])  # (2N+1, 3, 9)
        s_u = np.abs(K) @ h + bmax
        s_g = np.abs(K - self._E) @ h  # b_hat shifts tau_c and tau alike: not the rate
        tau_bar_all, tau_c_all = window[4:7].T, window[7:10].T
        lo_u_n, hi_u_n = -Fmax - tau_c_all + s_u, Fmax - tau_c_all - s_u
        slack = tau_c_all - tau_bar_all  # T tau_bar_dot
        lo_g_n, hi_g_n = -m.T * m.force_rate_max - slack + s_g, m.T * m.force_rate_max - slack - s_g

        def tightest(lo, hi):  # over each interval's three nodes
            three = np.stack([lo[0:-1:2], lo[1::2], lo[2::2]]), np.stack([hi[0:-1:2], hi[1::2], hi[2::2]])
            return three[0].max(axis=0), three[1].min(axis=0)

        return (lo_x, hi_x) + tightest(lo_u_n, hi_u_n) + tightest(lo_g_n, hi_g_n)

    def empty_rows(self, x: np.ndarray, window: np.ndarray) -> list[str]:
        """Why the QP at x is infeasible as posed: each bound pair it crosses, in words (empty: none crossed)."""
        names = ("e_x", "e_y", "e_psi", "u", "v", "r", "tau_X", "tau_Y", "tau_N")
        lo_x, hi_x, lo_u, hi_u, lo_g, hi_g = self.bounds(np.asarray(x, float), window)
        found = []
        for what, lo, hi, labels in (("state", lo_x, hi_x, names), ("command", lo_u, hi_u, ("X", "Y", "N")),
                                     ("force rate", lo_g, hi_g, ("X", "Y", "N"))):
            k, j = np.unravel_index(int(np.argmax(lo - hi)), lo.shape)
            if lo[k, j] - hi[k, j] > EMPTY_TOL:
                found.append(f"the {what} bound on {labels[j]} at step {k} is empty (by {lo[k, j] - hi[k, j]:.4g})")
        return found

    def solve(self, x: np.ndarray, window: np.ndarray) -> ShipPlan:
        """One sample: x the measured deviation x~(t_k) (9), window REF_ROWS x (2N+1)."""
        t0 = time.perf_counter()
        N = self.problem.horizon
        lo_x, hi_x, lo_u, hi_u, lo_g, hi_g = self.bounds(np.asarray(x, float), window)
        lbv = np.concatenate([lo_x[0], lo_u.ravel()])
        ubv = np.concatenate([hi_x[0], hi_u.ravel()])
        lba = np.concatenate([lo_x[1:].ravel(), lo_g.ravel()])
        uba = np.concatenate([hi_x[1:].ravel(), hi_g.ravel()])
        empty = max(np.max(lbv - ubv), np.max(lba - uba))

        def failed(status, called=True):
            return ShipPlan(np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan), np.nan, status,
                            (time.perf_counter() - t0) * 1e6, called)

        if empty > EMPTY_TOL:
            return failed("infeasible", False)
        if np.all(lbv <= 0) and np.all(ubv >= 0) and np.all(lba <= 0) and np.all(uba >= 0):
            return ShipPlan(np.zeros((N + 1, NX)), np.zeros((N, NU)), 0.0, "ok", (time.perf_counter() - t0) * 1e6, False)
        _, _, S = self.prediction(window)
        G = np.concatenate([S[NX:], np.zeros((NU * N, self.nv))])  # state rows k >= 1, then the rate rows
        for k in range(N):
            G[NX * N + NU * k:NX * N + NU * (k + 1)] = -self._E @ S[k * NX:(k + 1) * NX]
            G[NX * N + NU * k:NX * N + NU * (k + 1), NX + NU * k:NX + NU * (k + 1)] += np.eye(NU)
        F = frame(window[0, -1])
        H = 2 * (S.T * self._Qs) @ S + 2 * S[N * NX:].T @ (F.T @ self.P0 @ F) @ S[N * NX:]
        H[NX:, NX:] += self._R2
        # scaled: v = d v_s, rows divided by their scales, a small regularization (REGULARIZATION)
        d, r = self._d, self._r
        Hs = (H * d).T * d + REGULARIZATION * np.eye(self.nv)
        Gs = (G * d) / r[:, None]
        lbs, ubs, lbas, ubas = scaled = (lbv / d, ubv / d, lba / r, uba / r)
        vs = None if self._guess is None else self._guess.solve(Hs, Gs, *scaled)
        if vs is None:
            vs = np.asarray(self._qp(h=Hs, a=Gs, lbx=lbs, ubx=ubs, lba=lbas, uba=ubas)["x"]).ravel()
            Gv = Gs @ vs
            viol = max(np.max(lbs - vs), np.max(vs - ubs), np.max(lbas - Gv), np.max(Gv - ubas))
            if not (np.all(np.isfinite(vs)) and viol <= VIOLATION_TOL):
                if self._guess is not None:
                    self._guess.forget()
                return failed("failed")
            if self._guess is not None:
                self._guess.learn(vs, Gs, *scaled)
        v = vs * d
        X = (S @ v).reshape(N + 1, NX)
        return ShipPlan(X, v[NX:].reshape(N, NU), float(0.5 * vs @ Hs @ vs), "ok", (time.perf_counter() - t0) * 1e6)


@dataclass
class ShipController:
    """The tube MPC on the ship, sample by sample, with Theorem 1's shifted plan as the fallback, the
    ancillary law between samples, and the actuator model (the delivered force it assumes).

    construct: ShipController(mpc, reference, substeps); execute, per sample k: `decide(k, eta, nu)`, then
    per communication point i = 0..S-1 of the interval: `command(k, i, eta, nu)` -> tau_c held over h."""

    mpc: ShipMpc
    reference: ShipReference  # on the grid of spacing dt / (2 S)
    substeps: int
    observer: "BiasObserver | None" = None  # the bias estimate the law cancels; None: no estimate
    tau_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the delivered force the model assumes
    _plan: ShipPlan | None = None
    _shift: int = 0
    _nominal: np.ndarray | None = None  # x~_nom at the interval's points (S+1, 9)
    _u0: np.ndarray | None = None

    last_deviation: np.ndarray | None = None  # x~ - x~_nom at the last communication point
    first_command: np.ndarray | None = None  # tau_c at the interval's first point
    first_b_hat: np.ndarray | None = None  # b_hat there (with an observer)

    @property
    def nominal_start(self) -> np.ndarray:
        """x~_nom at the interval's start (the plan's x~_0, or the carried nominal state on a fallback)."""
        return self._nominal[0]

    @property
    def nominal_end(self) -> np.ndarray:
        return self._nominal[-1]

    def deviation(self, k: int, i: int, eta, nu) -> np.ndarray:
        """x~ at point i of interval k from the measured pose and body velocity and the actuator model."""
        g = (k * self.substeps + i) * 2
        net = self.tau_hat if self.observer is None else self.tau_hat + self._b_hat()
        return np.concatenate([eta, nu, net]) - self.reference.state(g)

    def _b_hat(self) -> np.ndarray:
        """The bias the law cancels: the observer's estimate clipped to b_max."""
        b = self.mpc.problem.bias_max
        return np.clip(self.observer.b_hat, -b, b)

    def decide(self, k: int, eta, nu) -> ShipPlan:
        pb = self.mpc.problem
        N, S = pb.horizon, self.substeps
        x = self.deviation(k, 0, eta, nu)
        plan = self.mpc.solve(x, self.reference.window(2 * S * k, 2 * N + 1, S))
        if plan.status == "ok":
            self._plan, self._shift = plan, 0
            x0, u0 = plan.x[0], plan.u[0]
        elif self._plan is None:
            raise RuntimeError(f"the first ship MPC problem is {plan.status}")
        else:  # the shifted plan, from the nominal state carried over from the last interval
            self._shift += 1
            x0 = self._nominal[-1]
            psi = self.reference.eta_bar[2 * S * k, 2]
            u0 = self._plan.u[self._shift] if self._shift < N else self.mpc.gain(psi) @ x0
        self._u0 = u0
        self._nominal = self._propagate(k, x0, u0)
        return plan

    def _propagate(self, k: int, x0, u0) -> np.ndarray:
        """x~_nom at the S+1 points of interval k (the linear model on each substep, usvx.control.ship.discretize)."""
        S, pb = self.substeps, self.mpc.problem
        win = self.reference.window(2 * S * k, 2 * S + 1, 1)
        Ad, Bd = discretize(jacobians(pb.model, win[0], win[1:4].T), input_matrix(pb.model), pb.dt / S)
        out = np.empty((S + 1, NX))
        out[0] = x0
        for i in range(S):
            out[i + 1] = Ad[i] @ out[i] + Bd[i] @ u0
        return out

    def command(self, k: int, i: int, eta, nu, h: float) -> np.ndarray:
        """tau_c (body frame) to hold over [t_i, t_i + h] at point i of interval k; advances the actuator model."""
        g = (k * self.substeps + i) * 2
        x = self.deviation(k, i, eta, nu)
        K = self.mpc.gain(self.reference.eta_bar[g, 2])
        m = self.mpc.problem.model
        self.last_deviation = x - self._nominal[i]
        tau_c = self.reference.tau_c_bar[g] + self._u0 + K @ self.last_deviation
        if self.observer is not None:
            tau_c = tau_c - self._b_hat()
            self.observer.update(nu, self.tau_hat, h)
        tau_c = np.clip(tau_c, -m.force_max, m.force_max)
        if i == 0:
            self.first_command = tau_c
            self.first_b_hat = None if self.observer is None else self.observer.b_hat.copy()
        tau_next = m.actuator_step(self.tau_hat, tau_c, h)
        if self.observer is not None:
            self.observer.predict(0.5 * (self.tau_hat + tau_next), h)
        self.tau_hat = tau_next
        return tau_c


@dataclass
class BiasObserver:
    """A velocity observer with a bias state (docs/method.md section 10.7), body frame:

        nu_hat_dot = M^-1 (tau + b_hat - C(nu_hat) nu_hat - D nu_hat) + 2 wo (nu - nu_hat)
        b_hat_dot  = wo^2 M (nu - nu_hat)

    per axis wo (rad/s): the estimation error of a constant b decays with the double pole at -wo (the
    damping's coupling aside). Sampled at the communication points: the correction with the measured nu
    at t_i (`update`), then the model's prediction over [t_i, t_i + h] with the delivered force (`predict`,
    explicit midpoint)."""

    model: ShipModel
    wo: np.ndarray
    nu_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))
    b_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def update(self, nu, tau, h: float) -> None:
        innov = np.asarray(nu, float) - self.nu_hat
        self.nu_hat = self.nu_hat + np.minimum(2 * self.wo * h, 1.0) * innov
        self.b_hat = self.b_hat + h * self.wo**2 * (self.model.M @ innov)

    def predict(self, tau, h: float) -> None:
        def acc(nu):
            return np.linalg.solve(self.model.M, tau + self.b_hat - self.model.coriolis(nu) - self.model.D @ nu)

        mid = self.nu_hat + 0.5 * h * acc(self.nu_hat)
        self.nu_hat = self.nu_hat + h * acc(mid)
