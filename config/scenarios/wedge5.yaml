# Five robots: a column (0.5 m apart) that becomes a wedge at t = 10 s, each follower moving to
# its new (l, psi) along a minimum-jerk reference; the leader tree has depth 2 (robot4 follows
# robot2, robot5 follows robot3). The leader drives a circle of radius 2.5 m; disturbances as
# in the paper's (36).
name: wedge5
description: Column to wedge at t = 10 s, five robots, leader tree of depth 2
duration: 30.0
control_period: 0.01
integration_step: 0.01   # RK4 at the control period: metrics equal those of 1 ms steps to 4 digits
time_mode: lockstep
seed: 5
fluctuation_range: 0.15
robot_radius: 0.05
slip: true
controllers:
  smooth_dit_smc_ndob: {K: [2, 12], c: [100, 100], layer_rate: [5, 8]}
robots:
  robot1:
    pose: {x: 0.0, y: 0.0, theta: 0.0}
    trajectory: {type: circle, v: 0.5, omega: 0.2}
    disturbance: {amplitude: [0.5, 0.5, 0.5], frequency: 1.0}
  robot2:
    leader: robot1
    initial: {l: 0.6, psi: 0.95*pi, theta: 0.0}
    desired: {l: 0.5, psi: pi}
    schedule: [{t: 10.0, l: 0.5, psi: 3*pi/4}]
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot3:
    leader: robot1
    initial: {l: 1.1, psi: -0.97*pi, theta: 0.0}
    desired: {l: 1.0, psi: pi}
    schedule: [{t: 10.0, l: 0.5, psi: -3*pi/4}]
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot4:
    leader: robot2
    initial: {l: 1.1, psi: 0.97*pi, theta: 0.0}
    desired: {l: 1.0, psi: pi}
    schedule: [{t: 10.0, l: 0.5, psi: 3*pi/4}]
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot5:
    leader: robot3
    initial: {l: 1.1, psi: -0.97*pi, theta: 0.0}
    desired: {l: 1.0, psi: pi}
    schedule: [{t: 10.0, l: 0.5, psi: -3*pi/4}]
    controller: smooth_dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
record: {topics: []}
