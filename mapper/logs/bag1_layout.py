"""The record layout of a ROS 1 bag, checked before rosbags reads it.

rosbags follows the bag's index: it seeks from the bag header to ``index_pos``, and from
each chunk info to its chunk, so lengths it never needs (the bag header's padding, the
chunk info's data, a chunk's declared uncompressed size, records inside a chunk that no
index points at) are never looked at, and a damaged file is accepted silently or fails
later with a message that names no place. This walk visits every record once, in file
order, reading headers only, and raises :class:`LogError` with the file offset and the
field that is wrong. It also hands back each compressed chunk's declared size, so that
decompression can be bounded by it (:func:`bounded_decompressor`).

Layout (ROS bag format 2.0): ``#ROSBAG V2.0\\n``; the bag header record (op 3); chunk
records (op 5), each followed by its index data records (op 4); at ``index_pos`` the
connection records (op 7) and then the chunk info records (op 6). Every record is
``header_len`` (uint32) | header (``len|name=value`` fields) | ``data_len`` (uint32) | data.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import lz4.frame

from mapper.logs.errors import LogError

MAGIC = b"#ROSBAG V2.0\n"
MAX_HEADER_BYTES = 1 << 20
"""A record header holds a few short fields (topic, ids, times); 1 MiB is far beyond any."""
MAX_CHUNK_BYTES = 256 << 20
"""Uncompressed chunk size this reader accepts. ``rosbag record`` closes a chunk at 768 KiB,
so a chunk exceeds that only by its last message; 256 MiB leaves room for any sonar ping."""
OP_NAMES = {
    2: "message data",
    3: "bag header",
    4: "index data",
    5: "chunk",
    6: "chunk info",
    7: "connection",
}
# Which record may follow which, in file order.
_NEXT = {3: {5, 6, 7}, 5: {4}, 4: {4, 5, 6, 7}, 7: {6, 7}, 6: {6}}
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
# A message record as writers lay it out: header_len 38, the fields op=0x02, conn (uint32)
# and time (2 x uint32), then data_len; the offsets of its parts from the record's start.
_MESSAGE_HEAD = b"\x26\x00\x00\x00\x04\x00\x00\x00op=\x02\x09\x00\x00\x00conn="
_TIME = b"\x0d\x00\x00\x00time="
_CONN_AT = len(_MESSAGE_HEAD)
_TIME_AT = _CONN_AT + 4
_STAMP_AT = _TIME_AT + len(_TIME)
_MESSAGE_BYTES = _STAMP_AT + 8 + 4


def fixed_message(data: bytes, o: int) -> tuple[bytes, bytes, int] | None:
    """The connection (4 bytes), time (8 bytes) and end offset of the message record at
    ``data[o:]`` when it is laid out as writers lay a message out and ends within
    ``data``; None otherwise (the general parser then reads it, or says what is wrong)."""
    if not (
        data.startswith(_MESSAGE_HEAD, o)
        and data.startswith(_TIME, o + _TIME_AT)
        and o + _MESSAGE_BYTES <= len(data)
    ):
        return None
    end = o + _MESSAGE_BYTES + _U32.unpack_from(data, o + _MESSAGE_BYTES - 4)[0]
    if end > len(data):
        return None
    return data[o + _CONN_AT : o + _TIME_AT], data[o + _STAMP_AT : o + _MESSAGE_BYTES - 4], end


def _fields(header: bytes, where: str) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    i = 0
    while i < len(header):
        if i + 4 > len(header):
            raise LogError(f"{where}: a header field length is cut off")
        (n,) = _U32.unpack_from(header, i)
        i += 4
        if n > len(header) - i:
            raise LogError(
                f"{where}: header field length {n:#x} runs past the header ({len(header)} bytes)"
            )
        name, eq, value = header[i : i + n].partition(b"=")
        if not eq:
            raise LogError(f"{where}: header field without '=' ({header[i : i + n][:20]!r})")
        out[name.decode("latin-1")] = value
        i += n
    return out


def _uint(fields: dict[str, bytes], name: str, fmt: struct.Struct, where: str) -> int:
    v = fields.get(name)
    if v is None or len(v) != fmt.size:
        raise LogError(f"{where}: field {name!r} missing or not {fmt.size} bytes")
    return fmt.unpack(v)[0]


class _Record:
    __slots__ = ("data_len", "data_pos", "end", "fields", "op", "pos")

    def __init__(self, pos: int, op: int, fields: dict[str, bytes], data_pos: int, data_len: int):
        self.pos, self.op, self.fields = pos, op, fields
        self.data_pos, self.data_len = data_pos, data_len
        self.end = data_pos + data_len


def _read_record(f: BinaryIO, pos: int, limit: int, label: str, scope: str) -> _Record:
    """The record at ``pos``; it must end by ``limit`` (the file's or its chunk's end)."""
    f.seek(pos)
    raw = f.read(4)
    if len(raw) == 4:
        (hl,) = _U32.unpack(raw)
        if hl <= MAX_HEADER_BYTES:
            raw += f.read(hl + 4)
    return _parse_record(raw, 0, pos, limit, label, scope)


def _parse_record(buf: bytes, o: int, pos: int, limit: int, label: str, scope: str) -> _Record:
    """The record at ``buf[o:]``, which lies at file offset ``pos``; it must end by
    ``limit`` (a file offset). ``buf`` holds at least the record's header."""
    if o + 4 > len(buf):
        raise LogError(
            f"{label}: {scope}record at offset {pos}: header_len is cut off; the file is "
            "truncated or corrupt"
        )
    (hl,) = _U32.unpack_from(buf, o)
    if hl > MAX_HEADER_BYTES or pos + 8 + hl > limit:
        raise LogError(
            f"{label}: {scope}record at offset {pos}: header_len {hl:#x} runs past the end "
            f"({limit - pos} bytes left); the file is truncated or corrupt"
        )
    header = buf[o + 4 : o + 4 + hl]
    (dl,) = _U32.unpack_from(buf, o + 4 + hl)
    data_pos = pos + 8 + hl
    if dl > limit - data_pos:
        raise LogError(
            f"{label}: {scope}record at offset {pos}: data_len {dl:#x} runs past the end "
            f"({limit - data_pos} bytes left); the file is truncated or corrupt"
        )
    where = f"{label}: {scope}record at offset {pos}"
    fields = _fields(header, where)
    op_raw = fields.get("op")
    if op_raw is None or len(op_raw) != 1 or op_raw[0] not in OP_NAMES:
        raise LogError(f"{where}: unknown record op {op_raw!r}")
    return _Record(pos, op_raw[0], fields, data_pos, dl)


def _check_chunk(
    f: BinaryIO, rec: _Record, label: str
) -> tuple[str, int, dict[int, tuple[bytes, bytes]] | None]:
    """Compression and declared size of a chunk and, when it is uncompressed, its message
    records by offset in the chunk: ``{offset: (conn, time)}`` (raw field bytes)."""
    where = f"{label}: chunk at offset {rec.pos}"
    compression = rec.fields.get("compression", b"").decode("latin-1")
    size = _uint(rec.fields, "size", _U32, where)
    if compression not in ("none", "bz2", "lz4"):
        raise LogError(f"{where}: compression {compression!r} is not none, bz2 or lz4")
    if compression == "none":
        if size != rec.data_len:
            raise LogError(
                f"{where}: declares size {size:#x} but holds {rec.data_len} uncompressed bytes"
            )
        messages: dict[int, tuple[bytes, bytes]] | None = {}
        # One read per chunk: a seek and three reads per message were most of the walk.
        f.seek(rec.data_pos)
        data = f.read(rec.data_len)
        scope = f"chunk at offset {rec.pos}: "
        pos = rec.data_pos
        while pos < rec.end:
            o = pos - rec.data_pos
            found = fixed_message(data, o)
            if found is not None:  # ~all of a bag's records: no general field loop
                conn, time, end = found
                messages[o] = (conn, time)
                pos = rec.data_pos + end
                continue
            inner = _parse_record(data, o, pos, rec.end, label, scope)
            if inner.op not in (2, 7):
                raise LogError(
                    f"{label}: chunk at offset {rec.pos}: record at offset {pos} is "
                    f"{OP_NAMES[inner.op]}, a chunk holds only message data and connections"
                )
            if inner.op == 2:
                fields = inner.fields
                messages[pos - rec.data_pos] = (fields.get("conn", b""), fields.get("time", b""))
            pos = inner.end
    elif not 0 < size <= MAX_CHUNK_BYTES:
        raise LogError(
            f"{where}: declares {size:#x} bytes uncompressed ({compression}, {rec.data_len} "
            f"compressed); a chunk holds 1 .. {MAX_CHUNK_BYTES} bytes: the chunk header is corrupt"
        )
    else:
        messages = None  # known only after decompression: bounded_decompressor checks the size
    return compression, size, messages


def _check_index_data(
    f: BinaryIO, rec: _Record, chunk_pos: int, messages: dict[int, tuple[bytes, bytes]], label: str
) -> None:
    """Each entry of an index data record must point at a message of its connection and
    time in the chunk before it: otherwise records were moved within the chunk."""
    conn = rec.fields.get("conn", b"")
    f.seek(rec.data_pos)
    data = f.read(rec.data_len)
    for k in range(rec.data_len // 12):
        time, (offset,) = data[12 * k : 12 * k + 8], _U32.unpack_from(data, 12 * k + 8)
        if messages.get(offset) != (conn, time):
            raise LogError(
                f"{label}: index data at offset {rec.pos}: entry {k} points at offset {offset} "
                f"of the chunk at offset {chunk_pos}, where no message of connection "
                f"{int.from_bytes(conn, 'little')} at that time is: records were moved or "
                "overwritten"
            )


def check_layout(path: Path, label: str | None = None) -> dict[int, tuple[str, int]]:
    """Walk every record of the ROS 1 bag ``path``; returns ``{chunk offset: (compression,
    declared uncompressed size)}``. Raises :class:`LogError` naming the offset and field of
    the first record that is out of place or whose lengths do not fit."""
    label = label or str(path)
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(
                f"{label}: not a readable ROS 1 bag (it does not start with {MAGIC!r}); "
                "the file is truncated or corrupt, or not a bag"
            )
        head = _read_record(f, len(MAGIC), size, label, "")
        where = f"{label}: bag header at offset {head.pos}"
        if head.op != 3:
            raise LogError(f"{where}: the first record is {OP_NAMES[head.op]}, not the bag header")
        index_pos = _uint(head.fields, "index_pos", _U64, where)
        n_conns = _uint(head.fields, "conn_count", _U32, where)
        n_chunks = _uint(head.fields, "chunk_count", _U32, where)
        chunks: dict[int, tuple[str, int]] = {}
        counts = {6: 0, 7: 0}
        pos, prev = head.end, 3
        chunk_pos, messages = 0, None
        if index_pos == 0:
            raise LogError(
                f"{where}: index_pos is 0: the bag was not closed and has no index; "
                "`rosbag reindex` rebuilds it"
            )
        while pos < size:
            rec = _read_record(f, pos, size, label, "")
            if rec.op not in _NEXT[prev]:
                expected = " or ".join(OP_NAMES[o] for o in sorted(_NEXT[prev]))
                raise LogError(
                    f"{label}: record at offset {pos} is {OP_NAMES[rec.op]} after "
                    f"{OP_NAMES[prev]}, expected {expected}: the file's records are out of "
                    "order or overwritten"
                )
            starts_index = rec.op in (6, 7) and prev not in (6, 7)
            if (starts_index and pos != index_pos) or (rec.op in (4, 5) and pos >= index_pos):
                raise LogError(
                    f"{label}: record at offset {pos} is {OP_NAMES[rec.op]}, but the bag "
                    f"header's index_pos {index_pos} puts the index "
                    f"{'there' if rec.op in (4, 5) else 'elsewhere'}; the file is corrupt"
                )
            if rec.op == 5:
                compression, declared, messages = _check_chunk(f, rec, label)
                chunks[pos] = (compression, declared)
                chunk_pos = pos
            elif rec.op == 4:
                w = f"{label}: index data at offset {pos}"
                n = _uint(rec.fields, "count", _U32, w)
                if rec.data_len != 12 * n:
                    raise LogError(f"{w}: data_len {rec.data_len:#x} for {n} entries of 12 bytes")
                if messages is not None:
                    _check_index_data(f, rec, chunk_pos, messages, label)
            elif rec.op == 6:
                w = f"{label}: chunk info at offset {pos}"
                n = _uint(rec.fields, "count", _U32, w)
                if rec.data_len != 8 * n:
                    raise LogError(f"{w}: data_len {rec.data_len:#x} for {n} entries of 8 bytes")
                at = _uint(rec.fields, "chunk_pos", _U64, w)
                if at not in chunks:
                    raise LogError(f"{w}: chunk_pos {at} is not the offset of a chunk")
            if rec.op in counts:
                counts[rec.op] += 1
            pos, prev = rec.end, rec.op
        if index_pos >= size:
            raise LogError(
                f"{where}: index_pos {index_pos} is past the end of the file ({size} bytes); "
                "the bag is truncated (`rosbag reindex` rebuilds it)"
            )
        if (counts[7], counts[6]) != (n_conns, n_chunks):
            raise LogError(
                f"{where}: conn_count {n_conns} and chunk_count {n_chunks}, but the index holds "
                f"{counts[7]} connections and {counts[6]} chunk infos"
            )
    return chunks


def bounded_decompressor(
    compression: str, size: int, label: str, pos: int
) -> Callable[[bytes], bytes]:
    """A decompressor for one chunk that stops at its declared ``size`` (bytes) and refuses
    a chunk whose content is longer or shorter, naming the chunk's offset ``pos``."""

    def run(data: bytes) -> bytes:
        d = bz2.BZ2Decompressor() if compression == "bz2" else lz4.frame.LZ4FrameDecompressor()
        try:
            out = d.decompress(data, max_length=size + 1)
        except (OSError, ValueError, RuntimeError, EOFError) as e:
            raise LogError(
                f"{label}: chunk at offset {pos}: {compression} data does not decompress ({e})"
            ) from None
        if len(out) != size or not d.eof:
            got = f"more than {size}" if len(out) > size else f"{len(out)}"
            raise LogError(
                f"{label}: chunk at offset {pos}: declares {size} bytes uncompressed but holds "
                f"{got}; the chunk is corrupt"
            )
        return out

    return run
