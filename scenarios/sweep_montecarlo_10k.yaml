# The 10 000-run seeded Monte-Carlo of the speed benchmark (README 'Benchmarks'): sweep_montecarlo.yaml
# (seeded random bounded disturbances and a random initial offset on the paper's set-point task) with
# 10 000 repeats.
name: montecarlo_10k
description: Does the tube hold for 10 000 random disturbance realizations?
base: paper_random.yaml
repeat: 10000
seed: 0
random:
  vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.02], [0.05, 0.05, 0.02]]}
sort_by: tube_max_ratio
