"""The controller kinds (docs/method.md sections 5.1, 5.5-5.7 and 7.2), in one table: what each kind is made of.

KINDS maps each `controller.kind` of a scenario to its row; the schema's allowed values are its keys, in
this order, and every place that depends on the kind (build, run, Controller, calibrate, the controller
FMU's generated header) reads the row instead of the name. A new kind is a new row (and its MPC class).
"""
from __future__ import annotations

from dataclasses import dataclass

from .mpc import MpcProblem, TubeMpc
from .nmpc import Nmpc


@dataclass(frozen=True)
class Kind:
    """One controller kind. The MPC is tightened by the tube with e_bar_0 free when `tube`, else e_bar_0 = e
    without tightening; `ancillary`: the law of eq. 27 feeds back e - e_bar*(t) between samples (else
    omega_bar is held); `observer`: a disturbance observer whose estimate the law cancels (the tube is sized
    for w - d_hat); `mpc`: the MPC class (None: no MPC, omega_bar = 0); `exportable`: the controller FMU holds
    it, else `not_exported` says why."""

    description: str  # the schema's text for this kind
    tube: bool
    ancillary: bool
    observer: bool
    mpc: type | None
    exportable: bool
    not_exported: str = ""

    def __post_init__(self):
        if self.exportable == bool(self.not_exported):
            raise ValueError("a kind that cannot be exported says why (not_exported), and only such a kind")

    def make_mpc(self, problem: MpcProblem, solver: str, iterations: int, scheme: str = "sqp") -> TubeMpc | Nmpc | None:
        """This kind's MPC of problem on the QP plugin solver; iterations: SQP iterations per sample and scheme
        ('sqp' or 'rti') of an Nmpc."""
        if self.mpc is None:
            return None
        return self.mpc(problem, solver, iterations, scheme) if self.mpc is Nmpc else self.mpc(problem, solver)


KINDS: dict[str, Kind] = {
    "tube": Kind("the paper's tube MPC", tube=True, ancillary=True, observer=False, mpc=TubeMpc, exportable=True),
    "offset_free": Kind("the tube MPC with a disturbance observer whose estimate the ancillary law cancels (section "
                        "`observer`)", tube=True, ancillary=True, observer=True, mpc=TubeMpc, exportable=True),
    "nominal": Kind("the same LTV MPC with e_bar_0 = e, no tightening, omega_bar held over each interval", tube=False,
                    ancillary=False, observer=False, mpc=TubeMpc, exportable=True),
    "nmpc": Kind("nonlinear MPC of the kinematic model, same cost and constraints, by SQP (mpc.nmpc_iterations) on "
                 "mpc.qp_solver", tube=False, ancillary=False, observer=False, mpc=Nmpc, exportable=True),
    "feedback": Kind("the ancillary law omega = K(t) e alone", tube=False, ancillary=True, observer=False, mpc=None,
                     exportable=False, not_exported="has no MPC"),
}


def described() -> str:
    """The schema's description of controller.kind: every kind with its text."""
    return "; ".join(f"'{name}': {k.description}" for name, k in KINDS.items()) + "."


def named(**flags: bool) -> list[str]:
    """The kinds whose rows have every given flag, e.g. named(tube=True), in table order."""
    return [name for name, k in KINDS.items() if all(getattr(k, f) == v for f, v in flags.items())]
