"""The device driver base: reconnect with back-off, garbled packets counted and skipped, a
silent device reported degraded, and the clock-offset estimate."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from mapper.devices.clock_sync import ClockOffset, host_stamp
from mapper.devices.driver import (
    DEGRADED,
    OK,
    Backoff,
    DeviceError,
    Driver,
    GarbledPacket,
)


class _Scripted(Driver):
    """A device whose link fails on the connects and reads a test scripts."""

    def __init__(self, script, sink, **kw):
        super().__init__("fake", sink, backoff=Backoff(0.01, 0.02), **kw)
        self.script = list(script)
        self.connects = 0
        self.lock = threading.Lock()

    def _connect(self):
        self.connects += 1
        if self.connects == 1:
            raise ConnectionRefusedError("not yet")

    def _read(self):
        with self.lock:
            step = self.script.pop(0) if self.script else "idle"
        if step == "idle":
            time.sleep(0.01)
            return []
        if step == "garbled":
            raise GarbledPacket("bad checksum")
        if step == "reset":
            raise ConnectionResetError("peer reset")
        if step == "bug":
            raise ZeroDivisionError("decoder bug")
        return [step]

    def _close(self):
        pass


def _wait(cond, timeout=5.0):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout
        time.sleep(0.005)


def test_a_driver_reconnects_counts_garbles_and_never_dies():
    got = []
    d = _Scripted([1, "garbled", 2, "reset", 3, "bug", 4], got.append).start()
    try:
        _wait(lambda: got == [1, 2, 3, 4])
        h = d.health()
        assert h.state == OK and h.messages == 4
        assert h.garbled == 2  # the bad checksum and the decoder's own exception
        assert h.reconnects == 2  # after the reset and after the decoder failure
        assert d.connects == 4  # the first refused
    finally:
        d.stop()
    assert not d._thread.is_alive()
    with pytest.raises(DeviceError, match="already started"):
        d.start()


def test_a_silent_device_is_degraded_and_recovers():
    now = [100.0]
    got = []
    d = _Scripted([1], got.append, silence_s=2.0, clock=lambda: now[0]).start()
    try:
        _wait(lambda: got == [1])
        assert d.health().state == OK
        now[0] += 2.5
        h = d.health()
        assert h.state == DEGRADED and "silent for 2.5 s" in h.reason
        with d.lock:
            d.script.append(2)
        _wait(lambda: got == [1, 2] and d.health().state == OK)
    finally:
        d.stop()


def test_the_clock_offset_is_the_least_delay_and_follows_the_window():
    rng = np.random.default_rng(0)
    c = ClockOffset(window=50)
    assert c.offset is None
    dev = np.arange(200) * 0.1
    delay = 0.002 + rng.exponential(0.01, 200)
    host = dev + 1000.0 + delay
    stamps = [c.to_host(a, b) for a, b in zip(dev, host, strict=True)]
    assert c.offset == pytest.approx(1000.0 + delay[-50:].min())
    # stamps never lie after the receive time, and are within the delays seen of the truth
    assert all(s <= h + 1e-9 for s, h in zip(stamps, host, strict=True))
    assert np.abs(np.array(stamps[50:]) - (dev[50:] + 1000.0)).max() < 0.01
    # a jump in the device clock (a reboot) leaves the window after 50 messages
    for k in range(60):
        c.to_host(k * 0.1, 2000.0 + k * 0.1 + 0.003)
    assert c.offset == pytest.approx(2000.003)
    assert host_stamp(10.0, 0.25) == 9.75
    with pytest.raises(DeviceError, match="finite"):
        c.to_host(float("nan"), 1.0)
    with pytest.raises(DeviceError, match="window"):
        ClockOffset(0)
