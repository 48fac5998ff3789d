"""The NMPC baseline (docs/method.md section 5.7): the same cost, horizon and constraints as the
tube MPC, on the nonlinear kinematic error model, solved by sequential quadratic programming.

Error dynamics, exact for eq. 1 without disturbance (the NMPC does not know d):

    e_dot = R(psi_bar + e_psi) (nu_bar + omega) - R(psi_bar) nu_bar         (earth frame)

discretized by multiple shooting: one classical RK4 step per interval with omega held and the
reference at the interval's start, middle and end (the window's nodes). Variables, cost and bounds
are those of the nominal MPC (e_0 = e, no tightening, the terminal box). The only nonlinearity is
in the shooting constraints, so Gauss-Newton SQP is exact Newton on the Lagrangian up to the
constraints' curvature: each iteration linearizes e_{k+1} = F_k(e_k, omega_k) at the current
iterate and solves the QP with the same solver plugins as the tube MPC. The iterate is warm-started
from the previous solution shifted by one interval; a fixed number of iterations runs in one
CasADi Function (COLD_ROUNDS times from a cold start), and the plan is accepted when its nonlinear shooting
defect is below DEFECT_TOL.

scheme 'rti' (real-time iteration, docs/method.md section 5.7): one Gauss-Newton QP per sample. The
preparation phase, which needs no measurement, linearizes the shooting at the shifted plan (its e_0 is
the plan's prediction) in a compiled Function; the feedback phase puts the measured e into e_0's
bounds and solves that QP with its structure (usvx/control/c/tube_qp.c, the affine term of the
linearization as c_k), falling back on the QP plugin. The plan is the QP's solution: accepted when it
meets every bound and the linearized shooting to VIOLATION_TOL (its nonlinear defect is the RTI's
approximation, not checked). A cold start (no plan yet, or after a failure) runs the SQP as above.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ..model.integrate import rk4_step
from ..model.vessel import rotation_sym
from . import qp as qp_factory
from .compiled import compiled
from .evaluate import Evaluator
from .mpc import (EMPTY_TOL, NU, NX, MpcProblem, Numbers, Plan, StructuredSolver, hessian, input_bounds_sym, plan_status,
                  terminal_bounds, window_width)

DEFECT_TOL = 1e-6  # m, m, rad: the largest shooting defect of an accepted plan
COLD_ROUNDS = 3  # calls of the SQP Function from a cold start (no shifted plan to start from); warm: 1
SCHEMES = ("sqp", "rti")  # sequential quadratic programming (iterations per sample), real-time iteration


def shooting_function(dt: float) -> ca.Function:
    """F(e, omega, nodes) -> e after one interval: RK4 on the error dynamics, nodes 3 x 3 (psi, u, v
    at the start, middle and end; r_bar does not enter)."""
    e, w = ca.SX.sym("e", NX), ca.SX.sym("omega", NU)
    nodes = ca.SX.sym("nodes", 4, 3)

    def f(tau, x):
        j = int(round(2 * tau / dt))
        psi, nu_bar = nodes[0, j], nodes[1:4, j]
        return rotation_sym(psi + x[2]) @ (nu_bar + w) - rotation_sym(psi) @ nu_bar

    return ca.Function("nmpc_shooting", [e, w, nodes], [rk4_step(f, 0.0, e, dt)], ["e", "omega", "nodes"], ["e_next"])


class Nmpc:
    """Nonlinear MPC of an MpcProblem (tube None), built once; `solve(e, window)` per sample."""

    def __init__(self, problem: MpcProblem, solver: str = "daqp", iterations: int = 3, scheme: str = "sqp"):
        if scheme not in SCHEMES:
            raise ValueError(f"unknown NMPC scheme {scheme!r} (allowed: {', '.join(SCHEMES)})")
        self.problem, self.iterations, self.scheme = problem, iterations, scheme
        N = problem.horizon
        self.nv = NX * (N + 1) + NU * N
        self.H = hessian(problem)
        self.F = shooting_function(problem.dt)
        self.data, A_sparsity = self._build_data_function()
        self.qp = qp_factory.make(solver, self.H.sparsity(), A_sparsity, N, NX, NU)
        self.ie = np.array([[k * (NX + NU) + i for i in range(NX)] for k in range(N + 1)])
        self.iw = np.array([[k * (NX + NU) + NX + i for i in range(NU)] for k in range(N)])
        self.sqp = None if solver == "hpipm" else self._build_sqp_function()
        self._guess: np.ndarray | None = None
        self.prepare = self.structured = None
        if scheme == "rti":
            self.prepare = Evaluator(compiled(self._build_prepare_function()))
            self.structured = StructuredSolver.of(np.asarray(self.H.full()), N)
        self.feedback_us = np.nan  # rti: the feedback phase of the last warm sample, us
        self.fallbacks = 0  # rti: warm samples whose QP went to the plugin

    def _linearized(self, e, ref, xg):
        """Per interval k at the guess xg: (F_k, its Jacobians Je_k, Jw_k, e_{k+1} of xg), and the bounds (e_0's
        are e) stacked with the crossed-bounds measure."""
        pb, N = self.problem, self.problem.horizon
        stages, lbx, ubx = [], [], []
        xb = pb.state_bound
        nb = Numbers.of(pb)
        for k in range(N):
            c = k * (NX + NU)
            ek, wk, e_next = xg[c:c + NX], xg[c + NX:c + NX + NU], xg[c + NX + NU:c + 2 * NX + NU]
            Fk = self.F(ek, wk, ref[:, 2 * k:2 * k + 3])
            stages.append((Fk, ca.jacobian(Fk, ek), ca.jacobian(Fk, wk), ek, wk, e_next))
            lo, hi = (e, e) if k == 0 else (ca.DM(-xb), ca.DM(xb))
            lbx.append(lo), ubx.append(hi)
            lo, hi = input_bounds_sym(nb, ref, k)
            lbx.append(lo), ubx.append(hi)
        lb, ub = terminal_bounds(nb, lbx, ubx)
        return stages, lb, ub

    def _build_prepare_function(self) -> ca.Function:
        """RTI's preparation: (e, ref, x_guess) -> (Je_k, Jw_k column-major stacked over k, the affine terms
        c_k = F_k - Je_k e_k - Jw_k w_k at the guess, lbx, ubx, crossed bounds); e enters e_0's bounds only."""
        N = self.problem.horizon
        e, ref, xg = ca.SX.sym("e", NX), ca.SX.sym("ref", 4, window_width(N)), ca.SX.sym("x", self.nv)
        stages, lb, ub = self._linearized(e, ref, xg)
        ab = ca.vertcat(*[ca.vertcat(ca.vec(ca.densify(Je)), ca.vec(ca.densify(Jw))) for _, Je, Jw, *_ in stages])
        c = ca.vertcat(*[Fk - Je @ ek - Jw @ wk for Fk, Je, Jw, ek, wk, _ in stages])
        return ca.Function("nmpc_rti_prepare", [e, ref, xg], [ab, c, lb, ca.fmax(lb, ub), ca.mmax(lb - ub)],
                           ["e", "ref", "x"], ["ab", "c", "lbx", "ubx", "empty"])

    def _build_data_function(self) -> tuple[ca.Function, ca.Sparsity]:
        """(e, ref, x_guess) -> linearized shooting rows A x = b, bounds, crossed bounds, defect at x_guess."""
        N = self.problem.horizon
        e, ref, xg = ca.SX.sym("e", NX), ca.SX.sym("ref", 4, window_width(N)), ca.SX.sym("x", self.nv)
        A, b, defect = ca.SX(NX * N, self.nv), [], []
        stages, lb, ub = self._linearized(e, ref, xg)
        for k, (Fk, Je, Jw, ek, wk, e_next) in enumerate(stages):
            c = k * (NX + NU)
            r = k * NX
            A[r:r + NX, c:c + NX] = Je
            A[r:r + NX, c + NX:c + NX + NU] = Jw
            A[r:r + NX, c + NX + NU:c + 2 * NX + NU] = -ca.SX.eye(NX)
            b.append(Je @ ek + Jw @ wk - Fk)  # A x = b is the linearization of e_{k+1} = F_k(e_k, omega_k)
            defect.append(Fk - e_next)
        f = ca.Function("nmpc_data", [e, ref, xg], [A, ca.vertcat(*b), lb, ca.fmax(lb, ub), ca.mmax(lb - ub),
                                                    ca.mmax(ca.fabs(ca.vertcat(*defect)))],
                        ["e", "ref", "x"], ["A", "b", "lbx", "ubx", "empty", "defect"])
        return f, A.sparsity()

    def _build_sqp_function(self) -> ca.Function:
        """`iterations` SQP steps in one Function: (e, ref, x0) -> (x, cost, bound violation, crossed, defect)."""
        e, ref, x0 = ca.MX.sym("e", NX), ca.MX.sym("ref", 4, window_width(self.problem.horizon)), ca.MX.sym("x", self.nv)
        x = x0
        for _ in range(self.iterations):
            A, b, lb, ub, empty, _ = self.data(e, ref, x)
            x = self.qp(h=self.H, a=A, lba=b, uba=b, lbx=lb, ubx=ub)["x"]
        _, _, lb, ub, empty, defect = self.data(e, ref, x)
        viol = ca.mmax(ca.vertcat(lb - x, x - ub))
        cost = 0.5 * ca.bilin(ca.DM(self.H), x, x)
        return ca.Function("nmpc_sqp", [e, ref, x0], [x, cost, viol, empty, defect])

    def _iterate(self, e, ref, x):
        if self.sqp is not None:
            return self.sqp(e, ref, x)
        for _ in range(self.iterations):  # HPIPM cannot be nested in a Function: iterate here
            A, b, lb, ub, empty, _ = self.data(e, ref, x)
            x = self.qp(h=self.H, a=A, lba=b, uba=b, lbx=lb, ubx=ub)["x"]
        _, _, lb, ub, empty, defect = self.data(e, ref, x)
        viol = max(float(ca.mmax(lb - x)), float(ca.mmax(x - ub)))
        return x, 0.5 * float(ca.bilin(ca.DM(self.H), x, x)), viol, empty, defect

    def _rti_step(self, e: np.ndarray, ref) -> tuple:
        """One real-time iteration from the shifted plan xg: (x, cost, violation, crossed bounds). Preparation
        at xg (e_0 its prediction), then the feedback with the measured e (timed in feedback_us)."""
        xg = self._guess
        ab, c, lb, ub, empty = self.prepare(xg[:NX], ref, xg)
        t1 = time.perf_counter()
        lb, ub, empty = lb.ravel(), ub.ravel(), empty.item()
        lb[:NX] = ub[:NX] = e
        if empty > EMPTY_TOL:
            x, cost, viol = np.full(self.nv, np.nan), np.nan, np.inf
        elif self.structured is not None and self.structured.solve(ab, c, lb, ub) > 0:
            x, cost, viol = self.structured.x.copy(), self.structured.info[0], self.structured.info[1]
        else:  # the C gave up, or is not built here: the same QP through the plugin
            self.fallbacks += 1
            A, b, lb, ub, empty, _ = self.data(e, ref, xg)
            x = self.qp(h=self.H, a=A, lba=b, uba=b, lbx=lb, ubx=ub)["x"]
            viol = max(float(ca.mmax(lb - x)), float(ca.mmax(x - ub)), float(ca.mmax(ca.fabs(A @ x - b))))
            x = np.asarray(x).ravel()
            cost, empty = 0.5 * float(x @ np.asarray(self.H.full()) @ x), float(empty)
        self.feedback_us = (time.perf_counter() - t1) * 1e6
        return x, cost, viol, empty

    def solve(self, e: np.ndarray, window: np.ndarray) -> Plan:
        """One sample: e (3,), window (2N+1, 4). Status 'ok' when the plan meets every bound to VIOLATION_TOL and
        (SQP) its nonlinear shooting defect is below DEFECT_TOL or (RTI, warm) its linearized shooting to
        VIOLATION_TOL; else 'failed' (or 'infeasible')."""
        t0 = time.perf_counter()
        N = self.problem.horizon
        cold = self._guess is None
        if self.scheme == "rti" and not cold:
            x, cost, viol, empty = self._rti_step(e, window.T)
            defect = 0.0  # RTI: the plan meets the linearized shooting (in viol), its nonlinear defect is not checked
        else:
            x = np.zeros(self.nv) if cold else self._guess
            x[:NX] = e
            for _ in range(COLD_ROUNDS if cold else 1):  # a cold start gets more iterations
                x, cost, viol, empty, defect = self._iterate(e, window.T, x)
        x = np.asarray(x).ravel()
        status = plan_status(x, viol, empty)
        if status == "ok" and float(defect) > DEFECT_TOL:
            status = "failed"
        dt_us = (time.perf_counter() - t0) * 1e6
        if status != "ok":
            self._guess = None
            return Plan(np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan), np.nan, status, dt_us)
        shifted = np.concatenate([x[NX + NU:], x[-(NX + NU):]])  # warm start: one interval on, the last repeated
        self._guess = shifted[:self.nv]
        return Plan(x[self.ie], x[self.iw], float(cost), "ok", dt_us)
