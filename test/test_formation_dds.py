"""Beyond the paper, through DDS: a formation change in a 5-robot leader tree, in lockstep.

The wedge5 scenario (column to wedge at t = 10 s along minimum-jerk references, robot4 and
robot5 following followers, the smooth DIT-SMC + NDOB) run by formation-run must give the same
metrics as the offline loop of the same scenario, exactly as the paper scenario does.
"""

import copy
import json
from pathlib import Path

import pytest

from formation_control import closed_loop
from formation_control.metrics import METRIC_KEYS
from formation_control.scenario import load_scenario

pytest.importorskip('rclpy', reason='the DDS tests need rclpy')

from test_orchestrator import assert_nothing_left, Orchestrator  # noqa: E402

WEDGE = Path(__file__).resolve().parents[1] / 'config' / 'scenarios' / 'wedge5.yaml'
DURATION = 14.0   # the change at 10 s and its 3 s transition


def test_wedge_formation_change_through_dds_equals_offline(tmp_path):
    out_dir = tmp_path / 'runs'
    orch = Orchestrator([WEDGE, '--duration', DURATION, '--domain-id', 108, '--quiet'], out_dir)
    try:
        code, out, err = orch.wait(timeout=400)
    finally:
        orch.kill()
    assert code == 0, f'{out}\n{err}'
    dds = json.loads((orch.run_dir() / 'metrics.json').read_text())['metrics']
    sc = copy.deepcopy(load_scenario(WEDGE))
    sc.duration = DURATION
    offline = closed_loop.simulate(sc)
    expected = offline.metrics()
    assert set(dds) == set(expected) == {'robot2', 'robot3', 'robot4', 'robot5'}
    for follower, want in expected.items():
        for key in METRIC_KEYS:
            if want[key] is None:
                assert dds[follower][key] is None, (follower, key)
            else:
                assert dds[follower][key] == pytest.approx(want[key], abs=1e-9), (follower, key)
    # the change really happened: robot3 ends at its wedge place, not its column place
    assert offline.followers['robot3']['l'][-1] == pytest.approx(0.5, abs=5e-3)
    assert_nothing_left(out_dir)
