# The paper's set point, but the vessel starts 2 m off in y and 0.1 rad off in heading, and the
# filter starts at the command (so the reference does not pull the vessel along): the error starts
# near the state limits and the MPC must bring the nominal error home through active constraints.
name: offset_start
description: Start away from the reference; state and input constraints active.
vessel:
  initial_pose: [2.0, 0.0, 0.6853981633974483]
constraints:
  error_max: [2.5, 2.5, 1.2]
  velocity_min: [-1.0, -1.0, -0.5]
  velocity_max: [1.0, 1.0, 0.5]
  velocity_bounds_on: deviation
disturbance:
  kind: sinusoid
  amplitude: [0.05, 0.05, 0.02]
  frequency: [0.3, 0.3, 0.3]
command:
  kind: setpoint
  pose: [2.0, 2.0, 0.7853981633974483]
filter: {zeta: 0.5, wn: 4.0, start: command}
gains:
  Lambda: [-0.5, -0.5, -0.5]
  P: lyapunov
tube: {shape: box, w_max: auto}
mpc: {horizon: 40, dt: 0.1, qp_solver: hpipm}   # HPIPM: linear in N, faster than DAQP from N = 40 (README)
simulation: {duration: 25.0, substeps: 10}
output: {dir: runs/offset_start}
