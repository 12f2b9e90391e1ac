"""Message boundaries in an Oculus TCP byte stream, whatever arrives.

TCP hands over bytes, not messages: a read may end mid-message, and a glitch (or a stream
joined mid-message) leaves bytes that are no message at all. :class:`StreamParser` keeps
the unfinished tail, finds each message by its 16-byte header and, where bytes are not a
message, skips ahead to the next 0x4f53 id, counting what it skipped. A candidate whose
header is implausible (a payload beyond ``max_payload``) or, for a ping, that does not
decode, is garbage too, and the scan resumes two bytes further on, so a false id inside
garbage costs only itself and never the real message after it.
"""

from __future__ import annotations

from dataclasses import dataclass

from mapper.devices.oculus_protocol import (
    HEADER_SIZE,
    MSG_SIMPLE_PING_RESULT,
    PING_HEADER_SIZE,
    MessageHeader,
    OculusError,
    SimplePingResult,
    decode_simple_ping,
    parse_header,
)

_ID = b"\x53\x4f"  # 0x4f53, little-endian
#: 16 MiB: a 512-beam, 4096-bin, 32-bit image with gains is 8.4 MB, far under it.
MAX_PAYLOAD = 16 << 20


@dataclass(frozen=True)
class StreamMessage:
    """One whole message: its header, its bytes, and the decoded ping for a
    ``SimplePingResult`` (None for other message types)."""

    header: MessageHeader
    data: bytes
    ping: SimplePingResult | None


class StreamParser:
    """Feed it bytes as they arrive; it returns the messages completed so far.

    Counters (since creation): ``garbage_bytes`` skipped, ``resyncs`` (runs of garbage, one
    per place the stream lost step), ``bad_messages`` (candidates with a valid id that were
    not a plausible or decodable message), ``messages`` returned."""

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self._buf = bytearray()
        self._max_payload = int(max_payload)
        self._in_garbage = False
        self.garbage_bytes = 0
        self.resyncs = 0
        self.bad_messages = 0
        self.messages = 0

    @property
    def pending(self) -> int:
        """Bytes held for a message not yet complete."""
        return len(self._buf)

    def _skip(self, n: int) -> None:
        if not self._in_garbage:
            self.resyncs += 1
            self._in_garbage = True
        self.garbage_bytes += n
        del self._buf[:n]

    def _plausible_ping(self, h: MessageHeader) -> bool:
        """For a ping, check its own message size field as soon as it has arrived, so that
        a false id in garbage is not waited on for up to ``max_payload`` bytes."""
        if h.msg_id != MSG_SIMPLE_PING_RESULT:
            return True
        head = PING_HEADER_SIZE.get(h.msg_version)
        if head is None:
            return False
        if len(self._buf) < head:
            return True  # not known yet
        at = 198 if h.msg_version == 2 else 118
        return int.from_bytes(self._buf[at : at + 4], "little") == h.message_size

    def feed(self, data: bytes | bytearray | memoryview) -> list[StreamMessage]:
        """Append ``data``; every message it completes, in stream order. Never raises on
        what the bytes hold."""
        self._buf += data
        out: list[StreamMessage] = []
        buf = self._buf
        while True:
            i = buf.find(_ID)
            if i < 0:
                # Keep a last 0x53: it may be the first byte of an id split across reads.
                keep = 1 if buf[-1:] == b"\x53" else 0
                if len(buf) > keep:
                    self._skip(len(buf) - keep)
                return out
            if i > 0:
                self._skip(i)
            if len(buf) < HEADER_SIZE:
                return out
            try:
                h = parse_header(buf)
            except OculusError:  # cannot happen after find(); kept so a change cannot crash
                self.bad_messages += 1
                self._skip(2)
                continue
            if h.payload_size > self._max_payload or not self._plausible_ping(h):
                self.bad_messages += 1
                self._skip(2)
                continue
            if len(buf) < h.message_size:
                return out
            data_ = bytes(buf[: h.message_size])
            ping = None
            if h.msg_id == MSG_SIMPLE_PING_RESULT:
                try:
                    ping = decode_simple_ping(data_)
                except OculusError:
                    self.bad_messages += 1
                    self._skip(2)
                    continue
            del buf[: h.message_size]
            self._in_garbage = False
            self.messages += 1
            out.append(StreamMessage(h, data_, ping))
