"""Connections' serialised messages from a ROS 1 bag, read by the bag's index with the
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
from collections import defaultdict
from collections.abc import Sequence

from mapper.logs.bag1_layout import _MESSAGE_BYTES, fixed_message

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<II")


def connection_messages(bag, conn_ids: Sequence[int]) -> dict[int, list[bytes] | None]:
    """The serialised messages of each connection in ``conn_ids`` of the opened rosbags
    ROS 1 ``Reader`` ``bag``, each in its index's order (as ``bag.messages`` yields them);
    None for a connection with a record not laid out as writers lay out a message, or not
    matching its index entry. Each chunk holding any of them is read and decompressed
    once, in file order, with the reader's own (bounded) decompressors."""
    out = {c: [b""] * len(bag.indexes[c]) for c in conn_ids}
    at_chunk: dict[int, list] = defaultdict(list)  # chunk -> (connection, slot, entry)
    for c in conn_ids:
        for slot, entry in enumerate(bag.indexes[c]):
            at_chunk[entry.chunk_pos].append((c, slot, entry))
    heads = {c: _U32.pack(c) for c in conn_ids}
    bad: set[int] = set()
    with open(bag.path, "rb") as f:
        for pos in sorted(at_chunk):
            chunk = bag.chunks[pos]
            f.seek(chunk.datapos)
            data = chunk.decompressor(f.read(chunk.datasize))
            for c, slot, entry in at_chunk[pos]:
                raw = None if c in bad else _message(data, entry, heads[c])
                if raw is None:
                    bad.add(c)
                else:
                    out[c][slot] = raw
    return {c: None if c in bad else out[c] for c in conn_ids}


def _message(data: bytes, entry, conn: bytes) -> bytes | None:
    """The data of the message record that index ``entry`` points at in the chunk
    ``data``, or None when the record is not laid out as writers lay out a message of
    connection ``conn`` at the entry's time."""
    found = fixed_message(data, entry.offset)
    if found is None or found[0] != conn or found[1] != _STAMP.pack(*divmod(entry.time, 10**9)):
        return None
    return data[entry.offset + _MESSAGE_BYTES : found[2]]
