"""The tube MPC on the ship's dynamics (docs/method.md section 10.5-10.6), construct and execute.

Variables z = [x~_0, u~_0, x~_1, ..., u~_{N-1}, x~_N] (deviation state 9, input 3, section 10.2):
    min  sum_k dt (x~_k' Q x~_k + u~_k' R u~_k) + x~_N' P(psi_bar_N) x~_N
    s.t. x~_{k+1} = Ad_k x~_k + Bd_k u~_k                      (the linearization along the reference)
         |x~(t_k) - x~_0| <= h                                  (the measured deviation in the box tube)
         |e_k| <= E - h_e                                       (error limits)
         velocity_min + h_nu <= nu_bar + nu~_k <= velocity_max - h_nu
         |tau_bar + tau~_k| <= force_max - h_tau                (what the actuators deliver)
         |tau_c_bar + u~_k| <= force_max - |K| h - b_max        (what they are told)
         |tau_c_bar - tau_bar + u~_k - tau~_k| <= T force_rate_max - |K - E_tau| h - b_max   (the rate, T tau_dot)
with the input rows' reference terms taken at the interval's three nodes (the tightest). The box h is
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
from .ship import NU, NX, REF_ROWS, ShipReference, discretize_sym, gain, lqr_at_rest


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


def _tau_selector() -> np.ndarray:
    E = np.zeros((NU, NX))
    E[:, 6:9] = np.eye(NU)
    return E


class ShipMpc:
    """construct: ShipMpc(problem, solver); execute: solve(x~, window) per sample.

    window: REF_ROWS x (2N+1), the reference (ShipReference.window) at t_k + j dt/2."""

    def __init__(self, problem: ShipMpcProblem, solver: str = "daqp"):
        self.problem = problem
        self.K0, self.P0 = problem.lqr()
        self.solver = qp_factory.resolve(solver, problem.horizon)
        self._data = self._graph()
        H, A = self._data.sparsity_out(0), self._data.sparsity_out(1)
        self._qp = qp_factory.make(self.solver, H, A, problem.horizon, NX, NU)
        N = problem.horizon
        self.ix = np.array([[k * (NX + NU) + i for i in range(NX)] for k in range(N + 1)])
        self.iu = np.array([[k * (NX + NU) + NX + i for i in range(NU)] for k in range(N)])

    def _graph(self) -> ca.Function:
        pb, m = self.problem, self.problem.model
        N, dt = pb.horizon, pb.dt
        nv = NX * (N + 1) + NU * N
        x0 = ca.SX.sym("x", NX)
        ref = ca.SX.sym("ref", REF_ROWS, 2 * N + 1)
        h = ca.DM(pb.tube)
        Fmax, T, rate, bmax = ca.DM(m.force_max), ca.DM(m.T), ca.DM(m.force_rate_max), ca.DM(pb.bias_max)
        E_tau = ca.DM(_tau_selector())
        A = ca.SX(NX * N + NU * N, nv)
        lbx, ubx, lba, uba = [], [], [], []
        state_lo_hi = []
        for j in range(0, 2 * N + 1, 2):  # the state bounds at the samples
            nu_bar, tau_bar = ref[1:4, j], ref[4:7, j]
            lo = ca.vertcat(-pb.error_max + h[0:3], pb.velocity_min - nu_bar + h[3:6], -Fmax - tau_bar + h[6:9])
            hi = ca.vertcat(pb.error_max - h[0:3], pb.velocity_max - nu_bar - h[3:6], Fmax - tau_bar - h[6:9])
            state_lo_hi.append((lo, hi))
        for k in range(N):
            nodes = [(ref[0, j], ref[1:4, j]) for j in (2 * k, 2 * k + 1, 2 * k + 2)]
            Ad, Bd = discretize_sym(m, nodes, dt)
            r, c = k * NX, k * (NX + NU)
            A[r:r + NX, c:c + NX] = Ad
            A[r:r + NX, c + NX:c + NX + NU] = Bd
            A[r:r + NX, c + NX + NU:c + 2 * NX + NU] = -ca.SX.eye(NX)
            lo, hi = state_lo_hi[k]
            if k == 0:
                lo, hi = ca.fmax(lo, x0 - h), ca.fmin(hi, x0 + h)
            lbx.append(lo), ubx.append(hi)
            ulo, uhi = -1e20 * ca.DM.ones(NU), 1e20 * ca.DM.ones(NU)
            glo, ghi = -1e20 * ca.DM.ones(NU), 1e20 * ca.DM.ones(NU)
            for j in (2 * k, 2 * k + 1, 2 * k + 2):
                K = self._gain_sym(ref[0, j])
                s_u = ca.fabs(K) @ h + bmax
                s_g = ca.fabs(K - E_tau) @ h + bmax
                tau_bar, tau_c_bar = ref[4:7, j], ref[7:10, j]
                ulo, uhi = ca.fmax(ulo, -Fmax - tau_c_bar + s_u), ca.fmin(uhi, Fmax - tau_c_bar - s_u)
                glo = ca.fmax(glo, -T * rate - (tau_c_bar - tau_bar) + s_g)
                ghi = ca.fmin(ghi, T * rate - (tau_c_bar - tau_bar) - s_g)
            lbx.append(ulo), ubx.append(uhi)
            g = NX * N + k * NU  # rate row: u~_k - tau~_k
            A[g:g + NU, c + NX:c + NX + NU] = ca.SX.eye(NU)
            A[g:g + NU, c + 6:c + 9] = -ca.SX.eye(NU)
            lba.append(glo), uba.append(ghi)
        lo, hi = state_lo_hi[N]
        lbx.append(lo), ubx.append(hi)
        lb, ub = ca.vertcat(*lbx), ca.vertcat(*ubx)
        la = ca.vertcat(ca.DM.zeros(NX * N), *lba)
        ua = ca.vertcat(ca.DM.zeros(NX * N), *uba)
        empty = ca.mmax(ca.vertcat(lb - ub, la - ua))
        H = ca.SX(nv, nv)
        for k in range(N):
            c = k * (NX + NU)
            H[c:c + NX, c:c + NX] = 2 * dt * ca.diag(pb.Q)
            H[c + NX:c + NX + NU, c + NX:c + NX + NU] = 2 * dt * ca.diag(pb.R)
        F = self._frame_sym(ref[0, 2 * N])
        c = N * (NX + NU)
        H[c:c + NX, c:c + NX] = 2 * F.T @ ca.DM(self.P0) @ F
        zero = ca.logic_and(ca.logic_and(ca.mmax(lb) <= 0, ca.mmin(ub) >= 0),
                            ca.logic_and(ca.mmax(la) <= 0, ca.mmin(ua) >= 0))
        return ca.Function("ship_mpc_data", [x0, ref], [H, A, lb, ca.fmax(lb, ub), la, ca.fmax(la, ua), empty, zero],
                           ["x", "ref"], ["H", "A", "lbx", "ubx", "lba", "uba", "empty", "zero"])

    @staticmethod
    def _frame_sym(psi):
        c, s = ca.cos(psi), ca.sin(psi)
        F = ca.SX.eye(NX)
        F[0, 0], F[0, 1], F[1, 0], F[1, 1] = c, s, -s, c
        return F

    def _gain_sym(self, psi):
        return ca.DM(self.K0) @ self._frame_sym(psi)

    def gain(self, psi) -> np.ndarray:
        """K(t) at the reference heading(s) psi: (..., 3, 9)."""
        return gain(self.K0, psi)

    def solve(self, x: np.ndarray, window: np.ndarray) -> ShipPlan:
        """One sample: x the measured deviation x~(t_k) (9), window REF_ROWS x (2N+1)."""
        t0 = time.perf_counter()
        N = self.problem.horizon
        H, A, lb, ub, la, ua, empty, zero = self._data(x, window)
        if float(empty) > EMPTY_TOL:
            return ShipPlan(np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan), np.nan, "infeasible",
                            (time.perf_counter() - t0) * 1e6, False)
        if bool(zero):
            return ShipPlan(np.zeros((N + 1, NX)), np.zeros((N, NU)), 0.0, "ok", (time.perf_counter() - t0) * 1e6, False)
        sol = self._qp(h=H, a=A, lbx=lb, ubx=ub, lba=la, uba=ua)
        z = np.asarray(sol["x"]).ravel()
        Az = np.asarray(A @ sol["x"]).ravel()
        lb, ub, la, ua = (np.asarray(v).ravel() for v in (lb, ub, la, ua))
        viol = max(np.max(lb - z), np.max(z - ub), np.max(la - Az), np.max(Az - ua))
        dt_us = (time.perf_counter() - t0) * 1e6
        scale = max(1.0, float(np.max(self.problem.model.force_max)))  # bounds in N: a relative tolerance
        if not (np.all(np.isfinite(z)) and viol <= VIOLATION_TOL * scale):
            return ShipPlan(np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan), np.nan, "failed", dt_us)
        return ShipPlan(z[self.ix], z[self.iu], 0.5 * float(sol["cost"]), "ok", dt_us)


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

    def deviation(self, k: int, i: int, eta, nu) -> np.ndarray:
        """x~ at point i of interval k from the measured pose and body velocity and the actuator model."""
        g = (k * self.substeps + i) * 2
        return np.concatenate([eta, nu, self.tau_hat]) - self.reference.state(g)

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
        """x~_nom at the S+1 points of interval k (the linear model, one RK4 step per substep)."""
        S, h = self.substeps, self.mpc.problem.dt / self.substeps
        out = np.empty((S + 1, NX))
        out[0] = x0
        f = _substep_function(self.mpc.problem.model)
        for i in range(S):
            g = (k * S + i) * 2
            win = self.reference.window(g, 3, 1)
            out[i + 1] = np.asarray(f(out[i], u0, win[0], win[1:4], h)).ravel()
        return out

    def command(self, k: int, i: int, eta, nu, h: float) -> np.ndarray:
        """tau_c (body frame) to hold over [t_i, t_i + h] at point i of interval k; advances the actuator model."""
        g = (k * self.substeps + i) * 2
        x = self.deviation(k, i, eta, nu)
        K = self.mpc.gain(self.reference.eta_bar[g, 2])
        m = self.mpc.problem.model
        tau_c = self.reference.tau_c_bar[g] + self._u0 + K @ (x - self._nominal[i])
        if self.observer is not None:
            self.observer.update(nu, self.tau_hat, h)
            tau_c = tau_c - np.clip(self.observer.b_hat, -self.mpc.problem.bias_max, self.mpc.problem.bias_max)
        tau_c = np.clip(tau_c, -m.force_max, m.force_max)
        tau_next = m.actuator_step(self.tau_hat, tau_c, h)
        if self.observer is not None:
            self.observer.predict(0.5 * (self.tau_hat + tau_next), h)
        self.tau_hat = tau_next
        return tau_c


_SUBSTEP: dict = {}


def _substep_function(model: ShipModel) -> ca.Function:
    """(x~, u~, psi nodes (3), nu nodes (3x3), h) -> x~ after h: discretize_sym on one substep."""
    key = tuple(np.concatenate([model.M.ravel(), model.D.ravel(), model.T]).tolist())
    if key not in _SUBSTEP:
        x, u, psi, nu, hs = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("psi", 3), ca.SX.sym("nu", 3, 3), ca.SX.sym("h")
        Ad, Bd = discretize_sym(model, [(psi[j], nu[:, j]) for j in range(3)], hs)
        _SUBSTEP[key] = ca.Function("ship_substep", [x, u, psi, nu, hs], [Ad @ x + Bd @ u])
    return _SUBSTEP[key]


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
