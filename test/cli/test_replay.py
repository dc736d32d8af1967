"""formation-replay against the recorder, over real DDS between real processes.

* A bag (the offline run of the paper scenario, 2 s, 3405 messages) replayed at rate 1 and
  recorded again by the recorder gives the same messages (bytes) in the same order, and each
  message's time relative to the first within 20 ms of the original for 99 % of the messages
  and within 100 ms for all (SCHED_FIFO for the player and the recorder, as
  ``--rt-priority``, where the machine allows it). These bounds tell paced from unpaced or
  mis-scaled playback (off by up to the bag's 2 s); the figures themselves are printed and
  belong to formation-bench. On a loaded 2-core machine (SCHED_FIFO) p99 is 0.3-2.4 ms and the
  maximum up to 8 ms: a tighter bound would fail from load, not from pacing.
* ``--clock`` publishes /clock with the bag's time (checked against the recorder's receipt
  times: bag time = rate × wall time + const), ``--topics`` replays only those, ``--rate``
  scales the timing.
* ``--loop`` plays again until SIGINT, then exits 0; a damaged bag replays what it can (exit 3);
  bad arguments exit 2 with one line naming the argument.

ROS_DOMAIN_IDs from the domain_id fixture (test/conftest.py).
"""

import os
from pathlib import Path
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from formation_control.analysis import offline_bag
from formation_control.bag import BagWriter

from support.replay import (messages, OWN_TOPICS, record_replay, replay_cmd, replay_env,
                            RT)

pytest.importorskip('rclpy', reason='the replay tests need rclpy')

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'


@pytest.fixture(scope='module')
def source(tmp_path_factory):
    """Write the offline run of the paper scenario, 2 s, as a bag."""
    _, bag, count = offline_bag.write_offline_bag(tmp_path_factory.mktemp('src') / 'run', PAPER,
                                                  duration=2.0)
    return bag


def _by_topic(msgs):
    out = {}
    for topic, _, data in msgs:
        out.setdefault(topic, []).append(data)
    return out


def test_replay_at_rate_1_is_recorded_as_the_original(source, tmp_path, domain_id):
    original = messages(source)
    # the bag's declared /rosout and /parameter_events (empty) are the recorder's own topics:
    # not replayed, as for a lockstep bag
    topics = sorted({t for t, _, _ in original} - OWN_TOPICS)
    result, recorded = record_replay(source, tmp_path / 'again', domain_id, '--topics', *topics)
    # the same messages, byte for byte, in the same order on every topic
    assert len(recorded) == len(original)
    assert _by_topic(recorded) == _by_topic(original)
    # recorded time of each message (matched by topic and bytes) against its original time
    when = {(topic, data): log_ns for topic, log_ns, data in recorded}
    assert len(when) == len(original)        # every (topic, bytes) is unique in this bag
    got = np.array([when[(t, d)] for t, _, d in original], dtype=np.int64)
    want = np.array([log_ns for _, log_ns, _ in original], dtype=np.int64)
    # the same order across topics: by recorded time the original times never go back
    assert np.all(np.diff(want[np.argsort(got, kind='stable')]) >= 0)
    deviation = (got - got[0]) - (want - want[0])
    deviation = np.abs(deviation - np.median(deviation)) / 1e6      # ms, offset removed
    print(f'rate 1, {len(original)} messages: |timing deviation| p50 '
          f'{np.median(deviation):.3f} ms, p99 {np.percentile(deviation, 99):.3f} ms, max '
          f'{deviation.max():.3f} ms (SCHED_FIFO: {RT})')
    print(next(line for line in result.stderr.splitlines() if ' published ' in line))
    assert np.percentile(deviation, 99) <= 20.0
    assert deviation.max() <= 100.0


def test_clock_topics_and_rate(source, tmp_path, domain_id):
    rate = 2.0
    topics = ['/robot2/odom', '/robot3/cmd_accel']
    result, recorded = record_replay(source, tmp_path / 'again', domain_id, '--rate', rate,
                                     '--clock', 200, '--topics', *topics, '/clock')
    assert {t for t, _, _ in recorded} == set(topics) | {'/clock'}
    original = [m for m in messages(source) if m[0] in topics]
    assert _by_topic([m for m in recorded if m[0] != '/clock']) == _by_topic(original)
    assert "note: the recorded /clock is not replayed" in result.stderr
    # --rate: the recorded times are the original ones divided by the rate
    got = np.array([log for t, log, _ in recorded if t != '/clock'], dtype=np.int64)
    want = np.array([log for _, log, _ in original], dtype=np.int64)
    deviation = (got - got[0]) - (want - want[0]) / rate
    deviation = np.abs(deviation - np.median(deviation)) / 1e6
    span = (got[-1] - got[0]) / 1e9
    print(f'rate {rate:g}: wall span {span:.4f} s for {(want[-1] - want[0]) / 1e9:g} s of bag; '
          f'max timing deviation {deviation.max():.3f} ms (message {deviation.argmax()} of '
          f'{len(deviation)})')
    assert np.percentile(deviation, 99) <= 20.0
    assert deviation.max() <= 100.0
    # --clock: the bag's time, from its first to its last log time, following the wall clock
    clock = [(log, int.from_bytes(data[4:8], 'little') * 10**9
              + int.from_bytes(data[8:12], 'little')) for t, log, data in recorded
             if t == '/clock']
    wall = np.array([c[0] for c in clock], dtype=float) / 1e9
    bag_time = np.array([c[1] for c in clock], dtype=float) / 1e9
    assert bag_time[0] == 0.0 and bag_time[-1] == want[-1] / 1e9
    assert np.all(np.diff(bag_time) > 0)
    assert len(clock) >= 0.8 * 200 * span        # about 200 Hz of wall time
    slope, offset = np.polyfit(wall - wall[0], bag_time, 1)
    residual = np.abs(bag_time - (slope * (wall - wall[0]) + offset))
    print(f'/clock: {len(clock)} messages, bag time = {slope:.4f} × wall time + const, '
          f'max residual {residual.max() * 1e3:.2f} ms of bag time')
    assert slope == pytest.approx(rate, rel=0.02)
    assert residual.max() <= 0.2


def test_loop_until_sigint(source, tmp_path, domain_id):
    proc = subprocess.Popen(replay_cmd(source, '--rate', 4, '--loop', '--topics',
                                       '/robot1/odom'), cwd=ROOT, env=replay_env(domain_id),
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    watchdog = threading.Timer(60.0, os.killpg, (proc.pid, signal.SIGKILL))
    watchdog.start()                           # bounds the readline below
    try:
        first = proc.stderr.readline()        # printed when the first pass starts
        assert first.startswith('formation-replay: replaying 201 messages on 1 topics at rate '
                                '4 (looping)'), first
        time.sleep(1.5)                        # three passes of 0.5 s
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err
    passes = int(err.split(' pass')[0].rsplit('(', 1)[1])
    published = int(err.split('published ')[1].split()[0])
    assert passes >= 2 and published >= 201 * passes, err


def test_damaged_bag_replays_what_it_can(source, tmp_path, domain_id):
    bag = tmp_path / 'odd'
    with BagWriter(bag) as writer:
        writer.add_topic('/robot1/odom', 'nav_msgs/msg/Odometry')
        writer.add_topic('/robot2/widget', 'acme_msgs/msg/Widget')
        for topic, log_ns, data in messages(source):
            if topic == '/robot1/odom':
                writer.write(topic, data, log_ns)
                writer.write('/robot2/widget', b'\x00\x01\x00\x00', log_ns)
    proc = subprocess.run(replay_cmd(bag, '--rate', 10), cwd=ROOT, env=replay_env(domain_id),
                          text=True, capture_output=True, timeout=60)
    assert proc.returncode == 3 and 'Traceback' not in proc.stderr
    assert ("formation-replay: not replayed: topic '/robot2/widget': unknown message type "
            "'acme_msgs/msg/Widget' (not installed here): its 201 messages are not replayed"
            in proc.stderr)
    assert 'formation-replay:   /robot1/odom: 201' in proc.stderr


@pytest.mark.parametrize('args, words', [
    (['--rate', '0'], '--rate must be a positive number, not 0'),
    (['--rate', '-2'], '--rate must be a positive number, not -2'),
    (['--rate', 'nan'], '--rate must be a positive number, not nan'),
    (['--rate', 'fast'], "argument --rate: invalid float value: 'fast'"),
    (['--clock', '0'], '--clock must be a positive rate in Hz, not 0'),
    (['--topics', '/nope'], "no topic '/nope' in the bag (it has: /clock, "),
    (['--delay', '-1'], '--delay must be a finite number >= 0, not -1'),
    (['--rt-priority', '100'], '--rt-priority must be 1-99, not 100'),
])
def test_bad_arguments_exit_2(source, args, words, domain_id):
    proc = subprocess.run(replay_cmd(source, *args), cwd=ROOT, env=replay_env(domain_id),
                          text=True, capture_output=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr and 'Traceback' not in proc.stderr


def test_no_bag_exits_2(tmp_path, domain_id):
    proc = subprocess.run(replay_cmd(tmp_path / 'missing'), cwd=ROOT, env=replay_env(domain_id),
                          text=True, capture_output=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"formation-replay: error: no bag at '{tmp_path / 'missing'}'"
