"""A differential-drive base on MuJoCo's physics (pure: no rclpy).

Each robot is its own MuJoCo world (``MujocoBase``): a floor plane and a rigid base on a free
joint, carrying two driven wheels (hinge joints with velocity-servo actuators whose torque is
limited to ±``torque_max``) and passive ball casters: the base rests on the wheels and the
rear caster (chassis centre of mass a sixth of ``caster_offset`` behind the axle), a front
caster 2 mm above the floor catches forward pitch. Wheel–floor contact has Coulomb friction
``friction``; the casters are frictionless (condim 1): they carry weight, not traction.
Slip, motor saturation and inertia come from MuJoCo's contact dynamics.
Robots do not touch each other (one world each, as in unicycle_sim).

Commands are body velocities (v, ω) (m/s, rad/s), turned into wheel speeds as ros2_control's
diff_drive_controller does, with wheel radius r and separation b:

    ω_left = (v − ω b/2) / r,   ω_right = (v + ω b/2) / r   (rad/s).

The servo torque is τ = clip(k_v (ω_cmd − ω_wheel), ±torque_max). The scenario's planar
disturbance π = (π_x, π_y, π_θ) (m/s², rad/s²) acts as an external force m π_xy and torque
I_zz π_θ on the base (m, I_zz the whole robot's mass and yaw inertia).

``state`` is (x, y, θ, ẋ, ẏ, ω) like ``UnicycleRobot.state``: the base origin (on the wheel
axle, midway between the wheels) in the world frame, its yaw, world velocity and yaw rate, so
``unicycle.odom_fields`` and the simulator node's machinery apply unchanged.
"""

import math

import mujoco
import numpy as np

from formation_control.plants.unicycle import Disturbance

# A small research base (TurtleBot 3 class, stiffer motors) that drives the paper's
# 0.5 m/s, 1 rad/s circle: wheel speeds up to (0.5 + 0.08)/0.033 ≈ 18 rad/s.
DEFAULTS = {
    'wheel_radius': 0.033,      # r (m)
    'wheel_separation': 0.16,   # b (m), between the wheels' contact points
    'wheel_width': 0.018,       # m
    'wheel_mass': 0.1,          # kg, each
    'base_mass': 1.0,           # kg, chassis
    'base_size': [0.14, 0.14, 0.05],   # chassis box length, width, height (m)
    'caster_offset': 0.06,      # m behind the axle
    'caster_radius': 0.01,      # m
    'caster_mass': 0.02,        # kg
    'torque_max': 0.3,          # N m per wheel
    'servo_gain': 0.2,          # k_v (N m s/rad): torque per rad/s of wheel-speed error
    'friction': 1.0,            # wheel–floor Coulomb friction coefficient
}
GEOMETRY_KEYS = tuple(DEFAULTS)


def check_geometry(params):
    """Return the full geometry dict (DEFAULTS overridden); ValueError naming a bad key."""
    out = dict(DEFAULTS)
    for key, value in params.items():
        if key not in DEFAULTS:
            raise ValueError(f'{key}: unknown base parameter (known: '
                             f'{", ".join(GEOMETRY_KEYS)})')
        out[key] = value
    size = out['base_size']
    if not isinstance(size, (list, tuple)) or len(size) != 3:
        raise ValueError(f'base_size: must be [length, width, height] (m), got {size!r}')
    for key, value in out.items():
        for v in (value if isinstance(value, (list, tuple)) else [value]):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    not math.isfinite(v) or not v > 0.0:
                raise ValueError(f'{key}: must be a finite number > 0, got {value!r}')
    if out['caster_radius'] >= out['wheel_radius']:
        raise ValueError(f'caster_radius: must be smaller than wheel_radius '
                         f'({out["wheel_radius"]:g} m), got {out["caster_radius"]!r}')
    if out['wheel_separation'] <= out['wheel_width']:
        raise ValueError('wheel_separation: must exceed wheel_width')
    return out


def base_xml(geometry, x=0.0, y=0.0, theta=0.0, timestep=0.001):
    """Return the MJCF text of one base in its own world, placed at (x, y, θ)."""
    g = geometry
    r, b, w = g['wheel_radius'], g['wheel_separation'], g['wheel_width']
    length, width, height = g['base_size']
    rc = g['caster_radius']
    cz = -(r - rc)              # caster centre below the axle: it touches the floor too
    tau = g['torque_max']
    solref = 4.0 * timestep     # contact time constant: stiff, and >= 2 timesteps (stable)
    # The base rests on the wheels and the rear caster, its chassis centre of mass a little
    # behind the axle (so the rear caster carries a sixth of the chassis); the front caster
    # clears the floor by 2 mm and only catches a forward pitch under hard braking.
    com_x = -g['caster_offset'] / 6.0
    # the chassis sits above the axle; it has no contacts (contype 0)
    return f"""
<mujoco model="diff_drive_base">
  <option timestep="{timestep!r}" integrator="implicitfast" cone="elliptic"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" contype="1" conaffinity="1" condim="1"
          friction="{g['friction']!r} 0.005 0.0001"/>
    <body name="base" pos="{x!r} {y!r} {r!r}" euler="0 0 {theta!r}">
      <freejoint name="base"/>
      <geom name="chassis" type="box" size="{length / 2!r} {width / 2!r} {height / 2!r}"
            pos="{com_x!r} 0 {height / 2!r}" mass="{g['base_mass']!r}"
            contype="0" conaffinity="0"/>
      <body name="left_wheel" pos="0 {b / 2!r} 0">
        <joint name="left_wheel" type="hinge" axis="0 1 0" damping="0"/>
        <geom type="cylinder" size="{r!r} {w / 2!r}" zaxis="0 1 0" mass="{g['wheel_mass']!r}"
              contype="0" conaffinity="0"/>
        <geom type="sphere" size="{r!r}" mass="0" contype="2" conaffinity="1" condim="3"
              friction="{g['friction']!r} 0.005 0.0001" solref="{solref!r} 1"/>
      </body>
      <body name="right_wheel" pos="0 {-b / 2!r} 0">
        <joint name="right_wheel" type="hinge" axis="0 1 0" damping="0"/>
        <geom type="cylinder" size="{r!r} {w / 2!r}" zaxis="0 1 0" mass="{g['wheel_mass']!r}"
              contype="0" conaffinity="0"/>
        <geom type="sphere" size="{r!r}" mass="0" contype="2" conaffinity="1" condim="3"
              friction="{g['friction']!r} 0.005 0.0001" solref="{solref!r} 1"/>
      </body>
      <geom name="rear_caster" type="sphere" size="{rc!r}"
            pos="{-g['caster_offset']!r} 0 {cz!r}" mass="{g['caster_mass'] / 2!r}" contype="2"
            conaffinity="1" condim="1" solref="{solref!r} 1"/>
      <geom name="front_caster" type="sphere" size="{rc!r}"
            pos="{g['caster_offset']!r} 0 {cz + 0.002!r}" mass="{g['caster_mass'] / 2!r}"
            contype="2"
            conaffinity="1" condim="1" solref="{solref!r} 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="left" joint="left_wheel" kv="{g['servo_gain']!r}" forcelimited="true"
              forcerange="{-tau!r} {tau!r}"/>
    <velocity name="right" joint="right_wheel" kv="{g['servo_gain']!r}" forcelimited="true"
              forcerange="{-tau!r} {tau!r}"/>
  </actuator>
</mujoco>
"""


def wheel_speeds(v, omega, radius, separation):
    """Return (ω_left, ω_right) (rad/s) for the body twist (v, ω), as diff_drive_controller."""
    half = 0.5 * separation * omega
    return (v - half) / radius, (v + half) / radius


class MujocoBase:
    """One differential-drive base in its own MuJoCo world (module docstring).

    Args:
        x, y, theta: initial pose (m, m, rad).
        v, omega: initial forward speed and yaw rate (m/s, rad/s); the wheels spin to match.
        geometry: base parameters (DEFAULTS keys); missing ones take the defaults.
        disturbance: a ``unicycle.Disturbance`` applied as force and torque on the base.
        settle_time: seconds simulated at rest at construction so the contacts settle before
            t = 0 (the settled pose is then moved back to exactly (x, y, θ)).
        timestep: MuJoCo's step (s): a step's duration is split into the fewest equal steps
            no longer than it.
    """

    model = 'kinematic'          # it takes velocity commands (simulator_node's braking)
    fluctuation = (0.0, 0.0)     # no Δ: the plant's own dynamics are the model error

    def __init__(self, x=0.0, y=0.0, theta=0.0, v=0.0, omega=0.0, geometry=None,
                 disturbance=None, settle_time=0.3, timestep=0.0005):
        self.geometry = check_geometry(geometry or {})
        self.disturbance = disturbance if disturbance is not None else Disturbance()
        if not (math.isfinite(timestep) and timestep > 0.0):
            raise ValueError(f'timestep: must be finite and > 0, got {timestep!r}')
        self.timestep = float(timestep)
        self.mj_model = mujoco.MjModel.from_xml_string(
            base_xml(self.geometry, x, y, theta, self.timestep))
        self.data = mujoco.MjData(self.mj_model)
        m = self.mj_model
        self._left = m.joint('left_wheel').dofadr[0]
        self._right = m.joint('right_wheel').dofadr[0]
        self._base = m.body('base').id
        self.mass = float(sum(m.body_mass))
        mujoco.mj_forward(m, self.data)
        # whole-robot yaw inertia about the base origin, from the composite inertia matrix
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, self.data, full)
        self.yaw_inertia = float(full[5, 5])
        self._settle(settle_time, x, y, theta)
        self._set_velocity(v, omega)
        self._initial = (self.data.qpos.copy(), self.data.qvel.copy(), self.data.act.copy())
        self.state = self._read_state()

    def _settle(self, duration, x, y, theta):
        d, m = self.data, self.mj_model
        d.ctrl[:] = 0.0
        for _ in range(int(round(duration / m.opt.timestep))):
            mujoco.mj_step(m, d)
        # back to the exact start pose, keeping the settled height and tilt
        d.qpos[0], d.qpos[1] = x, y
        q = d.qpos[3:7]
        tilt = _yaw(q)
        rot = np.zeros(4)
        mujoco.mju_axisAngle2Quat(rot, np.array([0.0, 0.0, 1.0]), theta - tilt)
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, rot, q.copy())
        d.qpos[3:7] = out
        d.qvel[:] = 0.0
        d.time = 0.0
        mujoco.mj_forward(m, d)

    def _set_velocity(self, v, omega):
        if v == 0.0 and omega == 0.0:
            return
        d = self.data
        th = _yaw(d.qpos[3:7])
        d.qvel[0], d.qvel[1] = v * math.cos(th), v * math.sin(th)
        d.qvel[5] = omega
        left, right = wheel_speeds(v, omega, self.geometry['wheel_radius'],
                                   self.geometry['wheel_separation'])
        d.qvel[self._left], d.qvel[self._right] = left, right
        d.ctrl[:] = (left, right)
        mujoco.mj_forward(self.mj_model, d)

    def reset(self):
        """Return to the initial (settled) state."""
        qpos, qvel, act = self._initial
        d = self.data
        d.qpos[:], d.qvel[:] = qpos, qvel
        if len(act):
            d.act[:] = act
        d.ctrl[:] = 0.0
        d.time = 0.0
        mujoco.mj_forward(self.mj_model, d)
        self.state = self._read_state()

    def step(self, command, t0, duration, substeps=1):
        """Advance by ``duration`` s from time t0 holding the velocity command (v, ω).

        MuJoCo steps of at most ``timestep`` each (``substeps``, the caller's RK4 count, is
        not used: contact dynamics need their own step).
        """
        m, d = self.mj_model, self.data
        g = self.geometry
        left, right = wheel_speeds(float(command[0]), float(command[1]), g['wheel_radius'],
                                   g['wheel_separation'])
        d.ctrl[0], d.ctrl[1] = left, right
        substeps = max(1, int(math.ceil(duration / self.timestep - 1e-9)))
        h = duration / substeps
        m.opt.timestep = h
        dist = self.disturbance
        push = dist.amplitude != (0.0, 0.0, 0.0) or dist.offset != (0.0, 0.0, 0.0)
        force = d.xfrc_applied[self._base]
        for j in range(substeps):
            if push:
                px, py, pt = dist(t0 + j * h)
                force[0], force[1], force[5] = (self.mass * px, self.mass * py,
                                                self.yaw_inertia * pt)
            mujoco.mj_step(m, d)
        self.state = self._read_state()

    def wheel_velocities(self):
        """Return the measured (ω_left, ω_right) (rad/s)."""
        return float(self.data.qvel[self._left]), float(self.data.qvel[self._right])

    def _read_state(self):
        d = self.data
        q = d.qpos[3:7]
        th = _yaw(q)
        # free joint: linear velocity in the world frame, angular velocity in the body frame
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, q)
        w = rot[6] * d.qvel[3] + rot[7] * d.qvel[4] + rot[8] * d.qvel[5]
        return (float(d.qpos[0]), float(d.qpos[1]), th, float(d.qvel[0]), float(d.qvel[1]),
                float(w))


def _yaw(q):
    """Return the yaw (rad) of a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
