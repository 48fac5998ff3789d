# Calibrated by `usvx calibrate cosim_vessel_forces.yaml` on 2026-12-15 from cosim_vessel_forces.yaml.
# tube.w_max = 1.2 x the largest w seen over 10 run(s) on this plant, seeds 1000-1009, varying vessel.initial_pose, plant.parameters.current_direction,
# in 2 round(s); per round: w_max used -> max |w_i| seen, max ||w|| seen, tube max ratio, violations:
#   0: auto -> [0.00917709, 0.0168237, 0.0137342], 0.0203541, 6.997, 0
#   1: [0.01102, 0.02019, 0.01649] -> [0.00905501, 0.0169167, 0.0143325], 0.0196965, 0.3968, 0
# The last round stayed within the calibrated bound.
# EMPIRICAL: the bound holds on these runs only; verify it on other seeds (a Monte-Carlo sweep).
name: cosim_vessel_forces_calibrated
vessel:
  initial_pose: [0.0, 0.0, 0.0]
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: current, speed: 0.02, direction: 1.5707963267948966}
command:
  kind: setpoint
  pose: [2.0, 2.0, 0.7853981633974483]
filter: {zeta: 0.9, wn: 0.5}
gains:
  Lambda: [-0.5, -0.5, -0.5]
  P: lyapunov
tube:
  shape: box
  w_max: [0.01102, 0.02019, 0.01649]
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 30.0, substeps: 5}
plant:
  kind: fmu
  fmu: ../build/fmu/Vessel3DOF.fmu
  outputs: {x: x, y: y, psi: psi}
  extra_outputs: [u, v, r, tau_X, tau_Y, tau_N]
  pose_parameters: {x: x0, y: y0, psi: psi0}
  parameters: {force_input: true, current_speed: 0.02, current_direction: 1.5707963267948966,
    tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
  velocity_loop:
    forces: {X: X, Y: Y, N: N}
    force_frame: body
    velocity: {u: u, v: v, r: r}
    velocity_frame: body
    bandwidth: [5.0, 5.0, 10.0]
    integral_time: [0.8, 0.8, 0.4]
    force_max: [20.0, 15.0, 5.0]
    realised_forces: {X: tau_X, Y: tau_Y, N: tau_N}  # the FMU's force after its own saturation
    M:
    - [25.6281, 0.467135, 6.40383]
    - [-0.673676, 33.7477, -1.24358]
    - [-0.415092, 1.07684, 2.46015]
    D:
    - [0.72768, -0.0371117, -0.578128]
    - [0.0877724, 0.861809, 0.280304]
    - [-0.0770227, -0.102046, 1.94361]
    identify:
      amplitude: [0.1, 0.05, 0.02]
      duration: 60.0
output: {dir: runs/cosim_vessel_forces_calibrated}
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
