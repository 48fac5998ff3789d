# Issue 19's comparison on the force-driven CyberShip II FMU (python fmu/build.py build/fmu): the kinematic
# prediction model through the velocity loop (cosim_vessel_forces.yaml) against the ship's dynamics
# (cosim_vessel_dynamic.yaml), each without (tube) and with (offset_free) its observer, on the paper's
# command with the FMU's 0.02 m/s current. The plant's outputs are its true pose.
#   usvx sweep scenarios/sweep_cosim_models.yaml --out runs/sweeps/cosim_models
#   usvx report runs/sweeps/cosim_models --columns base,controller.kind,rms_error_x,rms_error_y,max_abs_error_x,max_abs_error_y,steady_rms_xy,max_constraint_violation,tube_max_ratio,peak_force_x,peak_force_y,solve_time_us_median
# (README, "Kinematic and dynamic models compared").
name: cosim_models
description: kinematic vs dynamic prediction model, without and with the observer, on the CyberShip II FMU.
base: [cosim_vessel_forces.yaml, cosim_vessel_dynamic.yaml]
axes:
  controller.kind: [tube, offset_free]
sort_by: steady_rms_xy
