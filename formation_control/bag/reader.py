"""BagReader and open_bag: a rosbag2 MCAP bag (or bare .mcap files) read as one stream.

Nothing here imports rclpy: messages stay serialized CDR (formation_control.bag.messages
deserializes on request), so the analysis tools read bags without a ROS context.
"""

from __future__ import annotations

import heapq
import operator
from pathlib import Path
import re
from typing import Dict, Iterable, Iterator, List, NamedTuple, Optional, Union

from formation_control.bag.errors import BagError
from formation_control.bag.mcap_reader import BagMessage, McapFile
from formation_control.bag.metadata import METADATA_FILE, read_metadata

__all__ = ['BagMessage', 'BagReader', 'TopicInfo', 'open_bag']


class TopicInfo(NamedTuple):
    """A topic of a bag: name, type (``pkg/msg/Type``) and number of readable messages."""

    name: str
    type: str
    count: int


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
        self._files: List[McapFile] = []
        try:
            for file in self.files:
                self._files.append(McapFile(file))
        except BaseException:
            self.close()
            raise

    def _files_of_directory(self) -> List[Path]:
        if (self.path / METADATA_FILE).is_file():
            self.metadata, files = read_metadata(self.path)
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


def open_bag(path: Union[str, Path]) -> BagReader:
    """Open a bag for reading: a rosbag2 directory (with or without metadata.yaml) or a .mcap.

    Raises BagError when there is no readable bag there. A file that was cut off opens: see
    ``BagReader.truncated``.
    """
    return BagReader(path)
