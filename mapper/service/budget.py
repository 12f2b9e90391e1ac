"""Bounded work per request: large queries run in chunks, the call's deadline and
cancellation are checked between chunks, and the work stops when the call has ended."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import grpc

#: Ray-voxel crossings per raycast chunk (~0.1 s of work; bounds the overrun of a deadline).
RAY_CROSSINGS_PER_CHUNK = 2_000_000
#: Points per distance/occupancy chunk (bounds the memory a query holds at once).
POINTS_PER_CHUNK = 65_536


class CallEnded(Exception):
    """The call was cancelled or its deadline passed while its work was running."""


def check_call(context: grpc.ServicerContext) -> None:
    """Raise :class:`CallEnded` if the call ended (client gone, cancelled, deadline)."""
    remaining = context.time_remaining()
    if (remaining is not None and remaining <= 0) or not context.is_active():
        raise CallEnded("the call ended (deadline passed or cancelled); work stopped")


def chunks(n: int, size: int, context: grpc.ServicerContext | None) -> Iterator[slice]:
    """Slices of ``range(n)`` of ``size`` items, checking the call before each one."""
    size = max(1, int(size))
    for s in range(0, n, size):
        if context is not None:
            check_call(context)
        yield slice(s, min(n, s + size))


def rays_per_chunk(max_range_m: float, resolution_m: float) -> int:
    """Rays per chunk so that one chunk crosses about RAY_CROSSINGS_PER_CHUNK voxels."""
    per_ray = 3.0 * max_range_m / resolution_m + 4.0
    return max(1, int(RAY_CROSSINGS_PER_CHUNK // per_ray))


def run_chunked(
    n: int, size: int, context: grpc.ServicerContext | None, work: Callable[[slice], None]
) -> None:
    """``work(slice)`` for each chunk of ``range(n)``, stopping when the call ends."""
    for sl in chunks(n, size, context):
        work(sl)
