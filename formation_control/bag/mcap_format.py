"""MCAP on the wire: magic, opcodes, record layouts and the primitive encoders and decoders.

Everything the writer and the reader share about the byte format lives here, after the MCAP
specification (https://mcap.dev/spec): a record is an opcode byte, a little-endian u64 length
and a body; strings are a u32 length and UTF-8; maps a u32 byte length and key-value pairs.
"""

from __future__ import annotations

import struct
from typing import Dict, NamedTuple, Tuple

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
OP_NAMES = {
    OP_HEADER: 'header', OP_FOOTER: 'footer', OP_SCHEMA: 'schema', OP_CHANNEL: 'channel',
    OP_MESSAGE: 'message', OP_CHUNK: 'chunk', OP_MESSAGE_INDEX: 'message index',
    OP_CHUNK_INDEX: 'chunk index', OP_ATTACHMENT: 'attachment',
    OP_ATTACHMENT_INDEX: 'attachment index', OP_STATISTICS: 'statistics',
    OP_METADATA: 'metadata', OP_METADATA_INDEX: 'metadata index',
    OP_SUMMARY_OFFSET: 'summary offset', OP_DATA_END: 'data end',
}

REC = struct.Struct('<BQ')             # opcode, record length
MSG = struct.Struct('<BQHIQQ')         # record prefix + channel id, sequence, log/publish time
MSG_BODY = struct.Struct('<HIQQ')
U16 = struct.Struct('<H')
U32 = struct.Struct('<I')
U64 = struct.Struct('<Q')
FOOTER = struct.Struct('<BQQQI')       # opcode, length 20, summary start, offsets start, crc
FOOTER_SIZE = FOOTER.size             # 29
CHUNK_HEAD = struct.Struct('<QQQI')    # start, end, uncompressed size, uncompressed crc
STATS = struct.Struct('<QHIIIIQQ')     # messages, schemas, channels, attachments, metadata,
#                                         chunks, message start and end time


class Channel(NamedTuple):
    """An MCAP channel record: one topic with its message encoding and metadata."""

    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: Dict[str, str]


class Schema(NamedTuple):
    """An MCAP schema record: one message type with its definition text."""

    id: int
    name: str
    encoding: str
    data: bytes


# --------------------------------------------------------------------------------------------
# Encoding.
# --------------------------------------------------------------------------------------------

def pack_str(text: str) -> bytes:
    """Return an MCAP string: u32 byte length + UTF-8."""
    data = text.encode('utf-8')
    return U32.pack(len(data)) + data


def pack_map(pairs: Dict[str, str]) -> bytes:
    """Return an MCAP ``Map<string, string>``: u32 byte length + key-value strings."""
    body = b''.join(pack_str(k) + pack_str(v) for k, v in pairs.items())
    return U32.pack(len(body)) + body


def pack_record(opcode: int, body: bytes) -> bytes:
    """Return a whole record: opcode, u64 body length, body."""
    return REC.pack(opcode, len(body)) + body


# --------------------------------------------------------------------------------------------
# Decoding.
# --------------------------------------------------------------------------------------------

def read_str(buf, pos: int) -> Tuple[str, int]:
    """Return the MCAP string at ``pos`` and the position after it."""
    (size,) = U32.unpack_from(buf, pos)
    end = pos + 4 + size
    if end > len(buf):
        raise struct.error('string runs past the record')
    return bytes(buf[pos + 4:end]).decode('utf-8', 'replace'), end


def read_map(buf, pos: int, key_value) -> Tuple[dict, int]:
    """Return the MCAP map at ``pos`` (pairs read by ``key_value``) and the position after it."""
    (size,) = U32.unpack_from(buf, pos)
    pos += 4
    end = pos + size
    out = {}
    while pos < end:
        key, value, pos = key_value(buf, pos)
        out[key] = value
    return out, end


def kv_str(buf, pos: int) -> Tuple[str, str, int]:
    """Read one ``string: string`` map entry."""
    key, pos = read_str(buf, pos)
    value, pos = read_str(buf, pos)
    return key, value, pos


def kv_u16_u64(buf, pos: int) -> Tuple[int, int, int]:
    """Read one ``uint16: uint64`` map entry."""
    key, value = struct.unpack_from('<HQ', buf, pos)
    return key, value, pos + 10


def parse_schema(body) -> Schema:
    """Decode a schema record's body."""
    (schema_id,) = U16.unpack_from(body, 0)
    name, pos = read_str(body, 2)
    encoding, pos = read_str(body, pos)
    (size,) = U32.unpack_from(body, pos)
    return Schema(schema_id, name, encoding, bytes(body[pos + 4:pos + 4 + size]))


def parse_channel(body) -> Channel:
    """Decode a channel record's body."""
    channel_id, schema_id = struct.unpack_from('<HH', body, 0)
    topic, pos = read_str(body, 4)
    encoding, pos = read_str(body, pos)
    metadata, _ = read_map(body, pos, kv_str)
    return Channel(channel_id, schema_id, topic, encoding, metadata)
