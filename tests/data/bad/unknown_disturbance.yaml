# 'gust' is not a disturbance kind.
name: bad_disturbance
vessel:
  initial_pose: [0.0, 0.0, 0.0]
disturbance:
  kind: gust
  amplitude: [0.1, 0.1, 0.05]
