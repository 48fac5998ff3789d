# Monte-Carlo robustness of the offset-free tube MPC: 500 seeded random bounded disturbances
# (disturbance.seed = 0..499) and seeded random initial offsets of up to 5 cm and 0.02 rad on the
# paper's set-point task. The summary reports the fraction of runs that stayed in the tube and met
# every constraint.
name: montecarlo_offset_free
description: Does the offset-free tube hold for 500 random disturbance realizations?
base: paper_random_offset_free.yaml
repeat: 500
seed: 0
random:
  vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.02], [0.05, 0.05, 0.02]]}
sort_by: tube_max_ratio
