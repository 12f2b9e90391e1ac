"""Device clocks onto the host clock.

A device that stamps its own messages (an Oculus ping's start time, a DVL's time of
validity, an IMU's time since start-up) runs on its own clock, with an unknown offset from
the host and a slow drift. :class:`ClockOffset` estimates ``host - device`` online from each
message's device stamp and host receive time: transport and buffering only ever add delay,
so the smallest difference over a recent window is the offset plus the least delay, which
a burst of late messages cannot pull. Devices without a clock of their own are stamped with
the host receive time minus the rig's latency for that device (:func:`host_stamp`).
"""

from __future__ import annotations

import math
from collections import deque

from mapper.devices.driver import DeviceError


class ClockOffset:
    """Online ``host - device`` offset (s) over the last ``window`` messages."""

    def __init__(self, window: int = 200) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise DeviceError(f"window: expected an int >= 1, got {window!r}")
        self._diffs: deque[float] = deque(maxlen=window)
        self._mins: deque[float] = deque()  # monotone queue: the window's minimum in front

    @property
    def offset(self) -> float | None:
        """The current estimate (s), None before the first message."""
        return self._mins[0] if self._mins else None

    def to_host(self, device_s: float, host_receive_s: float) -> float:
        """Take one message's device stamp and host receive time (s); its host-clock stamp."""
        if not (math.isfinite(device_s) and math.isfinite(host_receive_s)):
            raise DeviceError(
                f"stamps: device {device_s!r} and host {host_receive_s!r} must be finite seconds"
            )
        d = host_receive_s - device_s
        if len(self._diffs) == self._diffs.maxlen:
            old = self._diffs[0]
            if self._mins and self._mins[0] == old:
                self._mins.popleft()
        self._diffs.append(d)
        while self._mins and self._mins[-1] > d:
            self._mins.pop()
        self._mins.append(d)
        return device_s + self._mins[0]


def host_stamp(host_receive_s: float, latency_s: float) -> float:
    """The host-clock stamp of a message from a device without its own clock: received at
    ``host_receive_s``, measured ``latency_s`` (the rig's constant for the device) earlier."""
    return float(host_receive_s) - float(latency_s)


class DeviceClock:
    """A :class:`ClockOffset` for a clock that may start again (a device restart, a time of
    day past midnight): when a stamp runs back by more than ``jump_s`` (s) the offset is
    learnt afresh, since the old window's minimum belongs to another clock."""

    def __init__(self, jump_s: float = 0.0, window: int = 200) -> None:
        self.jump_s = float(jump_s)
        self._window = window
        self.offset = ClockOffset(window)
        self._last: float | None = None
        self.restarts = 0

    def to_host(self, device_s: float, host_receive_s: float) -> float:
        """As :meth:`ClockOffset.to_host`."""
        if self._last is not None and device_s < self._last - self.jump_s:
            self.offset = ClockOffset(self._window)
            self.restarts += 1
        self._last = device_s
        return self.offset.to_host(device_s, host_receive_s)
