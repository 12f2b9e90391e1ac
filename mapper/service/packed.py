"""Repeated-double fields <-> numpy without a Python float per value.

Reading ``msg.xyz`` or assigning ``.tolist()`` makes one Python float object (24 bytes, plus
an 8-byte list slot) per value: a 10^6-point query then costs hundreds of MB of small
objects that the allocator keeps after the call. Here the values travel as the protobuf wire
bytes of packed ``repeated double`` fields (little-endian float64), parsed and built by numpy.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

#: Points from which a request is read and built, and a distance answer built, through
#: wire bytes rather than a Python float per value: faster from about 16 points (a 10 000
#: point answer 3.4 -> 0.36 ms on an empty map, the client's request 1.3 -> 0.03 ms);
#: single-point planner queries keep the plain path.
PACKED_MIN_POINTS = 64


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        if not b & 0x80:
            return n, i
        shift += 7


def doubles_field(msg, number: int) -> np.ndarray:
    """The values of the packed ``repeated double`` field ``number`` of ``msg`` (a message
    whose other fields are absent), as a read-only float64 array."""
    raw = msg.SerializeToString()  # upb always writes repeated doubles packed
    parts, i = [], 0
    while i < len(raw):
        key, i = _read_varint(raw, i)
        size, i = _read_varint(raw, i)  # packed fields are length-delimited
        if key == (number << 3) | 2:
            parts.append(np.frombuffer(raw, "<f8", size // 8, i))
        i += size
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts) if parts else np.zeros(0)


def doubles_bytes(number: int, values: np.ndarray) -> bytes:
    """Wire bytes of a packed ``repeated double`` field ``number`` holding ``values``."""
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    if not data:
        return b""
    return _varint((number << 3) | 2) + _varint(len(data)) + data


_libc = None
_M_MMAP_THRESHOLD = -3  # glibc mallopt parameter
_LARGE_BLOCK_BYTES = 1 << 20


def _glibc():
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        try:
            _libc = ctypes.CDLL(name) if name else False
        except OSError:
            _libc = False
    return _libc or None


def map_large_blocks_directly() -> None:
    """Serve every heap block of 1 MB or more by its own ``mmap`` (glibc; a no-op elsewhere).

    glibc raises its mmap threshold each time a large block is freed, so after the first big
    query the next ones' arrays come from the heap and fragment it; a fixed threshold gives
    each large array back to the OS the moment it is freed."""
    mallopt = getattr(_glibc(), "mallopt", None)
    if mallopt is not None:
        mallopt(_M_MMAP_THRESHOLD, _LARGE_BLOCK_BYTES)


def give_back_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``; a no-op elsewhere)."""
    trim = getattr(_glibc(), "malloc_trim", None)
    if trim is not None:
        trim(0)
