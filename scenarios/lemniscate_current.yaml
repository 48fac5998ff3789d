# Figure-eight (lemniscate of Gerono, 12 m half-width, 60 s period) against a 0.15 m/s
# cross current, absolute velocity limits, box tube sized automatically.
name: lemniscate_current
description: Lemniscate tracking with a constant cross current; box tube with w_max auto.
vessel:
  initial_pose: [0.0, 0.0, 0.7853981633974483]
constraints:
  error_max: [2.0, 2.0, 0.8]
  velocity_min: [-0.5, -1.0, -0.6]
  velocity_max: [3.0, 1.0, 0.6]
  velocity_bounds_on: absolute
disturbance:
  kind: current
  speed: 0.15
  direction: 1.5707963267948966
command:
  kind: lemniscate
  center: [0.0, 0.0]
  size: 12.0
  period: 60.0
filter: {zeta: 0.9, wn: 1.0}
gains:
  Lambda: [-0.5, -0.5, -0.5]
  P: lyapunov
tube: {shape: box, w_max: auto}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 60.0, substeps: 10}
output: {dir: runs/lemniscate_current}
