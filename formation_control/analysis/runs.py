"""A recorded run's bag → per-follower time series → the formation metrics.

``load_run(bag, scenario=None)`` reads a bag written by the recorder (formation_control.bag),
or any rosbag2/MCAP bag holding the same topics, and returns a ``RunData`` holding

* per robot its odometry (one sample per stamp: x, y, q_z, q_w, v, v_lat, ω and θ),
* per robot its cmd_accel (a, β) per stamp,
* per follower the series at each control stamp t_n < duration: e_l, e_ψ (formation/error),
  l, ψ (formation/measured), l_d, ψ_d (formation/desired), s (formation/sliding), d̂
  (formation/disturbance_estimate), the follower's command (a, β) and, with the scenario and
  an observer, the NDOB estimation error e_d = d_ℓ − d̂.

Every series also keeps the log time (the recorder's receipt time) of each kept message in
``log_ns``. Re-sent duplicates (the same stamp published twice, e.g. after a lockstep
re-send) are dropped: the first message of each stamp is kept; ``duplicates`` counts them per
topic. Times: t = (stamp_ns − origin_ns) / 1e9 with origin 0 in lockstep (so t_n = n·T_ns / 1e9
exactly as in the offline loop) and the first odometry stamp in realtime.

Reading streams the bag one chunk at a time and decodes only the topics the series use,
straight from their CDR bytes (the few fields needed, copied bit for bit; other encodings go
through rclpy's deserialization): memory holds the series, not the messages. What cannot be
read (a cut or damaged file, undecodable messages, a topic of a type not installed here, a
topic with an unexpected type, a bag directory without its metadata.yaml) is listed in
``problems`` (``bag_problems`` for what the bag itself lacks).

The true lumped disturbance d_ℓ is computed exactly as formation_control.formation.closed_loop
does: ``lumped_disturbance`` with the FormationState of the recorded odometry (built through
``RobotMeasurement.from_odom_fields``), the recorded commands of the follower and its leader,
and the robots' Δ and π rebuilt by ``closed_loop.build_robot`` from the scenario. In realtime
the leader's odometry and command are the latest ones at or before the follower's stamp, so
e_d there is an approximation.

``metrics()`` applies formation_control.core.metrics.follower_metrics, the offline definitions.
The scenario is the run's ``scenario.yaml`` next to the bag when not given.
"""

from array import array
from pathlib import Path
import struct
import sys
from typing import Any, Dict, Iterable, List, Optional, Tuple, TYPE_CHECKING, Union

import numpy as np

from formation_control.bag import deserialize, message_definition, open_bag
from formation_control.core.geometry import FormationState, RobotMeasurement
from formation_control.core.metrics import follower_metrics, format_metric, METRIC_KEYS
from formation_control.core.interfaces import (
    ACCEL_TYPE, CLOCK_TYPE, MIN_DISTANCE_TOPIC, MUJOCO_MIN_DISTANCE_TOPIC, NS_PER_S, ODOM_TYPE,
    TWIST_TYPE, VECTOR_TYPE)

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

FLOAT64_TYPE = 'std_msgs/msg/Float64'
ODOM_FIELDS = ('x', 'y', 'qz', 'qw', 'v', 'v_lat', 'omega')
FORMATION_TOPICS = {'error': ('e_l', 'e_psi'), 'measured': ('l', 'psi'),
                    'desired': ('l_d', 'psi_d'), 'sliding': ('s_l', 's_psi'),
                    'disturbance_estimate': ('dhat_l', 'dhat_psi')}
_ALIGNED = tuple(f'/formation/{name}' for name in FORMATION_TOPICS if name != 'error')


# --- CDR decoding of the few fields the series need ------------------------------------------

_ENDIAN = {b'\x00\x01': '<', b'\x00\x00': '>'}      # plain CDR, little / big endian
_HEAD = {e: struct.Struct(e + 'iII') for e in '<>'}   # stamp sec, nanosec, frame_id length
_U32 = {e: struct.Struct(e + 'I') for e in '<>'}
# Odometry from pose.pose.position.x: x, y, (z, q_x, q_y), q_z, q_w, (pose covariance 36 d),
# twist.linear.x, .y, (.z, angular.x, .y), angular.z
_ODOM = {e: struct.Struct(e + '2d24x2d288x2d24xd') for e in '<>'}
_ACCEL = {e: struct.Struct(e + 'd32xd') for e in '<>'}    # accel.linear.x, accel.angular.z
_VECTOR = {e: struct.Struct(e + '2d') for e in '<>'}      # vector.x, vector.y
_CLOCK = {e: struct.Struct(e + 'iI') for e in '<>'}
_DOUBLE = {e: struct.Struct(e + 'd') for e in '<>'}


def _decode_odom(data):
    e = _ENDIAN[data[:2]]
    sec, nsec, n = _HEAD[e].unpack_from(data, 4)
    off = 16 + n
    off += -(off - 4) & 3
    off += 4 + _U32[e].unpack_from(data, off)[0]
    off += -(off - 4) & 7
    return sec * NS_PER_S + nsec, _ODOM[e].unpack_from(data, off)


def _stamped_decoder(structs):
    def decode(data):
        e = _ENDIAN[data[:2]]
        sec, nsec, n = _HEAD[e].unpack_from(data, 4)
        off = 16 + n
        off += -(off - 4) & 7
        return sec * NS_PER_S + nsec, structs[e].unpack_from(data, off)
    return decode


def _decode_clock(data):
    sec, nsec = _CLOCK[_ENDIAN[data[:2]]].unpack_from(data, 4)
    return sec * NS_PER_S + nsec, ()


def _decode_float64(data):
    return 0, _DOUBLE[_ENDIAN[data[:2]]].unpack_from(data, 4)


def _stamp(stamp):
    return stamp.sec * NS_PER_S + stamp.nanosec


def _slow_fields(type_name, msg):
    """Return (stamp, fields) of a deserialized message (for non-plain CDR encodings)."""
    if type_name == ODOM_TYPE:
        p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
        return _stamp(msg.header.stamp), (p.x, p.y, q.z, q.w, tw.linear.x, tw.linear.y,
                                          tw.angular.z)
    if type_name == ACCEL_TYPE:
        return _stamp(msg.header.stamp), (msg.accel.linear.x, msg.accel.angular.z)
    if type_name == TWIST_TYPE:
        return _stamp(msg.header.stamp), (msg.twist.linear.x, msg.twist.angular.z)
    if type_name == VECTOR_TYPE:
        return _stamp(msg.header.stamp), (msg.vector.x, msg.vector.y)
    if type_name == CLOCK_TYPE:
        return _stamp(msg.clock), ()
    return 0, (float(msg.data),)


# a TwistStamped has AccelStamped's layout: header, linear (3 d), angular (3 d)
DECODERS = {ODOM_TYPE: (_decode_odom, 7), ACCEL_TYPE: (_stamped_decoder(_ACCEL), 2),
            TWIST_TYPE: (_stamped_decoder(_ACCEL), 2),
            VECTOR_TYPE: (_stamped_decoder(_VECTOR), 2), CLOCK_TYPE: (_decode_clock, 0),
            FLOAT64_TYPE: (_decode_float64, 1)}


def decode(type_name: str, data: bytes) -> Tuple[int, Tuple[float, ...]]:
    """Return (stamp_ns, fields) of one serialized message of a type in ``DECODERS``.

    Plain CDR is unpacked directly; any other encoding is deserialized by rclpy.

    Args:
        type_name: the message type, e.g. ``nav_msgs/msg/Odometry``.
        data: the serialized message.

    Raises:
        ValueError: the bytes are not a message of that type.
    """
    fast, _ = DECODERS[type_name]
    try:
        return fast(data)
    except KeyError:        # not plain CDR: let rclpy deserialize it
        pass
    except struct.error as exc:
        raise ValueError(f'truncated or malformed {type_name} message ({exc})') from None
    try:
        return _slow_fields(type_name, deserialize(bytes(data), type_name))
    except Exception as exc:  # noqa: BLE001 - rclpy raises plain exceptions here
        raise ValueError(f'cannot deserialize {type_name} ({exc})') from None


class _Sink:
    """Every decoded message of one topic, in compact arrays (stamps, log times, values).

    ``keep_logs`` False: no log times (topics aligned on another topic's stamps and dropped).
    """

    __slots__ = ('type', 'width', 'stamps', 'logs', 'values', 'bad', 'first_error')

    def __init__(self, type_name, keep_logs=True):
        self.type = type_name
        self.width = DECODERS[type_name][1]
        self.stamps = array('q')
        self.logs = array('q') if keep_logs else None
        self.values = array('d')
        self.bad = 0
        self.first_error = None

    def first_per_stamp(self):
        """Return (stamps, log times, values (n, width), duplicates), first message per stamp.

        When the stamps are strictly increasing (no re-sends) the arrays are views of the
        sink's own buffers: nothing is copied.
        """
        stamps = np.frombuffer(self.stamps, dtype=np.int64) if len(self.stamps) else \
            np.zeros(0, dtype=np.int64)
        logs = np.frombuffer(self.logs, dtype=np.int64) if self.logs else \
            np.zeros(len(stamps) if self.logs is not None else 0, dtype=np.int64)
        values = (np.frombuffer(self.values, dtype=float) if len(self.values) else
                  np.zeros(0)).reshape(len(stamps), self.width)
        if len(stamps) < 2 or bool(np.all(stamps[1:] > stamps[:-1])):
            return stamps, logs, values, 0
        unique, index = np.unique(stamps, return_index=True)
        logs = logs[index] if self.logs is not None else logs
        return unique, logs, values[index], len(stamps) - len(unique)


# --- results --------------------------------------------------------------------------------

class Series:
    """Samples per stamp: ``stamps_ns`` (int64), ``t`` (s), ``log_ns`` and arrays per field."""

    def __init__(self, stamps_ns: np.ndarray, t: np.ndarray, fields: Dict[str, np.ndarray],
                 log_ns: Optional[np.ndarray] = None) -> None:
        self.stamps_ns = stamps_ns
        self.t = t
        self.fields = fields
        self.log_ns = log_ns

    def __getattr__(self, name):
        try:
            return self.__dict__['fields'][name]
        except KeyError:
            raise AttributeError(name) from None

    def __len__(self):
        return len(self.stamps_ns)

    def last(self) -> Dict[str, float]:
        """Return {field: value} of the last sample."""
        return {k: float(v[-1]) for k, v in self.fields.items()}

    def arrays(self) -> List[np.ndarray]:
        """Return every array of the series."""
        out = [self.stamps_ns, self.t] + list(self.fields.values())
        return out + ([self.log_ns] if self.log_ns is not None else [])


def held_bytes(arrays: Iterable[np.ndarray]) -> int:
    """Return the memory held by ``arrays``: each underlying buffer once, with its capacity.

    Columns are views of one table per topic, whose buffer may be the decoder's array.array
    (with its spare capacity): ``sys.getsizeof`` of that, ``nbytes`` of a numpy owner.

    Args:
        arrays: numpy arrays (views or owners).

    Returns:
        Bytes.
    """
    seen = {}
    for a in arrays:
        root = a
        while isinstance(root, np.ndarray) and root.base is not None:
            root = root.base
        if isinstance(root, memoryview):     # np.frombuffer of an array.array
            root = root.obj
        if id(root) not in seen:
            seen[id(root)] = root.nbytes if isinstance(root, np.ndarray) else \
                sys.getsizeof(root)
    return sum(seen.values())


def find_scenario(bag_path: Union[str, Path]) -> Optional[Path]:
    """Return the run's scenario.yaml next to ``bag_path`` (a run directory's bag/), or None."""
    path = Path(bag_path)
    for candidate in (path.parent / 'scenario.yaml', path / 'scenario.yaml'):
        if candidate.is_file():
            return candidate
    return None


class RunData:
    """The series of one recorded run (see the module docstring)."""

    def __init__(self, bag_path: Union[str, Path], scenario: Optional['Scenario']) -> None:
        self.bag_path = Path(bag_path)
        self.scenario = scenario
        self.mode = None
        self.origin_ns = 0
        self.end_ns = None
        self.robots = {}           # name -> Series of odometry
        self.commands = {}         # name -> Series (a, beta)
        self.velocity_commands = {}  # name -> Series (v, omega) of cmd_vel, when recorded
        self.followers = {}        # name -> Series (e_l, e_psi, l, psi, l_d, psi_d, s_*, dhat_*,
        #                            a, beta)
        self.leaders_of = {}       # follower -> leader (None when unknown)
        self.disturbance_error = {}  # follower -> (ed_l, ed_psi) arrays, or None
        self.topic_counts = {}     # topic -> messages in the bag
        self.topic_types = {}
        self.duplicates = {}       # topic -> dropped re-sends
        self.min_distance_sim = None
        self.clock_end_ns = None
        self.truncated = None      # None, or why the bag is incomplete
        self.problems = []         # what could not be read or analysed

    # -- results --------------------------------------------------------------------------
    def metrics(self) -> Dict[str, Dict[str, Any]]:
        """Return the metrics of every follower: {follower: dict} (offline definitions)."""
        out = {}
        for name, s in self.followers.items():
            if not len(s):
                out[name] = None     # nothing recorded for this follower
                continue
            ed = self.disturbance_error.get(name)
            out[name] = follower_metrics(s.t, s.e_l, s.e_psi, s.a, s.beta,
                                         ed[0] if ed is not None else None,
                                         ed[1] if ed is not None else None)
        return out

    def min_distance(self) -> float:
        """Return the minimum distance between robot centres over the common stamps (m)."""
        names = list(self.robots)
        best = None
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                ra, rb = self.robots[a], self.robots[b]
                common, ia, ib = np.intersect1d(ra.stamps_ns, rb.stamps_ns,
                                                assume_unique=True, return_indices=True)
                if not len(common):
                    continue
                d = float(np.min(np.hypot(ra.x[ia] - rb.x[ib], ra.y[ia] - rb.y[ib])))
                best = d if best is None else min(best, d)
        return best

    def final_measurement(self, robot: str) -> RobotMeasurement:
        """Return the RobotMeasurement of the robot's last recorded odometry."""
        last = self.robots[robot].last()
        return RobotMeasurement.from_odom_fields(*(last[k] for k in ODOM_FIELDS))

    def nbytes(self) -> int:
        """Return the memory held by the series (the output of the analysis), see held_bytes."""
        arrays = [a for group in (self.robots, self.commands, self.followers)
                  for series in group.values() for a in series.arrays()]
        for ed in self.disturbance_error.values():
            if ed is not None:
                arrays += list(ed)
        return held_bytes(arrays)


# --- reading --------------------------------------------------------------------------------

def _robot_names(scenario, types):
    if scenario is not None:
        return list(scenario.robots)
    return sorted(t.split('/')[1] for t, ty in types.items()
                  if t.endswith('/odom') and t.count('/') == 2)


def _follower_names(scenario, types):
    if scenario is not None:
        return {f: scenario.robots[f].leader for f in scenario.followers}
    out = {}
    for topic in sorted(types):
        parts = topic.split('/')
        if len(parts) == 4 and parts[2:] == ['formation', 'error']:
            out[parts[1]] = None
    return out


def _type_installed(type_name):
    if not type_name:
        return False
    try:
        message_definition(type_name)
    except (LookupError, ValueError):
        return False
    return True


def _wanted_topics(run, robots, followers):
    """Return {topic: expected type} of the topics the series are made of."""
    wanted = {}
    for r in robots:
        wanted[f'/{r}/odom'] = ODOM_TYPE
        wanted[f'/{r}/cmd_accel'] = ACCEL_TYPE
        wanted[f'/{r}/cmd_vel'] = TWIST_TYPE
    for f in followers:
        for name in FORMATION_TOPICS:
            wanted[f'/{f}/formation/{name}'] = VECTOR_TYPE
    wanted[MIN_DISTANCE_TOPIC] = FLOAT64_TYPE
    wanted[MUJOCO_MIN_DISTANCE_TOPIC] = FLOAT64_TYPE
    if run.scenario is None:
        wanted['/clock'] = CLOCK_TYPE   # the end of a lockstep run without its scenario
    return wanted


def bag_problems(reader: Any) -> List[str]:
    """Return what an opened bag lacks: damaged files, a directory without metadata.yaml."""
    problems = list(reader.problems)
    if reader.path.is_dir() and reader.metadata is None:
        problems.append(f"'{reader.path}': no metadata.yaml (the rosbag2 bag information: "
                        'ROS distro, file list, message counts); the .mcap files '
                        f"{', '.join(f.name for f in reader.files)} were read without it")
    return problems


def load_run(bag_path: Union[str, Path], scenario: Union[None, str, Path, 'Scenario'] = None
             ) -> 'RunData':
    """Read a run's bag into time series.

    Args:
        bag_path: a rosbag2 directory or an .mcap file.
        scenario: a Scenario, a scenario file, or None (the run's scenario.yaml if found).

    Returns:
        The RunData; a damaged bag loads what can be read and says what could not in
        ``problems``.

    Raises:
        formation_control.bag.BagError: there is no readable bag at ``bag_path``.
    """
    from formation_control.formation.scenario import load_scenario
    if scenario is None:
        found = find_scenario(bag_path)
        scenario = load_scenario(found) if found is not None else None
    elif isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    run = RunData(bag_path, scenario)
    sinks = {}
    with open_bag(bag_path) as reader:
        for info in reader.topics():
            run.topic_counts[info.name] = info.count
            run.topic_types[info.name] = info.type
        robots = _robot_names(scenario, run.topic_types)
        followers = _follower_names(scenario, run.topic_types)
        run.leaders_of = followers
        for topic, type_name in run.topic_types.items():
            if not _type_installed(type_name):
                run.problems.append(
                    f"topic '{topic}': unknown message type "
                    f"'{type_name or '(no schema)'}' (not installed here): its "
                    f'{run.topic_counts[topic]} messages are not analysed')
        for topic, expected in _wanted_topics(run, robots, followers).items():
            found = run.topic_types.get(topic)
            if found is None:
                continue
            if found != expected:
                run.problems.append(f"topic '{topic}' has type '{found}', not '{expected}': "
                                    'it is not analysed')
                continue
            # formation topics other than the error are aligned on its stamps: no log times
            sinks[topic] = _Sink(expected, keep_logs=not topic.endswith(_ALIGNED))
        _read(reader, sinks)
        run.problems[:0] = bag_problems(reader)
        if reader.truncated:
            run.truncated = reader.truncation_reason or 'truncated'
    for topic, sink in sinks.items():
        if sink.bad:
            run.problems.append(f"topic '{topic}': {sink.bad} messages could not be decoded "
                                f'({sink.first_error})')
    _build(run, sinks, robots, followers)
    from formation_control.analysis.verdict import bag_problems as unsafe
    run.unsafe = unsafe(run)       # a diverged or colliding run (run_verdict)
    run.problems.extend(run.unsafe)
    return run


def _read(reader, sinks):
    """Stream the messages of the sinks' topics into them."""
    for topic, type_name, log_ns, data in reader.messages(list(sinks)):
        sink = sinks[topic]
        try:
            stamp, values = decode(sink.type, data)
        except ValueError as exc:
            sink.bad += 1
            if sink.first_error is None:
                sink.first_error = str(exc)
            continue
        sink.stamps.append(stamp)
        if sink.logs is not None:
            sink.logs.append(log_ns)
        sink.values.extend(values)


def _time_frame(run, first_odom_stamps):
    """Set run.mode, origin_ns and end_ns (samples with stamp − origin < end are kept)."""
    sc = run.scenario
    mode = sc.time_mode if sc is not None else ('lockstep' if run.clock_end_ns is not None
                                                else 'realtime')
    run.mode = mode
    if mode == 'lockstep':
        run.origin_ns = 0
        if sc is not None:
            run.end_ns = sc.steps * sc.period_ns
        else:
            run.end_ns = run.clock_end_ns
    else:
        run.origin_ns = min(first_odom_stamps) if first_odom_stamps else 0
        run.end_ns = int(round(sc.duration * 1e9)) if sc is not None else None


def _empty(width):
    return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, width)), 0)


def index_at(src_stamps: np.ndarray, stamps: np.ndarray,
             exact: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Return (row index, found mask) of each of ``stamps`` in the sorted ``src_stamps``.

    Args:
        src_stamps: the source's stamps (int64 ns), increasing.
        stamps: the stamps to look up (int64 ns).
        exact: find the row with that stamp (True) or the latest at or before it (False).
    """
    if not len(src_stamps):
        return np.zeros(len(stamps), dtype=np.intp), np.zeros(len(stamps), dtype=bool)
    if exact:
        idx = np.minimum(np.searchsorted(src_stamps, stamps), len(src_stamps) - 1)
        return idx, src_stamps[idx] == stamps
    idx = np.searchsorted(src_stamps, stamps, side='right') - 1
    return np.maximum(idx, 0), idx >= 0


def align(src_stamps: np.ndarray, src_values: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Return the rows of ``src_values`` at exactly ``stamps`` (NaN where there is none).

    ``src_stamps`` (int64 ns, increasing) are the stamps of the rows of ``src_values`` (n, k).
    When the source's stamps begin with exactly these (a lockstep bag's commands and
    formation topics have one stamp more, t_N) its values are returned as a view (no copy).

    Args:
        src_stamps: the source rows' stamps (int64 ns, increasing).
        src_values: the source rows, shape (n, k).
        stamps: the stamps wanted (int64 ns).

    Returns:
        An array of shape (len(stamps), k).
    """
    if len(src_stamps) >= len(stamps) and np.array_equal(src_stamps[:len(stamps)], stamps):
        return src_values[:len(stamps)]
    out = np.full((len(stamps), src_values.shape[1]), np.nan)
    idx, ok = index_at(src_stamps, stamps, exact=True)
    out[ok] = src_values[idx[ok]]
    return out


def _build(run, sinks, robots, followers):
    """Turn the sinks into the run's series (columns are views of one table per topic)."""
    tables = {}
    for topic, sink in sinks.items():
        stamps, logs, values, dup = sink.first_per_stamp()
        tables[topic] = (stamps, logs, values, dup)
        if dup:
            run.duplicates[topic] = dup
    if '/clock' in tables and len(tables['/clock'][0]):
        run.clock_end_ns = int(tables['/clock'][0][-1])
    for topic in (MIN_DISTANCE_TOPIC, MUJOCO_MIN_DISTANCE_TOPIC):
        if topic in sinks and len(sinks[topic].values):
            run.min_distance_sim = float(sinks[topic].values[-1])
    odom = {r: tables.get(f'/{r}/odom', _empty(7)) for r in robots}
    _time_frame(run, [int(o[0][0]) for o in odom.values() if len(o[0])])
    origin = run.origin_ns
    for r in robots:
        stamps, logs, values, _ = odom[r]
        fields = {n: values[:, i] for i, n in enumerate(ODOM_FIELDS)}
        fields['theta'] = np.arctan2(2.0 * fields['qw'] * fields['qz'],
                                     1.0 - 2.0 * fields['qz'] * fields['qz'])
        run.robots[r] = Series(stamps, (stamps - origin) / 1e9, fields, logs)
        stamps, logs, values, _ = tables.get(f'/{r}/cmd_accel', _empty(2))
        run.commands[r] = Series(stamps, (stamps - origin) / 1e9,
                                 {'a': values[:, 0], 'beta': values[:, 1]}, logs)
        if f'/{r}/cmd_vel' in tables:
            stamps, logs, values, _ = tables[f'/{r}/cmd_vel']
            run.velocity_commands[r] = Series(stamps, (stamps - origin) / 1e9,
                                              {'v': values[:, 0], 'omega': values[:, 1]},
                                              logs)
    for f, leader in followers.items():
        stamps, logs, _, _ = tables.get(f'/{f}/formation/error', _empty(2))
        if run.end_ns is not None:    # stamps increase: the kept ones are a prefix (views)
            kept = int(np.searchsorted(stamps - origin, run.end_ns, side='left'))
            stamps, logs = stamps[:kept], logs[:kept]
        fields = {}
        sources = {f'/{f}/formation/{name}': names for name, names in FORMATION_TOPICS.items()}
        sources[f'/{f}/cmd_accel'] = ('a', 'beta')
        for topic, names in sources.items():
            src = tables.get(topic, _empty(2))
            values = align(src[0], src[2], stamps)
            fields[names[0]], fields[names[1]] = values[:, 0], values[:, 1]
        run.followers[f] = Series(stamps, (stamps - origin) / 1e9, fields, logs)
        if not len(stamps):
            run.problems.append(f"follower '{f}': no formation/error messages: no metrics")
        run.disturbance_error[f] = _disturbance_error(run, f, leader, stamps, tables)


_BLOCK = 4096     # stamps per block of the NDOB error computation (bounds its index arrays)


def _disturbance_error(run, follower, leader, stamps, tables):
    """Return (ed_l, ed_psi) = d_ℓ − d̂ per stamp, or None without scenario or observer."""
    sc = run.scenario
    if sc is None or leader is None:
        return None
    from formation_control.formation.closed_loop import build_robot, lumped_disturbance
    from formation_control.controllers import CONTROLLERS
    if not CONTROLLERS[sc.robots[follower].controller].uses_observer:
        return None
    robot_k, robot_i = build_robot(sc, follower), build_robot(sc, leader)
    exact = run.mode == 'lockstep'
    empty2, empty7 = _empty(2), _empty(7)
    sources = [(tables.get(f'/{follower}/odom', empty7), True),
               (tables.get(f'/{leader}/odom', empty7), exact),
               (tables.get(f'/{follower}/cmd_accel', empty2), True),
               (tables.get(f'/{leader}/cmd_accel', empty2), exact),
               (tables.get(f'/{follower}/formation/disturbance_estimate', empty2), True)]
    ed = np.full((len(stamps), 2), np.nan)
    for start in range(0, len(stamps), _BLOCK):   # index arrays of one block at a time
        block = stamps[start:start + _BLOCK]
        found = np.ones(len(block), dtype=bool)
        rows = []
        for table, exact_match in sources:
            idx, ok = index_at(table[0], block, exact_match)
            rows.append((table[2], idx))
            found &= ok
        for n in np.flatnonzero(found):
            fk, fi, uk, ui, dh = (values[idx[n]].tolist() for values, idx in rows)
            fs = FormationState(RobotMeasurement.from_odom_fields(*fi),
                                RobotMeasurement.from_odom_fields(*fk), sc.robot_radius)
            t = (int(block[n]) - run.origin_ns) / 1e9
            d1, d2 = lumped_disturbance(fs, tuple(uk), tuple(ui), robot_k, robot_i, t)
            ed[start + n] = (d1 - dh[0], d2 - dh[1])
    return ed[:, 0], ed[:, 1]


# --- the table --------------------------------------------------------------------------

COLUMNS = (('settling 2 % (s)', 'settling_time_2pct', 1.0, 'not settled'),
           ('settling 5 % (s)', 'settling_time_5pct', 1.0, 'not settled'),
           ('RMS e_l (mm)', 'rms_l', 1e3, '—'), ('RMS e_ψ (mrad)', 'rms_psi', 1e3, '—'),
           ('max e_l (mm)', 'max_l', 1e3, '—'), ('max e_ψ (mrad)', 'max_psi', 1e3, '—'),
           ('TV a (m/s²/s)', 'tv_a', 1.0, '—'), ('TV β (rad/s²/s)', 'tv_beta', 1.0, '—'),
           ('peak a (m/s²)', 'peak_a', 1.0, '—'), ('peak β (rad/s²)', 'peak_beta', 1.0, '—'),
           ('NDOB e_d(0)', 'ndob_error_0', 1.0, '—'),
           ('NDOB e_d RMS', 'ndob_error_rms', 1.0, '—'))
assert tuple(c[1] for c in COLUMNS) == METRIC_KEYS


def format_table(metrics: Dict[str, Dict[str, Any]]) -> str:
    """Return the metrics as a plain text table: one row per metric, one column per follower."""
    followers = list(metrics)
    rows = [['metric'] + followers]
    for label, key, scale, none in COLUMNS:
        rows.append([label] + [format_metric(metrics[f][key], scale, none) if metrics[f] else
                               'no data' for f in followers])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, row in enumerate(rows):
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])]
        lines.append('  '.join(cells).rstrip())
        if j == 0:
            lines.append('  '.join('-' * w for w in widths))
    return '\n'.join(lines)
