# Verification of the calibrated tube of the dynamic model on the force-driven CyberShip II
# (cosim_vessel_dynamic.yaml, calibrated by `usvx calibrate` on seeds 1000-1009): 50 runs on seeds 0-49,
# never used for calibration, drawing the same fields (start offset, current direction). The calibrated
# bound is empirical; this sweep is its check.
#   usvx sweep scenarios/sweep_cosim_dynamic_mc.yaml --out runs/sweeps/cosim_dynamic_mc
name: cosim_dynamic_mc
description: Does the calibrated tube of the dynamic model on the CyberShip II hold on 50 other seeds?
base: cosim_vessel_dynamic_calibrated.yaml
repeat: 50
seed: 0
random:
  vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]}
  plant.parameters.current_direction: {uniform: [0.0, 6.283185307179586]}
sort_by: tube_max_ratio
