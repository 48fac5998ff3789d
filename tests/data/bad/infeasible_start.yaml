# The reference starts at the command (2, 2, pi/4); the vessel starts 18 m away, with
# |e_x| <= 2.5: the first QP has no solution.
name: bad_start
vessel:
  initial_pose: [20.0, 0.0, 0.0]
constraints:
  error_max: [2.5, 2.5, 1.2]
command:
  kind: setpoint
  pose: [2.0, 2.0, 0.7853981633974483]
filter:
  start: command
tube:
  w_max: 0.15
