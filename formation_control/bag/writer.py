"""BagWriter: rosbag2-compatible MCAP bags (``metadata.yaml`` + one ``.mcap`` file), fast.

In the MCAP file every message type has one ``ros2msg`` schema holding the type's ``.msg`` text
followed by the text of every type it depends on (each after a line of 80 ``=`` and a
``MSG: pkg/Type`` line), every topic one channel with message encoding ``cdr`` and the channel
metadata ``offered_qos_profiles`` (the publishers' QoS as YAML text) and ``topic_type_hash``
(RIHS01). Messages stay in their serialized CDR form. The records are written here directly
(the layout of formation_control.bag.mcap_format; the ``mcap`` library reads the result): the
``mcap`` library's writer costs about 9 us per message, this one under 2 us.
"""

from __future__ import annotations

import functools
from pathlib import Path
import struct
from typing import Dict, List, NamedTuple, Optional, Tuple
import zlib

from formation_control.bag.definitions import message_definition, split_type, \
    type_description_hash
from formation_control.bag.mcap_format import (
    CHUNK_HEAD, FOOTER, MCAP_MAGIC, MSG, OP_CHANNEL, OP_CHUNK, OP_CHUNK_INDEX, OP_DATA_END,
    OP_FOOTER, OP_HEADER, OP_MESSAGE, OP_MESSAGE_INDEX, OP_METADATA, OP_METADATA_INDEX,
    OP_SCHEMA, OP_STATISTICS, OP_SUMMARY_OFFSET, pack_map, pack_record, pack_str, REC, STATS,
    U16, U32, U64)
from formation_control.bag.errors import BagWriteError
from formation_control.bag.metadata import bagfile_information, METADATA_FILE, \
    serialized_metadata, write_metadata

__all__ = ['BagWriteError', 'BagWriter', 'COMPRESSIONS', 'DEFAULT_CHUNK_SIZE']

DEFAULT_CHUNK_SIZE = 768 * 1024  # the C++ MCAP writer's default, which rosbag2 uses
COMPRESSIONS = ('zstd', 'lz4', 'none')


class _Topic(NamedTuple):
    channel_id: int
    name: str
    type: str
    qos_yaml: str
    type_hash: str


class BagWriter:
    """Write a rosbag2 (MCAP storage) bag: ``<path>/metadata.yaml`` + ``<path>/<name>_0.mcap``.

    ``compression`` is the MCAP chunk compression (``zstd``, ``lz4`` or ``none``); as with
    rosbag2's MCAP storage it is internal to the file, so metadata.yaml's compression fields stay
    empty. ``chunk_size`` is the uncompressed chunk size at which a chunk is finished and
    written. The directory must not exist yet, or be empty: an existing bag is never
    overwritten (FileExistsError).

    Use as a context manager or call :meth:`close`; ``close`` writes metadata.yaml even when
    finishing the MCAP file failed, and the counts in it are those of the chunks that reached the
    file.
    """

    def __init__(self, path, compression: str = 'zstd', chunk_size: int = DEFAULT_CHUNK_SIZE,
                 *, compression_level: Optional[int] = None,
                 library: str = 'formation_control.bag'):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, "
                             f"not '{compression}'")
        if int(chunk_size) < 1:
            raise ValueError('chunk_size must be positive')
        self.path = Path(path).absolute()
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise FileExistsError(
                f"'{self.path}' already exists: refusing to overwrite an existing bag "
                '(choose another output directory or remove it)')
        if compression == 'zstd':
            import zstandard
            level = 3 if compression_level is None else int(compression_level)
            self._compress = zstandard.ZstdCompressor(level=level).compress
        elif compression == 'lz4':
            import lz4.frame
            level = 0 if compression_level is None else int(compression_level)
            self._compress = functools.partial(lz4.frame.compress, compression_level=level)
        else:
            self._compress = None
        self.compression = compression
        self._chunk_size = int(chunk_size)
        self.path.mkdir(parents=True, exist_ok=True)
        self.mcap_name = f'{self.path.name}_0.mcap'
        self.mcap_path = self.path / self.mcap_name
        # unbuffered: a failed write (a full disk) is known at once and cut off (_emit)
        self._file = open(self.mcap_path, 'wb', buffering=0)
        self._pos = 0
        self._closed = False
        self.error = None       # the OSError that stopped the writing (a full disk)
        self.dropped = 0        # messages not written because of it
        self._topics: Dict[str, _Topic] = {}
        self._topic_order: List[_Topic] = []
        self._channel_of: Dict[str, int] = {}
        self._schemas: Dict[str, int] = {}
        self._schema_records: List[bytes] = []
        self._channel_records: List[bytes] = []
        self._chunk_index_records: List[bytes] = []
        self._chunk_count = 0
        # Messages that reached the file (finished chunks) ...
        self._counts: Dict[int, int] = {}
        self._start = None
        self._end = None
        # ... and those of the chunk being built.
        self._chunk = bytearray()
        self._chunk_counts: Dict[int, int] = {}
        self._chunk_index: Dict[int, List[int]] = {}
        self._chunk_start = None
        self._chunk_end = None
        self._emit(MCAP_MAGIC)
        self._emit(pack_record(OP_HEADER, pack_str('ros2') + pack_str(library)))

    # -- API -------------------------------------------------------------------------------
    def add_topic(self, name: str, type: str, qos_profiles_yaml: str = '', *,
                  type_hash: Optional[str] = None, definition: Optional[Tuple[str, str]] = None
                  ) -> int:
        """Register a topic (MCAP schema + channel); return its channel id.

        ``qos_profiles_yaml`` is the ``offered_qos_profiles`` YAML text (see
        :func:`qos_profiles_yaml`). ``type_hash`` defaults to the installed type description's
        RIHS01 hash, ``definition`` (``(encoding, text)``) to :func:`message_definition`; a type
        whose definition is not installed gets an empty schema (rosbag2 does the same).
        Registering the same topic again with the same type returns the existing channel.
        """
        self._check_open()
        split_type(type)
        if name in self._topics:
            known = self._topics[name]
            if known.type != type:
                raise ValueError(f"topic '{name}' is already in the bag with type {known.type}, "
                                 f'not {type}')
            return known.channel_id
        schema_id = self._schemas.get(type)
        if schema_id is None:
            if definition is None:
                try:
                    definition = message_definition(type)
                except LookupError:
                    definition = ('ros2msg', '')
            schema_id = len(self._schemas) + 1
            encoding, text = definition
            record = pack_record(OP_SCHEMA, U16.pack(schema_id) + pack_str(type)
                                 + pack_str(encoding) + U32.pack(len(text.encode('utf-8')))
                                 + text.encode('utf-8'))
            self._emit(record)
            self._schemas[type] = schema_id
            self._schema_records.append(record)
        if type_hash is None:
            type_hash = type_description_hash(type)
        qos_text = qos_profiles_yaml if qos_profiles_yaml else '[]'
        channel_id = len(self._topics) + 1
        record = pack_record(OP_CHANNEL, U16.pack(channel_id) + U16.pack(schema_id)
                             + pack_str(name) + pack_str('cdr')
                             + pack_map({'offered_qos_profiles': qos_text,
                                         'topic_type_hash': type_hash}))
        self._emit(record)
        self._channel_records.append(record)
        topic = _Topic(channel_id, name, type, qos_text, type_hash)
        self._topics[name] = topic
        self._topic_order.append(topic)
        self._channel_of[name] = channel_id
        return channel_id

    def write(self, topic: str, data, log_time_ns: int, publish_time_ns: Optional[int] = None,
              sequence: int = 0) -> None:
        """Append one serialized (CDR) message; ``publish_time_ns`` defaults to the log time."""
        try:
            channel_id = self._channel_of[topic]
        except KeyError:
            self._check_open()
            if self.error is not None:
                self.dropped += 1
                return
            raise ValueError(f"unknown topic '{topic}': call add_topic() first") from None
        if self.error is not None:
            self.dropped += 1
            return
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        chunk = self._chunk
        offset = len(chunk)
        chunk += MSG.pack(OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time_ns,
                          publish_time_ns)
        chunk += data
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
            self._chunk_counts[channel_id] = 0
        index.append(log_time_ns)
        index.append(offset)
        self._chunk_counts[channel_id] += 1
        if self._chunk_start is None:
            self._chunk_start = self._chunk_end = log_time_ns
        elif log_time_ns < self._chunk_start:
            self._chunk_start = log_time_ns
        elif log_time_ns > self._chunk_end:
            self._chunk_end = log_time_ns
        if len(chunk) >= self._chunk_size:
            self._finish_chunk()

    def flush(self) -> None:
        """Finish the current chunk (if it has messages) and hand everything to the OS.

        After a flush, a crash loses nothing written so far: the reader recovers every complete
        chunk of a file that was never closed.
        """
        self._check_open()
        self._finish_chunk()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far (including the chunk being built)."""
        return sum(self._counts.values()) + sum(self._chunk_counts.values())

    @property
    def topic_counts(self) -> Dict[str, int]:
        """Per-topic message counts so far (including the chunk being built)."""
        return {t.name: self._counts.get(t.channel_id, 0) + self._chunk_counts.get(t.channel_id, 0)
                for t in self._topic_order}

    def close(self) -> None:
        """Finish the MCAP file (last chunk, summary, footer) and write metadata.yaml.

        metadata.yaml is written even if finishing the MCAP file fails; the error is then
        re-raised. Closing twice does nothing.
        """
        if self._closed:
            return
        self._closed = True
        self._channel_of = {}  # write() now raises 'closed'
        data_end = self._pos
        try:
            # also after a failed write: cutting the failed chunk off may have made room
            self._finish_file()
        except OSError as exc:
            self._cut(data_end)     # no half summary: the file ends after its last chunk
            self.error = self.error or exc
            raise BagWriteError(self.path, exc, self.dropped) from None
        finally:
            try:
                self._file.close()
            finally:
                self._write_metadata_yaml()

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"bag '{self.path}' is closed")

    def _emit(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                view = view[self._file.write(view):]
        except OSError:
            self._cut(self._pos)
            raise
        self._pos += len(data)

    def _cut(self, position: int) -> None:
        """Drop what was written after ``position`` (a record cut off by a full disk)."""
        try:
            self._file.truncate(position)
            self._file.seek(position)
        except OSError:
            pass
        self._pos = position

    def _fail(self, exc: OSError) -> None:
        """Stop writing after ``exc``: the chunk being built is dropped; raise BagWriteError."""
        self.error = exc
        self.dropped += sum(self._chunk_counts.values())
        self._chunk = bytearray()
        self._chunk_counts = {}
        self._chunk_index = {}
        self._chunk_start = self._chunk_end = None
        raise BagWriteError(self.path, exc, self.dropped)

    def _finish_chunk(self) -> None:
        if not self._chunk_counts:
            return
        raw = bytes(self._chunk)
        if self._compress is None:
            name, packed = '', raw
        else:
            name, packed = self.compression, self._compress(raw)
        body = (CHUNK_HEAD.pack(self._chunk_start, self._chunk_end, len(raw), zlib.crc32(raw))
                + pack_str(name) + U64.pack(len(packed)))
        chunk_offset = self._pos
        header = REC.pack(OP_CHUNK, len(body) + len(packed))
        indexes = []
        offsets = {}
        position = chunk_offset + len(header) + len(body) + len(packed)
        for channel_id in sorted(self._chunk_index):
            entries = self._chunk_index[channel_id]
            array = struct.pack(f'<{len(entries)}Q', *entries)
            record = pack_record(OP_MESSAGE_INDEX, U16.pack(channel_id) + U32.pack(len(array))
                                 + array)
            offsets[channel_id] = position
            position += len(record)
            indexes.append(record)
        try:
            self._emit(header + body)
            self._emit(packed)
            for record in indexes:
                self._emit(record)
        except OSError as exc:
            self._cut(chunk_offset)
            self._fail(exc)
        index_map = b''.join(U16.pack(c) + U64.pack(o) for c, o in offsets.items())
        self._chunk_index_records.append(pack_record(
            OP_CHUNK_INDEX,
            struct.pack('<QQQQ', self._chunk_start, self._chunk_end, chunk_offset,
                        len(header) + len(body) + len(packed))
            + U32.pack(len(index_map)) + index_map
            + U64.pack(position - chunk_offset - len(header) - len(body) - len(packed))
            + pack_str(name) + struct.pack('<QQ', len(packed), len(raw))))
        self._chunk_count += 1
        # The chunk is in the file: count its messages.
        for channel_id, count in self._chunk_counts.items():
            self._counts[channel_id] = self._counts.get(channel_id, 0) + count
        if self._start is None or self._chunk_start < self._start:
            self._start = self._chunk_start
        if self._end is None or self._chunk_end > self._end:
            self._end = self._chunk_end
        self._chunk = bytearray()
        self._chunk_counts = {}
        self._chunk_index = {}
        self._chunk_start = self._chunk_end = None

    def _finish_file(self) -> None:
        self._finish_chunk()
        metadata_offset = self._pos
        serialized = serialized_metadata(self._metadata())
        record = pack_record(OP_METADATA, pack_str('rosbag2')
                             + pack_map({'serialized_metadata': serialized}))
        self._emit(record)
        metadata_index = pack_record(OP_METADATA_INDEX, U64.pack(metadata_offset)
                                     + U64.pack(len(record)) + pack_str('rosbag2'))
        self._emit(pack_record(OP_DATA_END, U32.pack(0)))
        counts = b''.join(U16.pack(c) + U64.pack(n) for c, n in sorted(self._counts.items()))
        statistics = pack_record(OP_STATISTICS, STATS.pack(
            sum(self._counts.values()), len(self._schemas), len(self._topics), 0, 1,
            self._chunk_count, self._start or 0, self._end or 0)
            + U32.pack(len(counts)) + counts)
        summary_start = self._pos
        summary = bytearray()
        groups = []
        for opcode, records in ((OP_SCHEMA, self._schema_records),
                                (OP_CHANNEL, self._channel_records),
                                (OP_STATISTICS, [statistics]),
                                (OP_CHUNK_INDEX, self._chunk_index_records),
                                (OP_METADATA_INDEX, [metadata_index])):
            if records:
                start = len(summary)
                for item in records:
                    summary += item
                groups.append((opcode, summary_start + start, len(summary) - start))
        offsets_start = summary_start + len(summary)
        for opcode, start, length in groups:
            summary += pack_record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', opcode, start, length))
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack('<BQQQ', OP_FOOTER, 20, summary_start, offsets_start), crc)
        self._emit(bytes(summary))
        self._emit(FOOTER.pack(OP_FOOTER, 20, summary_start, offsets_start, crc))
        self._emit(MCAP_MAGIC)

    def _metadata(self) -> Dict[str, object]:
        """Return the rosbag2_bagfile_information mapping for what reached the file."""
        return bagfile_information(self.mcap_name, self._topic_order, self._counts,
                                   self._start, self._end)

    def _write_metadata_yaml(self) -> None:
        try:
            write_metadata(self.path, self._metadata())
        except OSError as exc:
            self.error = self.error or exc
            raise BagWriteError(self.path, exc, self.dropped, METADATA_FILE) from None
