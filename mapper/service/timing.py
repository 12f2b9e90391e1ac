"""Server-side stage timings for latency diagnosis (``mapper serve --timing-log FILE``).

When enabled, the server records for every ``QueryDistance`` call the monotonic time
(``time.monotonic``, the same clock in every process of the machine) at which the handler
started, decoded the request, pinned a view, finished the map query and built the response,
plus the client's send time when the call carries ``x-client-send`` metadata. The writer
records each job and each publish, and a probe thread records how late a 1 ms sleep wakes
up (the time the serving process could not run Python: GIL held or no free CPU). Everything
stays in memory and is written as JSON when the server stops. Off by default: then nothing
is recorded and the handlers pay one ``is None`` test.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

#: Metadata key with the client's ``time.monotonic()`` at send, as a decimal string.
CLIENT_SEND_KEY = "x-client-send"

_MAX_EVENTS = 2_000_000


class StageTimer:
    """Thread-safe in-memory event log (``list.append`` is atomic under the GIL)."""

    def __init__(self, path: str | Path, probe_period: float = 0.001) -> None:
        self.path = Path(path)
        self.calls: list[tuple] = []  # (client_send or nan, enter, decoded, pinned, queried, built)
        self.events: list[tuple] = []  # (name, start, end)
        self.probe: list[tuple] = []  # (start, lateness s) for lateness > 1 ms
        self._period = float(probe_period)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._probe, name="timing-probe", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def call(self, record: tuple) -> None:
        if len(self.calls) < _MAX_EVENTS:
            self.calls.append(record)

    def event(self, name: str, start: float, end: float) -> None:
        if len(self.events) < _MAX_EVENTS:
            self.events.append((name, start, end))

    def _probe(self) -> None:
        period = self._period
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(period)
            late = time.monotonic() - t - period
            if late > 0.001 and len(self.probe) < _MAX_EVENTS:
                self.probe.append((t, late))

    def write(self) -> None:
        self._stop.set()
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(
                {
                    "call_fields": [
                        "client_send",
                        "enter",
                        "decoded",
                        "pinned",
                        "queried",
                        "built",
                    ],
                    "calls": self.calls,
                    "events": self.events,
                    "probe": self.probe,
                    "probe_period": self._period,
                },
                f,
            )
        tmp.replace(self.path)


def client_send_time(context) -> float:
    """The ``x-client-send`` metadata value of a call, or NaN."""
    for k, v in context.invocation_metadata() or ():
        if k == CLIENT_SEND_KEY:
            try:
                return float(v)
            except ValueError:
                break
    return float("nan")
