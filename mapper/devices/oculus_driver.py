"""A live Oculus head over the network: TCP 52100, fire messages out, pings in.

The head pings only while a client keeps sending fire messages, so the driver sends one on
connecting and again every ``refire_s``. Pings are found in the TCP stream by
:class:`~mapper.devices.oculus_stream.StreamParser`; every run of garbage it skips is one
garbled packet in the driver's health. Each ping reaches the sink as an
:class:`OculusPing`, stamped on the host clock.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mapper.devices.clock_sync import ClockOffset, host_stamp
from mapper.devices.driver import Backoff, DeviceError, Driver, GarbledPacket
from mapper.devices.oculus_fire import FireConfig, encode_fire
from mapper.devices.oculus_protocol import SimplePingResult
from mapper.devices.oculus_status import DATA_PORT, STATUS_PORT, discover
from mapper.devices.oculus_stream import StreamParser
from mapper.sonar import PolarImage

log = logging.getLogger(__name__)

DEFAULT_FIRE = FireConfig()
DEFAULT_BACKOFF = Backoff()


@dataclass(frozen=True)
class OculusPing:
    """One ping from a head: ``image`` in REP 103 bearings, stamped (s, host clock) at the
    ping's start; ``ping`` the decoded message (every field a ROS ``sonar_oculus/OculusPing``
    holds, see :mod:`mapper.devices.oculus_ros`); ``part_number`` of the head (0 if
    unknown); ``host_receive_s`` when its last byte arrived (s, host clock)."""

    name: str
    image: PolarImage
    ping: SimplePingResult
    part_number: int
    host_receive_s: float

    @property
    def stamp(self) -> float:
        return self.image.stamp


class OculusDriver(Driver):
    """One head. ``address`` (IPv4) of the head, or None to find it by discovery on
    ``status_port`` as the first head with ``part_number``. ``fire`` the settings sent.
    ``bearing_sign`` maps the device's bearings to REP 103 (the rig's, -1 for an Oculus),
    ``vertical_aperture_rad`` the rig's (None: 20 deg in mode 1, 12 deg in mode 2).
    ``latency_s`` (s): for pings without a start time of their own (versions 0/1, whose
    u32 counter has no stated unit), stamp = host receive time - ``latency_s``; version-2
    pings carry a start time in seconds, put on the host clock by :class:`ClockOffset`."""

    def __init__(
        self,
        name: str,
        sink: Callable[[object], None],
        *,
        address: str | None = None,
        part_number: int | None = None,
        port: int = DATA_PORT,
        status_port: int = STATUS_PORT,
        discovery_timeout_s: float = 3.0,
        fire: FireConfig = DEFAULT_FIRE,
        refire_s: float = 0.5,
        bearing_sign: int = -1,
        vertical_aperture_rad: float | None = None,
        latency_s: float = 0.0,
        silence_s: float = 2.0,
        backoff: Backoff = DEFAULT_BACKOFF,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if address is None and part_number is None:
            raise DeviceError(
                f"{name}: give the head's address, or its part_number (1032 M750d, 1042 "
                "M1200d) to find it by discovery"
            )
        if bearing_sign not in (-1, 1):
            raise DeviceError(f"{name}: bearing_sign must be 1 or -1, got {bearing_sign!r}")
        if not (refire_s > 0 and math.isfinite(latency_s)):
            raise DeviceError(f"{name}: refire_s must be > 0 s and latency_s finite s")
        if part_number is not None:
            fire.check_for(part_number)
        super().__init__(name, sink, silence_s=silence_s, backoff=backoff, clock=clock)
        self.address, self.part_number, self.port = address, part_number, int(port)
        self._find = address is None
        self._status_port, self._discovery_timeout_s = status_port, discovery_timeout_s
        self._fire_msg = encode_fire(fire)
        self._refire_s = float(refire_s)
        self._bearing_sign = bearing_sign
        self._aperture = vertical_aperture_rad
        self._latency_s = float(latency_s)
        self._clock_offset = ClockOffset()
        self._sock: socket.socket | None = None
        self._parser = StreamParser()
        self._last_fire = 0.0
        self._unreported = 0  # garbage runs not yet raised as GarbledPacket
        self._ready: list[OculusPing] = []

    @property
    def parser(self) -> StreamParser:
        """The current connection's stream parser (its garbage counters)."""
        return self._parser

    def _connect(self) -> None:
        if self._find:
            heads = discover(self._discovery_timeout_s, self._status_port,
                             part_number=self.part_number)  # fmt: skip
            if not heads:
                raise ConnectionError(
                    f"no head with part number {self.part_number} broadcast on UDP "
                    f"{self._status_port} within {self._discovery_timeout_s} s"
                )
            self.address = heads[0].sender
        sock = socket.create_connection((self.address, self.port), timeout=2.0)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.25)
        self._sock = sock
        # A new connection is a new stream: an unfinished message of the old one is gone.
        self._parser = StreamParser()
        self._send_fire()

    def _send_fire(self) -> None:
        assert self._sock is not None
        self._sock.sendall(self._fire_msg)
        self._last_fire = time.monotonic()

    def _read(self) -> Sequence[object]:
        if self._unreported or self._ready:
            return self._drain()
        if self._sock is None:
            raise ConnectionError("not connected")
        if time.monotonic() - self._last_fire >= self._refire_s:
            self._send_fire()
        try:
            data = self._sock.recv(1 << 18)
        except TimeoutError:
            return []
        if not data:
            raise EOFError("the head closed the connection")
        now = self._clock()
        before = self._parser.resyncs
        items = []
        for m in self._parser.feed(data):
            if m.ping is None:
                continue  # other message types (a user config echo, ...) carry no image
            try:
                items.append(self._item(m.ping, now))
            except ValueError as e:  # decodes, but no valid image (bearings not monotonic)
                log.debug("%s: ping %d skipped: %s", self.name, m.ping.ping_id, e)
                self._unreported += 1
        self._unreported += self._parser.resyncs - before
        self._ready += items
        return self._drain()

    def _drain(self) -> list[OculusPing]:
        """Garbage first (one GarbledPacket per run skipped), then the good pings."""
        if self._unreported:
            self._unreported -= 1
            raise GarbledPacket("bytes between messages skipped (stream resynchronised)")
        out, self._ready = self._ready, []
        return out

    def _item(self, p: SimplePingResult, now: float) -> OculusPing:
        if p.header.msg_version == 2 and math.isfinite(p.ping_start_time):
            stamp = self._clock_offset.to_host(p.ping_start_time, now)
        else:
            stamp = host_stamp(now, self._latency_s)
        image = p.to_polar_image(self._bearing_sign, stamp, self._aperture)
        return OculusPing(self.name, image, p, int(self.part_number or 0), now)

    def _close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None
