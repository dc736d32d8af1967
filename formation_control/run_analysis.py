"""A recorded run's bag → per-follower time series → the formation metrics.

``load_run(bag, scenario=None)`` reads a bag written by the recorder (formation_control.bag)
and returns a ``RunData`` holding

* per robot its odometry (one sample per stamp: x, y, q_z, q_w, v, v_lat, ω and θ),
* per robot its cmd_accel (a, β) per stamp,
* per follower the series at each control stamp t_n < duration: e_l, e_ψ (formation/error),
  l, ψ (formation/measured), s (formation/sliding), d̂ (formation/disturbance_estimate), the
  follower's command (a, β) and, with the scenario and an observer, the NDOB estimation
  error e_d = d_ℓ − d̂.

Re-sent duplicates (the same stamp published twice, e.g. after a lockstep re-send) are
dropped: the first message of each stamp is kept. Times: t = (stamp_ns − origin_ns) / 1e9 with
origin 0 in lockstep (so t_n = n·T_ns / 1e9 exactly as in the offline loop) and the first
odometry stamp in realtime.

The true lumped disturbance d_ℓ is computed exactly as formation_control.closed_loop does:
``lumped_disturbance`` with the FormationState of the recorded odometry (built through
``RobotMeasurement.from_odom_fields``), the recorded commands of the follower and its leader,
and the robots' Δ and π rebuilt by ``closed_loop.build_robot`` from the scenario. In realtime
the leader's odometry and command are the latest ones at or before the follower's stamp, so
e_d there is an approximation.

``metrics()`` applies formation_control.metrics.follower_metrics, the offline definitions.
The scenario is the run's ``scenario.yaml`` next to the bag when not given.
"""

import bisect
from pathlib import Path

import numpy as np

from formation_control.bag import deserialize, open_bag
from formation_control.geometry import FormationState, RobotMeasurement
from formation_control.metrics import follower_metrics, format_metric, METRIC_KEYS

ODOM_TYPE = 'nav_msgs/msg/Odometry'
ACCEL_TYPE = 'geometry_msgs/msg/AccelStamped'
VECTOR_TYPE = 'geometry_msgs/msg/Vector3Stamped'
ODOM_FIELDS = ('x', 'y', 'qz', 'qw', 'v', 'v_lat', 'omega')
FORMATION_TOPICS = {'error': ('e_l', 'e_psi'), 'measured': ('l', 'psi'),
                    'sliding': ('s_l', 's_psi'), 'disturbance_estimate': ('dhat_l', 'dhat_psi')}


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Series:
    """Samples per stamp: ``stamps_ns`` (int64), ``t`` (s) and one float array per field."""

    def __init__(self, stamps_ns, t, fields):
        self.stamps_ns = stamps_ns
        self.t = t
        self.fields = fields

    def __getattr__(self, name):
        try:
            return self.__dict__['fields'][name]
        except KeyError:
            raise AttributeError(name) from None

    def __len__(self):
        return len(self.stamps_ns)

    def last(self):
        """Return {field: value} of the last sample."""
        return {k: float(v[-1]) for k, v in self.fields.items()}


def find_scenario(bag_path):
    """Return the run's scenario.yaml next to ``bag_path`` (a run directory's bag/), or None."""
    path = Path(bag_path)
    for candidate in (path.parent / 'scenario.yaml', path / 'scenario.yaml'):
        if candidate.is_file():
            return candidate
    return None


class _Collector:
    """First message per (topic, stamp), decoded to the few fields needed."""

    def __init__(self):
        self.data = {}      # topic -> {stamp: tuple}

    def add(self, topic, stamp, values):
        per = self.data.setdefault(topic, {})
        if stamp not in per:
            per[stamp] = values
            return True
        return False


def _decode(type_name, raw):
    msg = deserialize(raw, type_name)
    if type_name == ODOM_TYPE:
        p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
        return _stamp(msg), (p.x, p.y, q.z, q.w, tw.linear.x, tw.linear.y, tw.angular.z)
    if type_name == ACCEL_TYPE:
        return _stamp(msg), (msg.accel.linear.x, msg.accel.angular.z)
    if type_name == VECTOR_TYPE:
        return _stamp(msg), (msg.vector.x, msg.vector.y)
    return None


class RunData:
    """The series of one recorded run (see the module docstring)."""

    def __init__(self, bag_path, scenario):
        self.bag_path = Path(bag_path)
        self.scenario = scenario
        self.mode = None
        self.origin_ns = 0
        self.end_ns = None
        self.robots = {}           # name -> Series of odometry
        self.commands = {}         # name -> Series (a, beta)
        self.followers = {}        # name -> Series (e_l, e_psi, l, psi, s_*, dhat_*, a, beta)
        self.disturbance_error = {}  # follower -> (ed_l, ed_psi) arrays, or None
        self.topic_counts = {}     # topic -> messages in the bag
        self.topic_types = {}
        self.duplicates = {}       # topic -> dropped re-sends
        self.min_distance_sim = None
        self.clock_end_ns = None
        self.truncated = None      # None, or why the bag is incomplete

    # -- results --------------------------------------------------------------------------
    def metrics(self):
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

    def min_distance(self):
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

    def final_measurement(self, robot):
        """Return the RobotMeasurement of the robot's last recorded odometry."""
        last = self.robots[robot].last()
        return RobotMeasurement.from_odom_fields(*(last[k] for k in ODOM_FIELDS))


def load_run(bag_path, scenario=None):
    """Read a run's bag; ``scenario`` is a Scenario, a path, or None (scenario.yaml if found)."""
    from formation_control.scenario import load_scenario
    if scenario is None:
        found = find_scenario(bag_path)
        scenario = load_scenario(found) if found is not None else None
    elif isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    run = RunData(bag_path, scenario)
    collector = _Collector()
    with open_bag(bag_path) as reader:
        if reader.truncated:
            run.truncated = reader.truncation_reason or 'truncated'
        for info in reader.topics():
            run.topic_counts[info.name] = info.count
            run.topic_types[info.name] = info.type
        # only what the series need (formation/desired is not used; /clock only gives the
        # end of a lockstep run without its scenario)
        wanted = [name for name, type_name in run.topic_types.items()
                  if (type_name in (ODOM_TYPE, ACCEL_TYPE, VECTOR_TYPE)
                      and not name.endswith('/formation/desired'))
                  or name == '/unicycle_sim/min_distance'
                  or (name == '/clock' and scenario is None)]
        for topic, type_name, _, raw in reader.messages(wanted):
            if topic == '/clock':
                msg = deserialize(raw, type_name)
                stamp = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
                run.clock_end_ns = max(stamp, run.clock_end_ns or 0)
                continue
            if topic == '/unicycle_sim/min_distance':
                run.min_distance_sim = float(deserialize(raw, type_name).data)
                continue
            decoded = _decode(type_name, raw)
            if decoded is None:
                continue
            if not collector.add(topic, *decoded):
                run.duplicates[topic] = run.duplicates.get(topic, 0) + 1
    _build(run, collector.data)
    return run


def _time_frame(run, odom):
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
        stamps = [min(per) for per in odom.values() if per]
        run.origin_ns = min(stamps) if stamps else 0
        run.end_ns = int(round(sc.duration * 1e9)) if sc is not None else None


def _series(per_stamp, names, origin_ns, end_ns=None):
    stamps = sorted(s for s in per_stamp if end_ns is None or s - origin_ns < end_ns)
    arr = np.array([per_stamp[s] for s in stamps], dtype=float).reshape(len(stamps), len(names))
    stamps_ns = np.array(stamps, dtype=np.int64)
    t = np.array([(s - origin_ns) / 1e9 for s in stamps], dtype=float)
    return Series(stamps_ns, t, {n: arr[:, i].copy() for i, n in enumerate(names)})


def _robot_names(run, data):
    if run.scenario is not None:
        return list(run.scenario.robots)
    return sorted(t.split('/')[1] for t, ty in run.topic_types.items()
                  if ty == ODOM_TYPE and t.endswith('/odom') and t.count('/') == 2)


def _follower_names(run):
    if run.scenario is not None:
        return {f: run.scenario.robots[f].leader for f in run.scenario.followers}
    out = {}
    for topic in run.topic_types:
        parts = topic.split('/')
        if len(parts) == 4 and parts[2:] == ['formation', 'error']:
            out[parts[1]] = None
    return out


def _build(run, data):
    robots = _robot_names(run, data)
    odom = {r: data.get(f'/{r}/odom', {}) for r in robots}
    _time_frame(run, odom)
    for r in robots:
        run.robots[r] = _series(odom[r], ODOM_FIELDS, run.origin_ns)
        s = run.robots[r]
        s.fields['theta'] = np.arctan2(2.0 * s.qw * s.qz, 1.0 - 2.0 * s.qz * s.qz) \
            if len(s) else np.zeros(0)
        run.commands[r] = _series(data.get(f'/{r}/cmd_accel', {}), ('a', 'beta'),
                                  run.origin_ns)
    for f, leader in _follower_names(run).items():
        error = data.get(f'/{f}/formation/error', {})
        stamps = sorted(s for s in error if run.end_ns is None
                        or s - run.origin_ns < run.end_ns)
        fields = {}
        sources = dict(FORMATION_TOPICS, cmd_accel=('a', 'beta'))
        for topic, names in sources.items():
            per = data.get(f'/{f}/{topic}' if topic == 'cmd_accel'
                           else f'/{f}/formation/{topic}', {})
            nan = (float('nan'),) * 2
            values = np.array([per.get(s, nan) for s in stamps], dtype=float).reshape(-1, 2)
            fields[names[0]], fields[names[1]] = values[:, 0].copy(), values[:, 1].copy()
        t = np.array([(s - run.origin_ns) / 1e9 for s in stamps], dtype=float)
        run.followers[f] = Series(np.array(stamps, dtype=np.int64), t, fields)
        run.disturbance_error[f] = _disturbance_error(run, f, leader, stamps, data)


def _at_or_before(per_stamp, sorted_stamps, stamp, exact):
    if stamp in per_stamp:
        return per_stamp[stamp]
    if exact:
        return None
    i = bisect.bisect_right(sorted_stamps, stamp)
    return per_stamp[sorted_stamps[i - 1]] if i else None


def _disturbance_error(run, follower, leader, stamps, data):
    """Return (ed_l, ed_psi) = d_ℓ − d̂ per stamp, or None without scenario or observer."""
    sc = run.scenario
    if sc is None or leader is None:
        return None
    from formation_control.closed_loop import build_robot, lumped_disturbance
    from formation_control.controllers import CONTROLLERS
    if not CONTROLLERS[sc.robots[follower].controller].uses_observer:
        return None
    robot_k, robot_i = build_robot(sc, follower), build_robot(sc, leader)
    exact = run.mode == 'lockstep'
    odom_k, odom_i = data.get(f'/{follower}/odom', {}), data.get(f'/{leader}/odom', {})
    cmd_k, cmd_i = data.get(f'/{follower}/cmd_accel', {}), data.get(f'/{leader}/cmd_accel', {})
    dhat = data.get(f'/{follower}/formation/disturbance_estimate', {})
    sorted_i = sorted(odom_i)
    sorted_cmd_i = sorted(cmd_i)
    ed = np.full((len(stamps), 2), np.nan)
    for n, stamp in enumerate(stamps):
        fk = odom_k.get(stamp)
        fi = _at_or_before(odom_i, sorted_i, stamp, exact)
        uk = cmd_k.get(stamp)
        ui = _at_or_before(cmd_i, sorted_cmd_i, stamp, exact)
        dh = dhat.get(stamp)
        if fk is None or fi is None or uk is None or ui is None or dh is None:
            continue
        fs = FormationState(RobotMeasurement.from_odom_fields(*fi),
                            RobotMeasurement.from_odom_fields(*fk), sc.robot_radius)
        t = (stamp - run.origin_ns) / 1e9
        d1, d2 = lumped_disturbance(fs, uk, ui, robot_k, robot_i, t)
        ed[n] = (d1 - dh[0], d2 - dh[1])
    return ed[:, 0].copy(), ed[:, 1].copy()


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


def format_table(metrics):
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
