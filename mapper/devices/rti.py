"""Rowe Technologies (RTI) SeaPILOT DVL: the ASCII ensemble sentences over serial or TCP.

``$PRTI01,time,sample,temperature,btX,btY,btZ,btDepth,wmX,wmY,wmZ,wmDepth,status*HH``:
``time`` is the ensemble start time (hundredths of a second on the DVL's clock),
``temperature`` hundredths of a degree C, bottom-track (bt) and water-mass (wm) velocities in
mm/s in the instrument frame, depths (range to the bottom or the water-mass layer) in mm,
``status`` hex. A velocity of -99999 mm/s is the device's "bad velocity" sentinel, an empty
field "not measured". ``$PRTI02`` is the same ensemble with velocities in the Earth frame
(east, north, up).

The instrument frame is taken as the DVL's own frame, exactly as the recorded
``rti_dvl/DVL`` messages are: the rig's ``[dvl.mount]`` places it on the body.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mapper.devices.clock_sync import DeviceClock
from mapper.devices.driver import DeviceError, GarbledPacket
from mapper.devices.links import (
    LineDriver,
    SerialLink,
    TcpLink,
    parse_address,
    split_nmea,
)
from mapper.measurements import DvlSample

BAD_VELOCITY_MM_S = -99999
#: A device time that runs back by more than this (s) is a restart or the day's wrap: the
#: clock offset is learnt afresh.
CLOCK_JUMP_S = 1.0


@dataclass(frozen=True)
class RtiEarthVelocity:
    """A ``$PRTI02`` ensemble: bottom-track velocity over ground (m/s) in east, north, up
    (REP 105's ENU), NaN where the DVL reported none; ``altitude`` m."""

    stamp: float
    velocity_enu: np.ndarray
    altitude: float


def _int_field(fields: list[str], i: int, name: str) -> int | None:
    text = fields[i].strip()
    if not text:
        return None
    if len(text) > 12:  # no field of the sentence has more digits; bounds the arithmetic
        raise GarbledPacket(f"{fields[0]} field {name} has {len(text)} characters")
    try:
        return int(text)
    except ValueError:
        raise GarbledPacket(f"{fields[0]} field {name} is {text!r}, not an integer") from None


class RtiDecoder:
    """Decodes $PRTI01/$PRTI02 lines; other sentences are counted in ``skipped``."""

    def __init__(self) -> None:
        self.clock = DeviceClock(jump_s=CLOCK_JUMP_S)
        self.skipped = 0

    def decode(self, line: bytes, received_s: float) -> list[object]:
        fields = split_nmea(line)
        kind = fields[0]
        if kind not in ("PRTI01", "PRTI02"):
            self.skipped += 1
            return []
        if len(fields) < 13:
            raise GarbledPacket(f"{kind} has {len(fields)} fields, expected 13")
        t = _int_field(fields, 1, "time")
        if t is None:
            raise GarbledPacket(f"{kind} without a time")
        stamp = self.clock.to_host(t / 100.0, received_s)
        bt = [_int_field(fields, 4 + k, "bottom-track velocity") for k in range(3)]
        depth_mm = _int_field(fields, 7, "bottom-track depth")
        alt = depth_mm / 1000.0 if depth_mm is not None and depth_mm > 0 else math.nan
        # The log reader's convention: a sentinel velocity or a range to the bottom <= 0 is a
        # lost lock; an empty range only means the altitude is unknown.
        lost = any(v is None or v == BAD_VELOCITY_MM_S for v in bt) or (
            depth_mm is not None and depth_mm <= 0
        )
        v = np.full(3, np.nan) if lost else np.array(bt, dtype=np.float64) / 1000.0
        if kind == "PRTI02":
            return [RtiEarthVelocity(stamp, v, alt)]
        return [DvlSample(stamp, v, not lost, alt)]


class RtiDriver(LineDriver):
    """An RTI SeaPILOT on a serial ``port`` (with ``baud``) or at a TCP ``address``
    (``host:port``, e.g. a serial-to-Ethernet bridge). The sink receives :class:`DvlSample`
    (from $PRTI01) and :class:`RtiEarthVelocity` (from $PRTI02)."""

    def __init__(
        self,
        sink: Callable[[object], None],
        port: str = "",
        baud: int = 115200,
        address: str = "",
        name: str = "dvl",
        **driver_kw,
    ) -> None:
        super().__init__(name, sink, **driver_kw)
        if bool(port) == bool(address):
            raise DeviceError(
                "dvl.device: set exactly one of port (serial) and address (TCP host:port)"
            )
        self.serial_port, self.baud = port, baud
        self.tcp = parse_address(address, None, "dvl.device.address") if address else None
        self.decoder = RtiDecoder()

    def _open_link(self) -> TcpLink | SerialLink:
        if self.tcp is not None:
            return TcpLink(*self.tcp)
        return SerialLink(self.serial_port, self.baud)

    def _decode(self, frame: bytes, received_s: float) -> list[object]:
        return self.decoder.decode(frame, received_s)
