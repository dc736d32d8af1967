"""Message <-> number conversions: stamps, and stamped float64 messages patched in place.

Speed is the point: converting a message in rclpy costs more than the control law, so
``StampedDoublesWriter`` keeps one serialized message per topic and only patches its stamp and
values before publishing the bytes (the odometry side is formation_control.ros.odometry). It
falls back to rclpy's own serialization when its template fails the self-check.

Time: ``stamp_ns(sec, nanosec) = sec * 1_000_000_000 + nanosec`` (integers), t = stamp_ns / 1e9.
"""

import struct

from rclpy.serialization import deserialize_message

from formation_control.core.interfaces import NS_PER_S


def stamp_ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return stamp.sec * NS_PER_S + stamp.nanosec


class StampedDoublesWriter:
    """One pre-serialized stamped message whose stamp and float64 payload are patched in place.

    Works for messages made of a std_msgs/Header followed by float64 fields only
    (geometry_msgs/AccelStamped: 6, Vector3Stamped: 3). ``pack(stamp_ns, *values)`` returns
    the bytes to hand to ``Publisher.publish``. The template is checked once against rclpy's
    own serialization; if it does not match, ``raw`` is False and ``message(...)`` fills a
    reused message object instead.
    """

    def __init__(self, msg_type, frame_id, count, setter):
        self.msg_type = msg_type
        self.count = count
        self._setter = setter     # setter(msg, values) fills a message (fallback path)
        self._msg = msg_type()
        self._msg.header.frame_id = frame_id
        encoded = frame_id.encode('utf-8') + b'\x00'
        head = struct.pack('<iII', 0, 0, len(encoded)) + encoded
        head += b'\x00' * (-len(head) & 7)
        self._buf = bytearray(b'\x00\x01\x00\x00' + head + b'\x00' * (8 * count))
        self._head = struct.Struct('<iI')
        self._values = struct.Struct(f'<{count}d')
        self._offset = 4 + len(head)
        self.raw = self._self_check()

    def _self_check(self):
        probe = tuple(0.5 + i for i in range(self.count))
        try:
            got = deserialize_message(self.pack(1_234_567_890_123, *probe), self.msg_type)
        except Exception:  # noqa: B902
            return False
        # field by field: rclpy's serializer leaves its alignment padding uninitialised, so
        # two serializations of one message can differ in those bytes
        return got == self.message(1_234_567_890_123, *probe)

    def pack(self, stamp, *values):
        """Return the serialized message with ``stamp`` (int ns) and ``values``."""
        buf = self._buf
        self._head.pack_into(buf, 4, *divmod(stamp, NS_PER_S))
        self._values.pack_into(buf, self._offset, *values)
        return bytes(buf)

    def message(self, stamp, *values):
        """Return the reused message object filled with ``stamp`` and ``values``."""
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, NS_PER_S)
        self._setter(msg, values)
        return msg

    def data(self, stamp, *values):
        """Return what to publish: bytes when raw, else the filled message."""
        if self.raw:
            return self.pack(stamp, *values)
        return self.message(stamp, *values)


def _set_accel(msg, values):
    lin, ang = msg.accel.linear, msg.accel.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = values


def _set_vector(msg, values):
    vec = msg.vector
    vec.x, vec.y, vec.z = values


def accel_writer(frame_id):
    """Return the writer of geometry_msgs/AccelStamped; ``data(stamp, a, 0, 0, 0, 0, β)``."""
    from geometry_msgs.msg import AccelStamped
    return StampedDoublesWriter(AccelStamped, frame_id, 6, _set_accel)


def vector_writer(frame_id=''):
    """Return the writer of geometry_msgs/Vector3Stamped; ``data(stamp, x, y, z)``."""
    from geometry_msgs.msg import Vector3Stamped
    return StampedDoublesWriter(Vector3Stamped, frame_id, 3, _set_vector)
