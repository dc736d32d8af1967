# Ten robots in a column behind the leader: follower k keeps l = 0.4 (k - 1) m straight behind
# robot1 (psi = pi), while the leader drives a figure-eight of 3 m half-width. Every follower
# follows the leader itself: as a chain (each behind the one before) the column is not string
# stable under l-psi control — a follower directly behind must turn at (l/r) times its
# leader's yaw acceleration to keep the bearing, so yaw motion grows about tenfold per level
# and the offline loop diverges from the fifth robot on (see doc/controllers.md). Followers start
# 5 cm off their places; disturbances as the paper's (36).
name: column10
description: Ten-robot column behind the leader on a figure-eight
duration: 40.0
control_period: 0.01
integration_step: 0.01   # RK4 at the control period: metrics equal those of 1 ms steps to 4 digits
time_mode: lockstep
seed: 10
fluctuation_range: 0.15
robot_radius: 0.05
slip: true
controllers:
  smooth_dit_smc_ndob: {K: [2, 12], c: [100, 100], layer_rate: [5, 8]}
robots:
  robot1:
    pose: {x: 0.0, y: 0.0, theta: 0.7853981633974483}
    trajectory: {type: figure_eight, size: 3.0, period: 60.0}
    disturbance: {amplitude: [0.5, 0.5, 0.5], frequency: 1.0}
  robot2:
    leader: robot1
    initial: {l: 0.45, psi: pi, theta: 0.7853981633974483}
    desired: {l: 0.4, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot3:
    leader: robot1
    initial: {l: 0.85, psi: pi, theta: 0.7853981633974483}
    desired: {l: 0.8, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot4:
    leader: robot1
    initial: {l: 1.25, psi: pi, theta: 0.7853981633974483}
    desired: {l: 1.2, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot5:
    leader: robot1
    initial: {l: 1.65, psi: pi, theta: 0.7853981633974483}
    desired: {l: 1.6, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot6:
    leader: robot1
    initial: {l: 2.05, psi: pi, theta: 0.7853981633974483}
    desired: {l: 2.0, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot7:
    leader: robot1
    initial: {l: 2.45, psi: pi, theta: 0.7853981633974483}
    desired: {l: 2.4, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot8:
    leader: robot1
    initial: {l: 2.85, psi: pi, theta: 0.7853981633974483}
    desired: {l: 2.8, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot9:
    leader: robot1
    initial: {l: 3.25, psi: pi, theta: 0.7853981633974483}
    desired: {l: 3.2, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot10:
    leader: robot1
    initial: {l: 3.65, psi: pi, theta: 0.7853981633974483}
    desired: {l: 3.6, psi: pi}
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
record: {topics: []}
