# What does the guarantee cost? The five controllers on the shipped path scenarios and the paper's
# set point, each with its own tube, limits and disturbance:
#   usvx sweep scenarios/sweep_controllers.yaml --out runs/sweeps/controllers
#   usvx report runs/sweeps/controllers --columns base,controller.kind,rms_error_x,rms_error_y,rms_error_psi,steady_error_xy,max_constraint_violation,tube_max_ratio,solve_time_us_median,solve_time_us_p95
# (README, "Controllers compared"). steady_error_xy: max planar error over the last
# simulation.steady_window seconds (5 s on paper.yaml, 20 s on the paths).
name: controllers
description: tube, offset_free, nominal, nmpc and feedback on paper, circle_current and lemniscate_current.
base: [paper.yaml, circle_current.yaml, lemniscate_current.yaml]
axes:
  controller.kind: [tube, offset_free, nominal, nmpc, feedback]
sort_by: steady_error_xy
