"""formation-analyze on real bags: a formation-run lockstep bag, offline, foreign, damaged ones.

* The metrics of the paper scenario's lockstep bag (formation-run over DDS, 12 s) equal the
  offline table of the same scenario and duration (closed_loop.simulate) within 1e-9.
* Bags written by the rosbags library's Writer and by the mcap library alone (a bare .mcap,
  and a directory without metadata.yaml) give the same metrics as the offline loop.
* Damaged bags (cut mid-chunk, no summary, no metadata.yaml, an unknown type, a corrupted
  chunk): what is readable is analysed (checked against the offline loop), the exact problems
  are on stderr, exit code 3, never a traceback.
* ``--require`` exit codes; ``info`` against the bag's known content (and the mcap library's
  view of its chunks); ``export`` CSV against the offline series bit for bit; ``plot`` writes
  the PNGs; ``report`` is one self-contained HTML page (images inline).
* Memory: peak − output of the analysis does not grow with the bag's length (tracemalloc).

The offline bags are written by ``offline_bag.write_offline_bag`` (the messages a lockstep run
records, computed by closed_loop.simulate), in formation-run's directory layout.
"""

import base64
import csv
import json
from pathlib import Path
import re
import shutil

from mcap.reader import make_reader
import numpy as np
import pytest

from formation_control.formation import closed_loop
from formation_control.analysis import export, offline_bag
from formation_control.bag import BagWriter, message_definition, open_bag
from formation_control.bench import analysis as bench_analysis
from formation_control.formation.scenario_overrides import effective_scenario

from support.metrics import assert_metrics_equal
from support.analyze import cli, LOCKSTEP_DURATION

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
OFFLINE_DURATION = 3.0
PNG = b'\x89PNG\r\n\x1a\n'


def problems(stderr):
    return [line[len('formation-analyze: not analysed: '):] for line in stderr.splitlines()
            if line.startswith('formation-analyze: not analysed: ')]


# --- fixtures -------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def offline_run(tmp_path_factory):
    """Write an offline run of the paper scenario (3 s) as a run directory, 32 KiB chunks."""
    run_dir = tmp_path_factory.mktemp('offline') / 'run'
    scenario, bag, count = offline_bag.write_offline_bag(
        run_dir, PAPER, duration=OFFLINE_DURATION, chunk_size=32 * 1024)
    return {'dir': run_dir, 'bag': bag, 'count': count, 'scenario': scenario,
            'sim': closed_loop.simulate(scenario),
            'answered': offline_bag.simulate_with_final_answer(scenario)}


def mcap_chunks(path):
    """Return [(offset, length, start, end)] of the chunks of a complete MCAP file."""
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length, c.message_start_time,
                   c.message_end_time) for c in summary.chunk_indexes)


def data_end_offset(data):
    """Return the byte offset of the DataEnd record (walking the top-level records)."""
    pos = 8
    while data[pos] != 0x0F:
        pos += 9 + int.from_bytes(data[pos + 1:pos + 9], 'little')
    return pos


# --- metrics: lockstep bag against the offline table -------------------------------------------

def test_metrics_of_the_lockstep_bag_equal_the_offline_table(lockstep_run, tmp_path):
    out = tmp_path / 'metrics.json'
    code, stdout, stderr = cli('metrics', lockstep_run / 'bag', '--json', out)
    assert code == 0, stderr
    data = json.loads(out.read_text())
    scenario = effective_scenario(PAPER, duration=LOCKSTEP_DURATION)[0]
    offline = closed_loop.simulate(scenario)
    worst = assert_metrics_equal(data['metrics'], offline.metrics())
    print(f'largest |bag − offline| over every metric: {worst!r}')
    assert data['mode'] == 'lockstep' and data['problems'] == []
    assert data['run']['min_distance'] == closed_loop.min_distance(offline)
    # A missed step (the simulator waited its 2 s step_timeout, then re-sent the odometry)
    # leaves the metrics exact, and can happen under load (doc/performance.md): not asserted
    # to be 0, but the bag's count must equal the simulator's own.
    print(f"missed lockstep steps: {data['run']['missed_steps']}")
    assert data['run']['missed_steps'] == data['run']['missed_steps_logged']
    assert data['run']['missing_steps'] == 0
    for name in scenario.robots:
        r = data['robots'][name]
        assert r['commands'] == scenario.steps + 1   # the answer to the final odometry too
        assert r['control_period_p50'] == r['control_period_max'] == pytest.approx(0.01, 1e-12)
    for f in scenario.followers:
        assert data['robots'][f]['samples'] == scenario.steps
        assert data['robots'][f]['saturated_steps'] == 0      # no limits: never at ±inf
    assert 'settling 2 % (s)' in stdout and 'missed lockstep steps: 0' in stdout


# --- foreign bags -----------------------------------------------------------------------------

def _offline_messages(offline_run):
    with open_bag(offline_run['bag']) as reader:
        topics = {t.name: t.type for t in reader.topics()}
        messages = [(m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages()]
    return topics, messages


def test_bag_written_by_rosbags_writer(offline_run, tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    topics, messages = _offline_messages(offline_run)
    bag = tmp_path / 'by_rosbags'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {t: writer.add_connection(t, ty, typestore=store) for t, ty in topics.items()}
        for topic, log_ns, data in messages:
            writer.write(conns[topic], log_ns, data)
    assert (bag / 'metadata.yaml').is_file()
    code, stdout, stderr = cli('metrics', bag, '--scenario', offline_run['dir'] / 'scenario.yaml',
                               '--json', tmp_path / 'm.json')
    assert code == 0, stderr
    data = json.loads((tmp_path / 'm.json').read_text())
    assert assert_metrics_equal(data['metrics'], offline_run['sim'].metrics(), 0.0) == 0.0
    code, stdout, stderr = cli('info', bag, '--json', '-')
    assert code == 0, stderr
    assert json.loads(stdout)['messages'] == offline_run['count']


def test_bag_written_by_the_mcap_library_without_metadata(offline_run, tmp_path):
    from mcap.writer import Writer
    topics, messages = _offline_messages(offline_run)
    bare = tmp_path / 'plain.mcap'
    with open(bare, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        channels = {}
        for topic, type_name in topics.items():
            encoding, text = message_definition(type_name)
            schema = writer.register_schema(type_name, encoding, text.encode())
            channels[topic] = writer.register_channel(topic, 'cdr', schema)
        for topic, log_ns, data in messages:
            writer.add_message(channels[topic], log_ns, data, log_ns)
        writer.finish()
    scenario = offline_run['dir'] / 'scenario.yaml'
    want = offline_run['sim'].metrics()
    code, stdout, stderr = cli('metrics', bare, '--scenario', scenario, '--json', tmp_path / 'a')
    assert code == 0, stderr
    assert_metrics_equal(json.loads((tmp_path / 'a').read_text())['metrics'], want, 0.0)
    # The same file in a bag directory without metadata.yaml: read, and said.
    directory = tmp_path / 'dir'
    directory.mkdir()
    shutil.copy(bare, directory / 'plain_0.mcap')
    code, stdout, stderr = cli('metrics', directory, '--scenario', scenario, '--json',
                               tmp_path / 'b')
    assert code == 3
    assert problems(stderr) == [
        f"'{directory}': no metadata.yaml (the rosbag2 bag information: ROS distro, file list, "
        'message counts); the .mcap files plain_0.mcap were read without it']
    assert_metrics_equal(json.loads((tmp_path / 'b').read_text())['metrics'], want, 0.0)


# --- damaged bags ---------------------------------------------------------------------------

def _copy_run(offline_run, tmp_path, name):
    target = tmp_path / name
    shutil.copytree(offline_run['dir'], target)
    return target, target / 'bag' / 'bag_0.mcap'


def chunk_stamps(path, topic):
    """Return per chunk the log times of ``topic``'s messages (the mcap library's stream reader).

    In the data section every chunk is followed by its message index records, so the
    messages between two runs of message indexes are one chunk's.
    """
    from mcap.stream_reader import StreamReader
    chunks, channel, previous = [], None, None
    with open(path, 'rb') as stream:
        for record in StreamReader(stream).records:
            kind = type(record).__name__
            if kind == 'Channel' and record.topic == topic:
                channel = record.id
            elif kind == 'Message':
                if previous != 'Message':
                    chunks.append([])
                if record.channel_id == channel:
                    chunks[-1].append(record.log_time)
            previous = kind
    return chunks


def _surviving(mcap, scenario, lost):
    """Return {follower: log times of its error samples in the chunks not in ``lost``}.

    The error at t_N (the answer to the final state, as a lockstep run records it) is not a
    sample: the metrics cover t_0..t_(N-1).
    """
    out = {}
    end_ns = scenario.steps * scenario.period_ns
    for f in scenario.followers:
        per_chunk = chunk_stamps(mcap, f'/{f}/formation/error')
        out[f] = [t for i, c in enumerate(per_chunk) if i not in lost for t in c if t < end_ns]
    return out


def _samples(json_path, surviving):
    """Check every follower has exactly the samples of its surviving error messages."""
    data = json.loads(Path(json_path).read_text())
    for f, stamps in surviving.items():
        assert data['robots'][f]['samples'] == len(stamps), f
    return data


def test_bag_cut_mid_chunk(offline_run, tmp_path):
    run_dir, mcap = _copy_run(offline_run, tmp_path, 'cut')
    chunks = mcap_chunks(mcap)
    cut = len(chunks) // 2
    offset, length, _, _ = chunks[cut]
    assert len(chunk_stamps(mcap, '/robot2/formation/error')) == len(chunks)
    surviving = _surviving(mcap, offline_run['scenario'], range(cut, len(chunks)))
    mcap.write_bytes(mcap.read_bytes()[:offset + length // 2])
    code, stdout, stderr = cli('metrics', run_dir / 'bag', '--json', tmp_path / 'm.json')
    assert code == 3
    assert problems(stderr) == [
        f'bag_0.mcap: the file is cut inside a chunk record (starting at byte {offset}, '
        f'{length - length // 2} bytes missing)']
    data = _samples(tmp_path / 'm.json', surviving)
    assert data['run']['missing_steps'] > 0 and 'settling 2 % (s)' in stdout


def test_bag_without_summary(offline_run, tmp_path):
    run_dir, mcap = _copy_run(offline_run, tmp_path, 'nosummary')
    data = mcap.read_bytes()
    end = data_end_offset(data)
    mcap.write_bytes(data[:end])        # every chunk intact, no DataEnd, summary or footer
    code, stdout, stderr = cli('metrics', run_dir / 'bag', '--json', tmp_path / 'm.json')
    assert code == 3
    assert problems(stderr) == [f'bag_0.mcap: the file ends after {end} bytes without a '
                                'summary or footer (it was not closed)']
    got = json.loads((tmp_path / 'm.json').read_text())['metrics']
    assert_metrics_equal(got, offline_run['sim'].metrics(), 0.0)   # nothing is lost
    code, stdout, stderr = cli('info', run_dir / 'bag', '--json', '-')
    assert code == 3 and json.loads(stdout)['messages'] == offline_run['count']


def test_bag_without_metadata_yaml(offline_run, tmp_path):
    run_dir, _ = _copy_run(offline_run, tmp_path, 'nometa')
    (run_dir / 'bag' / 'metadata.yaml').unlink()
    code, stdout, stderr = cli('metrics', run_dir / 'bag', '--json', tmp_path / 'm.json')
    assert code == 3
    assert problems(stderr) == [
        f"'{run_dir / 'bag'}': no metadata.yaml (the rosbag2 bag information: ROS distro, file "
        'list, message counts); the .mcap files bag_0.mcap were read without it']
    got = json.loads((tmp_path / 'm.json').read_text())['metrics']
    assert_metrics_equal(got, offline_run['sim'].metrics(), 0.0)
    code, stdout, stderr = cli('info', run_dir / 'bag')
    assert code == 3 and 'unknown (no metadata.yaml)' in stdout and problems(stderr)


def test_bag_with_a_topic_of_unknown_type(offline_run, tmp_path):
    topics, messages = _offline_messages(offline_run)
    run_dir = tmp_path / 'unknown'
    run_dir.mkdir()
    shutil.copy(offline_run['dir'] / 'scenario.yaml', run_dir / 'scenario.yaml')
    with BagWriter(run_dir / 'bag') as writer:
        for topic, type_name in topics.items():
            writer.add_topic(topic, type_name)
        writer.add_topic('/robot2/widget', 'acme_msgs/msg/Widget')
        for i, (topic, log_ns, data) in enumerate(messages):
            writer.write(topic, data, log_ns)
            if i % 1000 == 0:
                writer.write('/robot2/widget', b'\x00\x01\x00\x00garbage', log_ns)
    widgets = (len(messages) + 999) // 1000
    code, stdout, stderr = cli('metrics', run_dir / 'bag', '--json', tmp_path / 'm.json')
    assert code == 3
    assert problems(stderr) == [
        "topic '/robot2/widget': unknown message type 'acme_msgs/msg/Widget' (not installed "
        f'here): its {widgets} messages are not analysed']
    got = json.loads((tmp_path / 'm.json').read_text())['metrics']
    assert_metrics_equal(got, offline_run['sim'].metrics(), 0.0)
    code, stdout, stderr = cli('info', run_dir / 'bag', '--json', '-')
    assert code == 0      # info shows every topic, whatever its type
    widget = [t for t in json.loads(stdout)['topics'] if t['name'] == '/robot2/widget']
    assert widget[0]['count'] == widgets and widget[0]['type'] == 'acme_msgs/msg/Widget'


def test_bag_with_a_corrupted_chunk(offline_run, tmp_path):
    run_dir, mcap = _copy_run(offline_run, tmp_path, 'corrupt')
    chunks = mcap_chunks(mcap)
    offset, length, start, end = chunks[2]
    data = bytearray(mcap.read_bytes())
    middle = offset + length // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    mcap.write_bytes(bytes(data))
    for command in (['metrics', run_dir / 'bag', '--json', tmp_path / 'm.json'],
                    ['export', run_dir / 'bag', '--csv', tmp_path / 'csv']):
        code, stdout, stderr = cli(*command)
        assert code == 3, stderr
        (problem,) = problems(stderr)
        assert problem.startswith(f'bag_0.mcap: chunk at byte {offset} is unreadable ('), problem
    surviving = _surviving(offline_run['bag'] / 'bag_0.mcap', offline_run['scenario'], {2})
    data = _samples(tmp_path / 'm.json', surviving)
    # the control period shows the hole: the chunk's time span without commands
    assert data['robots']['robot2']['control_period_max'] > (end - start) / 1e9
    # what was read is the offline run at the surviving stamps, bit for bit
    header, rows = _read_csv(tmp_path / 'csv' / 'follower_robot2.csv')
    col = {h: rows[:, i] for i, h in enumerate(header)}
    assert np.array_equal(col['stamp_ns'], surviving['robot2'])
    index = np.array(surviving['robot2']) // offline_run['scenario'].period_ns
    for key in ('e_l', 'e_psi', 'dhat_psi'):
        assert np.array_equal(col[key], offline_run['sim'].followers['robot2'][key][index])


def test_no_bag_and_bad_arguments_exit_2(tmp_path):
    code, _, err = cli('metrics', tmp_path / 'nothing')
    assert code == 2 and f"no bag at '{tmp_path / 'nothing'}'" in err
    (tmp_path / 'junk.mcap').write_bytes(b'not an mcap file at all')
    code, _, err = cli('info', tmp_path / 'junk.mcap')
    assert code == 2 and 'is not an MCAP file (bad magic)' in err
    code, _, err = cli('plot', '--out', tmp_path)
    assert code == 2 and 'give a BAG' in err


# --- --require ------------------------------------------------------------------------------

def test_require_exit_codes(offline_run):
    bag = offline_run['bag']
    m = offline_run['sim'].metrics()
    rms = m['robot3']['rms_l']
    code, out, err = cli('metrics', bag, '--require', f'robot3.rms_l<{rms * 1.01!r}',
                         'run.min_distance>0.05', 'robot3.settling_time_5pct<=3')
    assert code == 0, err
    assert out.count(' ok') == 3
    code, out, err = cli('metrics', bag, '--require', f'robot3.rms_l<{rms * 0.99!r}',
                         'run.min_distance>0.05')
    assert code == 1
    assert err.count('requirement not met') == 1 and 'robot3.rms_l<' in err
    # never settled within 3 s: None fails any threshold
    assert m['robot2']['settling_time_2pct'] is None
    code, out, err = cli('metrics', bag, '--require', 'robot2.settling_time_2pct<100')
    assert code == 1 and 'value None' in err
    code, out, err = cli('metrics', bag, '--require', 'robot2.rms_x<1')
    assert code == 2 and "unknown key 'robot2.rms_x'" in err and 'robot2.rms_l' in err
    code, out, err = cli('metrics', bag, '--require', 'robot2.rms_l~1')
    assert code == 2 and 'expected KEY<VALUE' in err
    code, out, err = cli('metrics', bag, '--require', 'robot2.rms_l<abc')
    assert code == 2 and "'abc' is not a number" in err


# --- info -----------------------------------------------------------------------------------

def test_info_fields_against_the_bag_content(offline_run):
    code, out, err = cli('info', offline_run['bag'], '--json', '-')
    assert code == 0, err
    data = json.loads(out)
    sc = offline_run['scenario']
    n = sc.steps
    # the lockstep layout: steps 0..N, each answered (commands and formation topics too),
    # the leader's path once, no clipped step (no limits), no logs
    expected = {'/clock': n + 1, '/unicycle_sim/min_distance': 1, '/rosout': 0,
                '/parameter_events': 0}
    for r in sc.robots:
        expected[f'/{r}/odom'] = n + 1
        expected[f'/{r}/cmd_accel'] = n + 1
    for r in sc.leaders:
        expected[f'/{r}/path'] = 1
    for f in sc.followers:
        for t in ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate'):
            expected[f'/{f}/formation/{t}'] = n + 1
        expected[f'/{f}/formation/saturation'] = 0
    assert {t['name']: t['count'] for t in data['topics']} == expected
    assert data['messages'] == sum(expected.values()) == offline_run['count']
    assert data['start_ns'] == 0 and data['end_ns'] == n * sc.period_ns
    assert data['duration_s'] == OFFLINE_DURATION
    mcap = offline_run['bag'] / 'bag_0.mcap'
    assert data['compression']['chunks'] == {'zstd': len(mcap_chunks(mcap))}
    assert data['files'] == [{'path': str(mcap), 'size': mcap.stat().st_size}]
    assert data['size'] == sum(p.stat().st_size for p in offline_run['bag'].iterdir())
    assert data['metadata'] and data['ros_distro'] and data['profile'] == 'ros2'
    odom = next(t for t in data['topics'] if t['name'] == '/robot2/odom')
    assert odom['type'] == 'nav_msgs/msg/Odometry' and odom['serialization_format'] == 'cdr'
    assert odom['rate_hz'] == pytest.approx((n + 1) / OFFLINE_DURATION)
    code, text, _ = cli('info', offline_run['bag'])
    assert code == 0
    assert f"Messages:          {offline_run['count']}" in text
    assert 'Duration:          3.000000000s' in text
    assert re.search(r'Topic: /robot2/odom +\| Type: nav_msgs/msg/Odometry +\| Count: +301 \|',
                     text)


# --- export ---------------------------------------------------------------------------------

def _read_csv(path):
    with open(path, newline='') as stream:
        rows = list(csv.reader(stream))
    return rows[0], np.array([[float(v) for v in row] for row in rows[1:]])


def test_export_csv_equals_the_series(offline_run, tmp_path):
    code, _, err = cli('export', offline_run['bag'], '--csv', tmp_path)
    assert code == 0, err
    sim = offline_run['sim']
    sc = offline_run['scenario']
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f'robot_{r}.csv' for r in sc.robots] + [f'follower_{f}.csv' for f in sc.followers])
    for r in sc.robots:
        header, rows = _read_csv(tmp_path / f'robot_{r}.csv')
        assert tuple(header) == export.ROBOT_COLUMNS
        col = {h: rows[:, i] for i, h in enumerate(header)}
        assert len(rows) == sc.steps + 1
        assert np.array_equal(col['stamp_ns'], np.arange(sc.steps + 1) * sc.period_ns)
        assert np.array_equal(col['x'], sim.states[r][:, 0])
        assert np.array_equal(col['y'], sim.states[r][:, 1])
        assert np.allclose(col['theta'], np.angle(np.exp(1j * sim.states[r][:, 2])),
                           atol=1e-12)
        # the command at the final odometry too: the bag has the answer at t_N
        answered = offline_run['answered'].commands[r][:, 0]
        assert len(answered) == sc.steps + 1
        assert np.array_equal(col['a'], answered)
    for f in sc.followers:
        header, rows = _read_csv(tmp_path / f'follower_{f}.csv')
        assert tuple(header) == export.FOLLOWER_COLUMNS
        col = {h: rows[:, i] for i, h in enumerate(header)}
        ref = sim.followers[f]
        assert np.array_equal(col['t'], sim.t)
        for key in ('l', 'psi', 'e_l', 'e_psi', 's_l', 's_psi', 'dhat_l', 'dhat_psi', 'ed_l',
                    'ed_psi'):
            assert np.array_equal(col[key], ref[key]), key
        assert np.array_equal(col['beta'], sim.commands[f][:, 1])
        assert np.array_equal(col['l_d'], ref['l'] - ref['e_l'])


# --- plot and report ------------------------------------------------------------------------

def _png_size(data):
    assert data[:8] == PNG
    return int.from_bytes(data[16:20], 'big'), int.from_bytes(data[20:24], 'big')


def test_plot_writes_the_figures(lockstep_run, offline_run, tmp_path):
    code, _, err = cli('plot', lockstep_run / 'bag', '--out', tmp_path / 'one')
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / 'one').iterdir())
    assert names == ['fig3_trajectories.png', 'fig4_formation.png', 'fig5_inputs_robot2.png',
                     'fig6_inputs_robot3.png', 'fig7_sliding.png', 'fig8_ndob_error.png',
                     'fig9_disturbance.png']
    for name in names:
        width, height = _png_size((tmp_path / 'one' / name).read_bytes())
        assert width >= 1000 and height >= 300, (name, width, height)
    code, _, err = cli('plot', '--compare', lockstep_run / 'bag', offline_run['bag'],
                       '--labels', 'dds', 'offline', '--out', tmp_path / 'cmp')
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / 'cmp').iterdir()) == [
        'compare_formation.png', 'compare_inputs_robot2.png', 'compare_inputs_robot3.png']


def test_report_is_one_self_contained_page(offline_run, tmp_path):
    out = tmp_path / 'sub' / 'report.html'
    code, _, err = cli('report', offline_run['bag'], '--out', out)
    assert code == 0, err
    text = out.read_text()
    assert text.startswith('<!DOCTYPE html>') and text.rstrip().endswith('</html>')
    sources = re.findall(r'(?:src|href)="([^"]*)"', text)
    assert sources and all(s.startswith('data:image/png;base64,') for s in sources)
    images = [base64.b64decode(s.split(',', 1)[1]) for s in sources]
    assert len(images) == 7 and all(_png_size(i)[0] >= 1000 for i in images)
    assert '<link' not in text and '<script' not in text
    m = offline_run['sim'].metrics()
    assert f"<td>{m['robot3']['settling_time_5pct']:.2f}</td>" in text
    assert 'minimum inter-robot distance' in text


# --- memory and the benchmark row -----------------------------------------------------------

def test_memory_beyond_the_output_does_not_grow_with_the_bag(tmp_path):
    measured = []
    for duration in (3.0, 12.0):   # 64 KiB chunks: both bags hold many (one is in memory)
        _, bag, count = offline_bag.write_offline_bag(tmp_path / f'r{duration:g}', PAPER,
                                                      duration=duration, chunk_size=64 * 1024)
        peak, output = bench_analysis.memory_of_load(bag)
        measured.append((count, peak, output))
        print(f'{duration:g} s bag, {count} messages: tracemalloc peak {peak / 2**20:.2f} MiB, '
              f'output arrays {output / 2**20:.2f} MiB, peak − output '
              f'{(peak - output) / 2**20:.2f} MiB')
    (n1, p1, o1), (n2, p2, o2) = measured
    assert o2 > 3.5 * o1                          # the output grows with the bag ...
    assert (p2 - o2) - (p1 - o1) < 0.15 * (o2 - o1)  # ... what is beyond it hardly


def test_bench_rows_have_the_formation_bench_shape():
    from formation_control.bench.rows import row
    rows = bench_analysis.bench_rows(PAPER, steps=100, repeat=1)
    assert len(rows) == 1
    assert set(rows[0]) == set(row('x', 1.0, 'u', 'b', 1.0))
    assert rows[0]['unit'] == 'msg/s' and rows[0]['value'] > 0 and rows[0]['baseline_value'] > 0
    # 101 steps of /clock, 3 odometries, 3 commands, 2 × 5 formation topics; the path, the
    # minimum distance
    assert f'{101 * (1 + 3 + 3 + 10) + 2} messages' in rows[0]['row']


# --- the Foxglove layout ----------------------------------------------------------------------

def _field_type(type_name, fields):
    """Return the type reached by ``fields`` (a dotted path) from ``type_name``, or None."""
    from formation_control.bag import get_message_class
    for name in fields:
        table = get_message_class(type_name).get_fields_and_field_types()
        if name not in table:
            return None
        package, _, base = table[name].partition('/')
        type_name = f'{package}/msg/{base}' if base else table[name]
    return type_name


def test_foxglove_layout_uses_the_recorded_topics_and_fields(lockstep_run):
    layout = json.loads((ROOT / 'config' / 'foxglove_layout.json').read_text())

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node['first']) + leaves(node['second'])

    panels = leaves(layout['layout'])
    assert sorted(panels) == sorted(layout['configById'])
    with open_bag(lockstep_run / 'bag') as reader:
        types = {t.name: t.type for t in reader.topics()}
    shown = set()
    for panel in panels:
        config = layout['configById'][panel]
        if panel.startswith('3D!'):
            assert config['followTf'] == 'world'
            for topic in config['topics']:
                assert topic in types, topic
                shown.add(topic)
            continue
        assert panel.startswith('Plot!')
        for entry in config['paths']:
            topic, _, fields = entry['value'].partition('.')
            assert topic in types, entry['value']
            assert _field_type(types[topic], fields.split('.')) == 'double', entry['value']
            shown.add(topic)
    # trajectories, l/ψ (measured and desired) and the inputs of every robot
    for r in ('robot1', 'robot2', 'robot3'):
        assert {f'/{r}/odom', f'/{r}/cmd_accel'} <= shown
    for f in ('robot2', 'robot3'):
        assert {f'/{f}/formation/measured', f'/{f}/formation/desired'} <= shown
