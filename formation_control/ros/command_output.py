"""The command a controller node publishes: acceleration, or velocity for a real base.

``command_interface`` (a node parameter and a per-robot scenario key):

* ``accel`` (default): geometry_msgs/AccelStamped on ``cmd_accel`` (linear.x = a,
  angular.z = β), the input of the paper's model;
* ``twist_stamped``: geometry_msgs/TwistStamped on ``cmd_vel`` (Jazzy's diff_drive_controller
  convention), linear.x = v, angular.z = ω, the law's (a, β) integrated by
  ``velocity_command.VelocityIntegrator`` (limits ``v_max``, ``omega_max``, ``a_max``,
  ``beta_max``);
* ``twist``: the same as plain geometry_msgs/Twist (older stacks; no stamp, so no lockstep
  pairing: use it in realtime).

Stamped commands carry the stamp of the odometry they answer and frame ``<robot>/base_link``.
In the velocity modes ``cmd_accel`` still carries the acceleration that was integrated (the
law's, limited, or the braking ramp): the recorder and the analysis read the law's input
there, and nothing subscribes to it for driving.
"""

from formation_control.ros import conversions, parameters, qos
from formation_control.controllers import ParameterError
from formation_control.core.velocity_command import (
    COMMAND_INTERFACES, VELOCITY_INTERFACES, VelocityIntegrator)


def _set_twist(msg, values):
    lin, ang = msg.twist.linear, msg.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = values


def twist_writer(frame_id):
    """Return the writer of geometry_msgs/TwistStamped; ``data(stamp, v, 0, 0, 0, 0, ω)``."""
    from geometry_msgs.msg import TwistStamped
    return conversions.StampedDoublesWriter(TwistStamped, frame_id, 6, _set_twist)


def declare_command_parameters(node):
    """Declare command_interface, v_max and omega_max; return (interface, v_max, omega_max)."""
    d = parameters.declare
    interface = d(node, 'command_interface', 'accel', 'command output: accel (AccelStamped '
                  'on cmd_accel) | twist_stamped (TwistStamped on cmd_vel) | twist (Twist on '
                  'cmd_vel)', read_only=True)
    if interface not in COMMAND_INTERFACES:
        raise ParameterError('command_interface', f'must be one of '
                                                  f'{", ".join(COMMAND_INTERFACES)}, got '
                                                  f'{interface!r}')
    v_max = d(node, 'v_max', parameters.INF, 'velocity modes: forward speed limit (m/s, > 0, inf '
              'allowed)', lo=0.0, hi=parameters.INF, check=lambda v: parameters.limit('v_max', v))
    omega_max = d(node, 'omega_max', parameters.INF, 'velocity modes: yaw rate limit (rad/s, > 0, '
                  'inf allowed)', lo=0.0, hi=parameters.INF,
                  check=lambda v: parameters.limit('omega_max', v))
    return interface, parameters.limit('v_max', v_max), parameters.limit('omega_max', omega_max)


class CommandOutput:
    """Publish a node's commands on the interface it was configured for (module docstring).

    Args:
        node: the rclpy node (publishers are created relative to its namespace).
        interface: one of COMMAND_INTERFACES.
        frame_id: header.frame_id of the stamped commands (``<robot>/base_link``).
        period: control period T (s) of the velocity integration.
        v_max, omega_max, a_max, beta_max: the integrator's limits.
    """

    def __init__(self, node, interface, frame_id, period, v_max, omega_max, a_max, beta_max):
        from geometry_msgs.msg import AccelStamped, Twist, TwistStamped
        self.interface = interface
        self.velocity = interface in VELOCITY_INTERFACES
        self._accel = conversions.accel_writer(frame_id)
        self.accel_pub = node.create_publisher(AccelStamped, 'cmd_accel', qos.STATE_QOS)
        self.vel_pub = None
        self.integrator = None
        self.accel_sent = 0
        self.vel_sent = 0
        self._cached = (0, 0.0, 0.0, 0.0, 0.0)
        if self.velocity:
            self.integrator = VelocityIntegrator(period, v_max, omega_max, a_max, beta_max)
            if interface == 'twist_stamped':
                self._twist = twist_writer(frame_id)
                self.vel_pub = node.create_publisher(TwistStamped, 'cmd_vel', qos.STATE_QOS)
            else:
                self._twist = None
                self._plain = Twist()
                self.vel_pub = node.create_publisher(Twist, 'cmd_vel', qos.STATE_QOS)

    def set_limits(self, **limits):
        """Change v_max, omega_max, a_max or beta_max of the velocity integration."""
        if self.integrator is not None:
            for key, value in limits.items():
                setattr(self.integrator, key, float(value))

    def send(self, stamp, a, b, v_meas, omega_meas, braking=False, cache=True):
        """Publish the command for the law's (a, β) (or a braking command) at ``stamp`` (ns).

        Accel mode publishes (a, β) as given (the caller's braking law included); the
        velocity modes integrate it, or ramp to zero when ``braking``, from the measured
        (v_meas, omega_meas) when the integrator (re)starts; v_meas None (no odometry at
        all) sends (v, ω) = (0, 0).
        """
        v = w = 0.0
        if self.velocity:
            vi = self.integrator
            if v_meas is None:         # nothing known of the robot: stop and start afresh
                vi.reset()
                a = b = 0.0
            elif braking:
                v, w = vi.brake(v_meas, omega_meas, stamp / 1e9)
            else:
                v, w = vi.step(a, b, v_meas, omega_meas, stamp / 1e9)
            a, b = vi.accel
        if cache:
            self._cached = (stamp, a, b, v, w)
        self._publish(stamp, a, b, v, w)

    def resend(self):
        """Publish the cached command again (lockstep: the simulator re-sent the step)."""
        self._publish(*self._cached)

    def coast(self):
        """Publish a = β = 0 at the cached stamp: the base holds its velocity.

        The velocity modes send the integrated (v, ω) of the last command again, which is the
        same thing for a velocity base.
        """
        stamp, _, _, v, w = self._cached
        self._publish(stamp, 0.0, 0.0, v, w)

    def _publish(self, stamp, a, b, v, w):
        self.accel_sent += 1
        self.accel_pub.publish(self._accel.data(stamp, a, 0.0, 0.0, 0.0, 0.0, b))
        if self.vel_pub is None:
            return
        self.vel_sent += 1
        if self._twist is not None:
            self.vel_pub.publish(self._twist.data(stamp, v, 0.0, 0.0, 0.0, 0.0, w))
        else:
            msg = self._plain
            msg.linear.x, msg.angular.z = float(v), float(w)
            self.vel_pub.publish(msg)

    def counts(self, namespace):
        """Return [(topic, messages published)] for a node's exit log."""
        out = [(f'{namespace}/cmd_accel', self.accel_sent)]
        if self.vel_pub is not None:
            out.append((f'{namespace}/cmd_vel', self.vel_sent))
        return out
