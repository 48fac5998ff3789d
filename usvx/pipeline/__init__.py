"""The pipeline, one module per stage:

command_filter -> linearization -> tube -> mpc -> simulator

`usvx.experiment` wires the stages together from a scenario.
"""
