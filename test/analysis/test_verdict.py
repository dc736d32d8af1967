"""The run verdict (analysis/verdict.py) on real bags and real exit reports.

Issue 11, "the summary tells the truth": robots closer than their bodies allow, and a follower
that braked for a large share of its steps, make the run unsafe (exit 3, doc/exit_codes.md);
several runs of one controller are labelled by their run (scenario, mode, time) in a report
(figures.run_labels, which the report and the figures use).
The bags are the offline loop written by the real bag writer (analysis/offline_bag); the
exit reports go through the real writer and reader (ros/exit_report).
"""

import math

import numpy as np

from formation_control.analysis import offline_bag, verdict
from formation_control.analysis.figures import run_labels
from formation_control.analysis.runs import load_run
from formation_control.core import limits
from formation_control.formation import closed_loop
from formation_control.ros import exit_report
from support.analyze import cli
from support.paths import PAPER

DURATION = 1.0     # s


def _scenario(tmp_path, old, new):
    text = PAPER.read_text()
    assert old in text, old
    path = tmp_path / 'scenario.yaml'
    path.write_text(text.replace(old, new, 1))
    return path


def test_robots_closer_than_their_bodies_make_formation_analyze_exit_3(tmp_path):
    # robot3 started 1 cm from robot2 (l 0.51 m against 0.5 m at the same bearing): the
    # bodies (0.03 m radius each) overlap from the first sample
    path = _scenario(tmp_path, 'initial: {l: 0.707, psi: 3*pi/4',
                     'initial: {l: 0.51, psi: 3.2*pi/4')
    scenario, bag, _ = offline_bag.write_offline_bag(tmp_path / 'run', path, duration=DURATION)
    # independent: the offline loop's own trajectories, the body radius of the defaults
    sim = closed_loop.simulate(scenario)
    d = np.hypot(*(sim.states['robot2'][:, :2] - sim.states['robot3'][:, :2]).T)
    allowed = 2 * limits.RobotLimits().body_radius
    assert float(d.min()) < allowed      # the scenario does bring the bodies together
    code, _, err = cli('metrics', bag)      # the real command line, in a process of its own
    assert code == 3, err
    line = next(x for x in err.splitlines() if 'collided' in x)
    assert 'unsafe run: robot2 and robot3 collided' in line, err
    assert f'closer than their bodies allow ({allowed:.4f} m)' in line
    reported = float(line.split('collided: ')[1].split(' m apart')[0])
    assert reported < allowed and math.isclose(reported, float(d.min()), abs_tol=0.01)
    # the paper's own scenario, the same length: bodies apart, no verdict
    _, good, _ = offline_bag.write_offline_bag(tmp_path / 'good', PAPER, duration=DURATION)
    assert verdict.bag_problems(load_run(good)) == []


def test_a_follower_braking_for_more_than_a_fifth_of_its_commands_is_unsafe(tmp_path):
    path = tmp_path / exit_report.FILE_NAME
    # robot2: 79 steps + 21 braking commands (21 % > 20 %); robot3: 80 + 20 (exactly 20 %)
    # besides 50 of start-up wait and 30 after its odometry ended (both left out);
    # robot4 respawned: 90 + 5 and 10 + 20 + 7 of start-up, 25 of 125 = 20 %, not more
    for node, steps, brakes, waiting, ended in [('/robot2/follower_controller', 79, 21, 0, 0),
                                                ('/robot3/follower_controller', 80, 100, 50, 30),
                                                ('/robot4/follower_controller', 90, 5, 0, 0),
                                                ('/robot4/follower_controller', 10, 27, 7, 0)]:
        exit_report.write({'node': node, 'role': 'follower', 'pid': 1, 'steps': steps,
                           'braking_commands': brakes, 'braking_before_first_step': waiting,
                           'braking_after_odometry_ended': ended}, path)
    problems = verdict.report_problems(exit_report.read(path))
    assert problems == ['robot2: the follower braked for 21 of its 100 commands while '
                        'controlling (21 % > 20 %)']
    assert all(verdict.is_unsafe_line(p) for p in problems)
    # a third process of robot4 with 1 step and 2 braking commands after it tips it over
    # (27 of 128 = 21 %)
    exit_report.write({'node': '/robot4/follower_controller', 'role': 'follower', 'pid': 2,
                       'steps': 1, 'braking_commands': 2, 'braking_before_first_step': 0},
                      path)
    assert [p.split(':')[0] for p in verdict.report_problems(exit_report.read(path))] == \
        ['robot2', 'robot4']


def test_runs_of_one_controller_are_labelled_by_scenario_mode_and_time(tmp_path):
    names = ['paper_circle-lockstep-20261218-021500', 'paper_circle-realtime-20261218-021700']
    runs = []
    for name in names:
        _, bag, _ = offline_bag.write_offline_bag(tmp_path / name, PAPER, duration=0.5)
        runs.append(load_run(bag))
    labels = run_labels(runs)
    assert len(set(labels)) == 2 and '#' not in ''.join(labels), labels
    for label, name in zip(labels, names):
        assert label.startswith('dit_smc_ndob') and name in label, (label, name)
