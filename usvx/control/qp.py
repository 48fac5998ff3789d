"""QP solver factory (docs/method.md section 5.1): min 1/2 x'Hx s.t. A x = 0, lbx <= x <= ubx,
as a CasADi conic plugin.

Solvers are built once per problem structure and called every step. HPIPM gets the
optimal-control block structure (variables ordered x0, u0, x1, u1, ..., xN).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

SOLVERS = ("daqp", "hpipm", "osqp", "proxqp", "qpoases")
# `qp_solver: auto`: DAQP (dense active set, exact) up to this horizon, PROXQP (proximal interior point,
# 1e-9) above it. Measured by `usvx bench scenarios/paper.yaml --horizons 10,20,30,40,60,80 --solvers
# daqp,osqp,proxqp,hpipm` (median us of the steps that ran the solver, compiled data): N = 20 DAQP 158,
# PROXQP 242; N = 30 DAQP 451, PROXQP 355; N = 80 DAQP 9010, PROXQP 998 (README, Benchmarks).
AUTO_DAQP_MAX_HORIZON = 25
CHOICES = ("auto",) + SOLVERS  # what mpc.qp_solver and the CLI's --solver accept
# The tube MPC with DAQP solves with the QP's structure (usvx.control.mpc.StructuredQp, docs/method.md
# section 5.1): DAQP's dual active-set iteration over the bounds, the dynamics through a Riccati
# recursion, in usvx's C; DAQP's plugin (make) is its fallback. Other users of the factory get the plugin.
STRUCTURED = ("daqp",)
# DAQP's plugin measures a bound's violation scaled by H's Cholesky factor (sqrt(dt Q_ii) = 0.32 on paper.yaml's
# e_bar_0): at its default 1e-6 it returned a plan 1.45e-6 outside e_bar_0's bound, which plan_status refuses
# (VIOLATION_TOL 1e-6, unscaled), in the controller FMU under libcosim at 1 ms (docs/method.md section 7.2).
# The tube MPC's plugin (the one the controller FMU compiles) uses this; the NMPC's and the ship's keep DAQP's.
DAQP_PRIMAL_TOL = 1e-9


def structured(name: str) -> bool:
    """True when the tube MPC solves with the QP's structure for the (resolved) solver `name`."""
    return name in STRUCTURED


def resolve(name: str, horizon: int, tube: bool = False) -> str:
    """The solver to build for `name` ('auto' picks by horizon, see AUTO_DAQP_MAX_HORIZON). tube: for the
    tube MPC, whose DAQP path is structured (STRUCTURED) and O(N): 'auto' is DAQP at every horizon (median of
    the solved steps, `usvx bench scenarios/paper.yaml --horizons 20,80 --solvers daqp,auto`: DAQP N = 20
    59-90 us, N = 80 124-174 us; PROXQP N = 80 1542-1689 us; README, Benchmarks)."""
    if name != "auto":
        return name
    return "daqp" if tube or horizon <= AUTO_DAQP_MAX_HORIZON else "proxqp"


def make(name: str, H: ca.Sparsity, A: ca.Sparsity, horizon: int, nx: int = 3, nu: int = 3,
         primal_tol: float | None = None) -> ca.Function:
    """A conic Function for the given sparsity patterns; primal_tol: DAQP's, if not its default (the tube MPC
    passes DAQP_PRIMAL_TOL)."""
    if name not in SOLVERS:
        raise ValueError(f"unknown QP solver {name!r} (allowed: {', '.join(SOLVERS)})")
    opts: dict = {"error_on_fail": False}
    if name == "hpipm":
        opts.update(N=horizon, nx=[nx] * (horizon + 1), nu=[nu] * horizon + [0], ng=[0] * (horizon + 1),
                    hpipm={"mode": "balance", "iter_max": 100, "res_g_max": 1e-10, "res_b_max": 1e-10,
                           "res_d_max": 1e-10, "res_m_max": 1e-10})
    elif name == "osqp":
        opts.update(osqp={"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True, "max_iter": 20000})
    elif name == "qpoases":
        opts.update(printLevel="none", sparse=True)
    elif name == "daqp":
        opts.update(daqp={"iter_limit": 2000, **({} if primal_tol is None else {"primal_tol": primal_tol})})
    elif name == "proxqp":
        opts.update(proxqp={"eps_abs": 1e-9, "max_iter": 20000})
    return ca.conic("tube_mpc_qp", name, {"h": H, "a": A}, opts)


class ActiveSet:
    """A dense QP min 1/2 v'Hv s.t. lbx <= v <= ubx, lba <= G v <= uba (H positive definite) solved by a
    primal-dual active-set iteration from a guessed active set, each answer accepted only when the KKT
    conditions hold (docs/method.md section 10.5). Per iteration, with the set's rows held at their bounds,
    [H C_A'; C_A 0] [v; lam] = [0; b_A]; if every row is within its bounds and every multiplier has the right
    sign (a row at its lower bound lam <= 0, at its upper lam >= 0, an equality either), v is the solution
    (for a convex QP these conditions are sufficient); else the row with the multiplier of the worst sign
    leaves the set and the most violated row joins it, for at most `iterations` rounds. The first guess is
    the previous QP's active set (receding horizon: it changes little from one sample to the next), empty at
    the start. construct: ActiveSet(iterations, tol); execute: solve(...) -> v or None (then the caller's
    solver, and learn(v, ...) from its answer)."""

    def __init__(self, iterations: int = 10, tol: float = 1e-9):
        self.iterations, self.tol = iterations, tol
        self.rows = np.zeros(0, int)  # indices into [bounds; general rows] of the guess
        self.upper = np.zeros(0, bool)  # per guessed row: at its upper bound (else its lower)

    def _kkt(self, H, G, lo, hi, rows, upper):
        """(v, lam) with the rows held at their bounds, or None when the rows are dependent."""
        n = H.shape[0]
        C = np.zeros((rows.size, n))
        bound = rows < n
        C[np.flatnonzero(bound), rows[bound]] = 1.0
        C[~bound] = G[rows[~bound] - n]
        rhs = np.concatenate([np.zeros(n), np.where(upper, hi[rows], lo[rows])])
        K = np.block([[H, C.T], [C, np.zeros((rows.size, rows.size))]])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(sol)) or np.abs(K @ sol - rhs).max() > self.tol * (1.0 + np.abs(sol).max()):
            return None  # no reliable multipliers
        return sol[:n], sol[n:]

    def solve(self, H, G, lbx, ubx, lba, uba) -> np.ndarray | None:
        """The solution v (and its active set kept as the next guess), or None after `iterations` rounds."""
        lo, hi = np.concatenate([lbx, lba]), np.concatenate([ubx, uba])
        finite = np.concatenate([lo[np.isfinite(lo)], hi[np.isfinite(hi)]])
        tol = self.tol * (1.0 + np.abs(finite).max(initial=0.0))
        rows, upper = self.rows, self.upper
        for _ in range(self.iterations):
            found = self._kkt(H, G, lo, hi, rows, upper)
            if found is None:
                return None
            v, lam = found
            Cv = np.concatenate([v, G @ v])
            below, above = lo - Cv, Cv - hi
            violation = np.maximum(below, above)
            equal = hi[rows] - lo[rows] <= tol
            wrong = np.where(equal, -np.inf, np.where(upper, -lam, lam))  # > 0: the multiplier's sign is wrong
            lam_tol = self.tol * (1.0 + np.abs(lam).max(initial=0.0))
            p = int(np.argmax(violation))
            d = int(np.argmax(wrong)) if rows.size else -1
            primal_ok, dual_ok = violation[p] <= tol, d < 0 or wrong[d] <= lam_tol
            if primal_ok and dual_ok:
                self.rows, self.upper = rows, upper
                return v
            if not dual_ok:
                keep = np.arange(rows.size) != d
                rows, upper = rows[keep], upper[keep]
            if not primal_ok:
                rows, upper = np.append(rows, p), np.append(upper, above[p] > below[p])
        return None

    def learn(self, v, G, lbx, ubx, lba, uba, tol: float = 1e-8) -> None:
        """Take the rows at their bounds in the solver's v as the next guess."""
        lo, hi = np.concatenate([lbx, lba]), np.concatenate([ubx, uba])
        Cv = np.concatenate([v, G @ v])
        at_lo, at_hi = np.abs(Cv - lo) <= tol * (1 + np.abs(lo)), np.abs(Cv - hi) <= tol * (1 + np.abs(hi))
        self.rows = np.flatnonzero(at_lo | at_hi)
        self.upper = at_hi[self.rows]  # an equality row (both) counts as upper; its multiplier is free

    def forget(self) -> None:
        self.rows, self.upper = np.zeros(0, int), np.zeros(0, bool)
