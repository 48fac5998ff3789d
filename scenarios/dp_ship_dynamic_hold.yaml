# The OSP DP ship (as dp_ship_hold.yaml) with the ship's dynamics as the prediction model
# (controller.model: dynamic, docs/method.md section 10): usvx plans the global force demand to ThMPC
# itself, within ThMPC's rate limits, and estimates the current and wave drift (the bias observer).
# Set USVX_DP_SHIP to the osp-dp-ship folder (the FMUs are third-party and not in this repository).
name: dp_ship_dynamic_hold
description: DP ship, hold position and heading for 300 s, dynamic prediction model.
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [5.0, 5.0, 0.1]
  velocity_min: [-0.5, -0.5, -0.01]
  velocity_max: [0.5, 0.5, 0.01]
  velocity_bounds_on: absolute
disturbance: {kind: none}
command: {kind: setpoint, pose: [0.0, 0.0, 0.0]}
filter: {zeta: 1.0, wn: 0.04, order: 3}
controller: {kind: tube, model: dynamic}
dynamics:
  # ThMPC measured from force steps (/tmp-free: a step of refx, refy, refMz through the system):
  # it realises a demand at 4 kN/s in X and Y and about 1.9e5 N m/s in N, then settles within about 1 s
  actuator_lag: 1.0
  force_rate_max: [4.0e3, 4.0e3, 1.9e5]
  Q: [1.0, 1.0, 1.0e3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  R: [1.0e-8, 1.0e-8, 1.0e-12]
  tube: [0.05, 0.05, 0.001, 0.005, 0.005, 0.0001, 1.0e3, 1.0e3, 5.0e4]
  observer_bandwidth: 0.2
  bias_max: [1.0e5, 1.0e5, 5.0e6]
mpc: {horizon: 20, dt: 1.0}
simulation: {duration: 300.0, substeps: 5, steady_window: 100.0}
plant:
  kind: system
  structure: ../fmu/dp_ship/OspSystemStructure.xml
  fmu_dir: ${USVX_DP_SHIP}
  outputs: {x: "NLPobserver.y_hat[1]", y: "NLPobserver.y_hat[2]", psi: "NLPobserver.y_hat[3]"}
  extra_outputs: [ThMPC.Fxg, ThMPC.Fyg, ThMPC.Mzg, "OSOM.q[1]", "OSOM.q[2]", "OSOM.q[3]"]
  velocity_loop:
    forces: {X: ThMPC.refx, Y: ThMPC.refy, N: ThMPC.refMz}
    force_frame: earth
    velocity: {u: "NLPobserver.v_hat[1]", v: "NLPobserver.v_hat[2]", r: "NLPobserver.v_hat[3]"}
    velocity_frame: earth
    M: [5.05e6, 9.85e6, 1.11e10]
    D: [5.0e4, 7.37e4, 7.76e7]
    force_max: [1.0e6, 8.0e5, 5.0e7]
output: {dir: runs/dp_ship_dynamic_hold, plots: true}
