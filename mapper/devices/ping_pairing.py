"""Two heads at once: pings of the horizontal and the vertical sonar paired by time, live.

:func:`mapper.logs.reader.match_pairs` pairs a whole log at once (nearest first, each ping
used once, within a slop). Live, a ping's partner may not have arrived yet, so
:class:`OnlinePairer` runs that same function on the pings held, and gives out a pair only
once both streams have passed it by twice the slop: by then every ping that could compete
for either member has arrived, so the answer is the offline one (except in chains of pings
closer together than the slop, where the offline greedy order can reach further back).
Pings left without a partner by then are dropped and counted. A pair reaches the pipeline
about 2 slop + one ping period after its pings.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from mapper.devices.driver import DeviceError, DeviceHealth
from mapper.devices.oculus_driver import OculusDriver, OculusPing
from mapper.logs.reader import DiveLog, match_pairs
from mapper.sonar import PolarImage, SonarPair


class OnlinePairer:
    """Push pings as they arrive; get :class:`SonarPair`\\ s (in horizontal ping order).
    ``slop_s`` (s) the largest stamp difference of a pair (the rig's ``pair_slop_s``);
    ``max_pending`` pings held per sonar at most (older ones are dropped when one head is
    silent). A vertical image of another shape is resized to the horizontal's, as the log
    reader does. Not thread-safe: :class:`PairedHeads` serialises pushes."""

    def __init__(self, slop_s: float, max_pending: int = 256) -> None:
        if not (math.isfinite(slop_s) and slop_s >= 0):
            raise DeviceError(f"slop_s: must be a finite number of seconds >= 0, got {slop_s!r}")
        if max_pending < 1:
            raise DeviceError(f"max_pending: must be >= 1, got {max_pending!r}")
        self.slop_s = float(slop_s)
        self._max = int(max_pending)
        self._held: dict[str, list[PolarImage]] = {"horizontal": [], "vertical": []}
        self.dropped = {"horizontal": 0, "vertical": 0}
        self.paired = 0

    def push(self, which: str, image: PolarImage) -> list[SonarPair]:
        """Add one ping of the ``which`` ("horizontal"/"vertical") sonar; the pairs it settles."""
        held = self._held.get(which)
        if held is None:
            raise DeviceError(f"which: must be 'horizontal' or 'vertical', got {which!r}")
        held.append(image)
        if len(held) > 1 and held[-2].stamp > image.stamp:  # a late ping: keep stamp order
            held.sort(key=lambda im: im.stamp)
        if len(held) > self._max:
            del held[0]
            self.dropped[which] += 1
        h, v = self._held["horizontal"], self._held["vertical"]
        if not h or not v:
            return []
        horizon = min(h[-1].stamp, v[-1].stamp) - 2.0 * self.slop_s
        return self._settle(horizon)

    def flush(self) -> list[SonarPair]:
        """The end of the streams: pair everything held."""
        return self._settle(math.inf)

    def _settle(self, horizon: float) -> list[SonarPair]:
        h, v = self._held["horizontal"], self._held["vertical"]
        th = np.array([im.stamp for im in h])
        tv = np.array([im.stamp for im in v])
        matched = match_pairs(th, tv, self.slop_s)
        out, done_h, done_v = [], set(), set()
        for i, j in matched:
            if max(th[i], tv[j]) <= horizon:
                done_h.add(i)
                done_v.add(j)
                vi = v[j]
                if vi.shape != h[i].shape:
                    vi = DiveLog._resize_like(vi, h[i])  # the reader's own resampling
                out.append(SonarPair(horizontal=h[i], vertical=vi))
        # A settled ping in no pair can get none any more; one whose pair is not settled
        # yet (its partner beyond the horizon) waits with it.
        in_h, in_v = {i for i, _ in matched}, {j for _, j in matched}
        for which, held, t, done, paired in (
            ("horizontal", h, th, done_h, in_h),
            ("vertical", v, tv, done_v, in_v),
        ):
            lost = [k for k in range(len(held)) if k not in paired and t[k] <= horizon]
            self.dropped[which] += len(lost)
            gone = done | set(lost)
            held[:] = [im for k, im in enumerate(held) if k not in gone]
        self.paired += len(out)
        return out


class PairedHeads:
    """The two sonars of a rig, each an :class:`OculusDriver` on its own address, paired
    online into ``sink(SonarPair)`` (called on a driver's thread: keep it quick).
    ``horizontal`` and ``vertical`` are the drivers' keyword arguments (address or
    part_number, port, fire, bearing_sign, ...); ``slop_s`` as :class:`OnlinePairer`."""

    def __init__(
        self,
        sink: Callable[[SonarPair], None],
        horizontal: dict[str, Any],
        vertical: dict[str, Any],
        slop_s: float,
    ) -> None:
        self._pairer = OnlinePairer(slop_s)
        self._lock = threading.Lock()
        self._sink = sink
        self.drivers = {
            which: OculusDriver(which, self._on_ping, **kw)
            for which, kw in (("horizontal", horizontal), ("vertical", vertical))
        }

    def _on_ping(self, item: object) -> None:
        assert isinstance(item, OculusPing)
        with self._lock:
            pairs = self._pairer.push(item.name, item.image)
        for p in pairs:
            self._sink(p)

    @property
    def pairer(self) -> OnlinePairer:
        return self._pairer

    def start(self) -> PairedHeads:
        for d in self.drivers.values():
            d.start()
        return self

    def stop(self) -> None:
        for d in self.drivers.values():
            d.stop()

    def health(self) -> list[DeviceHealth]:
        return [d.health() for d in self.drivers.values()]
