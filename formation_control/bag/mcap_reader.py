"""McapFile: one MCAP file read from its summary, or record by record when it was not closed.

Reading streams one chunk at a time in log-time order. A file that was not closed (the recorder
was killed, the disk filled up) has no summary: it is then scanned record by record, every
message of every complete chunk is yielded and the file reports ``truncated`` with a reason
instead of raising.
"""

from __future__ import annotations

import heapq
import operator
import os
from pathlib import Path
import struct
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple
import zlib

from formation_control.bag.errors import BagError
from formation_control.bag.mcap_format import (
    Channel, CHUNK_HEAD, FOOTER, FOOTER_SIZE, kv_str, kv_u16_u64, MCAP_MAGIC, MSG_BODY,
    OP_CHANNEL, OP_CHUNK, OP_CHUNK_INDEX, OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE,
    OP_METADATA, OP_NAMES, OP_SCHEMA, OP_STATISTICS, parse_channel, parse_schema, read_map,
    read_str, REC, Schema, STATS, U64)

__all__ = ['BagMessage', 'McapFile']


class BagMessage(NamedTuple):
    """One serialized message, as :meth:`BagReader.messages` yields it."""

    topic: str
    type: str
    log_time_ns: int
    data: bytes


class Block(NamedTuple):
    """A readable unit of a file: a chunk, or a run of messages outside chunks."""

    start: int             # earliest log time in it
    end: int               # latest log time in it
    offset: int            # file offset of its first record (also the tie-breaker)
    length: int            # chunk: record length including the 9-byte prefix
    messages: tuple        # loose messages: ((offset, length), ...); chunk: ()
    channels: frozenset    # channel ids in it, when known (from the chunk index); else empty


class ChunkError(Exception):
    """A chunk that cannot be read (bad offset, length, CRC or compression)."""


def decompress(compression: str, data: bytes, size: int) -> bytes:
    """Return a chunk's records from its ``zstd``, ``lz4`` or uncompressed data."""
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ChunkError(f"unsupported chunk compression '{compression}'")


class McapFile:
    """One MCAP file: its schemas, channels and blocks, from the summary or from a scan."""

    def __init__(self, path: Path):
        self.path = path
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.blocks: List[Block] = []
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
            opcode, length = REC.unpack(prefix)
            if opcode == OP_HEADER and 17 + length <= self.size:
                try:
                    self.profile, _ = read_str(self._read_at(17, length), 0)
                except (struct.error, UnicodeDecodeError):
                    pass

    # -- the summary -------------------------------------------------------------------------
    def _read_summary(self) -> bool:
        """Load schemas, channels, counts and chunk indexes from the summary; False if unusable."""
        tail = len(MCAP_MAGIC) + FOOTER_SIZE
        if self.size < 2 * len(MCAP_MAGIC) + FOOTER_SIZE:
            return False
        footer = self._read_at(self.size - tail, tail)
        if footer[-8:] != MCAP_MAGIC or footer[0] != OP_FOOTER:
            return False
        self._has_footer = True
        _, _, summary_start, offsets_start, crc = FOOTER.unpack_from(footer, 0)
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
                opcode, length = REC.unpack_from(summary, pos)
                body = memoryview(summary)[pos + 9:pos + 9 + length]
                if len(body) != length:
                    return False
                if opcode == OP_SCHEMA:
                    schema = parse_schema(body)
                    schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = parse_channel(body)
                    channels[channel.id] = channel
                elif opcode == OP_STATISTICS:
                    stats = STATS.unpack_from(body, 0)
                    chunk_count = stats[5]
                    self.start_time, self.end_time = (stats[6], stats[7]) if stats[0] else (
                        None, None)
                    counts, _ = read_map(body, STATS.size, kv_u16_u64)
                elif opcode == OP_CHUNK_INDEX:
                    start, end, offset, size = struct.unpack_from('<QQQQ', body, 0)
                    index_offsets, _ = read_map(body, 32, kv_u16_u64)
                    chunk_indexes.append(Block(start, end, offset, size, (),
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
                self.blocks.append(Block(min(times), max(times), loose[0][1], 0,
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
            opcode, length = REC.unpack(self._read_at(pos, 9))
            end = pos + 9 + length
            if opcode == 0 or (opcode not in OP_NAMES and opcode < 0x80):
                self._truncate(f'invalid record (opcode {opcode:#04x}) at byte {pos}: the rest '
                               'of the file is unreadable')
                break
            if end > self.size:
                self._truncate(
                    f'the file is cut inside a {OP_NAMES.get(opcode, "unknown")} record '
                    f'(starting at byte {pos}, {end - self.size} bytes missing)')
                break
            if opcode != OP_MESSAGE or len(loose) >= 4096:
                flush_loose()
            try:
                if opcode == OP_CHUNK:
                    start, stop = struct.unpack('<QQ', self._read_at(pos + 9, 16))
                    self.blocks.append(Block(start, stop, pos, 9 + length, (), frozenset()))
                elif opcode == OP_MESSAGE:
                    body = self._read_at(pos + 9, 22)
                    loose.append((MSG_BODY.unpack(body)[2], pos, length))
                elif opcode == OP_SCHEMA:
                    schema = parse_schema(self._read_at(pos + 9, length))
                    self.schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = parse_channel(self._read_at(pos + 9, length))
                    self.channels[channel.id] = channel
                elif opcode == OP_METADATA:
                    body = self._read_at(pos + 9, length)
                    name, at = read_str(body, 0)
                    self.metadata_records[name], _ = read_map(body, at, kv_str)
                elif opcode in (OP_DATA_END, OP_FOOTER):
                    if not self._has_footer:
                        self._truncate('the summary or footer at the end of the file is missing '
                                       'or cut (every message is intact)')
                    break
            except (struct.error, UnicodeDecodeError):
                self._truncate(f'unreadable {OP_NAMES.get(opcode, "unknown")} record at '
                               f'byte {pos}')
                break
            pos = end
        flush_loose()

    # -- loading blocks ----------------------------------------------------------------------
    def load(self, block: Block, topics: Optional[frozenset]) -> List[tuple]:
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
                channel, _, log_time, publish = MSG_BODY.unpack_from(body, 0)
                if wanted is None or channel in wanted:
                    out.append((log_time, block.offset, index, channel, publish, body[22:]))
            return out
        try:
            record = self._read_at(block.offset, block.length)
            if len(record) != block.length or record[0] != OP_CHUNK:
                raise ChunkError('no chunk record at the indexed offset')
            _, _, size, crc = CHUNK_HEAD.unpack_from(record, 9)
            compression, pos = read_str(record, 9 + CHUNK_HEAD.size)
            (packed_size,) = U64.unpack_from(record, pos)
            data = decompress(compression, record[pos + 8:pos + 8 + packed_size], size)
            if len(data) != size:
                raise ChunkError(f'chunk decompressed to {len(data)} bytes, not {size}')
            if crc and zlib.crc32(data) != crc:
                raise ChunkError('chunk CRC mismatch')
            unpack = MSG_BODY.unpack_from
            pos, index = 0, 0
            while pos < size:
                opcode = data[pos]
                (length,) = U64.unpack_from(data, pos + 1)
                body_at = pos + 9
                pos = body_at + length
                if pos > size:
                    raise ChunkError('record runs past the end of the chunk')
                if opcode == OP_MESSAGE:
                    channel, _, log_time, publish = unpack(data, body_at)
                    if wanted is None or channel in wanted:
                        out.append((log_time, block.offset, index, channel, publish,
                                    data[body_at + 22:pos]))
                    index += 1
                elif opcode == OP_CHANNEL:
                    channel = parse_channel(memoryview(data)[body_at:pos])
                    self.channels.setdefault(channel.id, channel)
                    if wanted is not None and channel.topic in topics:
                        wanted.add(channel.id)
                elif opcode == OP_SCHEMA:
                    schema = parse_schema(memoryview(data)[body_at:pos])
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
        for item in merge_blocks(blocks, lambda block: self.load(block, topics)):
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


def merge_blocks(blocks: List[Block], load) -> Iterator[tuple]:
    """Yield the messages of ``blocks`` (each read by ``load``) in log-time order."""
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
