# Gain / horizon / tube-shape grid on the paper's scenario: 3 x 3 x 2 = 18 points.
name: paper_grid
description: How tube size, tracking error and solve time change with Lambda, the horizon and the tube shape.
base: paper.yaml
axes:
  gains.Lambda: [[-0.5, -0.5, -0.5], [-1.0, -1.0, -1.0], [-2.0, -2.0, -2.0]]
  mpc.horizon: [10, 20, 40]
  tube.shape: [ball, box]
sort_by: iae
