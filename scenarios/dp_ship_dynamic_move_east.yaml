# The OSP DP ship (OSOM + ThMPC + NLPobserver on libcosim, as dp_ship_hold.yaml) with the ship's dynamics as
# the prediction model (controller.model: dynamic, docs/method.md section 10): usvx plans the global force
# demand to ThMPC itself, within ThMPC's force-rate limits, and estimates the current and wave drift (the bias
# observer). Every dp_ship_dynamic_*.yaml shares one tuning (filter, weights, tube, observer); only the command
# and the duration differ. The FMUs are third-party and not in this repository: set USVX_DP_SHIP to the
# osp-dp-ship folder (export USVX_DP_SHIP=/path/to/osp-dp-ship).
name: dp_ship_dynamic_move_east
description: 'DP ship, dynamic model, hold 300 s, move 10 m east (sway), hold to 700 s.'
vessel: {initial_pose: [0.0, 0.0, 0.0]}
constraints:
  error_max: [5.0, 5.0, 0.1]
  velocity_min: [-0.5, -0.5, -0.01]
  velocity_max: [0.5, 0.5, 0.01]
  velocity_bounds_on: absolute
disturbance: {kind: none}
# order 4: the reference's jerk starts at 0, so its force rate stays within ThMPC's 4 kN/s (a 20 m sway leg
# needs 3.0 kN/s at wn = 0.045; 90 % of a move in 148 s)
filter: {zeta: 1.0, wn: 0.045, order: 4}
controller: {kind: offset_free, model: dynamic}  # offset_free: with the bias observer
dynamics:
  # ThMPC, measured by force steps on refx, refy, refMz through this system: it realises a demand at 4 kN/s
  # in X and Y and about 1.9e5 N m/s in N, then settles within about 1 s
  actuator_lag: 1.0
  force_rate_max: [4.0e3, 4.0e3, 1.9e5]
  Q: [100.0, 100.0, 2.0e4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  R: [1.0e-8, 1.0e-8, 1.0e-12]
  # an empirical box on the deviation from the plan [m, m, rad, m/s, m/s, rad/s, N, N, N m]
  tube: [0.02, 0.02, 0.0005, 0.0005, 0.0005, 1.0e-5, 300.0, 300.0, 2.0e4]
  observer_bandwidth: 0.3
  bias_max: [1.0e5, 1.0e5, 5.0e6]
command:
  kind: schedule
  points:
  - {t: 0.0, pose: [0.0, 0.0, 0.0]}
  - {t: 300.0, pose: [0.0, 10.0, 0.0]}
mpc: {horizon: 20, dt: 1.0}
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
    # M and D as dp_ship_hold.yaml (M from `usvx identify`, D's surge term stated)
    M: [5.05e6, 9.85e6, 1.11e10]
    D: [5.0e4, 7.37e4, 7.76e7]
    force_max: [1.0e6, 8.0e5, 5.0e7]
    realised_forces: {X: ThMPC.Fxg, Y: ThMPC.Fyg, N: ThMPC.Mzg}  # what ThMPC's thrusters realise
simulation: {duration: 700.0, substeps: 5, steady_window: 100.0}
output: {dir: runs/dp_ship_dynamic_move_east, plots: true}
