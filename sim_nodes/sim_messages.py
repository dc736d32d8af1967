"""What the simulator nodes send and receive, and one simulated robot's record.

Pre-serialized odometry and /clock buffers, raw command parsing, and SimRobot (its robot,
base guard, command, publisher): message plumbing that unicycle_sim and mujoco_sim share.
"""

import struct

from geometry_msgs.msg import AccelStamped, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message

from formation_control.plants.unicycle import odom_fields
from formation_control.core.interfaces import NS_PER_S


class RawTemplate:
    """A message serialized once by rclpy, with the offsets of the fields a step changes.

    Publishing ``bytes`` skips rclpy's Python-to-C message conversion (about 40 µs for an
    Odometry with its covariance arrays): a step only packs the changing fields into the
    buffer. The offsets are found by serializing sentinel values, so the layout is rclpy's own.
    """

    def __init__(self, msg, fields):
        # fields: [(setter(msg, value), kind 'i' | 'I' | 'd')]; sentinels are distinct values.
        sentinels = []
        for k, (setter, kind) in enumerate(fields):
            value = (0x3A5C0000 + k) if kind in 'iI' else 1.2345678901234567e-300 * (k + 1)
            setter(msg, value)
            sentinels.append((kind, value))
        data = serialize_message(msg)
        self.endian = '<' if data[1] & 1 else '>'
        self.buffer = bytearray(data)
        self.packers = []
        for kind, value in sentinels:
            packed = struct.pack(self.endian + kind, value)
            offset = data.find(packed)
            if offset < 0 or data.find(packed, offset + 1) >= 0:
                raise RuntimeError('cannot locate a field in the serialized message')
            self.packers.append((struct.Struct(self.endian + kind).pack_into, offset))
            self.buffer[offset:offset + len(packed)] = bytes(len(packed))


def _set(path):
    """Return setter(msg, value) assigning the dotted attribute ``path`` of a message."""
    *parents, leaf = path.split('.')

    def setter(msg, value):
        for name in parents:
            msg = getattr(msg, name)
        setattr(msg, leaf, value)
    return setter


ODOM_FIELDS = [(_set('header.stamp.sec'), 'i'), (_set('header.stamp.nanosec'), 'I'),
               (_set('pose.pose.position.x'), 'd'), (_set('pose.pose.position.y'), 'd'),
               (_set('pose.pose.orientation.z'), 'd'), (_set('pose.pose.orientation.w'), 'd'),
               (_set('twist.twist.linear.x'), 'd'), (_set('twist.twist.linear.y'), 'd'),
               (_set('twist.twist.angular.z'), 'd')]


CLOCK_FIELDS = [(_set('clock.sec'), 'i'), (_set('clock.nanosec'), 'I')]


_LE_STAMP = struct.Struct('<iII').unpack_from


_LE_DOUBLE = struct.Struct('<d').unpack_from


def parse_accel(data, msg_type=AccelStamped):
    """Return (stamp_ns, a, beta) of a serialized geometry_msgs/AccelStamped.

    Reads only the stamp, accel.linear.x and accel.angular.z of little-endian classic CDR (what
    Fast DDS sends here, ~1 µs against ~12 µs for a full conversion); anything else goes
    through rclpy's deserializer. A geometry_msgs/TwistStamped has the same layout
    (``parse_twist``: stamp, linear.x = v, angular.z = ω).
    """
    if data[0] == 0 and data[1] == 1 and len(data) >= 16:
        sec, nanosec, length = _LE_STAMP(data, 4)
        offset = 16 + length
        offset += -(offset - 4) % 8       # doubles are 8-aligned from the end of the header
        if offset + 48 <= len(data):
            return (sec * NS_PER_S + nanosec, _LE_DOUBLE(data, offset)[0],
                    _LE_DOUBLE(data, offset + 40)[0])
    msg = deserialize_message(data, msg_type)
    stamp = msg.header.stamp
    body = msg.accel if msg_type is AccelStamped else msg.twist
    return stamp.sec * NS_PER_S + stamp.nanosec, body.linear.x, body.angular.z


def parse_twist(data):
    """Return (stamp_ns, v, omega, frame_id) of a serialized geometry_msgs/TwistStamped."""
    if data[0] == 0 and data[1] == 1 and len(data) >= 16:
        length = struct.unpack_from('<I', data, 12)[0]
        frame = bytes(data[16:15 + length]).decode('utf-8', 'replace')
    else:
        frame = deserialize_message(data, TwistStamped).header.frame_id
    return parse_accel(data, TwistStamped) + (frame,)


class SimRobot:
    """One simulated robot: dynamics, held command, its odometry buffer and publisher."""

    __slots__ = ('name', 'robot', 'controlled', 'odom_subscribers', 'initial_cmd', 'cmd',
                 'answered_ns', 'last_cmd_wall', 'odom', 'packers', 'pub', 'sub', 'published',
                 'interface', 'guard')

    def __init__(self, name, robot, controlled, odom_subscribers, initial_cmd, world_frame,
                 interface='accel'):
        self.name = name
        self.interface = interface
        self.robot = robot
        self.controlled = controlled
        self.odom_subscribers = odom_subscribers
        self.initial_cmd = initial_cmd
        self.cmd = initial_cmd
        self.answered_ns = -1
        self.last_cmd_wall = 0.0
        msg = Odometry()
        msg.header.frame_id = world_frame
        msg.child_frame_id = f'{name}/base_link'
        template = RawTemplate(msg, ODOM_FIELDS)
        self.odom = template.buffer
        self.packers = template.packers
        self.pub = None
        self.sub = None
        self.published = 0     # odometry messages published

    def fill(self, sec, nanosec):
        """Write the stamp and the current state's odom_fields into the odometry buffer."""
        buf = self.odom
        values = (sec, nanosec) + odom_fields(self.robot.state)
        for (pack, offset), value in zip(self.packers, values):
            pack(buf, offset, value)

    def publish(self):
        """Publish the odometry buffer (serialized nav_msgs/Odometry)."""
        self.published += 1
        self.pub.publish(bytes(self.odom))
