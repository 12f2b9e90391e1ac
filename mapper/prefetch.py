"""Iterate on a background thread, a bounded number of items ahead."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Any


def prefetched(items: Iterable[Any], depth: int = 32, stop: Any = None) -> Iterator[Any]:
    """Iterate ``items`` on a background thread, ``depth`` items ahead.

    Reading a log (bag records, image decoding, which releases the interpreter lock) then
    overlaps with the consumer's work. An exception raised while reading is re-raised here,
    at the item where it happened. ``stop`` (anything with ``is_set()``, e.g. a
    ``multiprocessing.Event``) also ends the reading early; closing this iterator does too.
    """
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    end = object()
    closed = threading.Event()

    def stopped() -> bool:
        return closed.is_set() or (stop is not None and stop.is_set())

    def produce() -> None:
        try:
            for item in items:
                while not stopped():
                    try:
                        buffer.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stopped():
                    return
            buffer.put((True, end))
        except BaseException as e:  # handed to the consumer, which raises it
            buffer.put((False, e))

    threading.Thread(target=produce, name="prefetch", daemon=True).start()
    try:
        while True:
            ok, item = buffer.get()
            if not ok:
                raise item
            if item is end:
                return
            yield item
    finally:
        closed.set()
