"""An experiment (docs/method.md sections 2-6): build (the scenario resolved into its pipeline),
checks, run.

    exp = build(scenario)      # usvx.experiment.build: grid, reference, tube, P, MPC, plant
    first_step(exp)            # usvx.experiment.checks: the QP at t = 0 is feasible
    result = run(exp)          # usvx.experiment.run: the closed loop, partial results on failure
"""
from .build import Experiment, build
from .checks import first_step
from .run import RunResult, run

__all__ = ["Experiment", "RunResult", "build", "first_step", "run"]
