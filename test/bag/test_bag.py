"""Bags written by formation_control.bag read back with rosbags, mcap and our own reader.

The writer must produce what rosbag2's MCAP storage produces (profile ros2, ros2msg schemas with
dependencies, cdr channels with offered_qos_profiles and type hashes, metadata.yaml version 9),
and the reader must stream any such bag, including one cut off in the middle.
"""

import io
from pathlib import Path
import random
import shutil

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
import yaml

from formation_control import bag

rclpy_serialization = pytest.importorskip('rclpy.serialization')
from geometry_msgs.msg import AccelStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

ODOM, ACCEL, CLOCK = 'nav_msgs/msg/Odometry', 'geometry_msgs/msg/AccelStamped', \
    'rosgraph_msgs/msg/Clock'
TOPICS = {'/robot2/odom': ODOM, '/robot2/cmd_accel': ACCEL, '/clock': CLOCK}
T0 = 1_700_000_000_000_000_000
N = 120


def _odom(i):
    msg = Odometry()
    msg.header.frame_id = 'world'
    msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + i, 7 * i
    msg.child_frame_id = 'robot2/base_link'
    msg.pose.pose.position.x = 0.5 * i
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance[0] = float(i)
    msg.twist.twist.linear.x = 1.0 + i
    return msg


def _accel(i):
    msg = AccelStamped()
    msg.header.stamp.sec = 100 + i
    msg.accel.linear.x = -0.25 * i
    msg.accel.angular.z = 0.125 * i
    return msg


def _clock(i):
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = 100 + i, 500
    return msg


def _write_bag(path, compression='zstd', chunk_size=bag.DEFAULT_CHUNK_SIZE, n=N):
    """Write n messages on each of the three topics; return the written (topic, time) list."""
    serialize = rclpy_serialization.serialize_message
    qos = bag.qos_profiles_yaml([bag.qos_profile(reliability='reliable')])
    written = []
    with bag.BagWriter(path, compression=compression, chunk_size=chunk_size) as writer:
        for topic, type_name in TOPICS.items():
            writer.add_topic(topic, type_name, qos)
        for i in range(n):
            t = T0 + i * 10_000_000
            for k, (topic, make) in enumerate((('/clock', _clock), ('/robot2/odom', _odom),
                                               ('/robot2/cmd_accel', _accel))):
                writer.write(topic, serialize(make(i)), t + k, t + k - 1000)
                written.append((topic, t + k))
    return written


@pytest.fixture(scope='module')
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp('bags') / 'run1'
    return path, _write_bag(path, chunk_size=16 * 1024)


def test_layout_and_metadata_yaml(written):
    path, sent = written
    assert sorted(p.name for p in path.iterdir()) == ['metadata.yaml', 'run1_0.mcap']
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'jazzy'
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['relative_file_paths'] == ['run1_0.mcap']
    assert info['message_count'] == 3 * N
    assert info['starting_time']['nanoseconds_since_epoch'] == min(t for _, t in sent)
    assert info['duration']['nanoseconds'] == max(t for _, t in sent) - min(t for _, t in sent)
    assert info['files'] == [{
        'path': 'run1_0.mcap', 'message_count': 3 * N,
        'starting_time': {'nanoseconds_since_epoch': T0},
        'duration': {'nanoseconds': info['duration']['nanoseconds']}}]
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert set(topics) == set(TOPICS)
    for name, entry in topics.items():
        meta = entry['topic_metadata']
        assert entry['message_count'] == N
        assert meta['type'] == TOPICS[name]
        assert meta['serialization_format'] == 'cdr'
        assert meta['type_description_hash'] == bag.type_description_hash(TOPICS[name])
        assert meta['type_description_hash'].startswith('RIHS01_')
        assert meta['offered_qos_profiles'][0]['reliability'] == 'reliable'
        assert meta['offered_qos_profiles'][0]['deadline'] == {'sec': 9223372036,
                                                               'nsec': 854775807}


def test_rosbags_anyreader_reads_types_counts_and_values(written):
    path, _ = written
    # An empty type store: rosbags must build every type from the schemas in the bag.
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as reader:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert counts == {topic: (type_name, N) for topic, type_name in TOPICS.items()}
        for connection in reader.connections:
            qos = connection.ext.offered_qos_profiles
            assert qos and qos[0].reliability.name == 'RELIABLE'
            assert connection.digest == bag.type_description_hash(connection.msgtype)
        seen = {topic: 0 for topic in TOPICS}
        last = 0
        for connection, timestamp, raw in reader.messages():
            assert timestamp >= last
            last = timestamp
            msg = reader.deserialize(raw, connection.msgtype)
            i = seen[connection.topic]
            seen[connection.topic] += 1
            if connection.topic == '/robot2/odom':
                assert msg.header.frame_id == 'world'
                assert msg.child_frame_id == 'robot2/base_link'
                assert msg.pose.pose.position.x == 0.5 * i
                assert msg.pose.covariance[0] == float(i)
                assert msg.twist.twist.linear.x == 1.0 + i
            elif connection.topic == '/robot2/cmd_accel':
                assert (msg.accel.linear.x, msg.accel.angular.z) == (-0.25 * i, 0.125 * i)
            else:
                assert (msg.clock.sec, msg.clock.nanosec) == (100 + i, 500)
        assert seen == {topic: N for topic in TOPICS}


def test_mcap_library_reads_ros2_profile_schemas_and_channels(written):
    path, sent = written
    with open(path / 'run1_0.mcap', 'rb') as stream:
        reader = make_reader(stream, validate_crcs=True)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3 * N
        assert len(summary.chunk_indexes) > 3  # several chunks
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(TOPICS.values())
        for schema in schemas.values():
            assert schema.encoding == 'ros2msg'
        odom_text = schemas[ODOM].data.decode()
        shipped = (bag.share_directory('nav_msgs') / 'msg' / 'Odometry.msg').read_text()
        assert odom_text.startswith(shipped)
        for dep in ('std_msgs/Header', 'builtin_interfaces/Time', 'geometry_msgs/Pose',
                    'geometry_msgs/Point', 'geometry_msgs/TwistWithCovariance'):
            assert odom_text.count('\n' + '=' * 80 + '\nMSG: ' + dep + '\n') == 1, dep
        assert 'MSG: builtin_interfaces/Time' in schemas[CLOCK].data.decode()
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr'
            assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['history'] == \
                'unknown'
            assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        got = [(c.topic, m.log_time, m.publish_time) for _, c, m in reader.iter_messages()]
        assert [(topic, t) for topic, t, _ in got] == sent
        assert all(p == t - 1000 for _, t, p in got)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert 'rosbag2' in metadata
        assert yaml.safe_load(metadata['rosbag2']['serialized_metadata'])['message_count'] == \
            3 * N
    with open(path / 'run1_0.mcap', 'rb') as stream:  # CRCs of every chunk and the summary
        assert sum(1 for _ in StreamReader(stream, validate_crcs=True).records) > 3 * N


def test_chunk_and_message_indexes_point_at_the_messages(written):
    """Indexed readers (rosbag2's C++ reader, Foxglove) seek with these: they must be exact."""
    import struct
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, MessageIndex
    import zstandard
    path, _ = written
    with open(path / 'run1_0.mcap', 'rb') as stream:
        summary = make_reader(stream).get_summary()
        channels = summary.channels
        seen = 0
        for index in summary.chunk_indexes:
            stream.seek(index.chunk_start_offset)
            opcode, length = struct.unpack('<BQ', stream.read(9))
            assert opcode == 0x06 and 9 + length == index.chunk_length
            chunk = Chunk.read(ReadDataStream(stream))
            assert (chunk.compression, len(chunk.data), chunk.uncompressed_size) == (
                index.compression, index.compressed_size, index.uncompressed_size)
            assert (chunk.message_start_time, chunk.message_end_time) == (
                index.message_start_time, index.message_end_time)
            records = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
            assert set(index.message_index_offsets) <= set(channels)
            total = 0
            for channel_id, offset in index.message_index_offsets.items():
                stream.seek(offset)
                opcode, _ = struct.unpack('<BQ', stream.read(9))
                assert opcode == 0x07
                message_index = MessageIndex.read(ReadDataStream(stream))
                assert message_index.channel_id == channel_id
                for log_time, at in message_index.records:
                    op, _, channel, _, t = struct.unpack_from('<BQHIQ', records, at)
                    assert (op, channel, t) == (0x05, channel_id, log_time)
                    total += 1
            first = min(index.message_index_offsets.values())
            assert first == index.chunk_start_offset + index.chunk_length
            seen += total
        assert seen == summary.statistics.message_count


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_every_compression_reads_back(tmp_path, compression):
    path = tmp_path / compression
    sent = _write_bag(path, compression=compression, chunk_size=8 * 1024, n=40)
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as reader:
        assert sum(c.msgcount for c in reader.connections) == 120
    with bag.open_bag(path) as reader:
        assert [(m.topic, m.log_time_ns) for m in reader.messages()] == sent
        assert not reader.truncated


def test_our_reader_topics_order_filters_and_deserialize(written):
    path, sent = written
    with bag.open_bag(path) as reader:
        assert reader.profile == 'ros2'
        assert not reader.truncated and reader.truncation_reason is None
        assert sorted(reader.topics()) == sorted(bag.TopicInfo(t, ty, N)
                                                 for t, ty in TOPICS.items())
        assert reader.message_count == 3 * N
        assert reader.start_time_ns == T0 and reader.end_time_ns == sent[-1][1]
        assert reader.metadata['message_count'] == 3 * N
        messages = list(reader.messages())
        assert [(m.topic, m.log_time_ns) for m in messages] == sent
        assert all(m.type == TOPICS[m.topic] for m in messages)
        odoms = list(reader.messages(topics=['/robot2/odom']))
        assert len(odoms) == N
        assert [bag.deserialize(m.data, m.type).pose.pose.position.x for m in odoms] == \
            [0.5 * i for i in range(N)]
        window = list(reader.messages('/clock', start_ns=T0 + 10 * 10_000_000,
                                      end_ns=T0 + 20 * 10_000_000))
        assert [bag.deserialize(m.data, CLOCK).clock.sec for m in window] == \
            list(range(110, 120))
        meta = reader.topic_metadata('/robot2/cmd_accel')
        assert meta['type'] == ACCEL and meta['schema_encoding'] == 'ros2msg'
        assert meta['type_description_hash'] == bag.type_description_hash(ACCEL)
        assert 'MSG: geometry_msgs/Accel' in meta['message_definition']


def test_our_reader_on_bare_mcap_and_directory_without_metadata(written, tmp_path):
    path, sent = written
    bare = tmp_path / 'copy.mcap'
    shutil.copy(path / 'run1_0.mcap', bare)
    loose = tmp_path / 'dir_without_metadata'
    loose.mkdir()
    shutil.copy(path / 'run1_0.mcap', loose / 'whatever_0.mcap')
    for target in (bare, loose):
        with bag.open_bag(target) as reader:
            assert reader.metadata is None
            assert {t.name: t.count for t in reader.topics()} == {t: N for t in TOPICS}
            assert [(m.topic, m.log_time_ns) for m in reader.messages()] == sent


def test_our_reader_on_a_bag_written_by_rosbags(tmp_path):
    store = get_typestore(Stores.ROS2_JAZZY)
    Time = store.types['builtin_interfaces/msg/Time']
    RosbagsClock = store.types[CLOCK]
    Vector3 = store.types['geometry_msgs/msg/Vector3']
    Accel = store.types['geometry_msgs/msg/Accel']
    Header = store.types['std_msgs/msg/Header']
    RosbagsAccel = store.types[ACCEL]
    path = tmp_path / 'by_rosbags'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        clock = writer.add_connection('/clock', CLOCK, typestore=store)
        accel = writer.add_connection('/robot3/cmd_accel', ACCEL, typestore=store)
        for i in range(30):
            writer.write(clock, 1000 + 2 * i,
                         store.serialize_cdr(RosbagsClock(Time(i, 0)), CLOCK))
            msg = RosbagsAccel(Header(Time(i, 0), 'world'),
                               Accel(Vector3(0.1 * i, 0, 0), Vector3(0, 0, -i)))
            writer.write(accel, 1001 + 2 * i, store.serialize_cdr(msg, ACCEL))
    for target in (path, next(path.glob('*.mcap'))):
        with bag.open_bag(target) as reader:
            assert not reader.truncated
            assert sorted(reader.topics()) == [bag.TopicInfo('/clock', CLOCK, 30),
                                               bag.TopicInfo('/robot3/cmd_accel', ACCEL, 30)]
            messages = list(reader.messages())
            assert [m.log_time_ns for m in messages] == list(range(1000, 1060))
            decoded = [bag.deserialize(m.data, m.type) for m in messages[1::2]]
            assert [d.accel.angular.z for d in decoded] == [-float(i) for i in range(30)]
            assert decoded[3].header.frame_id == 'world'


def _complete_chunk_messages(data):
    """Messages the mcap library's stream reader gets out of a cut file (an oracle)."""
    found = []
    try:
        for record in StreamReader(io.BytesIO(data)).records:
            if type(record).__name__ == 'Message':
                found.append(record.log_time)
    except (McapError, EOFError, ValueError, Exception):  # the cut: end of what is readable
        pass
    return found


@pytest.mark.parametrize('where', [0.5, 0.3, 0.6])
def test_truncated_file_yields_complete_chunks_and_says_so(written, tmp_path, where):
    path, sent = written
    data = (path / 'run1_0.mcap').read_bytes()
    cut = data[:int(len(data) * where)]
    expected = _complete_chunk_messages(cut)
    assert 0 < len(expected) < len(sent)
    directory = tmp_path / 'cut'
    directory.mkdir()
    (directory / 'cut_0.mcap').write_bytes(cut)  # as after a crash: no metadata.yaml
    with bag.open_bag(directory) as reader:
        assert reader.truncated
        assert 'the file is cut inside a' in reader.truncation_reason
        messages = list(reader.messages())
        assert [m.log_time_ns for m in messages] == expected
        assert [(m.topic, m.log_time_ns) for m in messages] == sent[:len(expected)]
        assert sum(t.count for t in reader.topics()) == len(expected)
        assert bag.deserialize(messages[-1].data, messages[-1].type) is not None
    # With the metadata.yaml of the complete bag beside it, the counts are still the file's.
    shutil.copy(path / 'metadata.yaml', directory / 'metadata.yaml')
    (directory / 'run1_0.mcap').write_bytes(cut)
    with bag.open_bag(directory) as reader:
        assert reader.truncated
        assert sum(t.count for t in reader.topics()) == len(expected)


def test_file_cut_in_its_summary_loses_nothing(written, tmp_path):
    path, sent = written
    data = (path / 'run1_0.mcap').read_bytes()
    target = tmp_path / 'cut_summary.mcap'
    target.write_bytes(data[:-50])
    with bag.open_bag(target) as reader:
        assert reader.truncated and 'every message is intact' in reader.truncation_reason
        assert [(m.topic, m.log_time_ns) for m in reader.messages()] == sent


def test_empty_and_garbage_files(tmp_path):
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    with bag.open_bag(empty) as reader:
        assert reader.truncated and list(reader.messages()) == [] and reader.topics() == []
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(b'not an mcap file at all')
    with pytest.raises(bag.BagError, match='not an MCAP file'):
        bag.open_bag(garbage)
    with pytest.raises(bag.BagError, match='no bag'):
        bag.open_bag(tmp_path / 'missing')
    (tmp_path / 'nothing').mkdir()
    with pytest.raises(bag.BagError, match='neither metadata.yaml nor'):
        bag.open_bag(tmp_path / 'nothing')


def test_log_time_order_across_overlapping_chunks(tmp_path):
    serialize = rclpy_serialization.serialize_message
    times = list(range(0, 3000, 3))
    random.Random(7).shuffle(times)  # chunks overlap in time everywhere
    path = tmp_path / 'shuffled'
    with bag.BagWriter(path, chunk_size=2048) as writer:
        writer.add_topic('/clock', CLOCK)
        writer.add_topic('/robot2/cmd_accel', ACCEL)
        for k, t in enumerate(times):
            if k % 2:
                writer.write('/clock', serialize(_clock(t)), t)
            else:
                writer.write('/robot2/cmd_accel', serialize(_accel(t)), t)
    with open(path / 'shuffled_0.mcap', 'rb') as stream:
        oracle = [m.log_time for _, _, m in make_reader(stream).iter_messages(
            log_time_order=True)]
    with bag.open_bag(path) as reader:
        got = [m.log_time_ns for m in reader.messages()]
        assert got == sorted(times) == oracle
        clock_times = [m.log_time_ns for m in reader.messages(topics={'/clock'})]
        assert clock_times == sorted(t for k, t in enumerate(times) if k % 2)


def test_metadata_yaml_written_on_close_after_an_error(tmp_path):
    serialize = rclpy_serialization.serialize_message
    path = tmp_path / 'failed'
    with pytest.raises(RuntimeError, match='boom'):
        with bag.BagWriter(path, chunk_size=1024) as writer:
            writer.add_topic('/clock', CLOCK)
            for i in range(50):
                writer.write('/clock', serialize(_clock(i)), 10 + i)
            raise RuntimeError('boom')
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == 50
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as reader:
        assert sum(1 for _ in reader.messages()) == 50

    # Finishing the file itself fails (say, the disk is full): metadata.yaml still appears,
    # counting the chunks that reached the file, and the error is not swallowed.
    path = tmp_path / 'broken'
    writer = bag.BagWriter(path, chunk_size=400)
    writer.add_topic('/clock', CLOCK)
    for i in range(30):
        writer.write('/clock', serialize(_clock(i)), 10 + i)
    writer.flush()
    in_file = writer.message_count
    writer.write('/clock', serialize(_clock(99)), 99)

    def fail(_):
        raise OSError(28, 'No space left on device')
    writer._compress = fail
    with pytest.raises(OSError):
        writer.close()
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == in_file == 30
    with bag.open_bag(path) as reader:
        assert reader.truncated and reader.message_count == 30
    with pytest.raises(ValueError, match='closed'):
        writer.write('/clock', b'', 1)


def test_writer_refuses_existing_bag_and_bad_arguments(tmp_path, written):
    path, _ = written
    before = sorted(p.name for p in path.iterdir())
    with pytest.raises(FileExistsError, match='refusing to overwrite'):
        bag.BagWriter(path)
    assert sorted(p.name for p in path.iterdir()) == before
    with pytest.raises(ValueError, match='compression'):
        bag.BagWriter(tmp_path / 'x', compression='bz2')
    empty = tmp_path / 'empty_dir'
    empty.mkdir()
    with bag.BagWriter(empty) as writer:  # an empty directory is fine
        writer.add_topic('/clock', CLOCK)
        with pytest.raises(ValueError, match='already in the bag'):
            writer.add_topic('/clock', ODOM)
        with pytest.raises(ValueError, match='unknown topic'):
            writer.write('/nope', b'', 1)
    with bag.open_bag(empty) as reader:
        assert reader.topics() == [bag.TopicInfo('/clock', CLOCK, 0)]
        assert list(reader.messages()) == []


def test_qos_yaml_is_what_rosbags_and_rosbag2_parse(tmp_path):
    from rosbags.rosbag2.metadata import parse_qos
    text = bag.qos_profiles_yaml([
        bag.qos_profile(reliability='best_effort', durability='transient_local',
                        deadline=1_500_000_000),
        bag.qos_profile()])
    assert text.startswith('- history: unknown\n  depth: 0\n  reliability: best_effort\n')
    first, second = parse_qos(text)
    assert first.reliability.name == 'BEST_EFFORT'
    assert first.durability.name == 'TRANSIENT_LOCAL'
    assert (first.deadline.sec, first.deadline.nsec) == (1, 500_000_000)
    assert second.reliability.name == 'RELIABLE'
    assert bag.parse_qos_profiles(text)[1]['liveliness'] == 'automatic'
    assert bag.qos_profiles_yaml([]) == '[]'


def test_message_definitions_follow_rosbag2(tmp_path):
    encoding, text = bag.message_definition('geometry_msgs/msg/AccelStamped')
    assert encoding == 'ros2msg'
    sections = text.split('\n' + '=' * 80 + '\n')
    headers = [s.splitlines()[0] for s in sections[1:]]
    # depth first, dependencies of each type in sorted order, each type once
    assert headers == ['MSG: geometry_msgs/Accel', 'MSG: geometry_msgs/Vector3',
                       'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert bag.message_definition('rosgraph_msgs/Clock') == bag.message_definition(CLOCK)
    with pytest.raises(LookupError):
        bag.message_definition('no_such_msgs/msg/Thing')
    assert bag.type_description_hash('no_such_msgs/msg/Thing') == ''
    assert Path(bag.share_directory('nav_msgs'), 'msg', 'Odometry.json').is_file()
