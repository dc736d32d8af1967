# The seed paper's Section 4 scenario: a leader on a circle (v = 0.5 m/s, ω = 1 rad/s) and two
# followers that converge to l = 0.13 m / 0.26 m at ψ = π/2, under parameter fluctuations
# (35) and sinusoidal disturbances (36). Values the paper leaves out are ours
# (doc/derivation.md §8, §10 item 18): NDOB gain c = 50 rad/s, leader loop gains 5, robots
# start at rest with the leader's heading, Δ drawn once per robot from the seed, eq. (2)
# literally (slip allowed).
name: paper_circle
description: Seed paper Section 4, three robots on a circle
duration: 30.0
control_period: 0.01
integration_step: 0.01   # RK4 at the control period: metrics equal those of 1 ms steps to 4 digits
time_mode: lockstep
seed: 2018
fluctuation_range: 0.15
robot_radius: 0.05
slip: true
world_frame: world
# Gains per controller type. dit_smc_ndob: the paper's values. The baselines' K (k1, k2) were
# picked by `python -m formation_control.bench.tuning` (the rule is in its docstring); c_s = 1 fixes
# their convergence (2 % after ln 50 ≈ 3.9 s) beside the DIT-SMC's 3.5 s.
controllers:
  dit_smc_ndob: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9], q2: [3, 7],
                 k_e: 20, epsilon: 4, K: [2, 2], eta: [0.2, 0.2], c: [50, 50]}
  dit_smc: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9], q2: [3, 7],
            k_e: 20, epsilon: 4, K: [2, 10], eta: [0.2, 0.2]}
  smc: {c_s: [1, 1], K: [2, 8], eta: [0.2, 0.2]}
  smc_ndob: {c_s: [1, 1], K: [0.5, 1], eta: [0.2, 0.2], c: [50, 50]}
  super_twisting: {c_s: [1, 1], k1: [2, 10], k2: [10, 50]}
  # beyond the paper: the DIT surface and NDOB with a boundary layer instead of sign(s)
  smooth_dit_smc_ndob: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9],
                        q2: [3, 7], k_e: 20, epsilon: 4, K: [2, 12], eta: [0.2, 0.2],
                        c: [100, 100], layer_rate: [5, 8]}
robots:
  robot1:
    pose: {x: 0.0, y: 0.0, theta: 0.0}
    trajectory: {type: circle, v: 0.5, omega: 1.0}
    tracking_gains: {k_v: 5.0, k_omega: 5.0}
    disturbance: {amplitude: [0.5, 0.5, 0.5], frequency: 1.0}
  robot2:
    leader: robot1
    initial: {l: 0.5, psi: 3.2*pi/4, theta: 0.0}
    desired: {l: 0.13, psi: pi/2}
    controller: dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
  robot3:
    leader: robot1
    initial: {l: 0.707, psi: 3*pi/4, theta: 0.0}
    desired: {l: 0.26, psi: pi/2}
    controller: dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
record: {topics: []}
