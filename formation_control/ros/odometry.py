"""Odometry input of the controller nodes: samples read straight from CDR bytes, frames, QoS.

Converting a whole nav_msgs/Odometry into a Python object costs 55-190 us in rclpy (its two
36-double covariance arrays), more than the control law. The nodes therefore subscribe to
odometry *serialized* (``raw=True``) and ``OdometryReader`` unpacks only the fields a
controller needs (stamp, frame_id, x, y, q_z, q_w, v, v_lat, omega) with one precompiled
``struct`` call. The doubles are copied bit for bit, so a node sees exactly the numbers the
simulator wrote (the lockstep bit-for-bit contract). Bytes that are not plain little/big
endian CDR (encapsulation 0x0000/0x0001) go through rclpy's own deserialization.
"""

import struct

from rcl_interfaces.msg import ParameterType
from rclpy.serialization import deserialize_message

from formation_control.controllers import ParameterError
from formation_control.core.interfaces import NS_PER_S
from formation_control.ros.conversions import stamp_ns
from formation_control.ros.parameters import declare
from formation_control.ros.qos import (BEST_EFFORT_ODOM_QOS, INPUT_QOS, ODOM_RELIABILITY,
                                       REALTIME_ODOM_QOS)

_U32 = {'<': struct.Struct('<I'), '>': struct.Struct('>I')}
_HEAD = {'<': struct.Struct('<iII'), '>': struct.Struct('>iII')}
_STAMP = {'<': struct.Struct('<iI'), '>': struct.Struct('>iI')}
# From pose.pose.position.x: x, y, (z, q_x, q_y), q_z, q_w, (pose covariance 36 d),
# twist.linear.x, .y, (.z, angular.x, .y), angular.z.
_ODOM_FIELDS = {'<': struct.Struct('<2d24x2d288x2d24xd'),
                '>': struct.Struct('>2d24x2d288x2d24xd')}
_ENDIAN = {b'\x00\x01': '<', b'\x00\x00': '>'}


class OdometrySample:
    """The parts of one nav_msgs/Odometry a controller uses.

    ``stamp_ns`` (int), ``frame_ok`` (header.frame_id is the expected world frame),
    ``frame_id`` (the received one, decoded only when wrong) and ``fields`` =
    (x, y, q_z, q_w, v, v_lat, ω), the arguments of RobotMeasurement.from_odom_fields.
    """

    __slots__ = ('stamp_ns', 'frame_ok', 'frame_id', 'fields')

    def __init__(self, stamp, frame_ok, frame_id, fields):
        self.stamp_ns = stamp
        self.frame_ok = frame_ok
        self.frame_id = frame_id
        self.fields = fields


class OdometryReader:
    """Read an OdometrySample from serialized (CDR) nav_msgs/Odometry bytes."""

    def __init__(self, world_frame):
        self.world_frame = world_frame
        encoded = world_frame.encode('utf-8')
        self._frame = encoded
        self._frame_len = len(encoded) + 1   # CDR strings carry their NUL

    def read(self, data):
        """Return the OdometrySample of ``data``; ValueError if the bytes are malformed."""
        endian = _ENDIAN.get(bytes(data[0:2]))
        if endian is None:
            return self._read_slow(data)
        try:
            sec, nsec, n = _HEAD[endian].unpack_from(data, 4)
            off = 16 + n
            off += -(off - 4) & 3
            off += 4 + _U32[endian].unpack_from(data, off)[0]
            off += -(off - 4) & 7
            fields = _ODOM_FIELDS[endian].unpack_from(data, off)
        except struct.error as exc:
            raise ValueError(f'truncated Odometry message ({exc})') from None
        frame_ok = n == self._frame_len and data[16:15 + n] == self._frame
        frame_id = None if frame_ok else bytes(data[16:15 + n]).decode('utf-8', 'replace')
        return OdometrySample(sec * NS_PER_S + nsec, frame_ok, frame_id, fields)

    def _read_slow(self, data):
        from nav_msgs.msg import Odometry
        try:
            msg = deserialize_message(bytes(data), Odometry)
        except Exception as exc:  # noqa: B902 - rclpy raises plain exceptions here
            raise ValueError(f'cannot deserialize Odometry ({exc})') from None
        return sample_from_odometry(msg, self.world_frame)


def peek_stamp(data):
    """Return header.stamp (ns) of serialized Odometry bytes; None if not plain CDR or short.

    One ``struct`` call: cheap enough for every message of a flood (the realtime follower
    decides on it whether a message is worth parsing).
    """
    endian = _ENDIAN.get(bytes(data[0:2]))
    if endian is None or len(data) < 12:
        return None
    sec, nsec = _STAMP[endian].unpack_from(data, 4)
    return sec * NS_PER_S + nsec


def declare_odom_frames(node, world_frame):
    """Declare odom_frames and odom_frame_offsets; return their frames.OdomFrames."""
    from formation_control.core.frames import OdomFrames
    frames = declare(node, 'odom_frames', None, 'odometry frames other than world_frame that '
                     'are accepted (REP 105 <robot>/odom), with a static transform each',
                     ros_type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True)
    offsets = declare(node, 'odom_frame_offsets', None, 'pose [x (m), y (m), theta (rad)] in '
                      'world_frame of each frame of odom_frames, flat',
                      ros_type=ParameterType.PARAMETER_DOUBLE_ARRAY, read_only=True)
    try:
        return OdomFrames(frames, offsets, world_frame)
    except ValueError as exc:
        name, _, reason = str(exc).partition(': ')
        raise ParameterError(name, reason) from None


def declare_odom_qos(node, mode):
    """Declare odom_reliability; return the QoS of the odometry subscriptions in ``mode``."""
    value = declare(node, 'odom_reliability', 'reliable', 'realtime: reliability of the '
                    'odometry subscriptions: reliable, or best_effort to match best-effort '
                    '(sensor-data QoS) publishers too; lockstep is always reliable',
                    read_only=True)
    if value not in ODOM_RELIABILITY:
        raise ParameterError('odom_reliability', f'must be reliable or best_effort, got '
                                                 f'{value!r}')
    if mode != 'realtime':
        return INPUT_QOS
    return BEST_EFFORT_ODOM_QOS if value == 'best_effort' else REALTIME_ODOM_QOS


def odom_events(node, topic):
    """Return subscription event callbacks that name the fix for an incompatible publisher."""
    from rclpy.event_handler import SubscriptionEventCallbacks

    def incompatible(status):
        node.get_logger().warning(
            f'{topic}: a publisher with incompatible QoS is not matched ({status.total_count} '
            'so far); for a best-effort (sensor-data QoS) odometry publisher set '
            'odom_reliability:=best_effort (realtime)', throttle_duration_sec=5.0)
    return SubscriptionEventCallbacks(incompatible_qos=incompatible,
                                      use_default_callbacks=False)


def in_common_frame(sample, frames):
    """Return ``sample`` with its pose in the common frame when its frame has a transform."""
    if sample.frame_ok or sample.frame_id not in frames:
        return sample
    return OdometrySample(sample.stamp_ns, True, sample.frame_id,
                          frames.to_common(sample.frame_id, sample.fields))


def sample_from_odometry(msg, world_frame):
    """Return the OdometrySample of a deserialized nav_msgs/Odometry message."""
    p = msg.pose.pose
    tw = msg.twist.twist
    frame = msg.header.frame_id
    return OdometrySample(stamp_ns(msg.header.stamp), frame == world_frame,
                          None if frame == world_frame else frame,
                          (p.position.x, p.position.y, p.orientation.z, p.orientation.w,
                           tw.linear.x, tw.linear.y, tw.angular.z))


class StampClock:
    """Drive a node's ROS clock from odometry stamps instead of a /clock subscription.

    In lockstep the simulator publishes /clock = t_n and then every odometry stamped t_n, so
    the stamps carry the same time; taking it from them saves one received message (about
    0.1 ms of CPU with rclpy and Fast DDS) per node and step. ``attach(node)`` returns None,
    leaving /clock in place, unless the node uses sim time.
    """

    def __init__(self, node, time_source):
        from rclpy.clock_type import ClockType
        from rclpy.time import Time
        self._time = Time
        self._type = ClockType.ROS_TIME
        self._clock = node.get_clock()
        self._source = time_source
        self.last_ns = None

    @classmethod
    def attach(cls, node):
        """Replace ``node``'s /clock subscription by stamps; return the StampClock or None."""
        source = getattr(node, '_time_source', None)
        sub = getattr(source, '_clock_sub', None)
        if source is None or sub is None or not source.ros_time_is_active:
            return None
        node.destroy_subscription(sub)
        source._clock_sub = None
        return cls(node, source)

    def __call__(self, ns):
        """Set the ROS time to ``ns`` (integer nanoseconds) if it changed."""
        if ns != self.last_ns:
            self.last_ns = ns
            now = self._time(nanoseconds=ns, clock_type=self._type)
            self._source._last_time_set = now
            self._clock.set_ros_time_override(now)
