# The paper's set point and gains under a seeded, bounded random disturbance (|d_i| <= 0.1, 0.1,
# 0.05), box tube sized for that bound plus 20% for the linearization error. Base of the
# Monte-Carlo sweep sweep_montecarlo.yaml.
name: paper_random
description: Paper set point, bounded random disturbance, box tube.
vessel: {initial_pose: [0.0, 0.0, 0.0]}
disturbance:
  kind: random
  amplitude: [0.1, 0.1, 0.05]
  interval: 0.5
  seed: 0
command: {kind: setpoint, pose: [2.0, 2.0, 0.7853981633974483]}
gains: {P: lyapunov}
tube: {shape: box, w_max: [0.12, 0.12, 0.06]}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 20.0, substeps: 10}
output: {dir: runs/paper_random, plots: false}
