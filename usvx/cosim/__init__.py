"""Co-simulation: the plant of a scenario as an FMU, driven through fmpy."""
