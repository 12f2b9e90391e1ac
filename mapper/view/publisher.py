"""A bounded hand-over from the pipeline to one publishing thread.

The pipeline only ever calls :meth:`Publisher.offer`, which never blocks: when the queue is
full (a slow or stuck viewer, a slow disk) the job is dropped and counted under its kind,
so the map is never slowed by its view. Building messages (voxel grids, images) and
logging them to the Foxglove sinks happens on the publisher's own thread.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable

log = logging.getLogger("mapper.view")

_STOP = object()


class RateGate:
    """At most ``hz`` passes per second of wall time, per key."""

    def __init__(self) -> None:
        self._next: dict[str, float] = {}

    def due(self, key: str, hz: float, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now < self._next.get(key, 0.0):
            return False
        self._next[key] = now + 1.0 / hz
        return True


class Publisher:
    """Runs offered jobs in order on a daemon thread; drops (and counts) when full."""

    def __init__(self, maxsize: int = 64, name: str = "view-publisher") -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped: Counter[str] = Counter()
        self.published: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()
        #: CPU seconds the publishing thread spent on jobs (building and sending messages)
        self.busy_s = 0.0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def offer(self, kind: str, job: Callable[[], None], wait: float = 0.0) -> bool:
        """Queue ``job``; False (counted in ``dropped[kind]``) when the queue stays full for
        ``wait`` s (0: do not wait; the pipeline's calls never wait)."""
        try:
            if wait > 0:
                self._queue.put((kind, job), timeout=wait)
            else:
                self._queue.put_nowait((kind, job))
            return True
        except queue.Full:
            self.dropped[kind] += 1
            return False

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            kind, job = item
            t0 = time.thread_time()
            try:
                job()
                self.published[kind] += 1
            except Exception:  # a bad frame must not end the view
                self.failed[kind] += 1
                if self.failed[kind] <= 3:
                    log.exception("view: publishing %s failed", kind)
            self.busy_s += time.thread_time() - t0

    def close(self, timeout: float = 30.0) -> None:
        """Let the queued jobs run (up to ``timeout`` s), then stop the thread."""
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            return
        self._thread.join(timeout)
