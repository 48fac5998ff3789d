# The paper's simulation (Wang, Sun, Yu 2016, section 5), on the nonlinear plant of eq. 1.
# Horizon: the paper does not state one. N = 20 (T_p = 2 s) spans the command filter's
# settling time 4 / (zeta wn) = 2 s, so the whole reference transient is inside the first
# prediction; N = 40 changes the maximum error by less than 1e-11 m (see README).
name: paper
description: Set point (2, 2, pi/4) from (0, 0, 0), sinusoidal lumped disturbance, ball tube (Lemma 1).
vessel:
  initial_pose: [0.0, 0.0, 0.0]
constraints:
  error_max: [2.5, 2.5, 1.2]
  velocity_min: [-1.0, -1.0, -1.0]
  velocity_max: [6.0, 3.0, 1.0]
  velocity_bounds_on: deviation      # the paper's reading: the limits bound omega = nu - nu_bar
disturbance:
  kind: sinusoid                     # w(t) = [0.1 sin 0.1t, 0.1 sin 0.1t, 0.05 sin 0.1t]
  amplitude: [0.1, 0.1, 0.05]
  frequency: [0.1, 0.1, 0.1]
command:
  kind: setpoint
  pose: [2.0, 2.0, 0.7853981633974483]
filter:
  zeta: 0.5
  wn: 4.0
gains:
  Lambda: [-0.5, -0.5, -0.5]         # the paper's "K = -0.5 I", read as A + B K = -0.5 I
  Q: [1.0, 1.0, 1.0]
  R: [0.2, 0.2, 0.2]
  P: [0.5, 0.5, 0.5]                 # the paper's P; condition 22 fails with it (usvx validate warns)
  terminal_level: 0.06
tube:
  shape: ball
  w_max: 0.15                        # ||w|| of the paper's w: sqrt(0.1^2 + 0.1^2 + 0.05^2) = 0.15
mpc:
  horizon: 20
  dt: 0.1
  qp_solver: daqp
  discretization: exact
controller:
  kind: tube
simulation:
  duration: 20.0
  substeps: 10
  steady_window: 5.0       # the metric steady_error_xy: max planar error over the last 5 s
output:
  dir: runs/paper
