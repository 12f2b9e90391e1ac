"""Ingest jobs for the map writer and the acknowledgement each one gets.

Every ingest message becomes one job on the :class:`~mapper.service.snapshots.MapStore`
writer; its outcome becomes one ``IngestAck`` whose status the contract defines per payload
type (see ``IngestStatus`` in ``mapper.proto``):

- a frame (pair, or cloud without a pose) before the first IMU sample cannot be placed:
  ``SKIPPED``, with the cause;
- a navigation sample that the navigation filter dropped (stale stamp, NaN, implausible
  value): ``DROPPED``, with the filter's reason;
- anything raised while decoding or running the job: ``REJECTED``, with the message.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from mapper.errors import MapperError
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.redact import redact

log = logging.getLogger("mapper.service")

#: Why a frame before the first IMU sample is skipped (the ack's ``error``).
NO_ATTITUDE = (
    "no attitude yet: send an IMU sample first (frames are placed with the IMU attitude; "
    "this frame was not integrated)"
)


@dataclass(frozen=True)
class Skipped:
    """A well-formed frame that was not integrated, and why."""

    reason: str


@dataclass(frozen=True)
class Dropped:
    """A well-formed navigation sample the navigation filter did not use, and why."""

    reason: str


def ingest_job(
    kind: str, payload: Any, note_frame: Callable[[Any], None], fused: Any = None
) -> Callable:
    """The writer job of one decoded ingest item: ``job(pipeline)`` returns the pipeline's
    frame result, :class:`Skipped`, :class:`Dropped` or None (a navigation sample used).
    ``kind`` is ``pair`` (``fused``: the pair's :meth:`DivePipeline.fuse` result when it
    was fused ahead), ``cloud`` (payload ``(stamp, points, T_map_body|None)``) or a
    navigation kind; ``note_frame(result)`` records an integrated frame."""
    if kind == "pair":

        def job(p):
            r = p.add_pair(payload, fused)
            if r is None:
                return Skipped(f"pair at {payload.stamp:.6f} s: {NO_ATTITUDE}")
            note_frame(r)
            return r

    elif kind == "cloud":
        stamp, points, T = payload

        def job(p):
            r = p.add_cloud(stamp, points, T)
            if r is None:
                return Skipped(f"cloud at {stamp:.6f} s without a pose: {NO_ATTITUDE}")
            note_frame(r)
            return r

    else:

        def job(p):
            reason = p.add_nav(payload)
            return Dropped(f"{kind} sample dropped by navigation: {reason}") if reason else None

    return job


def preview_job(pair: Any, fused: Any, imu_ahead: Any, note: Callable[[Any], None]) -> Callable:
    """The writer job that carves a pair fused ahead at its predicted pose
    (:meth:`DivePipeline.preview_pair`); returns the frame result or None (not previewed);
    ``note(result)`` records a previewed frame."""

    def job(p):
        r = p.preview_pair(pair, fused, imu_ahead)
        if r is not None:
            note(r)
        return r

    return job


def ingest_ack(seq: int, fut: Future, version: Callable[[], int]) -> pb.IngestAck:
    """The acknowledgement of the job behind ``fut`` (waits for it); ``version()`` is the
    published map version once the job's effect is visible."""
    try:
        result = fut.result()
    except Exception as e:
        if not isinstance(e, MapperError):
            log.exception("ingest message %d failed", seq)
        return pb.IngestAck(
            seq=seq, status=pb.INGEST_STATUS_REJECTED, error=redact(f"{type(e).__name__}: {e}")
        )
    if result is None:
        return pb.IngestAck(seq=seq, status=pb.INGEST_STATUS_ACCEPTED, map_version=version())
    if isinstance(result, Skipped):
        return pb.IngestAck(
            seq=seq, status=pb.INGEST_STATUS_SKIPPED, error=result.reason, map_version=version()
        )
    if isinstance(result, Dropped):
        return pb.IngestAck(
            seq=seq, status=pb.INGEST_STATUS_DROPPED, error=result.reason, map_version=version()
        )
    return pb.IngestAck(
        seq=seq,
        status=pb.INGEST_STATUS_INTEGRATED,
        frame_id=int(result.frame_id),
        n_points=int(result.n_points),
        moved_frames=int(result.moved_frames),
        map_version=version(),
        # what the pipeline refused on the way (a graph update GTSAM could not solve)
        error=redact("; ".join(getattr(result, "notes", ()))),
    )
