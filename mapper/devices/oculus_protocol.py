"""Decoder of raw Oculus (Blueprint Subsea) ``SimplePingResult`` messages.

Written from the public description of the protocol (see the project's reference notes),
not from the manufacturer's SDK or any driver. All fields are packed little-endian; offsets
below are from the start of the message (its 16-byte header included).

* **Header** (16 bytes): ``u16 oculus_id`` (0x4f53), ``u16 src_device``, ``u16 dst_device``,
  ``u16 msg_id``, ``u16 msg_version``, ``u32 payload_size`` (bytes after the header),
  ``u16 spare``.
* **SimplePingResult** (``msg_id`` 0x23), version 0/1: the fire message echoed at 16-52
  (master mode, ping rate, network speed, gamma, flags, then f64 range, gain %, speed of
  sound, salinity), then ping id (u32) at 53, status 57, f64 frequency 61, temperature 69,
  pressure 77, speed of sound used 85, u32 ping start time 93, u8 data size 97 (0..3 =
  1..4 bytes a sample), f64 range resolution 98, u16 n_ranges 106, u16 n_beams 108, u32
  image offset 110, image size 114, message size 118; the bearing table (n_beams x int16,
  0.01 deg) from 122. Version 2: the version-2 fire (ext flags and 8 reserved u32, 89 bytes),
  ping id 89, status 93, f64 frequency 97, temperature 105, pressure 113, heading 121, pitch
  129, roll 137, speed of sound 145, f64 ping start time (s) 153, data size 161, range
  resolution 162, n_ranges 170, n_beams 172, image offset 190, size 194, message size 198;
  bearings from 202.
* **Image**: ``n_ranges`` rows of ``n_beams`` samples at ``image_offset``. Some pings start
  every row with 4 gain bytes. Public decoders disagree on the flag that announces them and
  on their type, so this decoder decides from ``image_size`` alone: ``n_ranges * n_beams *
  bytes`` means no gains, ``n_ranges * (n_beams * bytes + 4)`` means gains; anything else is
  corrupt. The gain bytes are kept raw (``row_gain_bytes``).

Every inconsistency raises :class:`OculusError` naming the field and its byte offset.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from mapper.errors import MapperError
from mapper.logs.codec import centideg_to_bearings
from mapper.sonar import PolarImage

OCULUS_ID = 0x4F53
MSG_SIMPLE_PING_RESULT = 0x23
HEADER_SIZE = 16
#: Bytes before the bearing table, by message version.
PING_HEADER_SIZE = {0: 122, 1: 122, 2: 202}
ROW_GAIN_BYTES = 4

_HEADER = struct.Struct("<HHHHHIH")
_FIRE = struct.Struct("<BBBBBdddd")  # at 16: the fire message echoed (37 bytes)
_V1 = struct.Struct("<IIddddIBdHHIII")  # at 53
_V2 = struct.Struct("<IIddddddddBdHH16xIII")  # at 89


class OculusError(MapperError, ValueError):
    """A raw Oculus message is truncated, corrupt or not what was expected."""


@dataclass(frozen=True)
class MessageHeader:
    """The 16-byte header of every Oculus message; ``offset`` is its place in the stream."""

    oculus_id: int
    src_device: int
    dst_device: int
    msg_id: int
    msg_version: int
    payload_size: int
    spare: int
    offset: int = 0

    @property
    def message_size(self) -> int:
        """Header plus payload (bytes)."""
        return HEADER_SIZE + self.payload_size


@dataclass(frozen=True)
class FireSettings:
    """The fire message echoed in a ping: the operator's settings for it.

    ``master_mode`` 1 = low frequency / wide, 2 = high frequency; ``gamma_correction`` the
    raw byte (127 is about gamma 0.5); ``flags`` bit 0 range in metres, bit 1 16-bit data,
    bit 2 send gains, bit 3 simple return, bit 4 gain assist, bit 6 512 beams. ``range_m``
    (m, when flag bit 0), ``gain_percent`` (%), ``speed_of_sound`` (m/s, 0 = the device's
    own), ``salinity`` (ppt). ``ext_flags`` only in version 2 (else None).
    """

    master_mode: int
    ping_rate: int
    network_speed: int
    gamma_correction: int
    flags: int
    range_m: float
    gain_percent: float
    speed_of_sound: float
    salinity: float
    ext_flags: int | None = None


@dataclass(frozen=True)
class SimplePingResult:
    """One decoded ping. Angles and units as on the wire: ``bearings_centideg`` int16 in
    0.01 deg (device sign: positive to starboard), ``range_resolution_m`` (m), frequency
    (Hz), speed of sound (m/s); ``heading``/``pitch``/``roll`` (deg) are NaN before
    version 2. ``image`` is (n_ranges, n_beams), uint8/uint16/uint32 by ``bytes_per_sample``
    (24-bit samples are widened to uint32); ``row_gain_bytes`` (n_ranges, 4) uint8 or None."""

    header: MessageHeader
    fire: FireSettings
    ping_id: int
    status: int
    frequency_hz: float
    temperature_c: float
    pressure: float
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    speed_of_sound_used: float
    ping_start_time: float
    data_size: int
    range_resolution_m: float
    n_ranges: int
    n_beams: int
    image_offset: int
    image_size: int
    message_size: int
    bearings_centideg: np.ndarray
    image: np.ndarray
    row_gain_bytes: np.ndarray | None

    @property
    def bytes_per_sample(self) -> int:
        return self.data_size + 1

    @property
    def ranges_m(self) -> np.ndarray:
        """Bin centres (m): bin i at ``range_resolution * (1 + i)`` (as the Oculus driver)."""
        return self.range_resolution_m * (1.0 + np.arange(self.n_ranges))

    def to_polar_image(
        self,
        bearing_sign: int = -1,
        stamp: float = 0.0,
        vertical_aperture: float | None = None,
    ) -> PolarImage:
        """This ping as a :class:`~mapper.sonar.PolarImage` (REP 103 bearings).

        ``bearing_sign`` maps the device's bearings to REP 103 (the rig file's
        ``bearing_sign``; -1 for an Oculus, whose bearings are positive to starboard, while
        REP 103 is positive to port). Beams are reversed when that makes the bearings
        decrease, so the image's bearings increase as :class:`PolarImage` requires.
        ``vertical_aperture`` (rad) defaults to 20 deg in mode 1 and 12 deg in mode 2.
        Images deeper than 8 bits become float32 (values kept).
        """
        if bearing_sign not in (-1, 1):
            raise OculusError(f"bearing_sign: must be 1 or -1 (got {bearing_sign!r})")
        if vertical_aperture is None:
            vertical_aperture = math.radians(20.0 if self.fire.master_mode == 1 else 12.0)
        # The log reader's conversion, so a live ping and its recording agree bit for bit.
        theta = centideg_to_bearings(self.bearings_centideg, bearing_sign)
        img = self.image
        if theta.size > 1 and theta[-1] < theta[0]:
            theta = theta[::-1].copy()
            img = img[:, ::-1]
        img = np.ascontiguousarray(img if img.dtype == np.uint8 else img.astype(np.float32))
        return PolarImage(img, self.ranges_m, theta, float(stamp), float(vertical_aperture))


def _need(buf: memoryview | bytes, end: int, field: str, offset: int) -> None:
    if len(buf) < end:
        raise OculusError(
            f"{field} at byte {offset}: the message is truncated ({len(buf)} bytes, needs "
            f"{end}); capture the whole message"
        )


def parse_header(data: bytes | memoryview, offset: int = 0) -> MessageHeader:
    """The message header at ``offset`` of ``data``; checks the Oculus id."""
    buf = memoryview(data)
    _need(buf, offset + HEADER_SIZE, "header", offset)
    fields = _HEADER.unpack_from(buf, offset)
    h = MessageHeader(*fields, offset=offset)
    if h.oculus_id != OCULUS_ID:
        raise OculusError(
            f"oculus_id at byte {offset}: expected 0x{OCULUS_ID:04x}, got 0x{h.oculus_id:04x}; "
            "not an Oculus message, or the stream is out of step"
        )
    return h


def decode_simple_ping(data: bytes | memoryview, offset: int = 0) -> SimplePingResult:
    """Decode the ``SimplePingResult`` message that starts at ``offset`` of ``data``."""
    buf = memoryview(data)
    h = parse_header(buf, offset)
    if h.msg_id != MSG_SIMPLE_PING_RESULT:
        raise OculusError(
            f"msg_id at byte {offset + 6}: 0x{h.msg_id:02x} is not a SimplePingResult (0x23)"
        )
    if h.msg_version not in PING_HEADER_SIZE:
        raise OculusError(
            f"msg_version at byte {offset + 8}: {h.msg_version} is not a known SimplePingResult "
            f"version (known: {sorted(PING_HEADER_SIZE)})"
        )
    end = offset + h.message_size
    _need(buf, end, "payload", offset + HEADER_SIZE)
    msg = buf[offset:end]  # offsets below are from the message start
    v2 = h.msg_version == 2
    head = PING_HEADER_SIZE[h.msg_version]
    if len(msg) < head:
        raise OculusError(
            f"payload_size at byte {offset + 10}: {h.payload_size} bytes cannot hold the "
            f"{head}-byte version-{h.msg_version} ping header"
        )
    f = _FIRE.unpack_from(msg, 16)
    if v2:
        ext = struct.unpack_from("<I", msg, 53)[0]
        (ping_id, status, freq, temp, press, heading, pitch, roll, sos, t0, dsize, res,
         n_r, n_b, img_off, img_size, msg_size) = _V2.unpack_from(msg, 89)  # fmt: skip
        fire = FireSettings(*f, ext_flags=ext)
        o = {"data_size": 161, "res": 162, "n_ranges": 170, "n_beams": 172, "image_offset": 190,
             "image_size": 194, "message_size": 198}  # fmt: skip
    else:
        (ping_id, status, freq, temp, press, sos, t0, dsize, res, n_r, n_b, img_off, img_size,
         msg_size) = _V1.unpack_from(msg, 53)  # fmt: skip
        heading = pitch = roll = math.nan
        fire = FireSettings(*f)
        o = {"data_size": 97, "res": 98, "n_ranges": 106, "n_beams": 108, "image_offset": 110,
             "image_size": 114, "message_size": 118}  # fmt: skip

    def bad(field: str, why: str) -> OculusError:
        return OculusError(f"{field} at byte {offset + o[field]}: {why}")

    if msg_size != h.message_size:
        raise bad(
            "message_size",
            f"{msg_size} disagrees with the header's 16 + payload_size = {h.message_size}; "
            "the message is corrupt",
        )
    if dsize > 3:
        raise bad("data_size", f"code {dsize} is not 0..3 (8/16/24/32-bit samples)")
    if not (math.isfinite(res) and res > 0):
        raise bad("res", f"range resolution {res!r} m must be a positive number")
    if n_b == 0 or n_r == 0:
        raise bad("n_beams" if n_b == 0 else "n_ranges", "must be at least 1")
    table_end = head + 2 * n_b
    if table_end > len(msg):
        raise bad("n_beams", f"{n_b} bearings ({2 * n_b} bytes from {head}) overrun the message")
    if img_off < table_end or img_off + img_size > len(msg):
        raise bad(
            "image_offset",
            f"image [{img_off}, {img_off + img_size}) must lie between the bearing table's end "
            f"({table_end}) and the message's end ({len(msg)})",
        )
    bps = dsize + 1
    row = n_b * bps
    if img_size == n_r * row:
        stride, gains = row, False
    elif img_size == n_r * (row + ROW_GAIN_BYTES):
        stride, gains = row + ROW_GAIN_BYTES, True
    else:
        raise bad(
            "image_size",
            f"{img_size} bytes is neither {n_r} x {n_b} x {bps} = {n_r * row} (no row gains) "
            f"nor {n_r} x ({row} + 4) = {n_r * (row + 4)} (with row gains)",
        )
    bearings = np.frombuffer(msg, "<i2", n_b, head).copy()
    raw = np.frombuffer(msg, np.uint8, img_size, img_off).reshape(n_r, stride)
    gain_bytes = raw[:, :ROW_GAIN_BYTES].copy() if gains else None
    px = raw[:, ROW_GAIN_BYTES:] if gains else raw
    if bps == 1:
        image = px.copy()
    elif bps == 3:
        b = px.reshape(n_r, n_b, 3).astype(np.uint32)
        image = b[..., 0] | (b[..., 1] << 8) | (b[..., 2] << 16)
    else:
        image = np.ascontiguousarray(px).view(f"<u{bps}").reshape(n_r, n_b).copy()
    return SimplePingResult(
        header=h, fire=fire, ping_id=ping_id, status=status, frequency_hz=freq,
        temperature_c=temp, pressure=press, heading_deg=heading, pitch_deg=pitch,
        roll_deg=roll, speed_of_sound_used=sos, ping_start_time=float(t0), data_size=dsize,
        range_resolution_m=res, n_ranges=n_r, n_beams=n_b, image_offset=img_off,
        image_size=img_size, message_size=msg_size, bearings_centideg=bearings, image=image,
        row_gain_bytes=gain_bytes,
    )  # fmt: skip


def iter_messages(data: bytes | memoryview) -> Iterator[MessageHeader]:
    """The headers of back-to-back messages in a captured stream, in order. A trailing
    partial message raises :class:`OculusError` with its offset."""
    buf = memoryview(data)
    pos = 0
    while pos < len(buf):
        h = parse_header(buf, pos)
        _need(buf, pos + h.message_size, f"payload of the message at byte {pos}", pos + 16)
        yield h
        pos += h.message_size


def decode_stream(data: bytes | memoryview) -> list[SimplePingResult]:
    """Every ``SimplePingResult`` of a captured stream (other message types are skipped)."""
    return [
        decode_simple_ping(data, h.offset)
        for h in iter_messages(data)
        if h.msg_id == MSG_SIMPLE_PING_RESULT
    ]


def read_pings(path) -> list[SimplePingResult]:
    """Every ping of a raw capture file (the device's TCP stream, messages back to back)."""
    with open(path, "rb") as fh:
        return decode_stream(fh.read())
