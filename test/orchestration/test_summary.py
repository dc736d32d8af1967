"""formation-run's summary: steps that did not run are counted per cause (issue 11 item 5).

* steps_not_run splits a follower's missing lockstep steps: the ones the simulator never
  reached (interrupted), the follower's braking commands (braked), the rest (stalled: the
  simulator stepped without the follower's answer); the three sum to the steps missing.
* lockstep_gaps reads those figures from the nodes' real exit-report lines (written and read
  back with formation_control.ros.exit_report) and says "messages lost" only when the bag
  holds fewer messages than the follower published.
"""

from types import SimpleNamespace

import numpy as np

from formation_control.orchestration import summary
from formation_control.ros import exit_report


def test_steps_not_run_splits_the_missing_steps_by_cause():
    # 3000 expected; the run stopped after 1200 simulator steps (1800 never reached); of
    # those 1200 the follower braked on 40 and recorded 1155 controller steps: 5 stalled
    causes = summary.steps_not_run(3000 - 1155, 3000, 1200, 40)
    assert causes == {'interrupted': 1800, 'braked': 40, 'stalled': 5}
    # a complete run whose follower braked on 7 steps and missed 2 more
    assert summary.steps_not_run(9, 3000, 3000, 7) == dict(interrupted=0, braked=7, stalled=2)
    # the counts never exceed the steps missing (more braking commands than gaps: the
    # follower also braked on a resent step it had answered)
    assert summary.steps_not_run(3, 3000, 3000, 10) == dict(interrupted=0, braked=3, stalled=0)
    # no simulator report: nothing is called interrupted
    assert summary.steps_not_run(4, 3000, None, 0) == dict(interrupted=0, braked=0, stalled=4)


def _run(steps_recorded, topic_counts):
    n = steps_recorded
    series = SimpleNamespace(t=np.arange(n) * 0.01,
                             **{key: np.zeros(n) for key in summary.SERIES_KEYS})
    return SimpleNamespace(followers={'robot2': series}, topic_counts=topic_counts)


def _reports(tmp_path, sim_steps, braking, published):
    path = tmp_path / exit_report.FILE_NAME
    exit_report.write({'node': '/unicycle_sim', 'role': 'simulator', 'steps': sim_steps,
                       'published': {'/robot2/odom': sim_steps + 1}}, path)
    exit_report.write({'node': '/robot2/follower_controller', 'role': 'follower',
                       'steps': published, 'braking_commands': braking,
                       'published': {'/robot2/cmd_accel': published + braking,
                                     '/robot2/formation/error': published}}, path)
    return exit_report.read(tmp_path)


def test_lockstep_gaps_names_each_cause_from_the_exit_reports(tmp_path):
    sc = SimpleNamespace(steps=3000)
    # interrupted at step 1200; 30 of those the follower braked on; 1170 controller steps
    reports = _reports(tmp_path, 1200, 30, 1170)
    published = exit_report.published_counts(reports)
    run = _run(1170, {'/robot2/odom': 1201, '/robot2/cmd_accel': 1200,
                      '/robot2/formation/error': 1170})
    problems, notes = summary.lockstep_gaps(run, sc, published=published, reports=reports)
    assert problems == []
    assert notes == ['robot2: 1830 of the 3000 control steps did not run (1800 interrupted, '
                     '30 braked); every message published is in the bag']


def test_lockstep_gaps_calls_a_gap_lost_only_when_the_bag_holds_less(tmp_path):
    sc = SimpleNamespace(steps=3000)
    reports = _reports(tmp_path, 3000, 0, 3000)
    published = exit_report.published_counts(reports)
    run = _run(2990, {'/robot2/odom': 3001, '/robot2/cmd_accel': 3000,
                      '/robot2/formation/error': 2990})
    problems, notes = summary.lockstep_gaps(run, sc, published=published, reports=reports)
    assert notes == []
    assert problems == ['the bag lacks data of 10 of the 3000 control steps of robot2 '
                        '(messages lost between the nodes and the recorder)']
