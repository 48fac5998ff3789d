# Calibrated by `usvx calibrate cosim_vessel_dynamic.yaml` on 2026-12-22 from cosim_vessel_dynamic.yaml.
# dynamics.tube = 1.2 x the largest deviation seen over 10 run(s) on this plant, seeds 1000-1009, varying vessel.initial_pose, plant.parameters.current_direction,
# in 2 round(s); per round: tube used -> max |deviation_i| seen, tube max ratio, violations:
#   0: [0.02, 0.02, 0.02, 0.02, 0.02, 0.02, 0.5, 0.5, 0.2] -> [0.00651654, 0.00653053, 0.00403348, 0.0056709, 0.0059548, 0.00309637, 0.276041, 0.308924, 0.075449], 0.6178, 0
#   1: [0.00782, 0.007837, 0.004841, 0.006806, 0.007146, 0.003716, 0.3313, 0.3708, 0.09054] -> [0.00651654, 0.00653053, 0.00403348, 0.0056709, 0.0059548, 0.00309637, 0.276041, 0.308924, 0.075449], 0.8333, 0
# The last round stayed within the calibrated bound.
# EMPIRICAL: the bound holds on these runs only; verify it on other seeds (a Monte-Carlo sweep).
name: cosim_vessel_dynamic_calibrated
vessel:
  initial_pose: [0.0, 0.0, 0.0]
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: none}
command:
  kind: setpoint
  pose: [2.0, 2.0, 0.7853981633974483]
filter: {zeta: 0.9, wn: 0.5, order: 3}
controller: {kind: offset_free, model: dynamic}
dynamics:
  actuator_lag: 0.1
  force_rate_max: [100.0, 75.0, 25.0]
  Q: [10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
  R: [0.01, 0.01, 0.01]
  tube: [0.00782, 0.007837, 0.004841, 0.006806, 0.007146, 0.003716, 0.3313, 0.3708,
    0.09054]
  observer_bandwidth: 1.0
  bias_max: [1.0, 1.0, 0.5]
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 30.0, substeps: 5}
plant:
  kind: fmu
  fmu: ../build/fmu/Vessel3DOF.fmu
  outputs: {x: x, y: y, psi: psi}
  extra_outputs: [tau_X, tau_Y, tau_N]
  pose_parameters: {x: x0, y: y0, psi: psi0}
  parameters: {force_input: true, current_speed: 0.02, current_direction: 1.5707963267948966,
    tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
  velocity_loop:
    forces: {X: X, Y: Y, N: N}
    force_frame: body
    velocity: {u: u, v: v, r: r}
    velocity_frame: body
    force_max: [20.0, 15.0, 5.0]
    realised_forces: {X: tau_X, Y: tau_Y, N: tau_N}
    M:
    - [25.8, 0.0, 0.0]
    - [0.0, 33.8, 1.0948]
    - [0.0, 1.0948, 2.76]
    D:
    - [0.7225, 0.0, 0.0]
    - [0.0, 0.8612, 0.1079]
    - [0.0, -0.1052, 1.9]
output: {dir: runs/cosim_vessel_dynamic_calibrated}
calibration:
  repeat: 10
  seed: 1000
  random:
    vessel.initial_pose:
      uniform:
      - [-0.05, -0.05, -0.05]
      - [0.05, 0.05, 0.05]
    plant.parameters.current_direction:
      uniform: [0.0, 6.283185307179586]
  margin: 1.2
  rounds: 4
