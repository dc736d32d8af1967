"""Shutdown never loses the bag (doc/input_and_shutdown_faults.md).

* A second SIGINT or SIGTERM while formation-run stops is only noted: the recorder finishes
  the bag (summary, metadata.yaml), exit 130. A third one kills every node at once.
* A full disk, for real (a 600 KiB tmpfs mounted by the test; inside test/isolated.sh the
  test has its own mount namespace): one error line from the recorder and one from
  formation-run, exit 1, no traceback, a readable bag, no .tmp file, no half metrics.json.
* The bag writer alone on a full tmpfs: the failed chunk is cut off, later messages are
  dropped and counted, and what close() reports is what a reader reads.

ROS_DOMAIN_IDs from the domain_id fixture (test/conftest.py).
"""

import json
import os
import re
from pathlib import Path
import signal
import subprocess
import time

import pytest

from formation_control.bag import BagWriter, BagWriteError, open_bag

from support.paths import PAPER
from support.runs import assert_nothing_left, ClockWatch, Orchestrator

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


@pytest.fixture
def small_disk(tmp_path):
    """Mount a 600 KiB tmpfs at tmp_path/disk (the paper run's bag needs ~1 MB for 20 s)."""
    disk = tmp_path / 'disk'
    disk.mkdir()
    result = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=600k', 'tmpfs', str(disk)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs (run as root inside test/isolated.sh): '
                    f'{result.stderr.strip()}')
    yield disk
    subprocess.run(['umount', '-l', str(disk)], capture_output=True)


def _bag_is_finished(bag_dir):
    reader = open_bag(bag_dir)
    with reader:
        counts = {t.name: t.count for t in reader.topics()}
        return not reader.truncated and (Path(bag_dir) / 'metadata.yaml').exists(), counts


@pytest.mark.parametrize('second', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_second_signal_during_the_shutdown_does_not_lose_the_bag(launcher, second, domain_id):
    domain = domain_id
    orch = launcher([PAPER, '--duration', 30.0, '--domain-id', domain])
    watch = ClockWatch(domain)
    try:
        watch.wait_for(1.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    os.killpg(orch.proc.pid, signal.SIGINT)
    time.sleep(0.1)       # formation-run is stopping now (its stop takes ~1 s)
    os.killpg(orch.proc.pid, second)
    code, out, err = orch.wait(60)
    assert code == 130, err
    assert f'{second.name}: already stopping' in err, err
    assert 'killing every node' not in err
    assert 'Traceback' not in err
    run_dir = orch.run_dir()
    finished, counts = _bag_is_finished(run_dir / 'bag')
    assert finished, 'the bag lacks its summary or metadata.yaml'
    assert counts['/robot2/cmd_accel'] > 100          # /clock passed 1 s: 100 steps
    assert 'closed:' in (run_dir / 'logs' / 'recorder.log').read_text()
    assert_nothing_left(orch.out_dir)


def test_a_third_signal_kills_at_once(launcher, domain_id):
    orch = launcher([PAPER, '--duration', 30.0, '--domain-id', domain_id])
    watch = ClockWatch(domain_id)
    try:
        watch.wait_for(1.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    for _ in range(3):
        os.killpg(orch.proc.pid, signal.SIGINT)
        time.sleep(0.05)
    code, out, err = orch.wait(60)
    assert code == 130, err
    assert 'already stopping' in err and 'killing every node of the run now' in err, err
    assert 'Traceback' not in err
    assert_nothing_left(orch.out_dir)


def test_a_full_disk_during_a_run(small_disk, domain_id):
    orch = Orchestrator([PAPER, '--duration', 20.0, '--domain-id', domain_id, '--quiet'],
                        small_disk)
    try:
        code, out, err = orch.wait(120)
    finally:
        orch.kill()
    lines = err.strip().splitlines()
    assert code == 1, err
    # the recorder's own line when it fitted in its log (on the full disk), else the disk's
    assert re.match(r"formation-run: the recorder stopped: (cannot write the bag '.*': No space "
                    r'left on device; |the disk of .* is full \(\d+ KiB free\))', lines[0]), err
    # metrics.json fits when cutting the recorder's failed chunk off made room; else one line
    metrics_failed = lines[-1].startswith('formation-run: cannot write ') and \
        'metrics.json: No space left on device' in lines[-1]
    # between them at most the note that the bag has no summary (when it did not fit)
    assert all('is not finalised' in line
               for line in lines[1:len(lines) - metrics_failed]), err
    assert 'Traceback' not in err + out
    run_dir = next(p for p in small_disk.iterdir() if p.is_dir())
    recorder_log = (run_dir / 'logs' / 'recorder.log').read_text()
    assert 'Traceback' not in recorder_log
    # a line may follow a half line cut off by the full disk
    errors = [line for line in recorder_log.splitlines() if '[ERROR]' in line]
    assert len(errors) <= 1, recorder_log
    assert ('cannot write the bag' in lines[0]) == bool(errors), recorder_log
    assert not list(small_disk.rglob('*.tmp'))
    if metrics_failed:
        assert not (run_dir / 'metrics.json').exists()
    else:
        failure = json.loads((run_dir / 'metrics.json').read_text())['failure']
        assert failure.startswith('the recorder stopped: cannot write the bag')
    reader = open_bag(run_dir / 'bag')
    with reader:
        readable = sum(1 for _ in reader.messages())
        stated = sum(t.count for t in reader.topics())
    assert readable == stated > 1000
    closed = re.search(r'closed after a write error: (\d+) messages', recorder_log)
    if closed:                     # what the recorder says is what a reader reads
        assert int(closed.group(1)) == readable
    assert_nothing_left(small_disk)


def test_the_bag_writer_on_a_full_disk(small_disk):
    payload = os.urandom(2000)          # incompressible: fills the disk
    writer = BagWriter(small_disk / 'bag', compression='none', chunk_size=64 * 1024)
    writer.add_topic('/data', 'std_msgs/msg/String')
    written = 0
    with pytest.raises(BagWriteError, match='No space left on device'):
        for i in range(10_000):
            writer.write('/data', payload, i)
            written += 1
    for i in range(100):
        writer.write('/data', payload, 10_000 + i)     # dropped, no exception
    try:
        writer.close()
    except BagWriteError:
        pass            # no room for the summary: the file ends after its last chunk
    kept = writer.topic_counts['/data']
    assert kept + writer.dropped == written + 1 + 100
    assert not list(small_disk.rglob('*.tmp'))
    reader = open_bag(small_disk / 'bag')
    with reader:
        assert sum(1 for _ in reader.messages()) == kept > 0
    if (small_disk / 'bag' / 'metadata.yaml').exists():
        text = (small_disk / 'bag' / 'metadata.yaml').read_text()
        assert f'message_count: {kept}' in text


@pytest.mark.parametrize('environ, shm', [({}, True),
                                          ({'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}, False)])
def test_the_run_profile_sets_a_100_ms_writer_heartbeat(tmp_path, environ, shm):
    """Fast DDS's default 3 s heartbeat made each exit flush wait ~2 s (the 9 s stop)."""
    from formation_control.orchestration import dds_env
    import xml.etree.ElementTree as ET
    path = dds_env.fastdds_profile(tmp_path, environ)
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(path).getroot()
    writer = root.find('f:profiles/f:data_writer', ns)
    assert writer.get('is_default_profile') == 'true'
    period = writer.find('f:times/f:heartbeatPeriod', ns)
    assert (int(period.find('f:sec', ns).text), int(period.find('f:nanosec', ns).text)) == \
        (0, 100_000_000)
    assert (root.find('f:profiles/f:transport_descriptors', ns) is not None) == shm
    assert dds_env.fastdds_profile(
        tmp_path / 'x', dict(environ, FASTRTPS_DEFAULT_PROFILES_FILE='/own.xml')) is None
