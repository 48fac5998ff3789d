# The paper's command (2, 2, pi/4) tracked by the tube MPC with the FORCE-DRIVEN CyberShip II:
# the FMU of cosim_vessel_paper.yaml with force_input: true (its own PI velocity controller
# bypassed), driven by usvx's velocity loop (plant.velocity_loop, docs/method.md section 6.4),
# which turns the MPC's velocity command into the body forces X, Y, N.
# Build the FMU first:  python fmu/build.py build/fmu
# Same command, filter, limits, current (0.02 m/s towards y) and thrust limits (20 N, 15 N, 5 N m)
# as cosim_vessel_paper.yaml; the loop saturates at those limits (force_max). M and D below come
# from `usvx identify` on this plant. The tube is 'auto' (current only) until it is calibrated on
# the plant (`usvx calibrate`).
name: cosim_vessel_forces
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [1.0, 1.0, 0.6]
  velocity_min: [-0.3, -0.3, -0.5]
  velocity_max: [1.0, 0.5, 0.5]
  velocity_bounds_on: absolute
disturbance: {kind: current, speed: 0.02, direction: 1.5707963267948966}
command: {kind: setpoint, pose: [2.0, 2.0, 0.7853981633974483]}
filter: {zeta: 0.9, wn: 0.5}
gains: {Lambda: [-0.5, -0.5, -0.5], P: lyapunov}
tube: {shape: box, w_max: auto}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 30.0, substeps: 5}
plant:
  kind: fmu
  fmu: ../build/fmu/Vessel3DOF.fmu
  outputs: {x: x, y: y, psi: psi}
  extra_outputs: [u, v, r, tau_X, tau_Y, tau_N]
  pose_parameters: {x: x0, y: y0, psi: psi0}
  parameters: {force_input: true, current_speed: 0.02, current_direction: 1.5707963267948966, tau_max_X: 20.0, tau_max_Y: 15.0, tau_max_N: 5.0}
  velocity_loop:
    forces: {X: X, Y: Y, N: N}
    force_frame: body
    velocity: {u: u, v: v, r: r}
    velocity_frame: body
    # PI per axis: Kp = M_ii wb, Ki = Kp / Ti; with the feedforward the error obeys
    # s^2 + wb s + wb / Ti ~ 0, critically damped for Ti = 4 / wb. wb = 5 rad/s in surge and sway
    # is ten times the MPC's |Lambda| and the filter's wn (0.5 rad/s); the light yaw axis
    # (M_33 = 2.76 kg m^2) takes 10 rad/s (its rate lags 4 times less than at 5 rad/s);
    # wb h <= 0.2 at h = dt / substeps = 0.02 s.
    bandwidth: [5.0, 5.0, 10.0]
    integral_time: [0.8, 0.8, 0.4]
    force_max: [20.0, 15.0, 5.0]
    realised_forces: {X: tau_X, Y: tau_Y, N: tau_N}  # the FMU's force after its own saturation
    # M and D: from `usvx identify scenarios/cosim_vessel_forces.yaml` (the identify section below):
    # a zero-force run and one body force step per axis of [0.1, 0.05, 0.02] N, N, N m, 60 s each,
    # fit of M nu_dot + D nu = tau + b (full 3x3, integrated form): fit error (relative RMS
    # residual) X 0.00667, Y 0.00716, N 0.00354; condition number 9.38; bias b = [-0.000126,
    # 0.0171, -0.00208] N, N, N m (the current). The FMU's own linear model is M = [[25.8, 0, 0],
    # [0, 33.8, 1.0948], [0, 1.0948, 2.76]], D = [[0.7225, 0, 0], [0, 0.8612, 0.1079],
    # [0, -0.1052, 1.9]]. The fit is a linear model of the over-ground velocity in the current: the
    # rotating body frame (nu_c_dot = [r v_c, -r u_c, 0]) and C(nu_r) couple yaw into surge with
    # terms in v_c r (v_c = 0.02 m/s, changing while the vessel starts to drift), which go into
    # M_13 and D_13; with current_speed: 0 the same steps give M_13 = -0.07, D_13 = 0.012.
    M:
      - [25.6281, 0.467135, 6.40383]
      - [-0.673676, 33.7477, -1.24358]
      - [-0.415092, 1.07684, 2.46015]
    D:
      - [0.72768, -0.0371117, -0.578128]
      - [0.0877724, 0.861809, 0.280304]
      - [-0.0770227, -0.102046, 1.94361]
    identify: {amplitude: [0.1, 0.05, 0.02], duration: 60.0}
output: {dir: runs/cosim_vessel_forces}
# The runs `usvx calibrate` sizes the tube from: random start offsets (up to 5 cm, 0.05 rad) and
# current directions, seeds 1000-1009; the Monte-Carlo check (sweep_cosim_forces_mc.yaml) uses
# seeds 0-49.
calibration:
  repeat: 10
  seed: 1000
  random:
    vessel.initial_pose: {uniform: [[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]}
    plant.parameters.current_direction: {uniform: [0.0, 6.283185307179586]}
  margin: 1.2
  rounds: 4
