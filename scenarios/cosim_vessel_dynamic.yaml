# The paper's command (2, 2, pi/4) on the force-driven CyberShip II FMU (as cosim_vessel_forces.yaml),
# with the ship's dynamics as the prediction model (controller.model: dynamic, docs/method.md
# section 10): the MPC plans the body forces X, Y, N itself, within the thrust limits and a rate
# limit, and estimates the current's force (the bias observer); no velocity loop runs.
# Build the FMU first:  python fmu/build.py build/fmu
name: cosim_vessel_dynamic
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: none}  # the FMU's own current acts on the plant; usvx adds none
command: {kind: setpoint, pose: [2.0, 2.0, 0.7853981633974483]}
filter: {zeta: 0.9, wn: 0.5, order: 3}
controller: {kind: offset_free, model: dynamic}  # offset_free: with the bias observer
dynamics:
  # the FMU delivers its force input at once; the model's 0.1 s lag is a margin, and the rate limit a
  # choice of ours (the FMU has none)
  actuator_lag: 0.1
  force_rate_max: [100.0, 75.0, 25.0]
  Q: [10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
  R: [0.01, 0.01, 0.01]
  tube: [0.02, 0.02, 0.02, 0.02, 0.02, 0.02, 0.5, 0.5, 0.2]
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
  parameters: {force_input: true, current_speed: 0.02, current_direction: 1.5707963267948966, tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
  velocity_loop:
    forces: {X: X, Y: Y, N: N}
    force_frame: body
    velocity: {u: u, v: v, r: r}
    velocity_frame: body
    force_max: [20.0, 15.0, 5.0]
    realised_forces: {X: tau_X, Y: tau_Y, N: tau_N}  # the FMU's force after its own saturation
    # the FMU's own linear model (fmu/vessel3dof.py)
    M: [[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]]
    D: [[0.7225, 0.0, 0.0], [0.0, 0.8612, 0.1079], [0.0, -0.1052, 1.9]]
output: {dir: runs/cosim_vessel_dynamic}
# `usvx calibrate scenarios/cosim_vessel_dynamic.yaml --out scenarios/cosim_vessel_dynamic_calibrated.yaml`:
# dynamics.tube from the deviations seen over these runs (an empirical bound; docs/method.md section 10.6)
calibration:
  repeat: 10
  seed: 1000
  random:
    vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]}
    plant.parameters.current_direction: {uniform: [0.0, 6.283185307179586]}
  margin: 1.2
  rounds: 4
