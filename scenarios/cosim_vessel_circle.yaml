# A circle through the paper's command point (2, 2): radius 2 m about (0, 2) at 0.3 m/s,
# tracked by the tube MPC with the dynamic CyberShip II FMU as the plant (see
# cosim_vessel_paper.yaml; build the FMU first: python fmu/build.py build/fmu).
name: cosim_vessel_circle
vessel: {initial_pose: [2.0, 2.0, 1.5707963267948966]}
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: current, speed: 0.02, direction: 1.5707963267948966}
command: {kind: circle, center: [0.0, 2.0], radius: 2.0, speed: 0.3, start_angle: 0.0}
filter: {zeta: 0.9, wn: 0.5}
gains: {Lambda: [-0.5, -0.5, -0.5], P: lyapunov}
tube: {shape: box, w_max: auto}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 45.0, substeps: 5}
plant:
  kind: fmu
  fmu: ../build/fmu/Vessel3DOF.fmu
  inputs: {u: u_ref, v: v_ref, r: r_ref}
  outputs: {x: x, y: y, psi: psi}
  extra_outputs: [u, v, r, tau_X, tau_Y, tau_N]
  pose_parameters: {x: x0, y: y0, psi: psi0}
  parameters: {current_speed: 0.02, current_direction: 1.5707963267948966, tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
output: {dir: runs/cosim_vessel_circle}
