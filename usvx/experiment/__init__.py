"""An experiment (docs/method.md sections 2-6 and 10): build (the scenario resolved into its pipeline),
checks, run.

    exp = build(scenario)      # usvx.experiment.build: grid, reference, tube, P, MPC, plant
    first_step(exp)            # usvx.experiment.checks: the QP at t = 0 is feasible
    result = run(exp)          # usvx.experiment.run: the closed loop, partial results on failure

A scenario with controller.model: dynamic is built and run by usvx.experiment.ship instead (the ship's
dynamics as the prediction model); these three functions choose.
"""
from . import build as kinematic_build, checks, run as kinematic_run, ship
from .build import Experiment
from .run import RunResult


def build(sc, solver: str | None = None, collect: bool = False):
    """The scenario's pipeline: an Experiment, or a ShipExperiment for controller.model: dynamic."""
    if sc.controller.model == "dynamic":
        return ship.build(sc, solver, collect)
    return kinematic_build.build(sc, solver, collect)


def first_step(exp) -> None:
    """The first QP is feasible (the ship build has tried it already)."""
    if not isinstance(exp, ship.ShipExperiment):
        checks.first_step(exp)


def run(exp, on_step=None) -> RunResult:
    """Simulate the closed loop of a built experiment; on_step(k) after each sample k is done (progress)."""
    return (ship.run if isinstance(exp, ship.ShipExperiment) else kinematic_run.run)(exp, on_step)


__all__ = ["Experiment", "RunResult", "build", "first_step", "run"]
