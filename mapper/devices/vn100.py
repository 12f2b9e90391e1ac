"""VectorNav VN-100 IMU/AHRS over serial: its ASCII and binary outputs.

ASCII (``*HH`` XOR checksum, or ``*HHHH`` CRC-16):

- ``$VNYMR,yaw,pitch,roll,magX,magY,magZ,accX,accY,accZ,gyroX,gyroY,gyroZ``: attitude in
  degrees (yaw from north, z-y'-x''), magnetic field (Gauss), specific force (m/s^2) and
  angular rate (rad/s);
- ``$VNQMR,qx,qy,qz,qw,mag...,acc...,gyro...``: the same with the attitude quaternion
  (scalar last).

Binary: sync byte 0xFA, a group byte, one u16 field mask per group, the little-endian
payload, then a CRC-16 (CCITT, big-endian) over everything after the sync byte. The common
group (group 1) is decoded: ``TimeStartup`` (u64 ns), ``Quaternion``, ``YawPitchRoll``,
``AngularRate`` and ``Accel`` are used, the other common fields are skipped by size. Packets
with other groups cannot be sized without their configuration and are garbled packets:
configure the VN-100's binary output on the common group alone.

The VN-100's body frame is FRD and its attitude is the FRD body's in NED: samples are
converted to FLU rates and forces and ``q_enu_flu`` orientation (:mod:`mapper.devices.frames`).
ASCII outputs carry no time: they are stamped with the host receive time minus the rig's
latency; binary ``TimeStartup`` goes through a :class:`DeviceClock`.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Callable

import numpy as np

from mapper.devices.clock_sync import DeviceClock, host_stamp
from mapper.devices.driver import GarbledPacket
from mapper.devices.frames import frd_to_flu, ned_euler_to_enu_quat, ned_quat_to_enu
from mapper.devices.links import MAX_LINE_BYTES, FramedDriver, SerialLink, xor_checksum
from mapper.measurements import ImuSample

SYNC = 0xFA
#: The common group's fields in bit order: (name, bytes, struct format or None to skip).
COMMON_FIELDS: tuple[tuple[str, int, str | None], ...] = (
    ("time_startup", 8, "<Q"),
    ("time_gps", 8, None),
    ("time_syncin", 8, None),
    ("ypr", 12, "<3f"),
    ("quaternion", 16, "<4f"),
    ("angular_rate", 12, "<3f"),
    ("position", 24, None),
    ("velocity", 12, None),
    ("accel", 12, "<3f"),
    ("imu", 24, None),
    ("magpres", 20, None),
    ("deltatheta", 28, None),
    ("ins_status", 2, None),
    ("syncin_count", 4, None),
    ("time_gps_pps", 8, None),
)
#: A frame the framer could not delimit (junk, an unsupported group, a bad CRC); the
#: decoder turns it into one GarbledPacket. 0xFF never starts a real frame.
BAD_FRAME = b"\xff"


def crc16(data: bytes) -> int:
    """VectorNav's CRC-16 (CCITT polynomial 0x1021, initial value 0, as XMODEM)."""
    return binascii.crc_hqx(data, 0)


def binary_length(header: bytes) -> int | None:
    """Total packet length (sync to CRC) from its first 4 bytes; None for other groups."""
    if header[1] != 0x01:
        return None
    mask = int.from_bytes(header[2:4], "little")
    if mask >> len(COMMON_FIELDS):
        return None
    payload = sum(size for bit, (_, size, _) in enumerate(COMMON_FIELDS) if mask >> bit & 1)
    return 4 + payload + 2


class Vn100Framer:
    """Splits a VN-100 stream into ASCII lines and binary packets; anything else becomes one
    :data:`BAD_FRAME` per run of bytes skipped."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        frames: list[bytes] = []
        skipped = False
        buf = self._buf
        while buf:
            if buf[0] == ord("$"):
                end = buf.find(b"\n")
                if end < 0:
                    if len(buf) > MAX_LINE_BYTES:
                        del buf[:1]
                        skipped = True
                        continue
                    break
                frames.append(bytes(buf[:end]).rstrip(b"\r"))
                del buf[: end + 1]
            elif buf[0] == SYNC:
                if len(buf) < 4:
                    break
                n = binary_length(bytes(buf[:4]))
                if n is None:
                    del buf[:1]
                    skipped = True
                    continue
                if len(buf) < n:
                    break
                packet = bytes(buf[:n])
                if crc16(packet[1:]) != 0:  # the CRC over data + CRC is zero when intact
                    del buf[:1]
                    skipped = True
                    continue
                frames.append(packet)
                del buf[:n]
            else:
                # Skip to the next frame start.
                starts = [i for i in (buf.find(b"$"), buf.find(bytes([SYNC]))) if i >= 0]
                del buf[: min(starts) if starts else len(buf)]
                skipped = True
            if skipped:
                frames.append(BAD_FRAME)
                skipped = False
        return frames


def _ascii_fields(line: bytes) -> list[float]:
    body, star, tail = line[1:].partition(b"*")
    if not star:
        raise GarbledPacket(f"sentence without checksum: {line[:20]!r}")
    try:
        want = int(tail, 16)
    except ValueError:
        raise GarbledPacket(f"checksum {tail[:8]!r} is not hex") from None
    got = xor_checksum(body) if len(tail) == 2 else crc16(body) if len(tail) == 4 else None
    if got != want:
        raise GarbledPacket(f"checksum mismatch in {line[:20]!r}")
    try:
        values = [float(f) for f in body.decode("ascii").split(",")[1:]]
    except (UnicodeDecodeError, ValueError):
        raise GarbledPacket(f"non-numeric field in {line[:20]!r}") from None
    if not all(map(math.isfinite, values)):
        raise GarbledPacket(f"non-finite field in {line[:20]!r}")
    return values


class Vn100Decoder:
    """Decodes VN-100 frames into :class:`ImuSample` (REP 103 axes, see the module)."""

    def __init__(self, latency_s: float = 0.0) -> None:
        self.latency_s = float(latency_s)
        self.clock = DeviceClock()  # time since start-up runs back only at a restart
        self.skipped = 0

    def decode(self, frame: bytes, received_s: float) -> list[object]:
        if not frame or frame == BAD_FRAME:
            raise GarbledPacket("bytes that are neither a sentence nor an intact binary packet")
        if frame[0] == SYNC:
            return self._binary(frame, received_s)
        kind = frame[1:6]
        if kind not in (b"VNYMR", b"VNQMR"):
            self.skipped += 1  # other sentences (register replies, other outputs)
            return []
        values = _ascii_fields(frame)
        n = 12 if kind == b"VNYMR" else 13
        if len(values) != n:
            raise GarbledPacket(f"{kind.decode()} has {len(values)} values, expected {n}")
        if kind == b"VNYMR":
            yaw, pitch, roll = np.radians(values[:3])
            q = ned_euler_to_enu_quat(roll, pitch, yaw)
            rest = values[6:]
        else:
            q = self._quat(values[:4])
            rest = values[7:]
        stamp = host_stamp(received_s, self.latency_s)
        return [ImuSample(stamp, frd_to_flu(rest[3:6]), frd_to_flu(rest[0:3]), q)]

    def _quat(self, q_ned: list[float] | tuple[float, ...]) -> np.ndarray:
        norm = math.sqrt(sum(c * c for c in q_ned))
        if not 0.9 < norm < 1.1 or not math.isfinite(norm):
            raise GarbledPacket(f"quaternion of norm {norm:.3f}, not a unit quaternion")
        return ned_quat_to_enu(np.asarray(q_ned) / norm)

    def _binary(self, packet: bytes, received_s: float) -> list[object]:
        if len(packet) < 4 or binary_length(packet[:4]) != len(packet) or crc16(packet[1:]):
            raise GarbledPacket("binary packet of the wrong length or CRC")
        mask = int.from_bytes(packet[2:4], "little")
        values: dict[str, tuple] = {}
        offset = 4
        for bit, (name, size, fmt) in enumerate(COMMON_FIELDS):
            if mask >> bit & 1:
                if fmt is not None:
                    values[name] = struct.unpack_from(fmt, packet, offset)
                offset += size
        if "angular_rate" not in values or "accel" not in values:
            raise GarbledPacket(
                "binary output without AngularRate and Accel: enable both in the common group"
            )
        floats = [v for k, vs in values.items() if k != "time_startup" for v in vs]
        if not all(map(math.isfinite, floats)):
            raise GarbledPacket("non-finite value in a binary packet")
        if "quaternion" in values:
            q = self._quat(values["quaternion"])
        elif "ypr" in values:
            yaw, pitch, roll = np.radians(values["ypr"])
            q = ned_euler_to_enu_quat(roll, pitch, yaw)
        else:
            q = None
        if "time_startup" in values:
            stamp = self.clock.to_host(values["time_startup"][0] * 1e-9, received_s)
        else:
            stamp = host_stamp(received_s, self.latency_s)
        gyro = frd_to_flu(values["angular_rate"])
        acc = frd_to_flu(values["accel"])
        return [ImuSample(stamp, gyro, acc, q)]


class Vn100Driver(FramedDriver):
    """A VN-100 on serial ``port`` at ``baud``; the sink receives :class:`ImuSample`.
    ``latency_s`` is the rig's delay of the ASCII outputs, which carry no time."""

    def __init__(
        self,
        port: str,
        sink: Callable[[object], None],
        baud: int = 115200,
        latency_s: float = 0.0,
        name: str = "imu",
        **driver_kw,
    ) -> None:
        super().__init__(name, sink, **driver_kw)
        self.port, self.baud = port, baud
        self.decoder = Vn100Decoder(latency_s)
        self._framer = Vn100Framer()

    def _open_link(self) -> SerialLink:
        return SerialLink(self.port, self.baud)

    def _reset_framing(self) -> None:
        self._framer = Vn100Framer()

    def _split(self, data: bytes) -> list[bytes]:
        return self._framer.feed(data)

    def _decode(self, frame: bytes, received_s: float) -> list[object]:
        return self.decoder.decode(frame, received_s)
