# Circle of radius 10 m at 1.5 m/s against a 0.2 m/s current, with the vessel's real
# velocity limits (on nu, not on the deviation) and a box tube sized automatically.
name: circle_current
description: Circle tracking with a constant current; absolute velocity limits; box tube with w_max auto.
vessel:
  initial_pose: [0.0, -10.0, 0.0]
constraints:
  error_max: [2.0, 2.0, 0.8]
  velocity_min: [-0.5, -1.0, -0.5]
  velocity_max: [3.0, 1.0, 0.5]
  velocity_bounds_on: absolute
disturbance:
  kind: current
  speed: 0.2
  direction: 0.7853981633974483
command:
  kind: circle
  center: [0.0, 0.0]
  radius: 10.0
  speed: 1.5
  start_angle: -1.5707963267948966
filter: {zeta: 0.9, wn: 1.0}
gains:
  Lambda: [-0.5, -0.5, -0.5]
  Q: [1.0, 1.0, 1.0]
  R: [0.2, 0.2, 0.2]
  P: lyapunov
  terminal_level: 0.06
tube: {shape: box, w_max: auto}
mpc: {horizon: 20, dt: 0.1, qp_solver: daqp}
simulation: {duration: 60.0, substeps: 10}
output: {dir: runs/circle_current}
