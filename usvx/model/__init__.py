"""Problem description: the vessel's kinematics, disturbances, commands and the one RK4 step.

Plain models with their formulas (docs/method.md sections 1-2); nothing here reads a file format:
usvx.experiment.build turns the scenario schema into these objects.
"""
