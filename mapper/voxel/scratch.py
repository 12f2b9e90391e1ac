"""Per-thread scratch arrays for the voxel kernels' temporaries, reused from call to call.

Why: memory fresh from the operating system costs a page fault per 4 KB on first touch,
and on this project's machines (virtual, shared) a fault costs about 5 us, twenty times a
bare machine's. A frame's contribution made about 450 of them (2.5 ms, a fifth of the
frame) in the temporaries of the carving and veto kernels, which come and go at sizes
above malloc's threshold for handing memory back. Reused buffers touch their pages once.

A buffer belongs to one thread and one key; its contents are garbage on return, and it
is valid until the same thread asks for the same key again.
"""

from __future__ import annotations

import threading

import numpy as np

_LOCAL = threading.local()


def scratch(key: str, n: int, dtype: type) -> np.ndarray:
    """A 1-D array of ``n`` elements of ``dtype`` (uninitialised), this thread's for
    ``key``; grown (doubling) when ``n`` exceeds what it held."""
    buffers: dict[str, np.ndarray] = _LOCAL.__dict__.setdefault("buffers", {})
    buf = buffers.get(key)
    if buf is None or len(buf) < n or buf.dtype != dtype:
        size = max(n, 2 * len(buf)) if buf is not None and buf.dtype == dtype else n
        buf = buffers[key] = np.empty(max(size, 1), dtype)
    return buf[:n]
