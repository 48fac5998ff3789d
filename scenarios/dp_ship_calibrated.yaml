# Calibrated by `usvx calibrate dp_ship_calibration.yaml` on 2026-12-15 from dp_ship_calibration.yaml.
# tube.w_max = 1.2 x the largest w seen over 3 run(s) on this plant, varying command,
# in 2 round(s); per round: w_max used -> max |w_i| seen, max ||w|| seen, tube max ratio, violations:
#   0: [0.05, 0.03, 0.002] -> [0.0439296, 0.00830526, 0.000161232], 0.04393, 0.546, 0
#   1: [0.05272, 0.009967, 0.0001935] -> [0.0439296, 0.00830526, 0.000161232], 0.04393, 0.6716, 0
# The last round stayed within the calibrated bound.
# EMPIRICAL: the bound holds on these runs only; verify it on other seeds (a Monte-Carlo sweep).
name: dp_ship_calibration_calibrated
description: DP ship, the runs the tube of the dp_ship_* scenarios is calibrated on
  (usvx calibrate).
vessel:
  initial_pose: [0.0, 0.0, 0.0]
constraints:
  error_max: [5.0, 5.0, 0.1]
  velocity_min: [-0.5, -0.5, -0.01]
  velocity_max: [0.5, 0.5, 0.01]
  velocity_bounds_on: absolute
disturbance: {kind: none}
command:
  kind: setpoint
  pose: [0.0, 0.0, 0.0]
filter: {zeta: 1.0, wn: 0.05}
gains:
  Lambda: [-0.1, -0.03, -0.1]
  P: lyapunov
  terminal_level: 0.03
tube:
  shape: box
  w_max: [0.05272, 0.009967, 0.0001935]
mpc: {horizon: 20, dt: 1.0}
simulation: {duration: 300.0, substeps: 5, steady_window: 100.0}
plant:
  kind: system
  structure: ../fmu/dp_ship/OspSystemStructure.xml
  fmu_dir: ${USVX_DP_SHIP}
  outputs: {x: 'NLPobserver.y_hat[1]', y: 'NLPobserver.y_hat[2]', psi: 'NLPobserver.y_hat[3]'}
  extra_outputs: [ThMPC.Fxg, ThMPC.Fyg, ThMPC.Mzg, 'OSOM.q[1]', 'OSOM.q[2]', 'OSOM.q[3]']
  true_pose: {x: 'OSOM.q[1]', y: 'OSOM.q[2]', psi: 'OSOM.q[3]'}  # outputs: the observer's estimate
  velocity_loop:
    forces: {X: ThMPC.refx, Y: ThMPC.refy, N: ThMPC.refMz}
    force_frame: earth
    velocity: {u: 'NLPobserver.v_hat[1]', v: 'NLPobserver.v_hat[2]', r: 'NLPobserver.v_hat[3]'}
    velocity_frame: earth
    M: [5.05e6, 9.85e6, 1.11e10]
    D: [5.0e4, 7.37e4, 7.76e7]
    bandwidth: [0.3, 0.1, 0.3]
    integral_time: [10.0, 30.0, 10.0]
    force_max: [1.0e6, 8.0e5, 5.0e7]
    realised_forces: {X: ThMPC.Fxg, Y: ThMPC.Fyg, N: ThMPC.Mzg}  # what ThMPC's thrusters realise
    identify:
      amplitude: [2.0e5, 2.0e5, 1.0e7]
      duration: 100.0
output: {dir: runs/dp_ship_calibration_calibrated, plots: false}
calibration:
  axes:
    command:
    - kind: setpoint
      pose: [0.5, 0.0, 0.0]
    - kind: setpoint
      pose: [0.0, 0.5, 0.0]
    - kind: setpoint
      pose: [0.0, 0.0, 0.01]
  margin: 1.2
  rounds: 3
