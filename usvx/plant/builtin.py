"""The built-in plant (docs/method.md section 6.1): eq. 1 in closed loop with the law of eq. 27.

Over each sampling interval the state (eta, e_bar) is integrated with classical RK4 at `substeps`
steps; the reference and d(t) are sampled on a grid of half a substep, so every RK4 stage uses
exact reference values. The lumped disturbance w = e_dot - A e - B omega is evaluated at every
substep. Built once per (Lambda, dt, substeps, compensated) and process as a CasADi Function, and called
compiled to C where a compiler is available (usvx.control.compiled). With `compensated` (the offset-free
law) the interval takes the controller's d_hat, held over it, and the law cancels it; the plant itself
estimates nothing (the observer is the controller's, docs/method.md section 5.6).
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ..control.compiled import by_structure
from ..control.evaluate import Evaluator
from ..control.law import ancillary as ancillary_law, compensate, nominal_rate
from ..control.linearization import A_sym, K_sym
from ..model.integrate import rk4_step
from ..model.vessel import kinematics_sym, rotation_sym
from . import Interval

SIGNALS = ("eta", "e_bar", "nu", "omega", "w")


class BuiltinPlant:
    """The kinematic plant of eq. 1 (d(t) from the reference nodes): a Plant.

    compensated (controller.kind offset_free): the law subtracts R(psi_bar(t))^T d_hat, d_hat the controller's
    estimate given to each step and held over its interval (docs/method.md section 5.6).
    """

    def __init__(self, Lambda, dt: float, substeps: int, compensated: bool = False):
        self._key = _key(Lambda, dt, substeps, compensated)
        self._stacked = Evaluator(_run_interval(*self._key))

    def step(self, eta0, e_bar0, omega_bar, ancillary, nodes, d_hat=None) -> Interval:
        """One interval through interval_function, its outputs stacked into one matrix (one conversion)."""
        compensated = self._key[-1]
        if d_hat is not None and not compensated:
            raise ValueError("this built-in plant was built without the offset-free compensation: no d_hat")
        args = [eta0, e_bar0, omega_bar, ancillary, nodes]
        if compensated:
            args.append(np.zeros(3) if d_hat is None else d_hat)
        (out,) = self._stacked(*args)
        return Interval(*[out[3 * i:3 * i + 3] for i in range(5)])

    @property
    def function(self) -> ca.Function:
        """The interval's CasADi graph (interval_function), built on first use."""
        return _interval_function(*self._key)

    def extra_columns(self, n: int) -> dict:
        return {}

    def close(self) -> None:
        pass


def interval_function(Lambda, dt: float, substeps: int, compensated: bool = False) -> ca.Function:
    """CasADi Function for one sampling interval (built once per (Lambda, dt, substeps, compensated) and process).

    Inputs: eta0 (3), e_bar0 (3), omega_bar (3), ancillary (1: apply K(t) z, 0: hold omega_bar only),
            nodes (9 x 2S+1): per node eta_bar, nu_bar, d; compensated: also d_hat (3), held over the interval.
    Outputs (S+1 columns, at the substep instants): eta, e_bar, nu, omega, w.
    """
    return _interval_function(*_key(Lambda, dt, substeps, compensated))


def _key(Lambda, dt: float, substeps: int, compensated: bool = False) -> tuple:
    """(Lambda, dt, substeps, compensated) as plain values: what the interval's graph is built from."""
    return tuple(float(x) for x in np.asarray(Lambda, float)), float(dt), int(substeps), bool(compensated)


@lru_cache(maxsize=32)
def _run_interval(Lambda: tuple, dt: float, substeps: int, compensated: bool) -> ca.Function:
    """The stacked interval for numeric calls: compiled (found by its key without building the graph when
    it was compiled before, usvx.control.compiled), else the graph itself."""
    return by_structure(("usv_interval_stacked", Lambda, dt, substeps, "compensated" if compensated else None),
                        lambda: _stacked(_interval_function(Lambda, dt, substeps, compensated)))


@lru_cache(maxsize=32)
def _stacked(f: ca.Function) -> ca.Function:
    """f with its outputs stacked as the rows of one matrix (3 rows each)."""
    args = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(f.name() + "_stacked", args, [ca.vertcat(*f(*args))])


def _node(tau: float, h: float) -> int:
    """Index of the half-substep node at local time tau (s) for substeps of h seconds."""
    return int(round(2 * tau / h))


@lru_cache(maxsize=32)
def _interval_function(Lambda: tuple, dt: float, substeps: int, compensated: bool = False) -> ca.Function:
    Lambda = np.asarray(Lambda)
    S = substeps
    h = dt / S
    eta0, ebar0, wbar = (ca.SX.sym(n, 3) for n in ("eta0", "e_bar0", "omega_bar"))
    anc = ca.SX.sym("ancillary")
    nodes = ca.SX.sym("nodes", 9, 2 * S + 1)
    d_hat = ca.SX.sym("d_hat", 3)

    def signals(x, j):
        eta, ebar = x[:3], x[3:6]
        eta_bar, nu_bar, d = nodes[0:3, j], nodes[3:6, j], nodes[6:9, j]
        psi_b, u_b, v_b = eta_bar[2], nu_bar[0], nu_bar[1]
        e = eta - eta_bar
        A, B = A_sym(psi_b, u_b, v_b), rotation_sym(psi_b)
        omega = ancillary_law(wbar, K_sym(Lambda, psi_b, u_b, v_b), e, ebar, anc)
        if compensated:
            omega = compensate(omega, B, d_hat)
        nu = nu_bar + omega
        eta_dot = kinematics_sym(eta, nu, d)
        e_dot = eta_dot - B @ nu_bar
        w = e_dot - A @ e - B @ omega
        return ca.vertcat(eta_dot, nominal_rate(A, B, ebar, wbar)), nu, omega, w

    x = ca.vertcat(eta0, ebar0)
    outs = {k: [] for k in SIGNALS}

    def record(x, j):
        _, nu, omega, w = signals(x, j)
        for k, v in zip(outs, (x[:3], x[3:6], nu, omega, w)):
            outs[k].append(v)

    for i in range(S):
        record(x, 2 * i)
        x = rk4_step(lambda tau, y: signals(y, _node(tau, h))[0], i * h, x, h)
    record(x, 2 * S)
    inputs = [eta0, ebar0, wbar, anc, nodes] + ([d_hat] if compensated else [])
    names = ["eta0", "e_bar0", "omega_bar", "ancillary", "nodes"] + (["d_hat"] if compensated else [])
    return ca.Function("usv_interval", inputs, [ca.horzcat(*outs[k]) for k in outs], names, list(outs))


@lru_cache(maxsize=32)
def nominal_function(dt: float, substeps: int) -> ca.Function:
    """e_bar*(t) over one interval at the substep instants, by the same RK4 as interval_function.

    Inputs: e_bar0 (3), omega_bar (3), nodes (9 x 2S+1) as for interval_function. Output: 3 x (S+1).
    Used by plants that integrate the vessel elsewhere (an FMU).
    """
    S, h = substeps, dt / substeps
    ebar0, wbar = ca.SX.sym("e_bar0", 3), ca.SX.sym("omega_bar", 3)
    nodes = ca.SX.sym("nodes", 9, 2 * S + 1)

    def f(tau, x):
        j = _node(tau, h)
        psi, u, v = nodes[2, j], nodes[3, j], nodes[4, j]
        return nominal_rate(A_sym(psi, u, v), rotation_sym(psi), x, wbar)

    x, cols = ebar0, [ebar0]
    for i in range(S):
        x = rk4_step(f, i * h, x, h)
        cols.append(x)
    return ca.Function("usv_nominal", [ebar0, wbar, nodes], [ca.horzcat(*cols)], ["e_bar0", "omega_bar", "nodes"], ["e_bar"])
