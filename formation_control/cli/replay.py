"""formation-replay: republish a recorded bag, raw, with its original timing.

``formation-replay BAG [--rate R] [--clock [HZ]] [--topics T ...] [--loop]`` opens a rosbag2/MCAP
bag (formation_control.bag: a bag directory, a directory of .mcap files or one .mcap file) and
publishes its messages as they are stored: the serialized CDR bytes go to ``publish`` untouched
(no deserialisation, no re-serialisation), on publishers of the recorded types with the
recorded offered QoS (reliability and durability of the offers; history keep-last with the
offered depth, or 1000 when the bag does not know it, as the recorder stores what the graph
reports: ``unknown``, depth 0). Message k goes out at wall time
``start + (log_time_k − log_time_0) / R`` (absolute deadlines: a late message does not delay
the later ones), in log-time order.

``--clock [HZ]`` publishes ``/clock`` (rosgraph_msgs/Clock, reliable) with the bag's time:
the log time of each message just before it (at most HZ per second of wall time, default
100) and, between messages, the interpolated bag time at HZ, so nodes with
``use_sim_time:=true`` and viewers follow the bag. The recorded ``/clock`` is then not
replayed. ``--loop`` starts again at the end (the clock goes back to the start) until
SIGINT/SIGTERM. ``--wait-for-subscribers S`` waits up to S seconds until every publisher is
matched before the first message (replaying into a recorder or a viewer that is starting up),
``--delay S`` waits S seconds more. At the end reliable publishers are given up to
``--ack-timeout`` seconds to have every message acknowledged.

The exit line reports the messages published per topic and how late they went out against
their deadlines (p50/p99/max). Exit codes: 0 done (or stopped by SIGINT/SIGTERM); 1 a
runtime failure; 2 bad usage (no bag, unknown topic, bad rate); 3 the bag is damaged or holds
topics of unknown types (what could be read was replayed, what not is on stderr).
"""

import argparse
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, TYPE_CHECKING

from formation_control.bag import (BagError, get_message_class, INFINITE_DURATION_NS,
                                   open_bag, parse_qos_profiles)
from formation_control.analysis.runs import bag_problems
from formation_control.core.interfaces import CLOCK_TOPIC, CLOCK_TYPE, NS_PER_S

if TYPE_CHECKING:
    from rclpy.node import Node
    from rclpy.qos import QoSProfile

PROG = 'formation-replay'
DEFAULT_DEPTH = 1000


class UsageError(Exception):
    """Bad command line or input: one line on stderr, exit code 2."""


def _ns(value):
    if isinstance(value, dict):
        return int(value.get('sec', 0)) * NS_PER_S + int(value.get('nsec', 0))
    return int(value)


def qos_from_offers(offers: Sequence[Dict[str, Any]], default_depth: int = DEFAULT_DEPTH
                    ) -> 'QoSProfile':
    """Return the rclpy QoSProfile to publish with, from a topic's recorded offered profiles.

    Reliable only if every offer is, transient-local only if every offer is (so every
    subscriber the original publishers matched matches too); keep-last with the largest
    offered depth (``default_depth`` when none is known); deadline, lifespan and liveliness
    from the first offer when finite.

    Args:
        offers: the offered QoS profiles recorded in the bag's metadata (dicts; others are
            ignored).
        default_depth: the keep-last depth when no offer gives one.
    """
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                           ReliabilityPolicy)
    offers = [o for o in offers if isinstance(o, dict)]
    reliable = all(str(o.get('reliability', 'reliable')) == 'reliable' for o in offers)
    transient = bool(offers) and all(str(o.get('durability')) == 'transient_local'
                                     for o in offers)
    depths = [int(o.get('depth', 0) or 0) for o in offers
              if str(o.get('history')) in ('keep_last', 'unknown', 'system_default')]
    depth = max(depths) if depths and max(depths) > 0 else default_depth
    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient
                    else DurabilityPolicy.VOLATILE))
    if offers:
        first = offers[0]
        for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            try:
                ns = _ns(first.get(key, INFINITE_DURATION_NS))
            except (TypeError, ValueError):
                continue
            if 0 < ns < INFINITE_DURATION_NS:
                setattr(profile, key, Duration(nanoseconds=ns))
        liveliness = str(first.get('liveliness', 'automatic'))
        if liveliness == 'manual_by_topic':
            profile.liveliness = LivelinessPolicy.MANUAL_BY_TOPIC
        profile.avoid_ros_namespace_conventions = bool(
            first.get('avoid_ros_namespace_conventions', False))
    return profile


class Lateness:
    """Running record of how late messages were published against their deadlines (s)."""

    def __init__(self, keep: int = 200_000) -> None:
        self.keep = keep
        self.values = []
        self.count = 0
        self.worst = 0.0

    def add(self, seconds: float) -> None:
        """Record one message published ``seconds`` after its deadline."""
        self.count += 1
        self.worst = max(self.worst, seconds)
        if len(self.values) < self.keep:
            self.values.append(seconds)

    def summary(self) -> Optional[Tuple[float, float, float]]:
        """Return (p50, p99, max) in seconds, or None when nothing was published."""
        if not self.values:
            return None
        values = sorted(self.values)
        p99 = values[min(len(values) - 1, int(0.99 * len(values)))]
        return values[len(values) // 2], p99, self.worst


class Player:
    """Replays one opened bag on one rclpy node (see the module docstring)."""

    def __init__(self, node: 'Node', reader: Any, topics: Sequence[str], rate: float = 1.0,
                 clock_hz: Optional[float] = None, stop: Optional[threading.Event] = None,
                 log: Optional[Callable[[str], None]] = None) -> None:
        self.node = node
        self.reader = reader
        self.rate = rate
        self.clock_hz = clock_hz
        self.stop = stop or threading.Event()
        self.log = log or (lambda text: print(f'{PROG}: {text}', file=sys.stderr))
        self.publishers = {}
        self.counts = {}
        self.skipped = []
        self.lateness = Lateness()
        infos = {t.name: t for t in reader.topics()}
        for topic in topics:
            type_name = infos[topic].type
            try:
                cls = get_message_class(type_name)
            except (LookupError, ValueError, AttributeError, ImportError):
                self.skipped.append(f"topic '{topic}': unknown message type "
                                    f"'{type_name or '(no schema)'}' (not installed here): "
                                    f'its {infos[topic].count} messages are not replayed')
                continue
            offers = parse_qos_profiles(
                reader.topic_metadata(topic).get('offered_qos_profiles', ''))
            self.publishers[topic] = node.create_publisher(cls, topic, qos_from_offers(offers))
            self.counts[topic] = 0
        self.clock_pub = None
        if clock_hz:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            self.clock_pub = node.create_publisher(
                get_message_class(CLOCK_TYPE), CLOCK_TOPIC,
                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self._clock_msg = get_message_class(CLOCK_TYPE)()
        self._last_clock_wall = -1.0
        self._last_clock_ns = None
        self.loops = 0

    def wait_for_subscribers(self, timeout: float) -> List[str]:
        """Wait until every publisher has a subscriber; return the topics still unmatched."""
        deadline = time.monotonic() + timeout
        waiting = [t for t, p in self.publishers.items() if p.get_subscription_count() < 1]
        while waiting and time.monotonic() < deadline and not self.stop.is_set():
            self.stop.wait(0.02)
            waiting = [t for t in waiting if self.publishers[t].get_subscription_count() < 1]
        return waiting

    def _publish_clock(self, bag_ns, now):
        msg = self._clock_msg
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), NS_PER_S)
        self.clock_pub.publish(msg)
        self._last_clock_wall = now
        self._last_clock_ns = bag_ns

    def _wait_until(self, target, t0_bag, wall0):
        """Sleep until wall time ``target``, publishing the interpolated clock meanwhile."""
        while True:
            now = time.monotonic()
            if now >= target or self.stop.is_set():
                return now
            wake = target
            if self.clock_pub is not None:
                next_clock = self._last_clock_wall + 1.0 / self.clock_hz
                if now >= next_clock:
                    bag_ns = t0_bag + int((now - wall0) * self.rate * 1e9)
                    if self._last_clock_ns is None or bag_ns > self._last_clock_ns:
                        self._publish_clock(bag_ns, now)
                    next_clock = now + 1.0 / self.clock_hz
                wake = min(target, next_clock)
            left = wake - now
            if left > 0.002:
                self.stop.wait(left - 0.001)    # coarse, and wakes at once on a signal
            elif left > 0:
                time.sleep(left)

    def play_once(self) -> bool:
        """Publish every selected message once with its timing; return False if stopped."""
        topics = list(self.publishers)
        if not topics:
            return True
        wall0 = None
        t0_bag = None
        min_gap = 0.5 / self.clock_hz if self.clock_pub is not None else None
        for topic, _, log_ns, data in self.reader.messages(topics):
            if wall0 is None:
                wall0, t0_bag = time.monotonic(), log_ns
                self._last_clock_ns = None
            target = wall0 + (log_ns - t0_bag) / 1e9 / self.rate
            now = self._wait_until(target, t0_bag, wall0)
            if self.stop.is_set():
                return False
            if self.clock_pub is not None and (self._last_clock_ns is None or (
                    log_ns > self._last_clock_ns and now - self._last_clock_wall >= min_gap)):
                self._publish_clock(log_ns, now)
            self.publishers[topic].publish(data)
            self.lateness.add(time.monotonic() - target)
            self.counts[topic] += 1
        return True

    def play(self, loop: bool = False) -> bool:
        """Play once, or until stopped with ``loop``; return True if it ran to its end."""
        while not self.stop.is_set():
            before = sum(self.counts.values())
            if not self.play_once():
                return False
            self.loops += 1
            if not loop or sum(self.counts.values()) == before:
                return True     # a pass that published nothing would loop at 100 % CPU
        return False

    def wait_for_acks(self, timeout: float) -> bool:
        """Give reliable publishers up to ``timeout`` s to have everything acknowledged.

        Args:
            timeout: the longest wait in s.

        Returns:
            True if every message was acknowledged in time.
        """
        from formation_control.ros.runtime import flush_publishers
        publishers = list(self.publishers.values())
        if self.clock_pub is not None:
            publishers.append(self.clock_pub)
        return not flush_publishers(publishers, timeout)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of formation-replay."""
    parser = argparse.ArgumentParser(
        prog=PROG, description='Republish a recorded rosbag2/MCAP bag raw (bytes as stored, '
                               'recorded types and QoS) with its original timing.')
    parser.add_argument('bag', help='bag directory, directory of .mcap files or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0, metavar='R',
                        help='playback speed factor (default 1: the recorded timing)')
    parser.add_argument('--clock', nargs='?', type=float, const=100.0, default=None,
                        metavar='HZ', help="publish /clock with the bag's time (default "
                                           '100 Hz between messages)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='replay only these')
    parser.add_argument('--loop', action='store_true', help='start again at the end')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S s until every publisher is matched')
    parser.add_argument('--delay', type=float, default=0.0, metavar='S',
                        help='wait S s before the first message (after discovery)')
    parser.add_argument('--ack-timeout', type=float, default=5.0, metavar='S',
                        help='at the end, wait up to S s for reliable acknowledgements')
    parser.add_argument('--rt-priority', type=int, default=None, metavar='P',
                        help='run with the real-time scheduling policy SCHED_FIFO at priority '
                             'P (1-99; needs CAP_SYS_NICE): on a loaded machine it keeps the '
                             'schedule within a millisecond')
    parser.add_argument('--quiet', action='store_true', help='no summary on stderr')
    return parser


def _check_args(args, reader):
    if not args.rate > 0 or args.rate != args.rate or args.rate == float('inf'):
        raise UsageError(f'--rate must be a positive number, not {args.rate:g}')
    if args.clock is not None and not args.clock > 0:
        raise UsageError(f'--clock must be a positive rate in Hz, not {args.clock:g}')
    for name in ('wait_for_subscribers', 'delay', 'ack_timeout'):
        value = getattr(args, name)
        if not value >= 0 or value == float('inf'):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number >= 0, not "
                             f'{value:g}')
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise UsageError(f'--rt-priority must be 1-99, not {args.rt_priority}')
    names = [t.name for t in reader.topics()]
    if args.topics:
        unknown = [t for t in args.topics if t not in names]
        if unknown:
            raise UsageError(f"no topic {', '.join(repr(t) for t in unknown)} in the bag "
                             f"(it has: {', '.join(names)})")
        topics = list(dict.fromkeys(args.topics))
    else:
        topics = names
    if args.clock is not None and CLOCK_TOPIC in topics:
        topics.remove(CLOCK_TOPIC)    # --clock publishes its own /clock
    if args.loop:
        counts = {t.name: t.count for t in reader.topics()}
        if not sum(counts.get(t, 0) for t in topics):
            raise UsageError(f'--loop: nothing to replay (the selected topics of '
                             f'{args.bag} hold no readable message)')
    return topics


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run formation-replay; return the exit code (0, 1 failure, 2 usage, 3 damaged bag)."""
    args = build_parser().parse_args(argv)
    try:
        reader = open_bag(args.bag)
    except BagError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 2
    with reader:
        try:
            topics = _check_args(args, reader)
        except UsageError as exc:
            print(f'{PROG}: error: {exc}', file=sys.stderr)
            return 2
        try:
            return _replay(args, reader, topics)
        except KeyboardInterrupt:
            return 0


def _set_rt_priority(priority):
    """Switch this process to SCHED_FIFO at ``priority``; warn (and go on) if not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        print(f'{PROG}: warning: --rt-priority {priority}: cannot use SCHED_FIFO '
              f'({getattr(exc, "strerror", None) or exc}); running at normal priority',
              file=sys.stderr)


def _replay(args, reader, topics):
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    if args.rt_priority is not None:
        _set_rt_priority(args.rt_priority)   # before rclpy: DDS threads inherit it
    stop = threading.Event()
    previous = {}

    def on_signal(signum, frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, on_signal)
        except ValueError:  # not the main thread
            pass
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node('formation_replay')
        player = Player(node, reader, topics, args.rate, args.clock, stop)
        for line in player.skipped:
            print(f'{PROG}: not replayed: {line}', file=sys.stderr)
        if args.loop and not sum(t.count for t in reader.topics()
                                 if t.name in player.publishers):
            print(f'{PROG}: error: --loop: nothing to replay (no topic of {args.bag} with '
                  'messages has a known type)', file=sys.stderr)
            return 2
        if args.clock is not None and args.topics and CLOCK_TOPIC in args.topics:
            print(f'{PROG}: note: the recorded /clock is not replayed: --clock publishes the '
                  "bag's time", file=sys.stderr)
        if args.wait_for_subscribers > 0:
            left = player.wait_for_subscribers(args.wait_for_subscribers)
            if left and not stop.is_set():
                print(f"{PROG}: warning: no subscriber after {args.wait_for_subscribers:g} s "
                      f"on {', '.join(left)}; replaying anyway", file=sys.stderr)
        if args.delay > 0:
            stop.wait(args.delay)
        if not args.quiet:
            total = sum(t.count for t in reader.topics() if t.name in player.publishers)
            print(f'{PROG}: replaying {total} messages on {len(player.publishers)} topics at '
                  f"rate {args.rate:g}{' (looping)' if args.loop else ''}"
                  f"{', publishing /clock' if args.clock else ''}", file=sys.stderr, flush=True)
        started = time.monotonic()
        completed = player.play(args.loop)
        wall = time.monotonic() - started
        acked = player.wait_for_acks(args.ack_timeout) if completed else True
        if not args.quiet:
            _summary(player, wall, acked)
        damaged = bag_problems(reader)
        for line in damaged:
            print(f'{PROG}: not replayed: {line}', file=sys.stderr)
        return 3 if damaged or player.skipped else 0
    except Exception as exc:  # noqa: BLE001 - report in one line, never a traceback
        print(f'{PROG}: error: {type(exc).__name__}: {exc}', file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _summary(player, wall, acked):
    total = sum(player.counts.values())
    late = player.lateness.summary()
    lateness = (f'late against the schedule: p50 {late[0] * 1e3:.3f} ms, p99 '
                f'{late[1] * 1e3:.3f} ms, max {late[2] * 1e3:.3f} ms' if late else
                'nothing published')
    print(f'{PROG}: published {total} messages on {len(player.counts)} topics in {wall:.2f} s '
          f'({player.loops} pass{"es" if player.loops != 1 else ""}); {lateness}'
          + ('' if acked else '; not every message was acknowledged'), file=sys.stderr)
    for topic, count in player.counts.items():
        print(f'{PROG}:   {topic}: {count}', file=sys.stderr)


if __name__ == '__main__':
    sys.exit(main())
