"""Rosbag2-compatible MCAP bags: a fast writer and a streaming, truncation-tolerant reader.

A bag is a rosbag2 directory, as ``ros2 bag record -s mcap`` (Jazzy) writes it::

    <bag>/metadata.yaml        rosbag2 metadata, version 9
    <bag>/<bag>_0.mcap         MCAP, profile ``ros2``

In the MCAP file every message type has one ``ros2msg`` schema holding the type's ``.msg`` text
followed by the text of every type it depends on (each after a line of 80 ``=`` and a
``MSG: pkg/Type`` line), every topic one channel with message encoding ``cdr`` and the channel
metadata ``offered_qos_profiles`` (the publishers' QoS as YAML text) and ``topic_type_hash``
(RIHS01). Messages stay in their serialized CDR form: nothing here deserializes on the way in or
out, except :func:`deserialize` on request.

The module does not import rclpy (only :func:`deserialize` does, when called), so the analysis
tools can read bags without a ROS context. The MCAP records are written and parsed here
directly (the layout follows the MCAP specification; the ``mcap`` library reads the result):
the ``mcap`` library's writer costs about 9 us per message, this one under 2 us.

Reading streams one chunk at a time in log-time order. A file that was not closed (the recorder
was killed, the disk filled up) has no summary: it is then scanned record by record, every
message of every complete chunk is yielded and the reader reports ``truncated`` with a reason
instead of raising.
"""

from __future__ import annotations

import functools
import heapq
import importlib
import json
import operator
import os
from pathlib import Path
import re
import struct
import sys
from typing import Dict, Iterable, Iterator, List, NamedTuple, Optional, Sequence, Tuple
import zlib

import yaml

__all__ = [
    'BagError', 'BagMessage', 'BagReader', 'BagWriter', 'TopicInfo', 'deserialize',
    'get_message_class', 'message_definition', 'open_bag', 'parse_qos_profiles', 'qos_profile',
    'qos_profiles_yaml', 'share_directory', 'type_description_hash',
]

ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9
METADATA_FILE = 'metadata.yaml'
DEFAULT_CHUNK_SIZE = 768 * 1024  # the C++ MCAP writer's default, which rosbag2 uses
COMPRESSIONS = ('zstd', 'lz4', 'none')

MCAP_MAGIC = b'\x89MCAP0\r\n'
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F
_OP_NAMES = {
    OP_HEADER: 'header', OP_FOOTER: 'footer', OP_SCHEMA: 'schema', OP_CHANNEL: 'channel',
    OP_MESSAGE: 'message', OP_CHUNK: 'chunk', OP_MESSAGE_INDEX: 'message index',
    OP_CHUNK_INDEX: 'chunk index', OP_ATTACHMENT: 'attachment',
    OP_ATTACHMENT_INDEX: 'attachment index', OP_STATISTICS: 'statistics',
    OP_METADATA: 'metadata', OP_METADATA_INDEX: 'metadata index',
    OP_SUMMARY_OFFSET: 'summary offset', OP_DATA_END: 'data end',
}

_REC = struct.Struct('<BQ')             # opcode, record length
_MSG = struct.Struct('<BQHIQQ')         # record prefix + channel id, sequence, log/publish time
_MSG_BODY = struct.Struct('<HIQQ')
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_FOOTER = struct.Struct('<BQQQI')       # opcode, length 20, summary start, offsets start, crc
_FOOTER_SIZE = _FOOTER.size             # 29
_CHUNK_HEAD = struct.Struct('<QQQI')    # start, end, uncompressed size, uncompressed crc
_STATS = struct.Struct('<QHIIIIQQ')     # messages, schemas, channels, attachments, metadata,
#                                         chunks, message start and end time


class BagError(Exception):
    """A bag cannot be opened or written (missing, not MCAP, unsupported, ...)."""


# --------------------------------------------------------------------------------------------
# Message definitions and type hashes, from the interface files the message packages ship.
# --------------------------------------------------------------------------------------------

def _split_type(type_name: str) -> Tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into (pkg, 'msg', 'Type')."""
    parts = type_name.strip().split('/')
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    if len(parts) == 3 and all(parts):
        return parts[0], parts[1], parts[2]
    raise ValueError(f"'{type_name}' is not a ROS interface type name (pkg/msg/Type)")


@functools.lru_cache(maxsize=None)
def share_directory(package: str) -> Path:
    """Return the share directory of an installed ROS package.

    Asks ``ament_index_python`` first, then looks in ``<prefix>/share/<package>`` for the
    prefixes in ``AMENT_PREFIX_PATH``, the running Python's prefix and ``VIRTUAL_ENV`` (the
    PyPI wheels install the interface files there and set no ``AMENT_PREFIX_PATH``).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(package))
    except Exception:  # not installed, no AMENT_PREFIX_PATH, package not in the index
        pass
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes += [sys.prefix, os.environ.get('VIRTUAL_ENV', ''), sys.base_prefix]
    for prefix in prefixes:
        if prefix and (Path(prefix) / 'share' / package).is_dir():
            return Path(prefix) / 'share' / package
    raise LookupError(f"ROS package '{package}' not found (no share/{package} directory)")


_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string', 'wstring'))
# The field-type pattern rosbag2's MCAP storage uses to find a .msg file's dependencies.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_DEFINITION_RULE = '=' * 80 + '\n'


def _msg_dependencies(text: str, package: str) -> List[str]:
    deps = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if '/' in name else f'{package}/{name}')
    return sorted(deps)


def _interface_file(type_name: str, extension: str) -> Path:
    package, namespace, name = _split_type(type_name)
    path = share_directory(package) / namespace / f'{name}{extension}'
    if not path.is_file():
        raise LookupError(f'no {extension} file for {type_name} ({path})')
    return path


def _full_text(root: str, extension: str) -> str:
    """Concatenate a definition with its dependencies, depth first, as rosbag2 does."""
    seen = set()
    tag = 'MSG' if extension == '.msg' else 'IDL'

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise LookupError(f'definition of {root} nests too deep')
        text = _interface_file(type_name, extension).read_text(encoding='utf-8')
        if extension == '.msg':
            deps = _msg_dependencies(text, _split_type(type_name)[0])
        else:
            deps = sorted(set(_IDL_INCLUDE.findall(text)))
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                text += '\n' + _DEFINITION_RULE + f'{tag}: {dep}\n' + append(dep, depth - 1)
        return text

    if extension == '.msg':
        return append(root, 50)
    return _DEFINITION_RULE + f'IDL: {root}\n' + append(root, 50)


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> Tuple[str, str]:
    """Return ``(schema_encoding, text)`` of a message type, as rosbag2 stores it in MCAP.

    The text is the type's ``.msg`` file followed by every (recursive) dependency, each
    introduced by a line of 80 ``=`` and ``MSG: pkg/Type``; encoding ``ros2msg``. Without a
    ``.msg`` file the ``.idl`` files are used (``ros2idl``). Raises LookupError if neither is
    installed.
    """
    package, namespace, name = _split_type(type_name)
    root = f'{package}/{namespace}/{name}'
    try:
        return 'ros2msg', _full_text(f'{package}/{name}' if namespace == 'msg' else root, '.msg')
    except LookupError:
        return 'ros2idl', _full_text(root, '.idl')


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """Return the RIHS01 type hash of a message type from its shipped ``.json`` description.

    Returns '' when the description is not installed.
    """
    package, namespace, name = _split_type(type_name)
    full = f'{package}/{namespace}/{name}'
    try:
        data = json.loads(_interface_file(full, '.json').read_text(encoding='utf-8'))
    except (LookupError, ValueError, OSError):
        return ''
    for entry in data.get('type_hashes', []):
        if entry.get('type_name') == full:
            return entry.get('hash_string', '')
    return ''


# --------------------------------------------------------------------------------------------
# QoS profiles as rosbag2 (metadata version 9) writes them.
# --------------------------------------------------------------------------------------------

INFINITE_DURATION_NS = 0x7FFFFFFFFFFFFFFF  # RMW_DURATION_INFINITE
_QOS_KEYS = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
             'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions')
_QOS_TIMES = ('deadline', 'lifespan', 'liveliness_lease_duration')


def _duration(value) -> Dict[str, int]:
    if value is None:
        value = INFINITE_DURATION_NS
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    return {'sec': int(value) // 1_000_000_000, 'nsec': int(value) % 1_000_000_000}


def qos_profile(history: str = 'unknown', depth: int = 0, reliability: str = 'reliable',
                durability: str = 'volatile', deadline=None, lifespan=None,
                liveliness: str = 'automatic', liveliness_lease_duration=None,
                avoid_ros_namespace_conventions: bool = False) -> Dict[str, object]:
    """Return one offered-QoS entry in rosbag2's layout (policy names as rmw spells them).

    Durations are nanoseconds (None: infinite) or ``{'sec': s, 'nsec': ns}``. The defaults are
    what a publisher with the default reliable, volatile QoS reports through the graph
    (history is not part of what a publisher offers: ``unknown``, depth 0).
    """
    return {
        'history': str(history), 'depth': int(depth), 'reliability': str(reliability),
        'durability': str(durability), 'deadline': _duration(deadline),
        'lifespan': _duration(lifespan), 'liveliness': str(liveliness),
        'liveliness_lease_duration': _duration(liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles: Sequence[Dict[str, object]]) -> str:
    """Serialize offered QoS profiles to ``offered_qos_profiles`` YAML text.

    The layout is rosbag2's (yaml-cpp block style), as it stores the text in MCAP channel
    metadata.
    """
    if not profiles:
        return '[]'
    lines: List[str] = []
    for raw in profiles:
        profile = qos_profile(**{k: raw[k] for k in _QOS_KEYS if k in raw})
        lines += _yaml_list_item(_yaml_mapping(profile, 2), 0)
    return '\n'.join(lines)


def parse_qos_profiles(text) -> List[Dict[str, object]]:
    """Parse ``offered_qos_profiles`` (YAML text or an already parsed list) to a list of dicts.

    Anything unparsable gives an empty list.
    """
    if isinstance(text, list):
        return text
    if not text:
        return []
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return []
    return value if isinstance(value, list) else []


# --------------------------------------------------------------------------------------------
# A small YAML emitter with yaml-cpp's block layout (what rosbag2's metadata.yaml looks like).
# --------------------------------------------------------------------------------------------

_PLAIN = re.compile(r'[A-Za-z_/.][A-Za-z0-9_/.\-]*')
_YAML_WORDS = frozenset(('true', 'false', 'yes', 'no', 'on', 'off', 'null', 'y', 'n'))


def _yaml_scalar(value) -> str:
    if value is None:
        return '~'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (int, float)):
        return repr(value)
    text = str(value)
    if _PLAIN.fullmatch(text) and text.lower() not in _YAML_WORDS:
        return text
    return json.dumps(text, ensure_ascii=False)


def _yaml_list_item(lines: List[str], indent: int) -> List[str]:
    """Turn the lines of a value emitted at ``indent + 2`` into one ``- `` sequence entry."""
    first = ' ' * indent + '- ' + lines[0][indent + 2:]
    return [first] + lines[1:]


def _yaml_value(key: str, value, indent: int) -> List[str]:
    pad = ' ' * indent
    if isinstance(value, dict) and value:
        return [f'{pad}{key}:'] + _yaml_mapping(value, indent + 2)
    if isinstance(value, (list, tuple)) and value:
        lines = [f'{pad}{key}:']
        for item in value:
            if isinstance(item, dict) and item:
                lines += _yaml_list_item(_yaml_mapping(item, indent + 4), indent + 2)
            else:
                lines.append(f'{pad}  - {_yaml_scalar(item)}')
        return lines
    if isinstance(value, dict):
        return [f'{pad}{key}: {{}}']
    if isinstance(value, (list, tuple)):
        return [f'{pad}{key}: []']
    return [f'{pad}{key}: {_yaml_scalar(value)}']


def _yaml_mapping(mapping: Dict[str, object], indent: int) -> List[str]:
    lines: List[str] = []
    for key, value in mapping.items():
        lines += _yaml_value(key, value, indent)
    return lines


# --------------------------------------------------------------------------------------------
# Writing.
# --------------------------------------------------------------------------------------------

def _str(text: str) -> bytes:
    data = text.encode('utf-8')
    return _U32.pack(len(data)) + data


def _map(pairs: Dict[str, str]) -> bytes:
    body = b''.join(_str(k) + _str(v) for k, v in pairs.items())
    return _U32.pack(len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return _REC.pack(opcode, len(body)) + body


class _Topic(NamedTuple):
    channel_id: int
    name: str
    type: str
    qos_yaml: str
    type_hash: str


class BagWriteError(OSError):
    """Writing a bag failed (a full disk): what was written before stays readable."""

    def __init__(self, path, cause, dropped=0, what=None):
        self.cause = cause
        self.dropped = dropped
        reason = cause.strerror or str(cause)
        super().__init__(cause.errno, f"cannot write {what or 'the bag'} in '{path}': {reason}")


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
                 library: str = 'formation_control bag.py'):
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
        self._emit(_record(OP_HEADER, _str('ros2') + _str(library)))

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
        _split_type(type)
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
            record = _record(OP_SCHEMA, _U16.pack(schema_id) + _str(type) + _str(encoding)
                             + _U32.pack(len(text.encode('utf-8'))) + text.encode('utf-8'))
            self._emit(record)
            self._schemas[type] = schema_id
            self._schema_records.append(record)
        if type_hash is None:
            type_hash = type_description_hash(type)
        qos_text = qos_profiles_yaml if qos_profiles_yaml else '[]'
        channel_id = len(self._topics) + 1
        record = _record(OP_CHANNEL, _U16.pack(channel_id) + _U16.pack(schema_id) + _str(name)
                         + _str('cdr') + _map({'offered_qos_profiles': qos_text,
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
        chunk += _MSG.pack(OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time_ns,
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
        body = (_CHUNK_HEAD.pack(self._chunk_start, self._chunk_end, len(raw), zlib.crc32(raw))
                + _str(name) + _U64.pack(len(packed)))
        chunk_offset = self._pos
        header = _REC.pack(OP_CHUNK, len(body) + len(packed))
        indexes = []
        offsets = {}
        position = chunk_offset + len(header) + len(body) + len(packed)
        for channel_id in sorted(self._chunk_index):
            entries = self._chunk_index[channel_id]
            array = struct.pack(f'<{len(entries)}Q', *entries)
            record = _record(OP_MESSAGE_INDEX, _U16.pack(channel_id) + _U32.pack(len(array))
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
        index_map = b''.join(_U16.pack(c) + _U64.pack(o) for c, o in offsets.items())
        self._chunk_index_records.append(_record(
            OP_CHUNK_INDEX,
            struct.pack('<QQQQ', self._chunk_start, self._chunk_end, chunk_offset,
                        len(header) + len(body) + len(packed))
            + _U32.pack(len(index_map)) + index_map
            + _U64.pack(position - chunk_offset - len(header) - len(body) - len(packed))
            + _str(name) + struct.pack('<QQ', len(packed), len(raw))))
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
        serialized = '\n'.join(_yaml_mapping(self._metadata(), 0)) + '\n'
        record = _record(OP_METADATA, _str('rosbag2') + _map({'serialized_metadata': serialized}))
        self._emit(record)
        metadata_index = _record(OP_METADATA_INDEX, _U64.pack(metadata_offset)
                                 + _U64.pack(len(record)) + _str('rosbag2'))
        self._emit(_record(OP_DATA_END, _U32.pack(0)))
        counts = b''.join(_U16.pack(c) + _U64.pack(n) for c, n in sorted(self._counts.items()))
        statistics = _record(OP_STATISTICS, _STATS.pack(
            sum(self._counts.values()), len(self._schemas), len(self._topics), 0, 1,
            self._chunk_count, self._start or 0, self._end or 0)
            + _U32.pack(len(counts)) + counts)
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
            summary += _record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', opcode, start, length))
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack('<BQQQ', OP_FOOTER, 20, summary_start, offsets_start), crc)
        self._emit(bytes(summary))
        self._emit(_FOOTER.pack(OP_FOOTER, 20, summary_start, offsets_start, crc))
        self._emit(MCAP_MAGIC)

    def _metadata(self) -> Dict[str, object]:
        """Return the rosbag2_bagfile_information mapping for what reached the file."""
        start = self._start or 0
        duration = (self._end - self._start) if self._start is not None else 0
        total = sum(self._counts.values())
        topics = [{
            'topic_metadata': {
                'name': t.name, 'type': t.type, 'serialization_format': 'cdr',
                'offered_qos_profiles': parse_qos_profiles(t.qos_yaml),
                'type_description_hash': t.type_hash,
            },
            'message_count': self._counts.get(t.channel_id, 0),
        } for t in self._topic_order]
        return {
            'version': METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [self.mcap_name],
            'files': [{
                'path': self.mcap_name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': total,
            }],
            'custom_data': None,
            'ros_distro': ROS_DISTRO,
        }

    def _write_metadata_yaml(self) -> None:
        text = '\n'.join(_yaml_value('rosbag2_bagfile_information', self._metadata(), 0)) + '\n'
        tmp = self.path / (METADATA_FILE + '.tmp')
        try:
            tmp.write_text(text, encoding='utf-8')
            os.replace(tmp, self.path / METADATA_FILE)
        except OSError as exc:
            tmp.unlink(missing_ok=True)     # no stray .tmp on a full disk
            self.error = self.error or exc
            raise BagWriteError(self.path, exc, self.dropped, METADATA_FILE) from None


# --------------------------------------------------------------------------------------------
# Reading.
# --------------------------------------------------------------------------------------------

class TopicInfo(NamedTuple):
    """A topic of a bag: name, type (``pkg/msg/Type``) and number of readable messages."""

    name: str
    type: str
    count: int


class BagMessage(NamedTuple):
    """One serialized message, as :meth:`BagReader.messages` yields it."""

    topic: str
    type: str
    log_time_ns: int
    data: bytes


class _Channel(NamedTuple):
    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: Dict[str, str]


class _Schema(NamedTuple):
    id: int
    name: str
    encoding: str
    data: bytes


class _Block(NamedTuple):
    """A readable unit of a file: a chunk, or a run of messages outside chunks."""

    start: int             # earliest log time in it
    end: int               # latest log time in it
    offset: int            # file offset of its first record (also the tie-breaker)
    length: int            # chunk: record length including the 9-byte prefix
    messages: tuple        # loose messages: ((offset, length), ...); chunk: ()
    channels: frozenset    # channel ids in it, when known (from the chunk index); else empty


class _ChunkError(Exception):
    pass


def _read_str(buf, pos: int) -> Tuple[str, int]:
    (size,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + size
    if end > len(buf):
        raise struct.error('string runs past the record')
    return bytes(buf[pos + 4:end]).decode('utf-8', 'replace'), end


def _read_map(buf, pos: int, key_value) -> Tuple[dict, int]:
    (size,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + size
    out = {}
    while pos < end:
        key, value, pos = key_value(buf, pos)
        out[key] = value
    return out, end


def _kv_str(buf, pos):
    key, pos = _read_str(buf, pos)
    value, pos = _read_str(buf, pos)
    return key, value, pos


def _kv_u16_u64(buf, pos):
    key, value = struct.unpack_from('<HQ', buf, pos)
    return key, value, pos + 10


def _parse_schema(body) -> _Schema:
    (schema_id,) = _U16.unpack_from(body, 0)
    name, pos = _read_str(body, 2)
    encoding, pos = _read_str(body, pos)
    (size,) = _U32.unpack_from(body, pos)
    return _Schema(schema_id, name, encoding, bytes(body[pos + 4:pos + 4 + size]))


def _parse_channel(body) -> _Channel:
    channel_id, schema_id = struct.unpack_from('<HH', body, 0)
    topic, pos = _read_str(body, 4)
    encoding, pos = _read_str(body, pos)
    metadata, _ = _read_map(body, pos, _kv_str)
    return _Channel(channel_id, schema_id, topic, encoding, metadata)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(data)
    raise _ChunkError(f"unsupported chunk compression '{compression}'")


class _McapFile:
    """One MCAP file: its schemas, channels and blocks, from the summary or from a scan."""

    def __init__(self, path: Path):
        self.path = path
        self.schemas: Dict[int, _Schema] = {}
        self.channels: Dict[int, _Channel] = {}
        self.blocks: List[_Block] = []
        self.counts: Optional[Dict[int, int]] = None
        self.start_time: Optional[int] = None
        self.end_time: Optional[int] = None
        self.profile = ''
        self.truncated = False
        self.problems: List[str] = []
        self.metadata_records: Dict[str, Dict[str, str]] = {}
        self._has_footer = False
        try:
            self._file = open(path, 'rb')
        except OSError as exc:
            raise BagError(f"cannot open '{path}': {exc.strerror}") from None
        self.size = os.fstat(self._file.fileno()).st_size
        if self.size < len(MCAP_MAGIC):
            self._truncate('the file is empty' if self.size == 0 else
                           f'the file is only {self.size} bytes long')
            return
        if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            self._file.close()
            raise BagError(f"'{path}' is not an MCAP file (bad magic)")
        self._read_header()
        if not self._read_summary():
            self._scan()

    def close(self) -> None:
        self._file.close()

    def _truncate(self, reason: str) -> None:
        self.truncated = True
        self.problems.append(f'{self.path.name}: {reason}')

    def _read_at(self, offset: int, size: int) -> bytes:
        self._file.seek(offset)
        return self._file.read(size)

    def _read_header(self) -> None:
        prefix = self._read_at(8, 9)
        if len(prefix) == 9:
            opcode, length = _REC.unpack(prefix)
            if opcode == OP_HEADER and 17 + length <= self.size:
                try:
                    self.profile, _ = _read_str(self._read_at(17, length), 0)
                except (struct.error, UnicodeDecodeError):
                    pass

    # -- the summary -------------------------------------------------------------------------
    def _read_summary(self) -> bool:
        """Load schemas, channels, counts and chunk indexes from the summary; False if unusable."""
        tail = len(MCAP_MAGIC) + _FOOTER_SIZE
        if self.size < 2 * len(MCAP_MAGIC) + _FOOTER_SIZE:
            return False
        footer = self._read_at(self.size - tail, tail)
        if footer[-8:] != MCAP_MAGIC or footer[0] != OP_FOOTER:
            return False
        self._has_footer = True
        _, _, summary_start, offsets_start, crc = _FOOTER.unpack_from(footer, 0)
        footer_at = self.size - tail
        if summary_start == 0 or not 8 <= summary_start <= footer_at:
            return False
        summary = self._read_at(summary_start, footer_at - summary_start)
        if crc and zlib.crc32(footer[:1 + 8 + 16], zlib.crc32(summary)) != crc:
            self.problems.append(f'{self.path.name}: summary CRC mismatch, file scanned instead')
            return False
        schemas, channels, chunk_indexes, counts = {}, {}, [], None
        chunk_count = None
        try:
            pos = 0
            while pos < len(summary):
                opcode, length = _REC.unpack_from(summary, pos)
                body = memoryview(summary)[pos + 9:pos + 9 + length]
                if len(body) != length:
                    return False
                if opcode == OP_SCHEMA:
                    schema = _parse_schema(body)
                    schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = _parse_channel(body)
                    channels[channel.id] = channel
                elif opcode == OP_STATISTICS:
                    stats = _STATS.unpack_from(body, 0)
                    chunk_count = stats[5]
                    self.start_time, self.end_time = (stats[6], stats[7]) if stats[0] else (
                        None, None)
                    counts, _ = _read_map(body, _STATS.size, _kv_u16_u64)
                elif opcode == OP_CHUNK_INDEX:
                    start, end, offset, size = struct.unpack_from('<QQQQ', body, 0)
                    index_offsets, _ = _read_map(body, 32, _kv_u16_u64)
                    chunk_indexes.append(_Block(start, end, offset, size, (),
                                                frozenset(index_offsets)))
                pos += 9 + length
        except (struct.error, UnicodeDecodeError):
            return False
        if counts is None or (chunk_count and not chunk_indexes):
            return False  # no statistics or no chunk index: scan the data section instead
        if counts and not channels:
            return False  # channels not repeated in the summary
        if sum(counts.values()) and not chunk_indexes:
            return False  # messages outside chunks: only a scan finds them
        self.schemas, self.channels, self.blocks, self.counts = (
            schemas, channels, chunk_indexes, counts)
        return True

    # -- scanning ----------------------------------------------------------------------------
    def _scan(self) -> None:
        """Walk the top-level records (chunks are not decompressed here)."""
        pos = len(MCAP_MAGIC)
        loose: List[Tuple[int, int, int]] = []  # (log time, offset, length)

        def flush_loose():
            if loose:
                times = [t for t, _, _ in loose]
                self.blocks.append(_Block(min(times), max(times), loose[0][1], 0,
                                          tuple((o, n) for _, o, n in loose), frozenset()))
                loose.clear()

        while True:
            if pos == self.size:
                self._truncate(f'the file ends after {self.size} bytes without a summary or '
                               'footer (it was not closed)')
                break
            if pos + 9 > self.size:
                self._truncate(f'the file is cut inside a record header at byte {pos}')
                break
            opcode, length = _REC.unpack(self._read_at(pos, 9))
            end = pos + 9 + length
            if opcode == 0 or (opcode not in _OP_NAMES and opcode < 0x80):
                self._truncate(f'invalid record (opcode {opcode:#04x}) at byte {pos}: the rest '
                               'of the file is unreadable')
                break
            if end > self.size:
                self._truncate(
                    f'the file is cut inside a {_OP_NAMES.get(opcode, "unknown")} record '
                    f'(starting at byte {pos}, {end - self.size} bytes missing)')
                break
            if opcode != OP_MESSAGE or len(loose) >= 4096:
                flush_loose()
            try:
                if opcode == OP_CHUNK:
                    start, stop = struct.unpack('<QQ', self._read_at(pos + 9, 16))
                    self.blocks.append(_Block(start, stop, pos, 9 + length, (), frozenset()))
                elif opcode == OP_MESSAGE:
                    body = self._read_at(pos + 9, 22)
                    loose.append((_MSG_BODY.unpack(body)[2], pos, length))
                elif opcode == OP_SCHEMA:
                    schema = _parse_schema(self._read_at(pos + 9, length))
                    self.schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = _parse_channel(self._read_at(pos + 9, length))
                    self.channels[channel.id] = channel
                elif opcode == OP_METADATA:
                    body = self._read_at(pos + 9, length)
                    name, at = _read_str(body, 0)
                    self.metadata_records[name], _ = _read_map(body, at, _kv_str)
                elif opcode in (OP_DATA_END, OP_FOOTER):
                    if not self._has_footer:
                        self._truncate('the summary or footer at the end of the file is missing '
                                       'or cut (every message is intact)')
                    break
            except (struct.error, UnicodeDecodeError):
                self._truncate(f'unreadable {_OP_NAMES.get(opcode, "unknown")} record at '
                               f'byte {pos}')
                break
            pos = end
        flush_loose()

    # -- loading blocks ----------------------------------------------------------------------
    def load(self, block: _Block, topics: Optional[frozenset]) -> List[tuple]:
        """Return the block's messages as (log, offset, index, channel, publish, data) tuples.

        ``topics`` is the set of topic names to keep (None: all). A block that cannot be read
        gives no messages and a problem note.
        """
        wanted = None if topics is None else {
            c.id for c in self.channels.values() if c.topic in topics}
        out: List[tuple] = []
        if block.messages:
            for index, (offset, length) in enumerate(block.messages):
                body = self._read_at(offset + 9, length)
                channel, _, log_time, publish = _MSG_BODY.unpack_from(body, 0)
                if wanted is None or channel in wanted:
                    out.append((log_time, block.offset, index, channel, publish, body[22:]))
            return out
        try:
            record = self._read_at(block.offset, block.length)
            if len(record) != block.length or record[0] != OP_CHUNK:
                raise _ChunkError('no chunk record at the indexed offset')
            _, _, size, crc = _CHUNK_HEAD.unpack_from(record, 9)
            compression, pos = _read_str(record, 9 + _CHUNK_HEAD.size)
            (packed_size,) = _U64.unpack_from(record, pos)
            data = _decompress(compression, record[pos + 8:pos + 8 + packed_size], size)
            if len(data) != size:
                raise _ChunkError(f'chunk decompressed to {len(data)} bytes, not {size}')
            if crc and zlib.crc32(data) != crc:
                raise _ChunkError('chunk CRC mismatch')
            unpack = _MSG_BODY.unpack_from
            pos, index = 0, 0
            while pos < size:
                opcode = data[pos]
                (length,) = _U64.unpack_from(data, pos + 1)
                body_at = pos + 9
                pos = body_at + length
                if pos > size:
                    raise _ChunkError('record runs past the end of the chunk')
                if opcode == OP_MESSAGE:
                    channel, _, log_time, publish = unpack(data, body_at)
                    if wanted is None or channel in wanted:
                        out.append((log_time, block.offset, index, channel, publish,
                                    data[body_at + 22:pos]))
                    index += 1
                elif opcode == OP_CHANNEL:
                    channel = _parse_channel(memoryview(data)[body_at:pos])
                    self.channels.setdefault(channel.id, channel)
                    if wanted is not None and channel.topic in topics:
                        wanted.add(channel.id)
                elif opcode == OP_SCHEMA:
                    schema = _parse_schema(memoryview(data)[body_at:pos])
                    self.schemas.setdefault(schema.id, schema)
        except Exception as exc:  # a damaged chunk: zstd/lz4 errors, bad lengths, bad text
            note = f'{self.path.name}: chunk at byte {block.offset} is unreadable ({exc})'
            if note not in self.problems:
                self.problems.append(note)
            return []
        return out

    def count(self) -> Dict[int, int]:
        """Per-channel message counts (a full pass over the blocks when there is no summary)."""
        if self.counts is None:
            counts: Dict[int, int] = {}
            start = end = None
            for block in self.blocks:
                for message in self.load(block, None):
                    counts[message[3]] = counts.get(message[3], 0) + 1
                    start = message[0] if start is None else min(start, message[0])
                    end = message[0] if end is None else max(end, message[0])
            self.counts, self.start_time, self.end_time = counts, start, end
        return self.counts

    def messages(self, topics: Optional[frozenset], start_ns: Optional[int],
                 end_ns: Optional[int]) -> Iterator[BagMessage]:
        """Yield this file's messages in log-time order (ties in file order)."""
        wanted = None if topics is None else frozenset(
            c.id for c in self.channels.values() if c.topic in topics)
        blocks = [b for b in self.blocks
                  if (start_ns is None or b.end >= start_ns)
                  and (end_ns is None or b.start < end_ns)
                  and (wanted is None or not b.channels or b.channels & wanted)]
        names: Dict[int, Tuple[str, str]] = {}
        for item in _merge_blocks(blocks, lambda block: self.load(block, topics)):
            log_time = item[0]
            if (start_ns is not None and log_time < start_ns) or (
                    end_ns is not None and log_time >= end_ns):
                continue
            name_type = names.get(item[3])
            if name_type is None:
                channel = self.channels.get(item[3])
                if channel is None:
                    continue  # a message of a channel this file never defines
                schema = self.schemas.get(channel.schema_id)
                name_type = names[item[3]] = (channel.topic, schema.name if schema else '')
            yield BagMessage(name_type[0], name_type[1], log_time, item[5])


def _merge_blocks(blocks: List[_Block], load) -> Iterator[tuple]:
    """Merge the messages of (possibly overlapping) blocks into log-time order.

    Blocks are opened in order of their earliest log time; a message is released once no
    unopened block can hold an earlier one. Blocks that overlap nothing are sorted and passed
    through without the heap.
    """
    blocks = sorted(blocks, key=operator.itemgetter(0, 2))
    heap: List[tuple] = []
    count = len(blocks)
    i = 0
    while i < count or heap:
        if i < count and (not heap or blocks[i].start <= heap[0][0]):
            block = blocks[i]
            i += 1
            items = load(block)
            if not heap and (i == count or block.end < blocks[i].start):
                items.sort(key=operator.itemgetter(0, 2))
                yield from items
                continue
            for item in items:
                heapq.heappush(heap, item[:3] + (item,))
            continue
        yield heapq.heappop(heap)[3]


class BagReader:
    """A bag opened for reading: a rosbag2 directory or a bare ``.mcap`` file.

    Attributes: ``path``, ``files`` (the MCAP files, in order), ``metadata`` (the
    ``rosbag2_bagfile_information`` mapping of metadata.yaml, or None), ``truncated`` (True if a
    file was cut off: the messages of its complete chunks are still read), ``truncation_reason``
    (text or None) and ``problems`` (every issue found, including unreadable chunks).
    """

    def __init__(self, path):
        self.path = Path(path)
        self.metadata: Optional[dict] = None
        if self.path.is_dir():
            self.files = self._files_of_directory()
        elif self.path.is_file():
            self.files = [self.path]
        else:
            raise BagError(f"no bag at '{self.path}'")
        self._files: List[_McapFile] = []
        try:
            for file in self.files:
                self._files.append(_McapFile(file))
        except BaseException:
            self.close()
            raise

    def _files_of_directory(self) -> List[Path]:
        meta_path = self.path / METADATA_FILE
        if meta_path.is_file():
            try:
                info = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
                info = info['rosbag2_bagfile_information']
                names = [str(name) for name in info['relative_file_paths']]
            except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError) as exc:
                raise BagError(f"'{meta_path}' is not a rosbag2 metadata file ({exc})") from None
            if info.get('storage_identifier', 'mcap') != 'mcap':
                raise BagError(f"'{self.path}' uses storage '{info['storage_identifier']}'; "
                               'only MCAP bags are supported')
            if info.get('compression_mode'):
                raise BagError(f"'{self.path}' uses rosbag2 {info['compression_mode']} "
                               'compression, which is not supported')
            self.metadata = info
            files = [self.path / Path(name).name for name in names]
            missing = [str(f) for f in files if not f.is_file()]
            if missing:
                raise BagError(f"bag files listed in '{meta_path}' are missing: "
                               + ', '.join(missing))
            return files
        files = sorted(self.path.glob('*.mcap'), key=_file_order)
        if not files:
            raise BagError(f"'{self.path}' holds neither metadata.yaml nor an .mcap file")
        return files

    # -- information -------------------------------------------------------------------------
    @property
    def truncated(self) -> bool:
        return any(f.truncated for f in self._files)

    @property
    def truncation_reason(self) -> Optional[str]:
        reasons = [p for f in self._files if f.truncated for p in f.problems]
        return '; '.join(reasons) if reasons else None

    @property
    def problems(self) -> List[str]:
        return [p for f in self._files for p in f.problems]

    @property
    def profile(self) -> str:
        return self._files[0].profile if self._files else ''

    def topics(self) -> List[TopicInfo]:
        """Return (name, type, count) per topic; counts are of the messages that can be read."""
        found: Dict[str, list] = {}
        for file in self._files:
            counts = file.count()
            for channel in sorted(file.channels.values()):
                schema = file.schemas.get(channel.schema_id)
                entry = found.setdefault(channel.topic, [schema.name if schema else '', 0])
                entry[1] += counts.get(channel.id, 0)
        return [TopicInfo(name, type_, count) for name, (type_, count) in found.items()]

    def topic_metadata(self, topic: str) -> Dict[str, object]:
        """Return what the bag holds about a topic.

        Keys: ``type``, ``serialization_format``, ``offered_qos_profiles`` (YAML text),
        ``type_description_hash``, ``schema_encoding`` and ``message_definition``.
        """
        for file in self._files:
            file.count()
            for channel in file.channels.values():
                if channel.topic == topic:
                    schema = file.schemas.get(channel.schema_id)
                    return {
                        'type': schema.name if schema else '',
                        'serialization_format': channel.encoding,
                        'offered_qos_profiles': channel.metadata.get('offered_qos_profiles', ''),
                        'type_description_hash': channel.metadata.get('topic_type_hash', ''),
                        'schema_encoding': schema.encoding if schema else '',
                        'message_definition': schema.data.decode('utf-8', 'replace')
                        if schema else '',
                    }
        raise KeyError(f"no topic '{topic}' in bag '{self.path}'")

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics())

    @property
    def start_time_ns(self) -> Optional[int]:
        """Earliest log time of a readable message (None for an empty bag)."""
        times = [f.start_time for f in self._files if f.count() and f.start_time is not None]
        return min(times) if times else None

    @property
    def end_time_ns(self) -> Optional[int]:
        """Latest log time of a readable message (None for an empty bag)."""
        times = [f.end_time for f in self._files if f.count() and f.end_time is not None]
        return max(times) if times else None

    @property
    def duration_ns(self) -> int:
        start, end = self.start_time_ns, self.end_time_ns
        return 0 if start is None else end - start

    # -- messages ----------------------------------------------------------------------------
    def messages(self, topics: Optional[Iterable[str]] = None, *,
                 start_ns: Optional[int] = None, end_ns: Optional[int] = None
                 ) -> Iterator[BagMessage]:
        """Yield ``BagMessage(topic, type, log_time_ns, data)`` in log-time order.

        ``topics`` restricts to those topic names (a single string is one topic); ``start_ns``
        (inclusive) and ``end_ns`` (exclusive) restrict the log time. Only one chunk per file
        (more where chunks overlap in time) is held in memory at a time.
        """
        if isinstance(topics, str):
            topics = [topics]
        wanted = None if topics is None else frozenset(topics)
        streams = [f.messages(wanted, start_ns, end_ns) for f in self._files]
        if len(streams) == 1:
            return streams[0]
        return heapq.merge(*streams, key=operator.itemgetter(2))

    def close(self) -> None:
        for file in self._files:
            file.close()

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = ', truncated' if self.truncated else ''
        return f"BagReader('{self.path}', {len(self.files)} file(s){state})"


def _file_order(path: Path):
    match = re.search(r'_(\d+)\.mcap$', path.name)
    return (int(match.group(1)) if match else -1, path.name)


def open_bag(path) -> BagReader:
    """Open a bag for reading: a rosbag2 directory (with or without metadata.yaml) or a .mcap.

    Raises BagError when there is no readable bag there. A file that was cut off opens: see
    ``BagReader.truncated``.
    """
    return BagReader(path)


# --------------------------------------------------------------------------------------------
# Deserialization (imports rclpy when first used).
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def get_message_class(type_name: str):
    """Return the Python message class of ``pkg/msg/Type`` (rosidl_runtime_py if installed)."""
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        package, namespace, name = _split_type(type_name)
        try:
            return getattr(importlib.import_module(f'{package}.{namespace}'), name)
        except (ImportError, AttributeError):
            raise LookupError(f'message type {type_name} is not installed') from None
    return get_message(type_name)


def deserialize(raw: bytes, type_name: str):
    """Deserialize CDR bytes of a ``pkg/msg/Type`` message into its Python message object."""
    from rclpy.serialization import deserialize_message
    return deserialize_message(raw, get_message_class(type_name))
