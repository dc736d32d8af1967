# The seed paper's Section 4 formation (paper_circle.yaml) on MuJoCo differential-drive bases
# (mujoco_sim): every controller publishes TwistStamped on cmd_vel, its law's (a, beta)
# integrated at the control period (formation_control/core/velocity_command.py). The bases are
# rigid bodies on two torque-limited, velocity-servoed wheels and two ball casters, with
# wheel-floor friction; no parameter fluctuation Delta (the plant's own dynamics are the model
# error). The paper's disturbances act as a force m*pi_xy and a torque I_zz*pi_theta on each
# base. doc/real_bases.md has the measured results beside the unicycle simulator's.
name: paper_circle_mujoco
description: Seed paper Section 4 formation on MuJoCo differential-drive bases via cmd_vel
plant: mujoco
duration: 30.0
control_period: 0.01
integration_step: 0.01
physics_step: 0.0005
time_mode: lockstep
seed: 2018
robot_radius: 0.05
world_frame: world
# a small research base: r = 33 mm, b = 160 mm, 1.22 kg, 0.3 N m per wheel (formation_control/plants/mujoco_base.py)
base: {wheel_radius: 0.033, wheel_separation: 0.16, base_mass: 1.0, wheel_mass: 0.1,
       torque_max: 0.3, servo_gain: 0.2, friction: 1.0}
controllers:
  dit_smc_ndob: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9], q2: [3, 7],
                 k_e: 20, epsilon: 4, K: [2, 2], eta: [0.2, 0.2], c: [50, 50]}
  dit_smc: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9], q2: [3, 7],
            k_e: 20, epsilon: 4, K: [2, 10], eta: [0.2, 0.2]}
  smc: {c_s: [1, 1], K: [2, 8], eta: [0.2, 0.2]}
  smc_ndob: {c_s: [1, 1], K: [0.5, 1], eta: [0.2, 0.2], c: [50, 50]}
  super_twisting: {c_s: [1, 1], k1: [2, 10], k2: [10, 50]}
  smooth_dit_smc_ndob: {gamma: [4, 4], lam: [1, 1], p1: [9, 9], q1: [7, 7], p2: [5, 9],
                        q2: [3, 7], k_e: 20, epsilon: 4, K: [2, 12], eta: [0.2, 0.2],
                        c: [100, 100], layer_rate: [5, 8]}
robots:
  robot1:
    pose: {x: 0.0, y: 0.0, theta: 0.0}
    trajectory: {type: circle, v: 0.5, omega: 1.0}
    tracking_gains: {k_v: 5.0, k_omega: 5.0}
    disturbance: {amplitude: [0.5, 0.5, 0.5], frequency: 1.0}
    command_interface: twist_stamped
    limits: {v_max: 1.5, omega_max: 6.0, a_max: 2.0, beta_max: 10.0}
  robot2:
    leader: robot1
    initial: {l: 0.5, psi: 3.2*pi/4, theta: 0.0}
    desired: {l: 0.13, psi: pi/2}
    controller: dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
    command_interface: twist_stamped
    limits: {v_max: 1.5, omega_max: 6.0, a_max: 2.0, beta_max: 10.0}
  robot3:
    leader: robot1
    initial: {l: 0.707, psi: 3*pi/4, theta: 0.0}
    desired: {l: 0.26, psi: pi/2}
    controller: dit_smc_ndob
    disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
    command_interface: twist_stamped
    limits: {v_max: 1.5, omega_max: 6.0, a_max: 2.0, beta_max: 10.0}
record: {topics: []}
