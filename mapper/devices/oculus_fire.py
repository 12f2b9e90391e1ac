"""The Oculus "simple fire" message (``msg_id`` 0x15) a client sends to start and steer pings.

Written from the public description of the protocol (the project's reference notes), not
from the manufacturer's SDK. Layout, offsets from the message start (16-byte header
included): 16 master mode, 17 ping rate code, 18 network speed, 19 gamma byte, 20 flags,
21 f64 range, 29 f64 gain %, 37 f64 speed of sound (m/s, 0 = the device's own), 45 f64
salinity (ppt); 53 bytes in all (version 1). Version 2 adds ``u32 ext_flags`` at 53 and 8
reserved u32: 89 bytes. A ping echoes this message (``SimplePingResult.fire``), so
:func:`decode_fire` returns the same :class:`~mapper.devices.oculus_protocol.FireSettings`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from mapper.devices.oculus_protocol import (
    HEADER_SIZE,
    OCULUS_ID,
    FireSettings,
    OculusError,
    parse_header,
)

MSG_SIMPLE_FIRE = 0x15
FIRE_SIZE = {1: 53, 2: 89}

#: Ping rate (Hz) -> the wire's code; 0 Hz is standby (the head stops pinging).
PING_RATE_CODE = {10.0: 0, 15.0: 1, 40.0: 2, 5.0: 3, 2.0: 4, 0.0: 5}

FLAG_RANGE_IN_METRES = 1 << 0
FLAG_16_BIT = 1 << 1
FLAG_SEND_GAINS = 1 << 2
FLAG_SIMPLE_RETURN = 1 << 3
FLAG_GAIN_ASSIST = 1 << 4
FLAG_512_BEAMS = 1 << 6

_HEADER = struct.Struct("<HHHHHIH")
_BODY = struct.Struct("<BBBBBdddd")

#: Longest range (m) by part number and mode, from the public specification sheets.
RANGE_LIMIT_M = {1032: {1: 120.0, 2: 40.0}, 1042: {1: 40.0, 2: 10.0}}


@dataclass(frozen=True)
class FireConfig:
    """What the driver asks a head for. ``mode`` 1 = low frequency / wide, 2 = high
    frequency / narrow; ``ping_rate_hz`` one of 10, 15, 40, 5, 2 or 0 (standby);
    ``range_m`` (m); ``gain_percent`` (%); ``gamma_byte`` 0..255 (127 is about gamma 0.5);
    ``speed_of_sound_mps`` (m/s, 0 = the head's own from its temperature and salinity);
    ``salinity_ppt`` (ppt, 0 fresh, about 35 sea); ``network_speed`` the byte (255 = no
    limit); ``sixteen_bit``, ``send_gains``, ``gain_assist``, ``beams_512`` the flags;
    ``version`` of the fire message (1 or 2, the head answers with pings of the same
    generation). Defaults are the public ROS driver's: mode 1, gain 20 %, range 10 m."""

    mode: int = 1
    ping_rate_hz: float = 10.0
    range_m: float = 10.0
    gain_percent: float = 20.0
    gamma_byte: int = 127
    speed_of_sound_mps: float = 0.0
    salinity_ppt: float = 0.0
    network_speed: int = 255
    sixteen_bit: bool = False
    send_gains: bool = False
    gain_assist: bool = False
    beams_512: bool = True
    version: int = 2
    ext_flags: int = 0

    def __post_init__(self) -> None:
        def bad(field: str, why: str) -> OculusError:
            return OculusError(f"fire.{field}: {why}")

        if self.mode not in (1, 2):
            raise bad("mode", f"must be 1 (low frequency) or 2 (high frequency), got {self.mode!r}")
        if float(self.ping_rate_hz) not in PING_RATE_CODE:
            raise bad(
                "ping_rate_hz",
                f"{self.ping_rate_hz!r} Hz is not a rate the head knows; use one of "
                f"{sorted(PING_RATE_CODE)}",
            )
        for field, lo, hi in (
            ("range_m", 0.1, 120.0),
            ("gain_percent", 0.0, 100.0),
            ("speed_of_sound_mps", 0.0, 2000.0),
            ("salinity_ppt", 0.0, 50.0),
        ):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise bad(field, f"must be a finite number, got {v!r}")
            if not lo <= v <= hi:
                raise bad(field, f"{v} is outside [{lo}, {hi}]")
        if 0 < self.speed_of_sound_mps < 1300.0:
            raise bad(
                "speed_of_sound_mps",
                f"{self.speed_of_sound_mps} m/s is not water (1300..2000); 0 lets the head compute it",
            )
        for field in ("gamma_byte", "network_speed"):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                raise bad(field, f"must be an int in 0..255, got {v!r}")
        if self.version not in FIRE_SIZE:
            raise bad("version", f"must be 1 or 2, got {self.version!r}")
        if not isinstance(self.ext_flags, int) or not 0 <= self.ext_flags < 2**32:
            raise bad("ext_flags", f"must be a u32, got {self.ext_flags!r}")

    @property
    def flags(self) -> int:
        """The flags byte: range always in metres and the simple return always asked for
        (the only ping format this project decodes)."""
        f = FLAG_RANGE_IN_METRES | FLAG_SIMPLE_RETURN
        f |= FLAG_16_BIT if self.sixteen_bit else 0
        f |= FLAG_SEND_GAINS if self.send_gains else 0
        f |= FLAG_GAIN_ASSIST if self.gain_assist else 0
        f |= FLAG_512_BEAMS if self.beams_512 else 0
        return f

    def check_for(self, part_number: int) -> None:
        """Refuse a range beyond what the head (1032 M750d, 1042 M1200d) reaches in this
        mode; other part numbers are not checked."""
        limit = RANGE_LIMIT_M.get(int(part_number), {}).get(self.mode)
        if limit is not None and self.range_m > limit:
            raise OculusError(
                f"fire.range_m: {self.range_m} m is beyond part {part_number}'s {limit} m in "
                f"mode {self.mode}; shorten the range or change the mode"
            )

    def echo(self) -> FireSettings:
        """The fire settings a ping answering this message echoes."""
        return FireSettings(
            master_mode=self.mode,
            ping_rate=PING_RATE_CODE[float(self.ping_rate_hz)],
            network_speed=self.network_speed,
            gamma_correction=self.gamma_byte,
            flags=self.flags,
            range_m=float(self.range_m),
            gain_percent=float(self.gain_percent),
            speed_of_sound=float(self.speed_of_sound_mps),
            salinity=float(self.salinity_ppt),
            ext_flags=self.ext_flags if self.version == 2 else None,
        )


def encode_fire(cfg: FireConfig, src_device: int = 0, dst_device: int = 0) -> bytes:
    """The fire message for ``cfg`` (53 bytes in version 1, 89 in version 2)."""
    return encode_fire_settings(cfg.echo(), src_device, dst_device)


def encode_fire_settings(f: FireSettings, src_device: int = 0, dst_device: int = 0) -> bytes:
    """A fire message from raw settings; version 2 when ``f.ext_flags`` is set."""
    version = 1 if f.ext_flags is None else 2
    size = FIRE_SIZE[version]
    m = bytearray(size)
    _HEADER.pack_into(m, 0, OCULUS_ID, src_device, dst_device, MSG_SIMPLE_FIRE, version,
                      size - HEADER_SIZE, 0)  # fmt: skip
    fire_into(m, f)
    return bytes(m)


def fire_into(buf: bytearray, f: FireSettings) -> None:
    """Write ``f`` as a ping's fire echo at byte 16 (and ``ext_flags`` at 53 in version 2)."""
    _BODY.pack_into(buf, 16, f.master_mode, f.ping_rate, f.network_speed, f.gamma_correction,
                    f.flags, f.range_m, f.gain_percent, f.speed_of_sound, f.salinity)  # fmt: skip
    if f.ext_flags is not None:
        struct.pack_into("<I", buf, 53, f.ext_flags)


def decode_fire(data: bytes | memoryview, offset: int = 0) -> FireSettings:
    """The fire message at ``offset``; :class:`OculusError` names the bad field."""
    h = parse_header(data, offset)
    if h.msg_id != MSG_SIMPLE_FIRE:
        raise OculusError(
            f"msg_id at byte {offset + 6}: 0x{h.msg_id:02x} is not a simple fire (0x15)"
        )
    size = FIRE_SIZE.get(h.msg_version)
    if size is None:
        raise OculusError(
            f"msg_version at byte {offset + 8}: {h.msg_version} is not a fire version (1, 2)"
        )
    if h.message_size < size or len(data) < offset + size:
        raise OculusError(
            f"payload_size at byte {offset + 10}: a version-{h.msg_version} fire needs "
            f"{size} bytes in all; the message is truncated"
        )
    body = _BODY.unpack_from(data, offset + 16)
    ext = struct.unpack_from("<I", data, offset + 53)[0] if h.msg_version == 2 else None
    return FireSettings(*body, ext_flags=ext)
