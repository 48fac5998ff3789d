# Every entry of gains.Lambda must be < 0.
name: bad_lambda
gains:
  Q: [1.0, 1.0, 1.0]
  Lambda: [-0.5, 0.3, -0.5]
