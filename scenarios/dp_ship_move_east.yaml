# The OSP DP-ship demonstrator's vessel (OSOM: 2365 t, 107 m, waves Hs 1.5 m from north, current
# 0.2 m/s) with its thrust allocation (ThMPC) and wave filter (NLPobserver), run by libcosim; usvx's
# tube MPC and velocity loop take the place of the demonstrator's DP controller. Hold position and
# heading at the origin for 300 s, then move 10 m east (sway) and hold to 700 s;
# dp_ship_move_north's tuning, unchanged (the kinematic side of the sweep_dp_models.yaml comparison).
# The FMUs are third-party and not in this repository: set
# USVX_DP_SHIP to the osp-dp-ship folder (export USVX_DP_SHIP=/path/to/osp-dp-ship).
name: dp_ship_move_east
description: 'DP ship, hold 300 s, move 10 m east (sway; filtered step, 90 % in 195 s), hold to 700 s.'
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [5.0, 5.0, 0.1]
  velocity_min: [-0.5, -0.5, -0.01]
  velocity_max: [0.5, 0.5, 0.01]
  velocity_bounds_on: absolute
disturbance: {kind: none}
command:
  kind: schedule
  points:
  - {t: 0.0, pose: [0.0, 0.0, 0.0]}
  - {t: 300.0, pose: [0.0, 10.0, 0.0]}
# critically damped: 90 % of the 10 m in 3.89 / wn = 195 s (99 % in 332 s); a faster filter (wn = 0.035:
# 190 s to 99 %) asks ThMPC for force changes faster than it realises them (about 4 kN/s) and the
# surge loop goes into a growing limit cycle
filter: {zeta: 1.0, wn: 0.02}
gains: {Lambda: [-0.1, -0.03, -0.1], P: lyapunov, terminal_level: 0.03}
# tube.w_max: calibrated by `usvx calibrate scenarios/dp_ship_calibration.yaml` (holds at other set
# points, margin 1.2; see scenarios/dp_ship_calibrated.yaml): an empirical bound
tube: {shape: box, w_max: [0.05272, 0.009967, 0.0001935]}
mpc: {horizon: 20, dt: 1.0}
# the disturbance observer of controller.kind offset_free (sweep_dp_models.yaml runs it; kind tube does not):
# 0.05 rad/s holds the ship; the default 4 rad/s and 0.2 rad/s diverge on the hold (NLPobserver's
# estimate and ThMPC's lag in the loop)
observer: {bandwidth: 0.05}
simulation: {duration: 700.0, substeps: 5, steady_window: 200.0}
plant:
  kind: system
  structure: ../fmu/dp_ship/OspSystemStructure.xml
  fmu_dir: ${USVX_DP_SHIP}
  outputs: {x: "NLPobserver.y_hat[1]", y: "NLPobserver.y_hat[2]", psi: "NLPobserver.y_hat[3]"}
  extra_outputs: [ThMPC.Fxg, ThMPC.Fyg, ThMPC.Mzg, "OSOM.q[1]", "OSOM.q[2]", "OSOM.q[3]"]
  true_pose: {x: "OSOM.q[1]", y: "OSOM.q[2]", psi: "OSOM.q[3]"}  # outputs: the observer's estimate
  velocity_loop:
    forces: {X: ThMPC.refx, Y: ThMPC.refy, N: ThMPC.refMz}
    force_frame: earth
    velocity: {u: "NLPobserver.v_hat[1]", v: "NLPobserver.v_hat[2]", r: "NLPobserver.v_hat[3]"}
    velocity_frame: earth
    # M from `usvx identify scenarios/dp_ship_hold.yaml --diagonal` (fit error X 0.80, Y 0.23, N 0.12: ThMPC
    # realises the demand with a lag the linear model does not have); D: its Y and N, and 5e4 kg/s for X,
    # whose fitted damping came out negative (-7.1e4). The loop's integral action covers the rest.
    M: [5.05e6, 9.85e6, 1.11e10]
    D: [5.0e4, 7.37e4, 7.76e7]
    # sway is the slow axis: ThMPC builds sway force slowly (tunnel thruster, azimuths turning), and a
    # sway loop as fast as surge and yaw (0.3 rad/s) ends in a growing limit cycle on any sway move
    bandwidth: [0.3, 0.1, 0.3]
    integral_time: [10.0, 30.0, 10.0]
    force_max: [1.0e6, 8.0e5, 5.0e7]
    realised_forces: {X: ThMPC.Fxg, Y: ThMPC.Fyg, N: ThMPC.Mzg}  # what ThMPC's thrusters realise
    identify: {amplitude: [2.0e5, 2.0e5, 1.0e7], duration: 100.0}
output: {dir: runs/dp_ship_move_east, plots: true}
