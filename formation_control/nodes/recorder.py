"""Recorder node: record topics, serialized as they arrive, into a rosbag2 MCAP bag.

``ros2 run formation_control recorder --ros-args -p output:=runs/bag1`` records every topic it
discovers (re-checking the ROS graph every ``discovery_period`` seconds) into the rosbag2
directory ``runs/bag1`` (see :mod:`formation_control.bag`); ``-p topics:="[/clock, /robot2/odom]"``
records only those. The bag is finished (MCAP summary and metadata.yaml) on SIGINT or SIGTERM.

Subscriptions are raw: the CDR bytes go into the bag with no deserialize/serialize round trip.
Their QoS is adapted to the publishers' offers, as ``ros2 bag record`` does (reliable if every
publisher is reliable, else best effort; transient-local if every publisher is, else volatile),
keep-last with RECORD_DEPTH samples, as deep as this package's publishers keep (so the
publishers' depth bounds how far it may lag); the offered profiles are stored in the bag.
Keep-all (depth 1000) lost messages: in a 10-follower lockstep run over UDP only (about
10,000 messages/s, the recorder lagging) the bag lacked 2021-3698 of each follower's 4000
steps although every writer reported them acknowledged; with keep-last 20000, two such runs
recorded all 292,354 (test_faults.py::test_ten_followers_lockstep_over_udp_lose_nothing).

Time stamps: ``log_time`` is the time of receipt on the node's clock: system time, or, with
``use_sim_time:=true``, the latest ``/clock`` (read straight from the raw ``/clock`` messages: the
simulator's time, and 0 before the first one, as with rosbag2's ``--use-sim-time``).
``publish_time`` equals ``log_time``: the executor used here cannot hand message info (source
time stamps) to callbacks (see below); the messages' own ``header.stamp`` is in the data.

Speed: the node runs on rclpy's EventsExecutor (several times cheaper per callback than the
SingleThreadedExecutor), driven by ``spin_once(timeout_sec=...)``, because in rclpy 7.1.6 its
``spin()`` never runs a callback. A callback appends the bytes and a time stamp to the bag's
current chunk (about 2 us); a full chunk is compressed and written in the same thread.
"""

import struct
import sys
import time

from rcl_interfaces.msg import ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.expand_topic_name import expand_topic_name
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.validate_full_topic_name import validate_full_topic_name

from formation_control.bag import (
    BagWriter, COMPRESSIONS, get_message_class, qos_profile, qos_profiles_yaml)
from formation_control.controllers import ParameterError
from formation_control.core.interfaces import CLOCK_TOPIC
from formation_control.ros import runtime
from formation_control.ros.parameters import declare

RECORD_DEPTH = 20000      # = formation_control.ros.qos.STATE_QOS.depth, see the module docstring
# ranges (s): a graph looked at 20 times a second at most; a flush at least every hour
DISCOVERY_PERIOD = (0.05, 60.0)
FLUSH_PERIOD = (0.1, 3600.0)

_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all'}
_RELIABILITY = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 4: 'best_available'}
_DURABILITY = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 4: 'best_available'}
_LIVELINESS = {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 5: 'best_available'}


def offered_qos(profile) -> dict:
    """Convert a publisher's offered rclpy QoSProfile to the bag's QoS entry."""
    def name(table, value):
        return table.get(int(value), 'unknown')

    return qos_profile(
        history=name(_HISTORY, profile.history), depth=profile.depth,
        reliability=name(_RELIABILITY, profile.reliability),
        durability=name(_DURABILITY, profile.durability),
        deadline=profile.deadline.nanoseconds, lifespan=profile.lifespan.nanoseconds,
        liveliness=name(_LIVELINESS, profile.liveliness),
        liveliness_lease_duration=profile.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


def subscription_qos(offers) -> QoSProfile:
    """Return a keep-last (RECORD_DEPTH) subscription QoS that matches every offered profile."""
    offers = list(offers)
    reliable = bool(offers) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offers)
    transient = bool(offers) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


def _is_hidden(topic: str) -> bool:
    return any(part.startswith('_') for part in topic.split('/'))


_CLOCK_LE = struct.Struct('<iI')
_CLOCK_BE = struct.Struct('>iI')


def clock_ns(data: bytes) -> int:
    """Return the time in a serialized rosgraph_msgs/msg/Clock message, in nanoseconds."""
    layout = _CLOCK_LE if data[1] & 1 else _CLOCK_BE  # CDR encapsulation: 0x0001 = little end
    sec, nanosec = layout.unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec


class Recorder(Node):
    """Record discovered (or listed) topics, raw, into a rosbag2 MCAP bag."""

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        runtime.configure(self, self._configure)

    def _configure(self) -> None:
        """Declare and check the parameters (ParameterError), then create the bag (StartError)."""
        output = declare(self, 'output', None, 'bag directory to create (required; an existing '
                         'bag is never overwritten)', ros_type=ParameterType.PARAMETER_STRING,
                         read_only=True)
        topics = declare(self, 'topics', None, 'topics to record; empty: every topic '
                         'discovered (hidden ones excepted)',
                         ros_type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True) or []
        compression = declare(self, 'compression', 'zstd', 'MCAP chunk compression',
                              constraints='zstd, lz4 or none', read_only=True)
        period = declare(self, 'discovery_period', 1.0, 'seconds between two looks at the ROS '
                         'graph for new topics', lo=DISCOVERY_PERIOD[0], hi=DISCOVERY_PERIOD[1],
                         read_only=True)
        flush_period = declare(self, 'flush_period', 2.0, 'seconds between two flushes of the '
                               'bag to disk (bounds what a crash loses)', lo=FLUSH_PERIOD[0],
                               hi=FLUSH_PERIOD[1], read_only=True)
        if not output:
            raise ParameterError('output', 'is required: --ros-args -p output:=<bag directory>')
        if compression not in COMPRESSIONS:
            raise ParameterError('compression', f"must be one of {', '.join(COMPRESSIONS)}, "
                                                f'got {compression!r}')
        self._wanted = set()
        for topic in topics:
            try:
                name = expand_topic_name(topic, self.get_name(), self.get_namespace())
                validate_full_topic_name(name)
            except Exception as exc:  # noqa: B902 - rclpy raises its own exception types
                # rclpy's text goes on with the name and a caret on more lines: keep one line
                why = str(exc).splitlines()[0].rstrip(':')
                raise ParameterError('topics', f'{topic!r} is not a valid topic name '
                                               f'({why})') from None
            self._wanted.add(name)
        try:
            self.bag = BagWriter(output, compression=compression)
        except FileExistsError as exc:
            raise runtime.StartError(str(exc)) from None
        except OSError as exc:
            raise runtime.StartError(f"cannot create the bag '{output}': {exc}") from None
        try:
            self._start(period, flush_period, compression)
        except BaseException:
            self.bag.close()
            raise

    def _start(self, period: float, flush_period: float, compression: str) -> None:
        self._recording = {}
        self._ignored = set()
        self._warned = set()
        self._closed = False
        self._fqn = self.get_fully_qualified_name()
        self.report = None                       # the exit report, once the bag is closed
        self.write_error = None     # the bag could not be written (a full disk): stop
        self._cpu_start = time.process_time()    # after the imports: the recording's own cost
        self._use_sim_time = bool(self.get_parameter('use_sim_time').value)
        self._sim_ns = 0
        if self._use_sim_time and self._wanted and CLOCK_TOPIC not in self._wanted:
            # The time stamps need /clock even when it is not recorded.
            self.create_subscription(
                get_message_class('rosgraph_msgs/msg/Clock'), CLOCK_TOPIC, self._on_clock,
                QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)
        # Wall-clock timers: with use_sim_time, ROS time stands still until /clock comes.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(period, self.discover, clock=steady)
        self.create_timer(flush_period, self._flush, clock=steady)
        self.get_logger().info(
            f"recording {'all topics' if not self._wanted else ', '.join(sorted(self._wanted))} "
            f"to '{self.bag.path}' ({compression}; log time: "
            f"{'/clock' if self._use_sim_time else 'system time'})")
        self.discover()

    # -- discovery ---------------------------------------------------------------------------
    def discover(self) -> None:
        """Subscribe to every wanted topic that has publishers and no subscription yet."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recording or topic in self._ignored:
                continue
            if self._wanted:
                if topic not in self._wanted:
                    continue
            elif _is_hidden(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # subscribers only, for now: look again later
            self._subscribe(topic, types, publishers)
        self._check_new_offers()

    def _check_new_offers(self) -> None:
        """Warn (once per topic) about a publisher that came later and cannot match."""
        for topic, subscription in self._recording.items():
            if topic in self._warned:
                continue
            ours = subscription.qos_profile
            for publisher in self.get_publishers_info_by_topic(topic):
                offer = publisher.qos_profile
                if (ours.reliability == ReliabilityPolicy.RELIABLE
                        and offer.reliability != ReliabilityPolicy.RELIABLE) or (
                        ours.durability == DurabilityPolicy.TRANSIENT_LOCAL
                        and offer.durability != DurabilityPolicy.TRANSIENT_LOCAL):
                    self.get_logger().warning(
                        f"'{publisher.node_namespace.rstrip('/')}/{publisher.node_name}' "
                        f"publishes '{topic}' with a QoS the recorder's subscription (made for "
                        'the first publishers) does not match: its messages are not recorded')
                    self._warned.add(topic)
                    break

    def _subscribe(self, topic, types, publishers) -> None:
        type_name = publishers[0].topic_type
        if len(set(types)) > 1:
            self.get_logger().warning(
                f"topic '{topic}' has several types ({', '.join(types)}); recording {type_name}")
        try:
            msg_class = get_message_class(type_name)
        except (LookupError, ValueError) as exc:
            self.get_logger().warning(f"not recording '{topic}': {exc}")
            self._ignored.add(topic)
            return
        offers = [p.qos_profile for p in publishers if p.topic_type == type_name]
        type_hash = str(publishers[0].topic_type_hash)
        try:
            self.bag.add_topic(topic, type_name,
                               qos_profiles_yaml([offered_qos(p) for p in offers]),
                               type_hash=None if type_hash == 'INVALID' else type_hash)
        except OSError as exc:
            self._write_failed(exc)
            return
        self._recording[topic] = self.create_subscription(
            msg_class, topic, self._callback(topic), subscription_qos(offers), raw=True)
        self.get_logger().info(f"subscribed to '{topic}' ({type_name})")

    def _flush(self) -> None:
        try:
            self.bag.flush()
        except OSError as exc:
            self._write_failed(exc)

    def _write_failed(self, exc: OSError) -> None:
        """Note the first failed write (a full disk): stop_code() stops the recorder at once."""
        if self.write_error is None:
            self.write_error = exc

    def write_error_line(self, error=None) -> str:
        """Return the one line that says why the recording stopped."""
        error = getattr(error or self.write_error, 'cause', error or self.write_error)
        return (f"cannot write the bag '{self.bag.path}': {error.strerror or error}; "
                f'recording stopped with {self.bag.message_count} messages in the bag')

    def _callback(self, topic: str):
        bag_write = self.bag.write

        def write(topic, data, log_time, publish_time):
            try:
                bag_write(topic, data, log_time, publish_time)
            except OSError as exc:
                self._write_failed(exc)
        if self._use_sim_time:
            if topic == CLOCK_TOPIC:
                def record_clock(data):
                    self._on_clock(data)
                    write(topic, data, self._sim_ns, self._sim_ns)
                return record_clock

            def record_sim(data):
                now = self._sim_ns
                write(topic, data, now, now)
            return record_sim

        now_ns = time.time_ns

        def record(data):
            now = now_ns()
            write(topic, data, now, now)
        return record

    def _on_clock(self, data) -> None:
        try:
            self._sim_ns = max(self._sim_ns, clock_ns(data))
        except (IndexError, struct.error):
            pass

    # -- shutting down (hooks of formation_control.ros.runtime.run) --------------------------
    def stop_code(self):
        """Return 1 (and log why) once a write failed, else None: the runtime stops then."""
        if self.write_error is None:
            return None
        # logged first, while the failed chunk's room is free: the log is on the same disk
        self.get_logger().error(self.write_error_line())
        return 1

    def finish(self) -> int:
        """Drain the subscriptions, finalise the bag and log its lines; return the exit code.

        Called once the executor let go of the node; a second SIGINT cannot interrupt it (the
        runtime's handlers only ask the loop to end).
        """
        code = 0
        logger = self.get_logger()
        for line in self.close():
            if line.startswith('ERROR: '):
                logger.error(line[len('ERROR: '):])
                code = 1
            else:
                logger.info(line)
        return code

    def exit_report(self):
        """Return the recorder's exit figures once the bag is closed (else None)."""
        return self.report

    def drain(self) -> int:
        """Record the messages that arrived but were not handed to a callback yet.

        Works after the context was shut down (by a signal). Returns how many there were.
        """
        count = 0
        for subscription in list(self._recording.values()):
            callback = subscription.callback
            while True:
                try:
                    taken = subscription.handle.take_message(
                        subscription.msg_type, subscription.raw)
                except Exception:  # the handle is gone: nothing more to take
                    break
                if taken is None:
                    break
                callback(taken[0])
                count += 1
        return count

    def close(self) -> list:
        """Drain the subscriptions and finish the bag; return the lines to log about it.

        The lines are returned rather than logged: after a signal the context is gone, and the
        node's logger would complain that it cannot publish to /rosout.
        """
        if self._closed:
            return []
        self._closed = True
        close_error = None
        try:
            drained = self.drain() if self.write_error is None else 0
        finally:
            try:
                self.bag.close()
            except OSError as exc:
                close_error = exc
        counts = self.bag.topic_counts
        total = sum(counts.values())
        cpu = (f', {(time.process_time() - self._cpu_start) / total * 1e6:.1f} µs process CPU '
               'per message' if total else '')
        self.report = {'node': self._fqn, 'role': 'recorder', 'recorded': dict(counts),
                       'taken_at_shutdown': drained}
        if total:
            self.report['cpu_per_message_us'] = (
                (time.process_time() - self._cpu_start) / total * 1e6)
        lines = [f'{topic}: {count} messages' for topic, count in counts.items()]
        error = self.write_error or close_error
        error = getattr(error, 'cause', error)      # BagWriteError: the OSError itself
        if error is not None:
            finished = ('finished (summary and metadata.yaml)' if close_error is None
                        else 'not finished (readable: its complete chunks)')
            if self.write_error is None:      # only the summary did not fit: say it now
                lines.append('ERROR: ' + self.write_error_line(close_error))
            lines.append(f"bag '{self.bag.path}' closed after a write error: {total} messages "
                         f'on {len(counts)} topics, {finished}; {self.bag.dropped} messages '
                         'not recorded')
            return lines
        lines.append(f"bag '{self.bag.path}' closed: {total} messages on "
                     f'{len(counts)} topics ({drained} taken at shutdown){cpu}')
        return lines


def main(args=None):
    """Run the recorder until SIGINT or SIGTERM; return the exit code.

    2: a bad parameter (one line naming it); 1: the bag could not be created or written.
    """
    return runtime.run([Recorder], args, 'recorder')


if __name__ == '__main__':
    sys.exit(main())
