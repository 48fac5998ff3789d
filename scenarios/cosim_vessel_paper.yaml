# The paper's command (2, 2, pi/4) tracked by the tube MPC with a DYNAMIC vessel as the plant:
# CyberShip II (1:70 supply-ship model, 3-DOF, fully actuated, thrust-limited, with its own
# low-level velocity controller), packaged as an FMU by pythonfmu from fmu/vessel3dof.py.
# Build the FMU first:  python fmu/build.py build/fmu
# The model ship is slower than the paper's kinematic vessel, so the command filter is slowed
# down (wn = 0.5), the velocity limits are the ship's, and its thrust limits are raised to
# 20 N, 15 N, 5 N m (the FMU's defaults, 2 N, 1.5 N, 1 N m, cannot follow even that reference).
# The mismatch between the kinematic model the MPC uses and the ship's dynamics shows up as
# lumped w; the box tube is sized with 'auto' for the current only, and the run reports
# whether it held (it does not: see README, 'Co-simulation').
name: cosim_vessel_paper
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: current, speed: 0.02, direction: 1.5707963267948966}
command: {kind: setpoint, pose: [2.0, 2.0, 0.7853981633974483]}
filter: {zeta: 0.9, wn: 0.5}
gains: {Lambda: [-0.5, -0.5, -0.5], P: lyapunov}
tube: {shape: box, w_max: auto}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 30.0, substeps: 5}
plant:
  kind: fmu
  fmu: ../build/fmu/Vessel3DOF.fmu
  inputs: {u: u_ref, v: v_ref, r: r_ref}
  outputs: {x: x, y: y, psi: psi}
  extra_outputs: [u, v, r, tau_X, tau_Y, tau_N]
  pose_parameters: {x: x0, y: y0, psi: psi0}
  parameters: {current_speed: 0.02, current_direction: 1.5707963267948966, tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
output: {dir: runs/cosim_vessel_paper}
