"""Structured exit reports: one JSON object per node, written once at its exit.

Every node of a run (simulator, leader, followers, recorder) appends one line to the file
named by the environment variable ``FORMATION_CONTROL_EXIT_REPORTS`` when it exits; the
orchestrator sets it to ``<run>/logs/exit_reports.jsonl``. The tools that need a node's
figures (formation-run's summary, the benchmark, the load test) read these objects instead
of parsing the human exit log line, whose wording is free to change.

Keys every report has: ``node`` (fully qualified name), ``role`` (``simulator``,
``leader``, ``follower``, ``recorder``), ``pid``. Then, as the role has them: ``steps``,
``braking_commands`` (with ``braking_before_first_step``, the start-up wait for odometry,
and ``braking_after_odometry_ended``, the stale-odometry brakes after the last step),
``coasting_commands`` (realtime: a = β = 0 sent on a missed step),
``odometry_refused`` (leader, follower: stamps ahead, implausible
odometry), ``saturated_steps``, the simulator's ``mode``, ``missed_steps``, ``resends``,
``stalls``, ``min_distance_m``, ``clipped_commands``, ``speed_clips`` and ``robot_faults``
([{"robot", "t", "reason"}]), ``taken_at_shutdown`` (recorder), ``cpu_per_step_us``,
``cpu_per_message_us``, ``published`` and ``recorded`` ({topic: messages}), timing
percentiles in seconds (``period_s``: {"p50", "p99", "max", "count"}, ``period_error_s``:
{"p50", "p99", "max"}, ``latency_s``: {"p50", "p99", "count"}) and ``timer_rate_hz``
(realtime follower).
"""

import json
import math
import os
from pathlib import Path

ENV_VAR = 'FORMATION_CONTROL_EXIT_REPORTS'
FILE_NAME = 'exit_reports.jsonl'


def _plain(value):
    """Return ``value`` with non-finite floats as None (JSON has no NaN or Infinity)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def write(report, path=None):
    """Append ``report`` as one JSON line to ``path`` (default: the environment variable).

    One ``write`` call on an ``O_APPEND`` descriptor, so the reports of the nodes that share a
    file (several processes, or several nodes in one process) never interleave.

    Args:
        report: the node's figures (JSON-serialisable; non-finite floats become null).
        path: the file; None reads the environment variable.

    Returns:
        True when written, False when no file is configured or it cannot be written (a
        report must never fail a node's exit).
    """
    path = path or os.environ.get(ENV_VAR)
    if not path:
        return False
    line = (json.dumps(_plain(dict(report, pid=os.getpid())), sort_keys=True) + '\n').encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
        finally:
            os.close(fd)
    except OSError:
        return False
    return True


def read(path):
    """Return the reports in ``path`` (a file, or a run's ``logs`` directory holding one).

    A missing file gives []; a line that is not a JSON object (a node killed while writing)
    is skipped.
    """
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    try:
        lines = path.read_text(encoding='utf-8', errors='replace').splitlines()
    except OSError:
        return []
    reports = []
    for line in lines:
        try:
            report = json.loads(line)
        except ValueError:
            continue
        if isinstance(report, dict) and 'node' in report:
            reports.append(report)
    return reports


def latest_by_node(reports):
    """Return {node: its last report} (a respawned node reports once per process)."""
    return {r['node']: r for r in reports}


def published_counts(reports):
    """Return {topic: messages published} summed over every publishing node's reports.

    Each process of a respawned node reports what it published itself, so the sum over
    all of its reports is what a recorder of the whole run must hold.
    """
    counts = {}
    for report in reports:
        for topic, n in (report.get('published') or {}).items():
            counts[topic] = counts.get(topic, 0) + int(n)
    return counts


def of_role(reports, role):
    """Return the reports of ``role`` in file order."""
    return [r for r in reports if r.get('role') == role]
