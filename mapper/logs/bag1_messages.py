"""One connection's serialised messages from a ROS 1 bag, read by the bag's index with the
record layout that writers give a message.

rosbags parses every message record's header field by field (``Header.read``); over the
~10^5 navigation messages of a 10-minute dive that was most of the time spent reading
them. A message record as every writer lays it out has a fixed header (see
:mod:`mapper.logs.bag1_layout`), so its data can be sliced out at known offsets once the
header bytes, the connection and the time are checked against the index entry. A record
laid out otherwise is left to rosbags, which also says what is wrong with a damaged one.
"""

from __future__ import annotations

import struct

from mapper.logs.bag1_layout import (
    _CONN_AT,
    _MESSAGE_BYTES,
    _MESSAGE_HEAD,
    _STAMP_AT,
    _TIME,
    _TIME_AT,
)

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<II")


def connection_messages(bag, conn_id: int) -> list[bytes] | None:
    """The serialised messages of connection ``conn_id`` of the opened rosbags ROS 1
    ``Reader`` ``bag``, in its index's order (as ``bag.messages`` yields them); None when
    a record is not laid out as writers lay out a message, or does not match its index
    entry. Chunks are decompressed with the reader's own (bounded) decompressors."""
    conn = _U32.pack(conn_id)
    out: list[bytes] = []
    at, data = None, b""
    with open(bag.path, "rb") as f:
        for entry in bag.indexes[conn_id]:
            if entry.chunk_pos != at:
                chunk = bag.chunks[entry.chunk_pos]
                f.seek(chunk.datapos)
                data, at = chunk.decompressor(f.read(chunk.datasize)), entry.chunk_pos
            o = entry.offset
            if not (
                data.startswith(_MESSAGE_HEAD, o)
                and data.startswith(conn, o + _CONN_AT)
                and data.startswith(_TIME, o + _TIME_AT)
                and o + _MESSAGE_BYTES <= len(data)
            ):
                return None
            sec, nsec = _STAMP.unpack_from(data, o + _STAMP_AT)
            (size,) = _U32.unpack_from(data, o + _MESSAGE_BYTES - 4)
            end = o + _MESSAGE_BYTES + size
            if sec * 1_000_000_000 + nsec != entry.time or end > len(data):
                return None
            out.append(data[o + _MESSAGE_BYTES : end])
    return out
