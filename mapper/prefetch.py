"""Iterate on a background thread, a bounded number of items ahead."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Any


def prefetched(
    items: Iterable[Any], depth: int = 32, stop: Any = None, batch: int = 1
) -> Iterator[Any]:
    """Iterate ``items`` on a background thread, ``depth`` items ahead.

    Reading a log (bag records, image decoding, which releases the interpreter lock) then
    overlaps with the consumer's work. An exception raised while reading is re-raised here,
    at the item where it happened. ``stop`` (anything with ``is_set()``, e.g. a
    ``multiprocessing.Event``) also ends the reading early; closing this iterator does too.
    With ``batch > 1`` the thread hands over lists of up to ``batch`` items (``depth`` of
    them ahead): for a stream of ~10^5 small items, such as navigation samples, one handover
    per item costs more than the item's own work.
    """
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    end = object()
    closed = threading.Event()

    def stopped() -> bool:
        return closed.is_set() or (stop is not None and stop.is_set())

    def hand_over(chunk: list) -> bool:
        while not stopped():
            try:
                buffer.put((True, chunk), timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        chunk: list = []
        try:
            for item in items:
                chunk.append(item)
                if len(chunk) >= batch:
                    if not hand_over(chunk):
                        return
                    chunk = []
            chunk.append(end)
            hand_over(chunk)
        except BaseException as e:  # handed to the consumer, which raises it
            if chunk and chunk[-1] is not end:
                hand_over(chunk)
            buffer.put((False, e))

    threading.Thread(target=produce, name="prefetch", daemon=True).start()
    try:
        while True:
            ok, chunk = buffer.get()
            if not ok:
                raise chunk
            for item in chunk:
                if item is end:
                    return
                yield item
    finally:
        closed.set()
