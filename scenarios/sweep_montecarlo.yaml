# Monte-Carlo robustness: 200 seeded random bounded disturbances (disturbance.seed = 0..199) and
# a seeded random initial offset of up to 5 cm and 0.02 rad on the paper's set-point task.
# The summary reports the fraction of runs that stayed in the tube and met every constraint.
name: montecarlo
description: Does the tube hold for 200 random disturbance realizations?
base: paper_random.yaml
repeat: 200
seed: 0
random:
  vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.02], [0.05, 0.05, 0.02]]}
sort_by: tube_max_ratio
