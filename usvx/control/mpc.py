"""Stage 4: the tube MPC's QP (docs/method.md section 5.1, paper eq. 15-26), built once, solved every sample.

QP over the horizon (N intervals of dt), variables ordered for HPIPM
x = [e_bar_0, omega_bar_0, e_bar_1, ..., omega_bar_{N-1}, e_bar_N]:
    min  sum_k dt/2 (e_bar_k' Q e_bar_k + omega_bar_k' R omega_bar_k) + 1/2 e_bar_N' P e_bar_N
    s.t. e_bar_{k+1} = Ad_k e_bar_k + Bd_k omega_bar_k           (linearization along the reference)
         e - e_bar_0 in Omega (polytope)                          (eq. 24: e_bar_0 is free)
         |e_bar_k| <= E - h                                       (E (-) Omega, eq. 16)
         omega_bar_k in V (-) K(t) Omega at the interval's nodes  (eq. 17)
         e_bar_N in the box inscribed in E_f                      (eq. 18)
The stage cost uses the rectangle rule at the samples. The linearization (Ad, Bd) and the
input tightening are computed inside one CasADi Function of the reference window, so a
solve is two calls into C++: data(p) and the QP.

The cost has no linear term and the dynamics are homogeneous, so x = 0 minimizes it over the
equality constraints: whenever the bounds admit x = 0 (lbx <= 0 <= ubx), x = 0 is the QP's solution
and no solver is called (docs/method.md section 5.1). For the tube MPC that is every sample at which
the error is inside the initial polytope and 0 inside the tightened input set.

With DAQP (qp.structured), the solved samples go through StructuredQp: DAQP's dual active-set
iteration on the bounds, with the dynamics through a Riccati recursion (usvx/control/c/tube_qp.c),
so that nothing is refactorized as dense rows when only A_d, B_d change; DAQP's plugin is its
fallback, and the only path without a C compiler.
"""
from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np

from . import qp as qp_factory
from .compiled import by_structure, c_library
from .evaluate import Evaluator
from .linearization import K_sym, discretize_sym
from .tube import TubeDesign, support_sym

NX = NU = 3
BIG = 1e9  # stands in for an absent bound
EMPTY_TOL = 1e-12  # a bound pair crossed by more than this: the QP is infeasible as posed
VIOLATION_TOL = 1e-6  # the largest constraint violation of an accepted plan (units of the bounded variable)
TUBE_QP_C = Path(__file__).parent / "c" / "tube_qp.c"  # the QP with its structure (StructuredQp)


@dataclass(frozen=True)
class MpcProblem:
    """Plain description of the receding-horizon problem (no numerics)."""

    horizon: int
    dt: float
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    Lambda: np.ndarray
    error_max: np.ndarray
    velocity_min: np.ndarray
    velocity_max: np.ndarray
    bounds_on: str  # 'deviation' | 'absolute'
    tube: TubeDesign | None  # None: the nominal MPC (no tightening, e_bar_0 = e)
    terminal_box: np.ndarray  # half-widths of the box inscribed in E_f
    discretization: str = "exact"
    compensation: np.ndarray | None = None  # offset-free: bound on |d_hat_i| (earth frame), tightens V too

    @property
    def state_bound(self) -> np.ndarray:
        """Tightened state limits E (-) Omega."""
        return self.error_max - (self.tube.halfwidth if self.tube else 0.0)


@dataclass
class Plan:
    """One solution: nominal errors (N+1, 3), nominal inputs (N, 3)."""

    e_bar: np.ndarray
    omega_bar: np.ndarray
    cost: float
    status: str  # 'ok', or the solver's failure
    solve_time_us: float = 0.0
    solver_called: bool = True  # False: x = 0 was feasible, hence the solution, and no solver ran


def window_width(horizon: int) -> int:
    """Number of reference nodes (half-sample spacing) a solve needs."""
    return 2 * horizon + 1


def hessian(pb: MpcProblem) -> ca.DM:
    """Cost Hessian over x = [e_bar_0, omega_bar_0, ..., e_bar_N]: blocks dt Q, dt R, ..., P."""
    N = pb.horizon
    nv = NX * (N + 1) + NU * N
    blocks = [(k * (NX + NU) + d, pb.dt * W) for k in range(N) for d, W in ((0, pb.Q), (NX, pb.R))]
    blocks.append((N * (NX + NU), pb.P))
    rows, cols, vals = [], [], []
    for o, W in blocks:  # the nonzeros only (the pattern ca.sparsify gives a dense H)
        i, j = np.nonzero(W)
        rows += (o + i).tolist()
        cols += (o + j).tolist()
        vals += np.asarray(W)[i, j].tolist()
    return ca.DM.triplet(rows, cols, ca.DM(vals), nv, nv)


@dataclass(frozen=True)
class Numbers:
    """The numbers of an MpcProblem that the QP's data depend on (docs/method.md sections 4.3, 5.1):
    CasADi DMs, or the symbols of the data Functions' parameter vector p, so that one built Function
    serves every problem of the same structure. shape: the tube's ('ball', 'box') or None."""

    dt: object
    Lambda: object
    state_bound: object  # E (-) Omega
    initial_box: object  # the polytope for e - e_bar_0 (tube only)
    halfwidth: object  # Omega's half-widths (tube only)
    velocity_min: object
    velocity_max: object
    compensation: object  # offset-free: the bound on |d_hat_i| (zeros without)
    terminal: object  # the terminal box inside the tightened state set
    shape: str | None
    bounds_on: str
    compensated: bool

    @staticmethod
    def values(pb: MpcProblem) -> np.ndarray:
        """The parameter vector p of a problem (SIZE numbers, in the order `of` reads them)."""
        return Numbers.stack(pb, np.concatenate, np.minimum).astype(float)

    @staticmethod
    def stack(pb: MpcProblem, cat, fmin):
        """p of pb with the given concatenation and element-wise minimum: numpy's for numbers, or CasADi's
        (lambda parts: ca.vertcat(*parts), ca.fmin) for a problem whose numbers are symbols (the controller
        FMU's tunable parameters, usvx.export.controller)."""
        tube = pb.tube
        z = np.zeros(3)
        return cat([[pb.dt], pb.Lambda, pb.state_bound, tube.initial_box if tube else z,
                    tube.halfwidth if tube else z, pb.velocity_min, pb.velocity_max,
                    z if pb.compensation is None else pb.compensation, fmin(pb.state_bound, pb.terminal_box)])

    @classmethod
    def of(cls, pb: MpcProblem, p=None) -> "Numbers":
        """The numbers of pb as DMs, or (p given: an SX or MX vector of SIZE) as those symbols."""
        p = ca.DM(cls.values(pb)) if p is None else p
        parts = [p[0]] + [p[i:i + 3] for i in range(1, SIZE, 3)]
        return cls(*parts, pb.tube.shape if pb.tube else None, pb.bounds_on, pb.compensation is not None)


SIZE = 25  # numbers in Numbers.values


def input_bounds_sym(nb: Numbers, ref, k: int):
    """Bounds on omega_bar_k: V (-) K(t) Omega (-) the compensation's support, the tightest over the
    interval's three nodes (docs/method.md sections 4.3 and 5.6). ref: 4 x (2N+1) CasADi window."""
    lo, hi = -BIG * ca.DM.ones(NU), BIG * ca.DM.ones(NU)
    for j in (2 * k, 2 * k + 1, 2 * k + 2):
        K = K_sym(nb.Lambda, ref[0, j], ref[1, j], ref[2, j])
        s = support_sym(nb.shape, nb.halfwidth, K) if nb.shape else ca.DM.zeros(NU)
        if nb.compensated:
            s = s + compensation_support_sym(nb.compensation, ref[0, j])
        nu_bar = ref[1:4, j] if nb.bounds_on == "absolute" else ca.DM.zeros(NU)
        lo = ca.fmax(lo, nb.velocity_min - nu_bar + s)
        hi = ca.fmin(hi, nb.velocity_max - nu_bar - s)
    return lo, hi


def compensation_support_sym(bound, psi):
    """Support, per body-frame row, of B(t)^-1 d_hat = R(psi_bar)^T d_hat over the box |d_hat_i| <= bound_i."""
    c, s = ca.fabs(ca.cos(psi)), ca.fabs(ca.sin(psi))
    return ca.vertcat(c * bound[0] + s * bound[1], s * bound[0] + c * bound[1], bound[2])


def terminal_bounds(nb: Numbers, lbx: list, ubx: list):
    """Append the terminal box (inside the tightened state set) to the bounds; return them stacked."""
    lbx.append(-nb.terminal), ubx.append(nb.terminal)
    return ca.vertcat(*lbx), ca.vertcat(*ubx)


def plan_status(x: np.ndarray, viol: float, empty: float) -> str:
    """'ok' when x is finite and satisfies every constraint to VIOLATION_TOL; 'infeasible' for bounds crossed by
    more than EMPTY_TOL."""
    if float(empty) > EMPTY_TOL:
        return "infeasible"
    return "ok" if np.all(np.isfinite(x)) and float(viol) <= VIOLATION_TOL else "failed"


class TubeMpc:
    """The QP of an MpcProblem. `solve(e, window)` per sample.

    window: reference at the nodes t_k + j dt/2, j = 0..2N, columns (psi_bar, u_bar, v_bar, r_bar).
    The CasADi Functions are built once per structure (structure_key) and process, with the
    problem's numbers as their parameter p (Numbers) and the Hessian as an input: problems that
    differ only in numbers share them.
    """

    def __init__(self, problem: MpcProblem, solver: str = "daqp"):
        self.problem = problem
        N = problem.horizon
        self.nv = NX * (N + 1) + NU * N
        self.H = hessian(problem)
        self._p = Numbers.values(problem)  # numpy, for the buffered zero check
        self.p = ca.DM(self._p)
        self.functions = _functions(structure_key(problem, solver, self.H), problem, solver, self.H.sparsity())
        self.qp = self.functions.qp
        self.ie = np.array([[k * (NX + NU) + i for i in range(NX)] for k in range(N + 1)])
        self.iw = np.array([[k * (NX + NU) + NX + i for i in range(NU)] for k in range(N)])
        self._h = np.asarray(self.H.nonzeros(), float)
        self._zero = Evaluator(self.functions.run_zero)  # called at every sample: through its buffers
        self._step = None if self.functions.run_step is None else Evaluator(self.functions.run_step)
        self.structured = StructuredQp.of(self) if qp_factory.structured(solver) else None

    # symbolic or numeric calls of the graphs (solve uses their compiled twins)
    def data(self, e, ref):
        """(A, lbx, ubx, crossed bounds) of the QP at e (3) with the window ref (4 x 2N+1)."""
        return self.functions.data(e, ref, self.p)

    def zero_feasible(self, e, ref):
        """1 when x = 0 meets every bound (then it is the QP's solution), else 0."""
        return self.functions.zero(e, ref, self.p)

    def step(self, e, ref):
        """data and QP in one call: (x, cost, constraint violation, crossed bounds); not for HPIPM."""
        return self.functions.step(e, ref, self.p, self._h)

    def blocks(self, e, ref):
        """(Ad_k, Bd_k stacked (18 N: each column-major), lbx, ubx, crossed bounds) at e with the window ref."""
        _, lb, ub, empty = self.functions.bounds(e, ref, self.p)
        return self.functions.dynamics(ref, self.p), lb, ub, empty

    # ------------------------------------------------------------------ solve
    def solve(self, e: np.ndarray, window: np.ndarray) -> Plan:
        """Solve at one sample: e the current error (3,), window (2N+1, 4).

        Status 'ok' when the returned point is finite and satisfies every constraint to VIOLATION_TOL
        (checked here, whatever the solver says); else 'infeasible' (crossed bounds) or 'failed'.
        """
        t0 = time.perf_counter()
        N = self.problem.horizon
        ref = window.T
        if self.structured is not None:  # the zero check gives the bounds too
            zero, lb, ub, empty = self.structured.bounds(e, ref, self._p)
        else:
            zero = self._zero(e, ref, self._p)[0]
        if zero[0, 0]:  # x = 0 is feasible, hence optimal
            return Plan(np.zeros((N + 1, NX)), np.zeros((N, NU)), 0.0, "ok", (time.perf_counter() - t0) * 1e6, False)
        solved = None if self.structured is None else self.structured.solve(ref, self._p, lb, ub, empty)
        if solved is not None:
            x, cost, viol, empty = solved
        elif self._step is not None:
            x, cost, viol, empty = self._step(e, ref, self._p, self._h)
            cost, viol, empty = cost.item(), viol.item(), empty.item()
        else:  # HPIPM crashes when nested in a CasADi Function: call it directly
            A, lb, ub, empty = self.functions.run_data(e, ref, self.p)
            sol = self.qp(h=self.H, a=A, lba=0, uba=0, lbx=lb, ubx=ub)
            x, cost = sol["x"], sol["cost"]
            viol = max(float(ca.mmax(lb - x)), float(ca.mmax(x - ub)), float(ca.mmax(ca.fabs(A @ x))))
        x = np.asarray(x).ravel()
        status = plan_status(x, viol, empty)
        dt_us = (time.perf_counter() - t0) * 1e6
        if status != "ok":
            return Plan(np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan), np.nan, status, dt_us)
        return Plan(x[self.ie], x[self.iw], float(cost), "ok", dt_us)


class StructuredSolver:
    """usvx/control/c/tube_qp.c for one horizon and Hessian: min 1/2 x'Hx on e_{k+1} = Ad_k e_k + Bd_k w_k + c_k
    and the bounds (x ordered as in TubeMpc; H block diagonal with 3 x 3 blocks). `solve(ab, c, lb, ub)`
    leaves x, [cost, violation, iterations] in self.x, self.info and returns the C's flag (< 0: gave up)."""

    def __init__(self, lib: ctypes.CDLL, H: np.ndarray, N: int):
        self.N, self.lib = N, lib
        self.h = np.ascontiguousarray(np.concatenate([H[3 * b:3 * b + 3, 3 * b:3 * b + 3].ravel(order="F")
                                                      for b in range(2 * N + 1)]))
        self.x, self.info = np.zeros(H.shape[0]), np.zeros(3)
        self.work = np.zeros(lib.tube_qp_work_size(N))
        self.iwork = np.zeros(lib.tube_qp_iwork_size(N), np.intc)
        # the fixed arrays' addresses, taken once (each .ctypes.data costs about a microsecond)
        self._at = (self.h.ctypes.data, self.x.ctypes.data, self.info.ctypes.data, self.work.ctypes.data,
                    self.iwork.ctypes.data)

    @classmethod
    def of(cls, H: np.ndarray, N: int) -> "StructuredSolver | None":
        """The solver, or None where tube_qp.c cannot be compiled here."""
        lib = c_library(TUBE_QP_C)
        if lib is None:
            return None
        P = ctypes.c_void_p
        lib.tube_qp.argtypes = [ctypes.c_int] + [P] * 9
        lib.tube_qp.restype = ctypes.c_int
        lib.tube_qp_work_size.restype = lib.tube_qp_iwork_size.restype = ctypes.c_long
        return cls(lib, H, N)

    def solve(self, ab: np.ndarray, c: np.ndarray | None, lb: np.ndarray, ub: np.ndarray) -> int:
        h, x, info, work, iwork = self._at
        return self.lib.tube_qp(self.N, h, ab.ctypes.data, None if c is None else c.ctypes.data, lb.ctypes.data,
                                ub.ctypes.data, x, info, work, iwork)


class StructuredQp:
    """The solved samples of a TubeMpc through usvx/control/c/tube_qp.c (docs/method.md section 5.1): the
    bounds Function gives the zero check and the bounds, the dynamics Function Ad_k, Bd_k, the C solves the QP with H's 3 x 3 diagonal blocks
    (fixed per problem). `solve` returns (x, cost, violation, crossed bounds), or None when the C gave up
    (a singular working set, the iteration limit): the caller then runs DAQP's plugin on the same QP."""

    def __init__(self, solver: StructuredSolver, bounds: ca.Function, dynamics: ca.Function):
        self.qp, self.bounds, self._dynamics = solver, Evaluator(bounds), Evaluator(dynamics)
        self.h = solver.h
        self.calls = self.fallbacks = 0

    @classmethod
    def of(cls, mpc: "TubeMpc") -> "StructuredQp | None":
        """The structured path of mpc, or None where tube_qp.c cannot be compiled here."""
        solver = StructuredSolver.of(np.asarray(mpc.H.full()), mpc.problem.horizon)
        f = mpc.functions
        return None if solver is None else cls(solver, f.run_bounds, f.run_dynamics)

    def solve(self, ref, p, lb, ub, empty):
        """The QP of the window ref whose bounds (from `bounds`) are lb, ub, crossed by `empty`."""
        empty = empty.item()
        self.calls += 1
        if empty > EMPTY_TOL:  # crossed bounds: infeasible as posed, whatever a solver returns
            return np.full_like(self.qp.x, np.nan), np.nan, np.inf, empty
        if self.qp.solve(self._dynamics(ref, p)[0], None, lb, ub) < 0:
            self.fallbacks += 1
            return None
        return self.qp.x.copy(), self.qp.info[0], self.qp.info[1], empty


class Functions:
    """The Functions of one structure. For numeric calls: run_data(e, ref, p), run_zero(e, ref, p) and
    run_step(e, ref, p, h) (h: H's nonzeros; None for HPIPM), compiled to C where a compiler is available
    (usvx.control.compiled: found by the structure's key without building a graph when this machine has
    compiled it before), and the QP plugin qp. As CasADi graphs, for symbolic calls and code generation:
    data, zero and step, built on first use. pb supplies the structure, not the numbers."""

    def __init__(self, key: tuple, pb: MpcProblem, solver: str, H_sparsity: ca.Sparsity):
        self._pb, self._solver, self._H = pb, solver, H_sparsity
        self.run_data = by_structure(("tube_mpc_data",) + key, lambda: self.data)
        self.run_zero = by_structure(("tube_mpc_zero_feasible",) + key, lambda: self.zero)
        self.qp = qp_factory.make(solver, H_sparsity, self.run_data.sparsity_out(0), pb.horizon, NX, NU,
                                  qp_factory.DAQP_PRIMAL_TOL)
        self.run_step = None if solver == "hpipm" else _step(self.run_data, self.qp, pb.horizon, H_sparsity)
        structured = qp_factory.structured(solver)
        self.run_bounds = by_structure(("tube_mpc_zero_bounds",) + key, lambda: self.bounds) if structured else None
        self.run_dynamics = by_structure(("tube_mpc_dynamics",) + key, lambda: self.dynamics) if structured else None

    @property
    def bounds(self) -> ca.Function:
        return self._graphs[2]

    @property
    def dynamics(self) -> ca.Function:
        return self._graphs[3]

    @cached_property
    def _graphs(self) -> tuple[ca.Function, ...]:
        return _graphs(self._pb)

    @property
    def data(self) -> ca.Function:
        return self._graphs[0]

    @property
    def zero(self) -> ca.Function:
        return self._graphs[1]

    @cached_property
    def step(self) -> ca.Function | None:
        """HPIPM crashes when nested in a CasADi Function: TubeMpc.solve calls it directly (None here)."""
        return None if self._solver == "hpipm" else _step(self.data, self.qp, self._pb.horizon, self._H)


def structure_key(pb: MpcProblem, solver: str, H: ca.DM) -> tuple:
    """Everything that changes the Functions' graph: the horizon, the discretization, the bounds' kind,
    the tube's shape (or none), whether an offset-free compensation tightens V, the solver, and the
    Hessian's sparsity (diagonal or full weights). The numbers are not in it: they are p and H."""
    sp = H.sparsity()
    return (pb.horizon, pb.discretization, pb.bounds_on, pb.tube.shape if pb.tube else None,
            pb.compensation is not None, solver, sp.size1(), tuple(sp.get_triplet()[0]), tuple(sp.get_triplet()[1]))


_CACHE: dict[tuple, Functions] = {}
CACHE_SIZE = 32


def _functions(key: tuple, pb: MpcProblem, solver: str, H_sparsity: ca.Sparsity) -> Functions:
    """The Functions of key's structure, made on first use in this process."""
    if key not in _CACHE:
        if len(_CACHE) >= CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = Functions(key, pb, solver, H_sparsity)
    return _CACHE[key]


def _graphs(pb: MpcProblem) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    """The graphs data(e, ref, p) -> (A, lbx, ubx, crossed bounds), zero(e, ref, p), bounds(e, ref, p) ->
    (zero, lbx, ubx, crossed bounds) and dynamics(ref, p) -> Ad_k, Bd_k (column-major, stacked over k) of
    pb's structure."""
    N = pb.horizon
    nv = NX * (N + 1) + NU * N
    e = ca.SX.sym("e", NX)
    ref = ca.SX.sym("ref", 4, window_width(N))  # rows psi_bar, u_bar, v_bar, r_bar
    p = ca.SX.sym("p", SIZE)
    nb = Numbers.of(pb, p)
    A = ca.SX(NX * N, nv)
    lbx, ubx, ab = [], [], []
    xb = nb.state_bound
    for k in range(N):
        nodes = [(ref[0, j], ref[1, j], ref[2, j]) for j in (2 * k, 2 * k + 1, 2 * k + 2)]
        Ad, Bd = discretize_sym(nodes, nb.dt, pb.discretization)
        ab += [ca.vec(ca.densify(Ad)), ca.vec(ca.densify(Bd))]
        r, c = k * NX, k * (NX + NU)
        A[r:r + NX, c:c + NX] = Ad
        A[r:r + NX, c + NX:c + NX + NU] = Bd
        A[r:r + NX, c + NX + NU:c + 2 * NX + NU] = -ca.SX.eye(NX)
        # state bounds on e_bar_k
        if k == 0:
            if nb.shape is None:
                lo, hi = e, e
            else:
                lo = ca.fmax(-xb, e - nb.initial_box)
                hi = ca.fmin(xb, e + nb.initial_box)
            lbx.append(lo), ubx.append(hi)
        else:
            lbx.append(-xb), ubx.append(xb)
        lo, hi = input_bounds_sym(nb, ref, k)
        lbx.append(lo), ubx.append(hi)
    lb, ub = terminal_bounds(nb, lbx, ubx)
    empty = ca.mmax(lb - ub)  # > 0: some bound pair is crossed, the QP is infeasible as posed
    data = ca.Function("tube_mpc_data", [e, ref, p], [A, lb, ca.fmax(lb, ub), empty],
                       ["e", "ref", "p"], ["A", "lbx", "ubx", "empty"])
    zero = ca.logic_and(ca.mmax(lb) <= 0, ca.mmin(ca.fmax(lb, ub)) >= 0)
    zero = ca.Function("tube_mpc_zero_feasible", [e, ref, p], [ca.logic_and(zero, empty <= EMPTY_TOL)],
                       ["e", "ref", "p"], ["zero"])
    bounds = ca.Function("tube_mpc_zero_bounds", [e, ref, p], [zero(e, ref, p), lb, ca.fmax(lb, ub), empty],
                         ["e", "ref", "p"], ["zero", "lbx", "ubx", "empty"])
    dynamics = ca.Function("tube_mpc_dynamics", [ref, p], [ca.vertcat(*ab)], ["ref", "p"], ["ab"])
    return data, zero, bounds, dynamics


def _step(data: ca.Function, qp: ca.Function, N: int, H_sparsity: ca.Sparsity) -> ca.Function:
    """data + QP in one Function: (e, ref, p, H's nonzeros) -> (x, cost, constraint violation, crossed bounds)."""
    em, rm, pm = ca.MX.sym("e", NX), ca.MX.sym("ref", 4, window_width(N)), ca.MX.sym("p", SIZE)
    hm = ca.MX.sym("h", H_sparsity.nnz())  # H's nonzeros: every input dense, for Evaluator's buffers
    Am, lbm, ubm, emptym = data(em, rm, pm)
    sol = qp(h=ca.MX(H_sparsity, hm), a=Am, lba=0, uba=0, lbx=lbm, ubx=ubm)
    x = sol["x"]
    viol = ca.mmax(ca.vertcat(lbm - x, x - ubm, ca.fabs(Am @ x)))
    return ca.Function("tube_mpc_step", [em, rm, pm, hm], [x, sol["cost"], viol, emptym])
