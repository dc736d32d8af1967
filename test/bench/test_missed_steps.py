"""bench/missed_steps: the fault-injected offline loop, checked against closed_loop.simulate."""

import subprocess
import sys

import numpy as np

from formation_control.bench import missed_steps
from formation_control.formation.closed_loop import simulate
from formation_control.formation.scenario import load_scenario

from support.paths import ROOT

PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'


def test_without_faults_it_is_the_offline_closed_loop():
    sc = load_scenario(PAPER)
    sc.duration = 2.0
    reference = simulate(sc)
    for policy in missed_steps.POLICIES:
        r = missed_steps.run(sc, policy, seed=1, stall=0.0, p_stale=0.0, p_gap=0.0)
        for name in sc.followers:
            assert np.array_equal(np.asarray(r['e_l'][name]),
                                  reference.followers[name]['e_l']), (policy, name)


def test_faults_are_injected_and_the_policies_differ():
    # the faults change the run (a stall every 8-18 s from 5 s on, gaps, stale pairs), and
    # in a gap the two policies send different commands: the runs part
    sc = load_scenario(PAPER)
    clean = missed_steps.run(sc, 'coast', seed=3, stall=0.0, p_stale=0.0, p_gap=0.0,
                             duration=15.0)
    runs = {p: missed_steps.run(sc, p, seed=3, duration=15.0) for p in missed_steps.POLICIES}
    for name in sc.followers:
        assert len(runs['coast']['e_l'][name]) < len(clean['e_l'][name])   # steps missed
        assert runs['coast']['max_e_l'][name] != runs['resend']['max_e_l'][name]
        assert runs['coast']['max_e_l'][name] > clean['max_e_l'][name]


def test_the_command_line_prints_a_line_per_policy_and_seed_and_refuses_a_bad_file(tmp_path):
    cmd = [sys.executable, '-m', 'formation_control.bench.missed_steps']
    ok = subprocess.run(cmd + [str(PAPER), '--duration', '6', '--seeds', '1', '2'],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    lines = ok.stdout.splitlines()
    assert [line.split()[0] for line in lines] == ['resend', 'resend', 'coast', 'coast']
    assert all('closest approach' in line for line in lines)
    bad = subprocess.run(cmd + [str(tmp_path / 'missing.yaml')], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and 'missing.yaml' in bad.stderr
    assert 'Traceback' not in bad.stderr
