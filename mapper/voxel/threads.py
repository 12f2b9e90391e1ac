"""The map's worker threads: one process-wide pool of min(2, cores) threads.

NumPy releases the interpreter lock inside its kernels, so work split over these threads
runs on two cores. A task given to the pool must never wait on the pool itself (the pool
is small and shared by every caller in the process).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

THREADS = min(2, os.cpu_count() or 1)
_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()


def pool() -> ThreadPoolExecutor | None:
    """The shared pool, created on first use; None on a one-core machine."""
    global _POOL
    if THREADS < 2:
        return None
    with _LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(THREADS, thread_name_prefix="voxel")
        return _POOL


def run_parts(fn: Callable[[Any], Any], parts: Sequence[Any]) -> list[Any]:
    """``[fn(p) for p in parts]``, on the pool when there is more than one part."""
    p = pool() if len(parts) > 1 else None
    if p is None:
        return [fn(part) for part in parts]
    return list(p.map(fn, parts))
