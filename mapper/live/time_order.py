"""Measurements of several devices put back into time order for the pipeline.

Each driver hands over its items when they arrive, stamped on the host clock; a sonar ping
stamped at its start can arrive after IMU samples stamped later. The pipeline needs one
stream in stamp order, so :class:`TimeOrder` releases an item once nothing stamped before
it can still come: every named source (a device, whose items come in stamp order) has
delivered an item stamped at or after it, less ``jitter_s``, or has been silent for
``hold_s`` of host time past it. Waiting only for the sources, not a fixed ``hold_s`` for
every item, is what keeps a live frame's latency to the slowest device's period. An item
whose stamp is older than one already released (a device later than ``hold_s``) is dropped
and counted, never passed out of order.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from collections import Counter
from typing import Any

from mapper.devices.driver import DeviceError


class TimeOrder:
    """A thread-safe reorder buffer: :meth:`push` from any driver thread, :meth:`ready`
    from the consumer. Items need a ``stamp`` (s, host clock); ``kind_of`` names an item's
    kind for the late-drop counts."""

    def __init__(
        self, hold_s: float = 0.3, sources: tuple[str, ...] = (), jitter_s: float = 0.02
    ) -> None:
        for name, v in (("hold_s", hold_s), ("jitter_s", jitter_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise DeviceError(f"{name}: expected seconds >= 0, got {v!r}")
        self.hold_s, self.jitter_s = float(hold_s), float(jitter_s)
        #: newest stamp (s) of each named source; -inf until its first item
        self._newest = dict.fromkeys(sources, -math.inf)
        self._heap: list[tuple[float, int, Any]] = []
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._released = -math.inf
        self.late: Counter[str] = Counter()

    def push(self, item: Any, source: str | None = None) -> bool:
        """Take one item (from ``source``, one of the names given at construction, or
        None for items that ``limit`` of :meth:`ready` accounts for); False (and counted in
        :attr:`late`) when its stamp is older than an item already released."""
        stamp = float(item.stamp)
        with self._lock:
            if not math.isfinite(stamp) or stamp < self._released:
                self.late[type(item).__name__] += 1
                return False
            if source in self._newest:
                self._newest[source] = max(self._newest[source], stamp)
            heapq.heappush(self._heap, (stamp, next(self._seq), item))
            return True

    def ready(self, now: float, limit: float = math.inf) -> list[Any]:
        """The items that no source can still precede at host time ``now`` (s) (see the
        module docstring; with no sources named, those stamped ``hold_s`` before ``now``),
        and not after ``limit`` (s: e.g. the sonar pairer's watermark, before which a pair
        may still come), in stamp order (arrival order on ties)."""
        out = []
        with self._lock:
            floor = now - self.hold_s
            cut = min([limit, *(max(t - self.jitter_s, floor) for t in self._newest.values())])
            if not self._newest:
                cut = min(cut, floor)
            while self._heap and self._heap[0][0] <= cut:
                stamp, _, item = heapq.heappop(self._heap)
                self._released = stamp
                out.append(item)
        return out

    def drain(self) -> list[Any]:
        """Everything still held, in stamp order (the end of a session)."""
        return self.ready(math.inf)

    def __len__(self) -> int:
        with self._lock:
            return len(self._heap)
