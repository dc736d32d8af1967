"""CDR encoding (plain CDR, little endian) of the few message types the offline tools write.

Byte-compatible with what rclpy serializes, without rclpy: offline bags (benchmark, tests,
examples) are written from the closed loop's arrays directly.
"""

import math
import struct
from typing import Sequence

from formation_control.core.interfaces import NS_PER_S

__all__ = ['cdr_accel', 'cdr_clock', 'cdr_float64', 'cdr_odometry', 'cdr_path', 'cdr_vector']

_ENCAPSULATION = b'\x00\x01\x00\x00'   # plain CDR, little endian


def _pad(buf, align):
    return buf + b'\0' * (-(len(buf) - 4) & (align - 1))


def _header(stamp_ns, frame):
    sec, nsec = divmod(stamp_ns, NS_PER_S)
    text = frame.encode('utf-8') + b'\0'
    return _ENCAPSULATION + struct.pack('<iII', sec, nsec, len(text)) + text


def cdr_odometry(stamp_ns: int, frame: str, child: str, fields: Sequence[float]) -> bytes:
    """Return the CDR bytes of a nav_msgs/Odometry with (x, y, q_z, q_w, v, v_lat, ω)."""
    x, y, qz, qw, v, v_lat, w = fields
    text = child.encode('utf-8') + b'\0'
    buf = _pad(_header(stamp_ns, frame), 4) + struct.pack('<I', len(text)) + text
    return _pad(buf, 8) + struct.pack('<3d4d36d3d3d36d', x, y, 0.0, 0.0, 0.0, qz, qw,
                                      *([0.0] * 36), v, v_lat, 0.0, 0.0, 0.0, w, *([0.0] * 36))


def cdr_accel(stamp_ns: int, frame: str, a: float, beta: float) -> bytes:
    """Return the CDR bytes of a geometry_msgs/AccelStamped (linear.x = a, angular.z = β)."""
    return _pad(_header(stamp_ns, frame), 8) + struct.pack('<6d', a, 0.0, 0.0, 0.0, 0.0, beta)


def cdr_vector(stamp_ns: int, frame: str, x: float, y: float, z: float = 0.0) -> bytes:
    """Return the CDR bytes of a geometry_msgs/Vector3Stamped."""
    return _pad(_header(stamp_ns, frame), 8) + struct.pack('<3d', x, y, z)


def cdr_clock(stamp_ns: int) -> bytes:
    """Return the CDR bytes of a rosgraph_msgs/Clock."""
    return _ENCAPSULATION + struct.pack('<iI', *divmod(stamp_ns, NS_PER_S))


def cdr_float64(value: float) -> bytes:
    """Return the CDR bytes of a std_msgs/Float64."""
    return _ENCAPSULATION + struct.pack('<d', value)


def cdr_path(stamp_ns: int, frame: str, poses: Sequence[Sequence[float]]) -> bytes:
    """Return the CDR bytes of a nav_msgs/Path of (x, y, θ) poses (each stamped 0, in frame)."""
    pad = _pad
    buf = pad(_header(stamp_ns, frame), 4) + struct.pack('<I', len(poses))
    text = frame.encode('utf-8') + b'\0'
    for x, y, th in poses:
        buf = pad(buf, 4) + struct.pack('<iII', 0, 0, len(text)) + text
        buf = pad(buf, 8) + struct.pack('<7d', float(x), float(y), 0.0, 0.0, 0.0,
                                        math.sin(0.5 * th), math.cos(0.5 * th))
    return buf
