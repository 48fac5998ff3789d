# 100-point grid on the paper's scenario, used to time sweeps (README 'Benchmarks'):
# 5 Lambdas x 5 horizons x 2 tube shapes x 2 disturbance amplitudes.
name: bench100
base: paper.yaml
axes:
  gains.Lambda: [[-0.5, -0.5, -0.5], [-0.75, -0.75, -0.75], [-1.0, -1.0, -1.0], [-1.5, -1.5, -1.5], [-2.0, -2.0, -2.0]]
  mpc.horizon: {arange: [10, 35, 5]}
  tube.shape: [ball, box]
  disturbance.amplitude: [[0.1, 0.1, 0.05], [0.05, 0.05, 0.025]]
