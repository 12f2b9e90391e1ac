"""An Oculus head on loopback, for tests and for running the live session without hardware.

It broadcasts its status on UDP (to 127.0.0.1), serves one client at a time on TCP, and,
like a head, pings only while fire messages keep arriving (none for ``fire_timeout_s`` and
it falls silent). Pings come either from a real capture (its messages sent byte for byte,
in a loop) or from :class:`~mapper.sonar.PolarImage`\\ s encoded as the last fire message
asks: version 1 or 2 after the fire's version, 16-bit samples and per-row gains after its
flags. :meth:`kill` drops the head off the network mid-stream and :meth:`restart` brings it
back on the same port; :meth:`inject_garbage` puts bytes before the next ping.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mapper.devices.oculus_encode import encode_simple_ping
from mapper.devices.oculus_fire import (
    FLAG_16_BIT,
    FLAG_SEND_GAINS,
    MSG_SIMPLE_FIRE,
    decode_fire,
)
from mapper.devices.oculus_protocol import FireSettings, OculusError, iter_messages
from mapper.devices.oculus_status import OculusStatus, encode_status
from mapper.devices.oculus_stream import StreamParser
from mapper.logs.codec import bearings_to_centideg
from mapper.sonar import PolarImage

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


def capture_messages(path: str | Path) -> list[bytes]:
    """The messages of a raw capture file (the device's TCP stream), each as bytes."""
    data = Path(path).read_bytes()
    return [data[h.offset : h.offset + h.message_size] for h in iter_messages(data)]


class OculusEmulator:
    """One emulated head. ``part_number`` and ``device_id`` go into its status;
    ``tcp_port`` 0 picks a free port (see :attr:`port`); ``status_port`` is where status
    datagrams go (127.0.0.1), every ``status_interval_s`` (s). Give ``capture`` (messages,
    see :func:`capture_messages`) or ``images`` (PolarImages, REP 103, with the rig's
    ``bearing_sign``); ``rate_hz`` pings a second; ``device_clock_offset_s`` is added to
    host time to make the version-2 start times of a clock of its own."""

    def __init__(
        self,
        part_number: int,
        device_id: int,
        *,
        capture: Sequence[bytes] | None = None,
        images: Sequence[PolarImage] | None = None,
        bearing_sign: int = -1,
        rate_hz: float = 10.0,
        tcp_port: int = 0,
        status_port: int = 52102,
        status_interval_s: float = 0.1,
        fire_timeout_s: float = 3.0,
        device_clock_offset_s: float = -1000.0,
    ) -> None:
        if (capture is None) == (images is None):
            raise ValueError("capture/images: give exactly one source of pings")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: must be > 0, got {rate_hz!r}")
        self.part_number, self.device_id = int(part_number), int(device_id)
        self._capture = list(capture) if capture is not None else None
        self._images = list(images) if images is not None else None
        self._sign = bearing_sign
        self._period = 1.0 / float(rate_hz)
        self._status_port = int(status_port)
        self._status_interval = float(status_interval_s)
        self._fire_timeout = float(fire_timeout_s)
        self._clock_offset = float(device_clock_offset_s)
        self._lock = threading.Lock()
        self._garbage: list[bytes] = []
        self._stop = threading.Event()
        self._down = threading.Event()  # set while killed
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self.port = int(tcp_port)
        self.sent = 0  # pings sent, over all connections
        self.fires: list[FireSettings] = []  # every fire message received

    # -- life cycle -----------------------------------------------------------------------
    def start(self) -> OculusEmulator:
        """Broadcast status and serve TCP; returns this emulator."""
        self._listen()
        for target in (self._broadcast, self._serve):
            t = threading.Thread(target=target, daemon=True, name=f"oculus-emu-{target.__name__}")
            t.start()
            self._threads.append(t)
        return self

    def _listen(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((LOOPBACK, self.port))
        s.listen(1)
        s.settimeout(0.05)
        self.port = s.getsockname()[1]
        self._listener = s

    def kill(self) -> None:
        """Drop off the network: close the connection and the port, stop the status."""
        with self._lock:
            self._down.set()
            if self._client is not None:
                try:  # shutdown, not close: it sends the FIN now and wakes the serving thread
                    self._client.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            if self._listener is not None:
                self._listener.close()
            self._client = self._listener = None

    def restart(self) -> None:
        """Come back on the same TCP port after :meth:`kill`."""
        with self._lock:
            self._listen()
            self._down.clear()

    def stop(self) -> None:
        """End the emulator's threads and close its sockets."""
        self._stop.set()
        self.kill()
        for t in self._threads:
            t.join(2.0)

    def __enter__(self) -> OculusEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def inject_garbage(self, data: bytes) -> None:
        """Send ``data`` just before the next ping (on the current connection)."""
        with self._lock:
            self._garbage.append(bytes(data))

    # -- status ---------------------------------------------------------------------------
    def status(self) -> OculusStatus:
        return OculusStatus(self.device_id, 0, self.part_number, 1, LOOPBACK, "255.0.0.0",
                            f"02:00:00:00:{self.device_id >> 8 & 255:02x}:{self.device_id & 255:02x}")  # fmt: skip

    def _broadcast(self) -> None:
        msg = encode_status(self.status())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not self._stop.wait(self._status_interval):
                if not self._down.is_set():
                    try:
                        s.sendto(msg, (LOOPBACK, self._status_port))
                    except OSError:
                        pass

    # -- data -----------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            listener = self._listener
            if listener is None or self._down.is_set():
                time.sleep(0.02)
                continue
            try:
                client, _ = listener.accept()
            except (TimeoutError, OSError):
                continue
            with self._lock:
                if self._down.is_set():
                    client.close()
                    continue
                self._client = client
            try:
                self._stream(client)
            except (OSError, ValueError) as e:  # ValueError: select on a socket just closed
                log.debug("emulated head %d: connection ended: %s", self.device_id, e)
            finally:
                client.close()

    def _stream(self, client: socket.socket) -> None:
        parser = StreamParser()
        fire: FireSettings | None = None
        last_fire = 0.0
        next_ping = time.monotonic()
        while not self._stop.is_set() and not self._down.is_set():
            wait = max(0.0, min(next_ping - time.monotonic(), 0.05))
            readable, _, _ = select.select([client], [], [], wait)
            if readable:
                data = client.recv(4096)
                if not data:
                    return
                for m in parser.feed(data):
                    if m.header.msg_id == MSG_SIMPLE_FIRE:
                        try:
                            fire = decode_fire(m.data)
                        except OculusError:
                            continue
                        self.fires.append(fire)
                        last_fire = time.monotonic()
            now = time.monotonic()
            if fire is None or now - last_fire > self._fire_timeout or now < next_ping:
                continue
            with self._lock:
                garbage, self._garbage = b"".join(self._garbage), []
            client.sendall(garbage + self._next_ping(fire))
            next_ping += self._period
            if next_ping < now - self._period:  # fell behind (a loaded machine): do not burst
                next_ping = now + self._period

    def _next_ping(self, fire: FireSettings) -> bytes:
        k = self.sent
        self.sent += 1
        if self._capture is not None:
            return self._capture[k % len(self._capture)]
        assert self._images is not None
        im = self._images[k % len(self._images)]
        bear = bearings_to_centideg(im.bearings, self._sign)
        img = np.clip(np.rint(im.intensities), 0, 255).astype(np.uint8)
        if bear[-1] < bear[0]:  # a head orders its beams by increasing device bearing
            bear, img = bear[::-1], img[:, ::-1]
        if fire.flags & FLAG_16_BIT:
            img = img.astype(np.uint16) * 257  # the 8-bit value in both bytes: 0..65535
        v2 = fire.ext_flags is not None
        gains = np.full(img.shape[0], 1.0, np.float32) if fire.flags & FLAG_SEND_GAINS else None
        return encode_simple_ping(
            img, bear, float(im.ranges[0]), fire, ping_id=k, version=2 if v2 else 1,
            start_time=(time.time() + self._clock_offset) if v2
            else int((time.monotonic() - self._t0) * 1000),
            row_gains=gains, src_device=self.device_id & 0xFFFF,
        )  # fmt: skip
