"""The Oculus status broadcast (UDP 52102, about once a second) and discovery of heads.

Layout (142 bytes, offsets from the message start, written from the public description):
the 16-byte header, ``u32 device_id`` at 16, ``u16 device_type`` at 20, ``u16 part_number``
at 22 (1032 = M750d, 1042 = M1200d), ``u32 status`` at 24, the head's IPv4 address at 52
and net mask at 56, MAC (6 bytes) at 64, temperatures at 70, pressure at 134. The address
is read as four octets in network order (a.b.c.d at 52..55); which byte order the device
uses is *not verified*, so discovery also reports the datagram's sender address, and the
driver connects to that one (it is where the head really is).
"""

from __future__ import annotations

import ipaddress
import socket
import struct
import time
from dataclasses import dataclass

from mapper.devices.oculus_protocol import HEADER_SIZE, OCULUS_ID, OculusError, parse_header

STATUS_PORT = 52102
DATA_PORT = 52100
STATUS_SIZE = 142
#: The header's msg_id of a status message. Public notes name none; heads are told apart
#: by port and size, so the decoder does not check it and the emulator writes this one.
MSG_STATUS = 0x01
PART_NAMES = {1032: "M750d", 1042: "M1200d"}


@dataclass(frozen=True)
class OculusStatus:
    """One status broadcast: ``ip`` and ``mask`` dotted quads, ``mac`` "aa:bb:..."."""

    device_id: int
    device_type: int
    part_number: int
    status: int
    ip: str
    mask: str
    mac: str

    @property
    def model(self) -> str:
        """ "M750d", "M1200d", or "unknown part N"."""
        return PART_NAMES.get(self.part_number, f"unknown part {self.part_number}")


@dataclass(frozen=True)
class SeenHead:
    """A head found by :func:`discover`: its last status and the datagram's sender IP."""

    status: OculusStatus
    sender: str


def decode_status(data: bytes | memoryview) -> OculusStatus:
    """Decode a status datagram; :class:`OculusError` names the bad field."""
    h = parse_header(data)
    if len(data) < STATUS_SIZE or h.message_size < STATUS_SIZE:
        raise OculusError(
            f"payload_size at byte 10: a status message is {STATUS_SIZE} bytes, this one "
            f"{len(data)} (header says {h.message_size}); not a status broadcast"
        )
    dev_id, dev_type, part, status = struct.unpack_from("<IHHI", data, 16)
    ip = str(ipaddress.IPv4Address(bytes(data[52:56])))
    mask = str(ipaddress.IPv4Address(bytes(data[56:60])))
    mac = ":".join(f"{b:02x}" for b in bytes(data[64:70]))
    return OculusStatus(dev_id, dev_type, part, status, ip, mask, mac)


def encode_status(s: OculusStatus) -> bytes:
    """A 142-byte status message (for the emulator); other fields are zero."""
    m = bytearray(STATUS_SIZE)
    struct.pack_into("<HHHHHIH", m, 0, OCULUS_ID, s.device_id & 0xFFFF, 0, MSG_STATUS, 0,
                     STATUS_SIZE - HEADER_SIZE, 0)  # fmt: skip
    struct.pack_into("<IHHI", m, 16, s.device_id, s.device_type, s.part_number, s.status)
    m[52:56] = ipaddress.IPv4Address(s.ip).packed
    m[56:60] = ipaddress.IPv4Address(s.mask).packed
    m[64:70] = bytes(int(x, 16) for x in s.mac.split(":"))
    return bytes(m)


def discover(
    timeout_s: float = 2.0,
    port: int = STATUS_PORT,
    address: str = "0.0.0.0",
    part_number: int | None = None,
    count: int | None = None,
) -> list[SeenHead]:
    """Listen on UDP ``address:port`` for at most ``timeout_s`` (s); the heads seen (one per
    device id, latest status), in the order first seen. Returns early once a head with
    ``part_number`` is seen (then only those), or once ``count`` heads are. Datagrams that
    are not status messages are ignored."""
    if not (timeout_s > 0):
        raise OculusError(f"timeout_s: must be > 0 s, got {timeout_s!r}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seen: dict[int, SeenHead] = {}
    try:
        # Several listeners (two drivers discovering at once) may share the port.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((address, port))
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data, (sender, _) = sock.recvfrom(4096)
            except TimeoutError:
                break
            try:
                st = decode_status(data)
            except OculusError:
                continue
            seen[st.device_id] = SeenHead(st, sender)
            if part_number is not None and st.part_number == part_number:
                break
            if count is not None and len(seen) >= count:
                break
    finally:
        sock.close()
    heads = list(seen.values())
    if part_number is not None:
        heads = [h for h in heads if h.status.part_number == part_number]
    return heads
