# Issue 19's comparison on the OSP DP ship: the kinematic prediction model (with its velocity loop) against
# the ship's dynamics (controller.model: dynamic), each without (tube) and with (offset_free) its observer:
# the kinematic model's disturbance observer (section `observer`, 0.05 rad/s), the dynamic model's bias
# observer (0.3 rad/s). Each model keeps its own shipped tuning (dp_ship_*.yaml: filter wn 0.02, order 2;
# dp_ship_dynamic_*.yaml: one tuning, order 4, wn 0.045). "After the transient" is the last 100 s of every run (simulation.steady_window):
# every manoeuvre has settled by then. Needs USVX_DP_SHIP; 20 runs of 300-1700 s of ship time.
#   usvx sweep scenarios/sweep_dp_models.yaml --out runs/sweeps/dp_models
#   usvx report runs/sweeps/dp_models --columns base,controller.kind,true_steady_rms_xy,true_steady_max_xy,steady_rms_xy,max_constraint_violation,constraint_violations,tube_max_ratio,infeasible_steps,peak_force_x,peak_force_y,solve_time_us_median,completed
# (README, "Kinematic and dynamic models compared").
name: dp_models
description: kinematic vs dynamic prediction model, without and with the observer, on five DP-ship manoeuvres.
base: [dp_ship_dynamic_hold.yaml, dp_ship_dynamic_move_north.yaml, dp_ship_dynamic_move_east.yaml,
       dp_ship_dynamic_turn.yaml, dp_ship_dynamic_box.yaml,
       dp_ship_hold.yaml, dp_ship_move_north.yaml, dp_ship_move_east.yaml, dp_ship_turn.yaml, dp_ship_box.yaml]
axes:
  controller.kind: [tube, offset_free]
  simulation.steady_window: [100.0]
sort_by: true_steady_rms_xy
