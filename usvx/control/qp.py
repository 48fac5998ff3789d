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


def make(name: str, H: ca.Sparsity, A: ca.Sparsity, horizon: int, nx: int = 3, nu: int = 3) -> ca.Function:
    """A conic Function for the given sparsity patterns."""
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
        opts.update(daqp={"iter_limit": 2000})
    elif name == "proxqp":
        opts.update(proxqp={"eps_abs": 1e-9, "max_iter": 20000})
    return ca.conic("tube_mpc_qp", name, {"h": H, "a": A}, opts)


class ActiveSet:
    """A dense QP min 1/2 v'Hv s.t. lbx <= v <= ubx, lba <= G v <= uba (H positive definite) solved on a
    guessed active set and accepted only when the KKT conditions hold (docs/method.md section 10.5): with the
    guessed rows at their bounds, [H C_A'; C_A 0] [v; lam] = [0; b_A]; then every row within its bounds and
    every multiplier of the right sign (a row at its lower bound lam <= 0, at its upper lam >= 0, an equality
    either). For a convex QP these conditions are sufficient, so an accepted v is the solution, as exact as
    the linear solve. The guess is the previous QP's active set (receding horizon: it rarely changes from
    one sample to the next); a guess that fails leaves the QP to the solver, whose active set is the next
    guess. construct: ActiveSet(tol); execute: solve(...) -> v or None, then learn(v, ...) after the solver."""

    def __init__(self, tol: float = 1e-9):
        self.tol = tol
        self.rows: np.ndarray | None = None  # indices into [bounds; general rows] of the guess
        self.upper: np.ndarray | None = None  # per guessed row: at its upper bound (else its lower)

    @staticmethod
    def _stack(G, lbx, ubx, lba, uba):
        return np.concatenate([lbx, lba]), np.concatenate([ubx, uba]), lbx.size

    def solve(self, H, G, lbx, ubx, lba, uba) -> np.ndarray | None:
        """v if the guess satisfies the KKT conditions, else None."""
        if self.rows is None:
            return None
        lo, hi, n = self._stack(G, lbx, ubx, lba, uba)
        rows, upper = self.rows, self.upper
        C = np.zeros((rows.size, n))
        bound = rows < n
        C[np.flatnonzero(bound), rows[bound]] = 1.0
        C[~bound] = G[rows[~bound] - n]
        b = np.where(upper, hi[rows], lo[rows])
        K = np.block([[H, C.T], [C, np.zeros((rows.size, rows.size))]])
        try:
            sol = np.linalg.solve(K, np.concatenate([np.zeros(n), b]))
        except np.linalg.LinAlgError:
            return None
        v, lam = sol[:n], sol[n:]
        if not np.all(np.isfinite(sol)) or np.abs(K @ sol - np.concatenate([np.zeros(n), b])).max() > self.tol * (
                1.0 + np.abs(sol).max()):
            return None  # a guess whose rows are dependent: no reliable multipliers
        scale = 1.0 + np.abs(lo).max(initial=0.0, where=np.isfinite(lo)) + np.abs(hi).max(initial=0.0,
                                                                                             where=np.isfinite(hi))
        tol = self.tol * scale
        Cv = np.concatenate([v, G @ v])
        if np.any(Cv < lo - tol) or np.any(Cv > hi + tol):
            return None
        equal = hi[rows] - lo[rows] <= tol
        lam_tol = self.tol * (1.0 + np.abs(lam).max(initial=0.0))
        if np.any(~equal & upper & (lam < -lam_tol)) or np.any(~equal & ~upper & (lam > lam_tol)):
            return None
        return v

    def learn(self, v, G, lbx, ubx, lba, uba, tol: float = 1e-8) -> None:
        """Take the rows at their bounds in the solver's v as the next guess."""
        lo, hi, n = self._stack(G, lbx, ubx, lba, uba)
        Cv = np.concatenate([v, G @ v])
        at_lo, at_hi = np.abs(Cv - lo) <= tol * (1 + np.abs(lo)), np.abs(Cv - hi) <= tol * (1 + np.abs(hi))
        self.rows = np.flatnonzero(at_lo | at_hi)
        self.upper = at_hi[self.rows]  # an equality row (both) counts as upper; its multiplier is free

    def forget(self) -> None:
        self.rows = self.upper = None
