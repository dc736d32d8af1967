"""Message ↔ core conversions and ROS parameter helpers shared by the controller nodes.

Speed is the point of this module: converting a whole nav_msgs/Odometry into a Python object
costs 55–190 µs in rclpy (its two 36-double covariance arrays), more than the control law.
The nodes therefore subscribe to odometry *serialized* (``raw=True``) and ``OdometryReader``
unpacks only the fields a controller needs (stamp, frame_id, x, y, q_z, q_w, v, v_lat, ω)
straight from the CDR bytes, with one precompiled ``struct`` call. The doubles are copied bit
for bit, so a node sees exactly the numbers the simulator wrote (the lockstep bit-for-bit
contract). Likewise ``StampedDoublesWriter`` keeps one serialized message per topic and only
patches its stamp and values before publishing the bytes.

Both fall back to rclpy's own (de)serialization when the bytes are not plain little/big
endian CDR (encapsulation 0x0000/0x0001), or when a template fails its self-check.

Time: ``stamp_ns(sec, nanosec) = sec * 1_000_000_000 + nanosec`` (integers), t = stamp_ns / 1e9.
"""

import math
import re
import struct
import sys
import time

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
import rclpy
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from formation_control.ros import exit_report
from formation_control.controllers import ParameterError
from formation_control.controllers.base import check_value
from formation_control.core.interfaces import NS_PER_S

# State, command and formation topics: reliable, keep-last. The depth is what a slow reader (the
# recorder on a busy machine) may lag behind before a reliable writer drops a message it never
# acknowledged: 20000 samples (200 s at 100 Hz) instead of the usual 10. 1000 was not enough:
# lockstep with 10 followers (about 10,000 messages/s) at load 10-16 lost 8-8332 messages in 8
# of 12 runs, in bursts; with 20000, 0 of 10 (8 over UDP only, the worst case); about 4 % more
# memory.
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20000,
                       reliability=ReliabilityPolicy.RELIABLE)
# Controllers' subscriptions: only the latest odometry matters to them.
INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE)
# Realtime odometry subscriptions with odom_reliability best_effort: they match reliable
# publishers and the best-effort (sensor-data QoS) ones robot drivers use, which a reliable
# reader ignores. Not the default: a best-effort reader of a reliable writer gets no
# retransmissions, and under load here that cost the respawn test (test_faults) its
# re-convergence in 4 of 5 runs against 0 of 3 with reliable readers.
BEST_EFFORT_ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                  reliability=ReliabilityPolicy.BEST_EFFORT)
# Realtime odometry subscriptions (reliable): the control timer uses only the newest sample, so
# a flood's surplus is overwritten in the reader's history (depth 1) instead of being taken.
REALTIME_ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                               reliability=ReliabilityPolicy.RELIABLE)
ODOM_RELIABILITY = ('reliable', 'best_effort')
BRAKE_GAIN = 2.0

_U32 = {'<': struct.Struct('<I'), '>': struct.Struct('>I')}
_HEAD = {'<': struct.Struct('<iII'), '>': struct.Struct('>iII')}
# From pose.pose.position.x: x, y, (z, q_x, q_y), q_z, q_w, (pose covariance 36 d),
# twist.linear.x, .y, (.z, angular.x, .y), angular.z.
_ODOM_FIELDS = {'<': struct.Struct('<2d24x2d288x2d24xd'),
                '>': struct.Struct('>2d24x2d288x2d24xd')}
_ENDIAN = {b'\x00\x01': '<', b'\x00\x00': '>'}


def stamp_ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def split_ns(ns):
    """Return (sec, nanosec) of integer nanoseconds."""
    return divmod(ns, NS_PER_S)


def brake(v, omega, gain=BRAKE_GAIN):
    """Return the braking command (a, β) = (−k v, −k ω); non-finite inputs give 0."""
    return (-gain * v if math.isfinite(v) else 0.0,
            -gain * omega if math.isfinite(omega) else 0.0)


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
        want = self.message(1_234_567_890_123, *probe)
        return (serialize_message(got) == serialize_message(want)
                and got.header.frame_id == want.header.frame_id)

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


_NUMBER = re.compile(r'[0-9][0-9.e+-]*')


def warning_key(reason):
    """Return the throttling key of a warning: its text without the numbers (one per cause)."""
    return _NUMBER.sub('#', reason)


class Throttle:
    """Let one message per key through every ``period`` wall seconds (warnings)."""

    def __init__(self, period=2.0):
        self.period = period
        self._last = {}

    def __call__(self, key):
        now = time.monotonic()
        last = self._last.get(key)
        if last is None or now - last >= self.period:
            self._last[key] = now
            return True
        return False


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


# --- ROS parameters --------------------------------------------------------------------------

INF = math.inf


def descriptor(description, *, read_only=False, lo=None, hi=None, integer=False,
               constraints=''):
    """Return a ParameterDescriptor; ``lo``/``hi`` give a (closed) numeric range."""
    d = ParameterDescriptor(description=description, read_only=read_only,
                            additional_constraints=constraints)
    if lo is not None or hi is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo if lo is not None else -2 ** 63),
                                            to_value=int(hi if hi is not None else 2 ** 63 - 1),
                                            step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -INF),
                to_value=float(hi if hi is not None else INF), step=0.0)]
    return d


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def coerce_value(value, ros_type):
    """Return ``value`` converted to ``ros_type`` when that is lossless, else unchanged.

    Integers are accepted for doubles (``desired_l: 1``), integer lists for double arrays,
    integral doubles for integer arrays (``p1: [9.0, 9.0]``) and one number for a pair.
    """
    if ros_type == ParameterType.PARAMETER_DOUBLE and _number(value):
        return float(value)
    if ros_type == ParameterType.PARAMETER_DOUBLE_ARRAY:
        if _number(value):
            return [float(value), float(value)]
        if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
            items = list(value)
            if all(_number(v) for v in items):
                return [float(v) for v in items]
    if ros_type == ParameterType.PARAMETER_INTEGER_ARRAY and (
            isinstance(value, (list, tuple)) or hasattr(value, 'tolist')):
        items = list(value)
        if all(_number(v) and float(v).is_integer() for v in items):
            return [int(v) for v in items]
    return value


def _ros_type(value):
    return Parameter.Type.from_parameter_value(value).value


def declare(node, name, default, description, *, ros_type=None, check=None, **desc):
    """Declare one parameter with a descriptor; return its value.

    A params-file value of a compatible type is coerced first (``coerce_value``). rclpy's
    refusals (type, range) are raised as ParameterError(name, reason); for a value out of
    range, ``check(value)`` (if given) raises the ParameterError with the precise reason.
    """
    want = ros_type if ros_type is not None else _ros_type(default)
    d = descriptor(description, integer=want == ParameterType.PARAMETER_INTEGER, **desc)
    overrides = getattr(node, '_parameter_overrides', None)
    if isinstance(overrides, dict) and name in overrides:
        given = overrides[name].value
        fixed = coerce_value(given, want)
        if fixed is not given:
            overrides[name] = Parameter(name, value=fixed)
    try:
        if default is None:
            # No value (an empty list: rclpy cannot type one): dynamically typed and NOT_SET
            # rather than statically typed and uninitialized, whose get_parameters answer is
            # empty for every name asked with it (so `ros2 param dump` showed nothing).
            d.dynamic_typing = True
            param = node.declare_parameter(name, None, d)
            given = param.value
            if given is not None and _ros_type(given) != want:
                raise ParameterError(name, f'must be of type '
                                           f'{Parameter.Type(want).name.lower()}, got {given!r}')
        else:
            param = node.declare_parameter(name, default, d)
    except InvalidParameterTypeException:
        given = overrides[name].value if isinstance(overrides, dict) and name in overrides \
            else None
        raise ParameterError(name, f'must be of type {Parameter.Type(want).name.lower()}, '
                                   f'got {given!r}') from None
    except InvalidParameterValueException:
        given = overrides[name].value if isinstance(overrides, dict) and name in overrides \
            else default
        if check is not None:
            check(given)
        lo, hi = desc.get('lo'), desc.get('hi')
        if hi is None or hi == INF:
            raise ParameterError(name, f'must be >= {lo:g}, got {given!r}') from None
        raise ParameterError(name, f'must be within [{lo:g}, {hi:g}], got {given!r}') from None
    except ParameterUninitializedException:
        raise ParameterError(name, 'is required') from None
    value = param.value
    if hasattr(value, 'tolist'):   # array.array from a params file
        value = value.tolist()
    return value


_GAIN_TYPES = {'pair': ParameterType.PARAMETER_DOUBLE_ARRAY,
               'odd_pair': ParameterType.PARAMETER_INTEGER_ARRAY,
               'float': ParameterType.PARAMETER_DOUBLE,
               'bool': ParameterType.PARAMETER_BOOL}
_GAIN_TEXT = {'pair': 'pair [l channel, psi channel] of doubles',
              'odd_pair': 'pair [l channel, psi channel] of odd positive integers',
              'float': 'double', 'bool': 'bool'}


def gain_default(kind, default):
    """Return a spec default as a ROS parameter value."""
    if kind == 'pair':
        return [float(v) for v in default]
    if kind == 'odd_pair':
        return [int(v) for v in default]
    if kind == 'float':
        return float(default)
    return bool(default)


def gain_value(kind, value):
    """Return a ROS parameter value as the plain Python value a controller validates."""
    if hasattr(value, 'tolist'):
        value = value.tolist()
    if isinstance(value, tuple):
        value = list(value)
    return value


def gain_ros_type(kind):
    """Return the ROS ParameterType of a spec kind."""
    return _GAIN_TYPES[kind]


def _check_gain(name, kind, value, minimum):
    try:
        check_value(name, kind, value, minimum)
    except ParameterError as exc:
        raise ParameterError(name, exc.reason) from None


def declare_gains(node, controller_cls, prefix='gains.'):
    """Declare ``<prefix><name>`` for every entry of ``controller_cls.spec``; return the values.

    The values are returned unvalidated (the controller validates them with the relations
    between gains); pairs are double arrays, p/q integer arrays. A params-file entry under
    ``prefix`` that the controller does not have raises ParameterError.
    """
    values = {}
    for name, (kind, default, minimum) in controller_cls.spec.items():
        text = (f'{controller_cls.name} gain {name}: {_GAIN_TEXT[kind]}'
                + (f', each > {minimum:g}' if minimum is not None else ''))
        lo = minimum if kind == 'float' and minimum is not None else None
        values[name] = gain_value(kind, declare(
            node, prefix + name, gain_default(kind, default), text, ros_type=_GAIN_TYPES[kind],
            lo=lo, check=lambda v, n=name, k=kind, m=minimum: _check_gain(prefix + n, k, v, m)))
    overrides = getattr(node, '_parameter_overrides', None)
    for key in sorted(overrides or ()):
        if key.startswith(prefix) and key[len(prefix):] not in controller_cls.spec:
            raise ParameterError(key, f'unknown gain of controller {controller_cls.name!r} '
                                      f'(known: {", ".join(sorted(controller_cls.spec))})')
    return values


def coerce_parameters(node, params):
    """Pre-set callback body: convert compatible types of ``params`` to the declared ones."""
    out = []
    for p in params:
        try:
            want = node.describe_parameter(p.name).type
        except Exception:  # noqa: B902 - undeclared: leave it to rclpy
            out.append(p)
            continue
        fixed = coerce_value(p.value, want)
        out.append(p if fixed is p.value else Parameter(p.name, value=fixed))
    return out


def finite(name, value, minimum=None, strict=True):
    """Return ``value`` as a finite float (> or ≥ ``minimum``) or raise ParameterError."""
    if not _number(value) or not math.isfinite(value):
        raise ParameterError(name, f'must be a finite number, got {value!r}')
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ParameterError(name, f'must be {">" if strict else ">="} {minimum:g}, '
                                   f'got {value!r}')
    return float(value)


def limit(name, value):
    """Return a positive number or inf as a float, or raise ParameterError."""
    if not _number(value) or not value > 0.0:
        raise ParameterError(name, f'must be a positive number or inf, got {value!r}')
    return float(value)


# --- running a node ----------------------------------------------------------------------

def flush_publishers(publishers, timeout=5.0):
    """Wait, at most ``timeout`` s in all, until every reader acknowledged all we published.

    Called before a node is destroyed (with ``node.publishers``): a reliable reader that lags
    (the recorder on a busy machine) still gets the last messages instead of losing them with
    the writer. Returns the topics whose readers did not acknowledge everything in time
    ([] when all did); the rest of the budget's publishers are not waited for then.
    """
    from rclpy.duration import Duration
    publishers = list(publishers)
    deadline = time.monotonic() + timeout
    for k, pub in enumerate(publishers):
        left = deadline - time.monotonic()
        try:
            if left <= 0.0 or not pub.wait_for_all_acked(
                    Duration(nanoseconds=int(left * 1e9))):
                return [p.topic_name for p in publishers[k:]]
        except _rclpy.RCLError:        # the context is gone: nothing more can be confirmed
            return [p.topic_name for p in publishers[k:]]
    return []


def flush_and_report(node, timeout=5.0):
    """Flush ``node``'s publishers; warn on its logger naming the topics not confirmed."""
    unconfirmed = flush_publishers(node.publishers, timeout)
    if unconfirmed:
        node.get_logger().warning(f'not every reader acknowledged everything within '
                                  f'{timeout:g} s (the last messages may be lost to it): '
                                  + ', '.join(unconfirmed))
    return unconfirmed


def spin(nodes, stop=None):
    """Drive ``nodes`` with one EventsExecutor until shutdown or until ``stop`` is non-empty."""
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    for node in nodes:
        executor.add_node(node)
    stop = [] if stop is None else stop
    try:
        # rclpy 7.1.6: EventsExecutor.spin() and spin_once() without a timeout never run
        # callbacks; a loop of spin_once(timeout_sec) does.
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            executor.remove_node(node)
        executor.shutdown(timeout_sec=1.0)


def run(factories, args=None, name='node', shutdown_timeout=7.0, teardown_timeout=5.0):
    """Init rclpy, build one node per factory, spin them together; return the exit code.

    0 after Ctrl-C / SIGTERM, 2 when a node refused its parameters (it logged the one error
    line) or the ROS arguments are invalid. SIGINT and SIGTERM end the loop through our own
    handlers, so the context is still up for each node's exit log (``node.summary()``) and
    its structured report (``node.exit_report()``, formation_control.ros.exit_report).

    Two watchdogs dump the Python stacks and end a hung exit: while the nodes log and flush
    their last messages (``shutdown_timeout`` s), with exit code 1, a failure (messages may
    be lost); then while the nodes and the context are destroyed (``teardown_timeout`` s), by
    SIGALRM, which the orchestrator reports as a warning (``teardown_hangs``). Tearing Fast
    DDS down hung twice in clean-clone CI (once in rmw_destroy_node, once in the
    participant's destruction), each time after every message had been flushed.
    Both together stay within the orchestrator's SIGINT and SIGTERM waits (10 s + 3 s).
    """
    import faulthandler
    import signal
    from rclpy.signals import SignalHandlerOptions
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: B902 - bad --ros-args, e.g. an unreadable params file
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    nodes = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        spin(nodes, stop)
    except ParameterError:
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        faulthandler.dump_traceback_later(shutdown_timeout, exit=True)
        try:
            for node in nodes:
                if code == 0 and hasattr(node, 'exit_report') and rclpy.ok():
                    report = node.exit_report()
                    node.get_logger().info(f'exiting: {node.summary(report)}')
                    exit_report.write(report)
                if code == 0 and rclpy.ok():
                    flush_and_report(node)
        finally:
            faulthandler.cancel_dump_traceback_later()
        # SIGALRM's default action ends the process; faulthandler's handler (chained) dumps the
        # stacks first. Neither needs the GIL, which a call hung in the middleware may hold.
        faulthandler.register(signal.SIGALRM, chain=True)
        signal.setitimer(signal.ITIMER_REAL, teardown_timeout)
        try:
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            faulthandler.unregister(signal.SIGALRM)
    return code


def refuse_clock_change(params):
    """on-set-parameters callback: ``use_sim_time`` cannot change on a running node.

    Switching the clock under a running controller or simulator silences it (its stamps and
    timeouts then refer to a clock nobody drives); it is chosen at start only.
    """
    from rcl_interfaces.msg import SetParametersResult
    for p in params:
        if p.name == 'use_sim_time':
            return SetParametersResult(successful=False, reason='use_sim_time: cannot be '
                                       'changed on a running node (set it at start)')
    return SetParametersResult(successful=True)


def ranged(name, value, inclusive_low=False):
    """Return ``value`` if it is within ``limits.RANGES[name]``, else raise ParameterError."""
    from formation_control.core.limits import range_problem
    problem = range_problem(name, value, inclusive_low)
    if problem:
        raise ParameterError(name, problem)
    return value
