"""The leader node's input checks (ros.robot_node.RobotNode, shared with the follower).

A realtime leader_trajectory runs as its own process and the test plays the simulator, as in
test/system/test_realtime_safety.py for the follower: odometry stamped 10^6 s ahead of the
node's clock and finite but absurd odometry (x = 1e300, driving backwards) are refused, the
leader brakes from the last measurement it trusted (so the brake decelerates the real robot),
the forged stamp never becomes "the last stamp" (the law steps again on the next real message)
and the exit report counts the refusals.
"""

import pytest

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')

from formation_control.ros import exit_report  # noqa: E402
from formation_control.plants.unicycle import odom_fields  # noqa: E402

from support.faults import drive_phases, start_realtime_leader  # noqa: E402
from support.nodes import LEADER, NS, start_pair  # noqa: E402

FORGED = 5          # messages stamped 10^6 s ahead, each after a real one


def test_leader_refuses_forged_stamps_and_absurd_odometry(nodes, ros_factory, domain_id,
                                                          tmp_path, monkeypatch):
    reports = tmp_path / 'exit_reports.jsonl'
    monkeypatch.setenv(exit_report.ENV_VAR, str(reports))
    ros = ros_factory(domain_id)
    proc, lead, seen = start_realtime_leader(nodes, ros, domain_id)
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)            # driving forward: v = 0.2 m/s, omega = 0.1 rad/s
    assert ok[4] > 0.0
    # absurd: x = 1e300 and driving backwards (plausible on its own): braking on it would give
    # a > 0; braking from the trusted measurement gives (-2 v, -2 omega) of the real one
    absurd = (1e300,) + ok[1:4] + (-1.0, 0.0, 0.0)
    trusted_brake = (-2.0 * ok[4], -2.0 * ok[6])
    forged = []

    def send(now, kind):
        lead.publish(now, fields=absurd if kind == 'absurd' else ok)
        if kind == 'forged' and len(forged) < FORGED:
            # after the real one, so that it is the newest message when the timer runs
            forged.append(now)
            lead.publish(now + 10 ** 6 * NS, fields=ok)
    phases = [('good', 1.0, 100, 'good'), ('forged', 1.0, 100, 'forged'),
              ('absurd', 0.8, 100, 'absurd'), ('good again', 1.0, 100, 'good')]
    spans = drive_phases(ros, phases, send)
    assert len(forged) == FORGED
    period = LEADER['control_period']
    for name, start, end, _ in spans:
        commands = seen.between(start + 0.15, end)[0]     # 0.15 s: messages in flight
        steps = [c for c in commands if (c[1], c[2]) != trusted_brake]
        span = end - start - 0.15
        print(f'{name:12s}: {len(commands) / span:5.0f} commands/s, {len(steps) / span:5.0f} '
              f'law steps/s')
        assert len(commands) >= 0.5 * span / period, name    # it keeps commanding
        if name == 'absurd':
            # every command brakes from the trusted +0.2 m/s: a < 0, never a = +2 from -1 m/s
            assert steps == [], (name, steps[:5])
        else:
            # the forged stamp never became "the last stamp": the law steps on real messages
            assert len(steps) >= 0.5 * span / period, name
    assert proc.stop() == 0
    out = proc.output()
    assert 'ahead of this node' in out and 'implausible odometry' in out, out
    assert 'Traceback' not in out
    report, = [r for r in exit_report.read(reports) if r['role'] == 'leader']
    absurd_span = spans[2][2] - spans[2][1]
    # each forged message, and each absurd one a control step saw (at least half of them)
    assert report['odometry_refused'] >= FORGED + 0.5 * absurd_span / period, report
    assert report['braking_commands'] >= 0.5 * absurd_span / period, report
