"""The ``mujoco_sim`` node: differential-drive bases on MuJoCo physics (plants.mujoco_base).

The same node as ``unicycle_sim`` (sim_nodes.simulator_node: topics, lockstep and realtime
protocol, ``~/start`` and ``~/reset`` services, ``~/min_distance``, stale and non-finite
command handling) with a different plant: every robot is a ``MujocoBase`` driven by velocity
commands.

* sub ``/<robot>/cmd_vel``: geometry_msgs/TwistStamped (``<robot>.command_interface``
  twist_stamped, the default; header.stamp names the lockstep step, header.frame_id must be
  ``<robot>/base_link`` or empty, else the command is refused like a non-finite one) or plain
  Twist (``twist``); the wheel speeds follow from ``base.wheel_radius`` and
  ``base.wheel_separation`` as diff_drive_controller computes them;
* pub ``/<robot>/odom``: the base's pose in the world frame, its body-frame twist.

Parameters beyond unicycle_sim's: ``base.<key>`` for every key of
``mujoco_base.DEFAULTS`` (geometry, masses, motor torque limit and servo gain, friction) and
``physics_step`` (MuJoCo's timestep, s). ``model``, ``slip``, ``slip_damping``,
``velocity_lag``, the fluctuations and ``integration_step`` do not apply (the dynamics are
MuJoCo's); the planar disturbances act as a force and torque on the base.
"""

import sys

from rcl_interfaces.msg import ParameterType

from formation_control.plants.mujoco_base import check_geometry, DEFAULTS, MujocoBase
from sim_nodes.sim_messages import SimRobot
from formation_control.controllers import ParameterError
from formation_control.ros import runtime
from sim_nodes.simulator_node import SimulatorNode
from formation_control.plants.unicycle import Disturbance

NODE_NAME = 'mujoco_sim'
INTERFACES = ('twist_stamped', 'twist')


class MujocoSimNode(SimulatorNode):
    """Simulate N differential-drive bases on MuJoCo (module docstring)."""

    NODE_NAME = NODE_NAME

    def _read_parameters(self):
        geometry = {}
        for key, default in DEFAULTS.items():
            ptype = ParameterType.PARAMETER_DOUBLE_ARRAY if isinstance(default, list) else None
            value = self._declare(f'base.{key}', default, f'MuJoCo base: {key} (SI units; '
                                  'formation_control/plants/mujoco_base.py)', ptype)
            geometry[key] = value
        try:
            self.geometry = check_geometry(geometry)
        except ValueError as exc:
            key, _, reason = str(exc).partition(': ')
            raise ParameterError(f'base.{key}', reason) from None
        self.physics_step = self._declare('physics_step', 0.0005, "MuJoCo's timestep (s)",
                                          lo=1e-6, hi=0.1)
        super()._read_parameters()

    def _build_robots(self):
        """Build one MujocoBase per robot at its pose, with its disturbance."""
        self.robots = []
        for name in self.robot_names:
            p = self.robot_params[name]
            interface = p['command_interface'] or 'twist_stamped'
            if interface not in INTERFACES:
                raise ParameterError(f'{name}.command_interface',
                                     f'mujoco_sim bases take velocity commands (twist_stamped or '
                                     f'twist), got {interface!r}')
            x, y, th = p['pose']
            robot = MujocoBase(x, y, th, v=p['velocity'][0], omega=p['velocity'][1],
                               geometry=self.geometry,
                               disturbance=Disturbance(p['disturbance_amplitude'],
                                                       p['disturbance_frequency'],
                                                       p['disturbance_phase'],
                                                       p['disturbance_offset']),
                               timestep=self.physics_step)
            initial_cmd = (float(p['velocity'][0]), float(p['velocity'][1]))
            self.robots.append(self._guarded(
                SimRobot(name, robot, bool(p['controlled']), p['odom_subscribers'], initial_cmd,
                         self.world_frame, interface), p))
        self.controlled = [r for r in self.robots if r.controlled]

    def _log_configuration(self):
        g = self.geometry
        names = ', '.join(r.name + ('' if r.controlled else ' (uncontrolled)')
                          for r in self.robots)
        self.get_logger().info(
            f'{self.mode}, MuJoCo bases (r = {g["wheel_radius"]:g} m, b = '
            f'{g["wheel_separation"]:g} m, {self.robots[0].robot.mass:g} kg, torque limit '
            f'{g["torque_max"]:g} N m, friction {g["friction"]:g}): {len(self.robots)} robots '
            f'({names}), period {self.control_period:g} s, physics step '
            f'{self.physics_step:g} s; '
            + ('waiting for controllers' if self.autostart else 'waiting for ~/start'))


def main(args=None):
    """Run the mujoco_sim node until SIGINT/SIGTERM; return the exit code."""
    return runtime.run([MujocoSimNode], args, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
