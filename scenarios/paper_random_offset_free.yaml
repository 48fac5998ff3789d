# The paper's set point under a seeded, bounded random disturbance (|d_i| <= 0.1, 0.1, 0.05 and
# |d_dot_i| <= 2 |d_i| / 0.5 s) with the offset-free tube MPC (docs/method.md section 5.6).
# The tube is EMPIRICAL: the a priori bound on the estimation error w - d_hat (auto) has no fixed
# point on the paper's 6.2 m/s reference, and its disturbance part alone (0.3, 0.3, 0.15) empties
# the tightened input set. The given bound [0.15, 0.15, 0.075] was calibrated on the Monte-Carlo
# sweep_montecarlo_offset_free.yaml (seeds 0..499: largest |w - d_hat| seen 0.140, 0.137, 0.070)
# and checked on seeds 1000..1499 (README, "Controllers compared"), both with the observer usvx ran
# before (continuous, inside the built-in plant). With the controller's sampled observer it is
# exceeded in 3 of those 500 runs (largest 0.153, 0.148, 0.076; the tube held): a recalibration is
# pending (README). Every run checks it again (w_bound_exceeded).
name: paper_random_offset_free
description: Paper set point, bounded random disturbance, offset-free tube MPC, box tube given.
vessel: {initial_pose: [0.0, 0.0, 0.0]}
disturbance:
  kind: random
  amplitude: [0.1, 0.1, 0.05]
  interval: 0.5
  seed: 0
command: {kind: setpoint, pose: [2.0, 2.0, 0.7853981633974483]}
gains: {P: lyapunov}
tube: {shape: box, w_max: [0.15, 0.15, 0.075]}
mpc: {horizon: 20, dt: 0.1}
simulation: {duration: 20.0, substeps: 10}
controller: {kind: offset_free}
output: {dir: runs/paper_random_offset_free, plots: false}
