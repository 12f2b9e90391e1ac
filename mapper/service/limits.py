"""Server limits and the request error that maps to a gRPC status code.

Every limit is a field of :class:`ServiceLimits` (frozen, defaults sized for one vehicle and a
few planners on a small computer). A request over a limit gets ``RESOURCE_EXHAUSTED``; a
malformed one gets ``INVALID_ARGUMENT``. Both messages name the offending field.
"""

from __future__ import annotations

from dataclasses import dataclass

from mapper.errors import MapperError

INVALID_ARGUMENT = "INVALID_ARGUMENT"
RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"
NOT_FOUND = "NOT_FOUND"
FAILED_PRECONDITION = "FAILED_PRECONDITION"


class ServiceError(MapperError):
    """A service setting or a client-side call failed."""


class RequestError(MapperError, ValueError):
    """A request the server refuses. ``code`` is the gRPC status code name."""

    def __init__(self, field: str, message: str, code: str = INVALID_ARGUMENT) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.code = code


@dataclass(frozen=True)
class ServiceLimits:
    """Limits of one server. Sizes in bytes, lengths in metres, times in seconds."""

    #: Largest request or response message (bytes), enforced by gRPC itself.
    max_message_bytes: int = 64 * 1024 * 1024
    #: Points per occupancy/distance query, rays per raycast.
    max_points_per_query: int = 1_000_000
    #: Voxels in one dense grid request (the map's own limit applies as well).
    max_box_voxels: int = 8_000_000
    #: Points of one fused cloud.
    max_cloud_points: int = 2_000_000
    #: Pixels of one sonar image.
    max_image_pixels: int = 4_000_000
    #: Largest distance-query radius (m).
    max_distance_m: float = 50.0
    #: Default distance-query radius (m) when the request leaves it 0.
    default_max_distance_m: float = 2.0
    #: Largest raycast length (m).
    max_ray_range_m: float = 500.0
    #: Largest export chunk (bytes).
    max_chunk_bytes: int = 4 * 1024 * 1024
    #: Ingest messages buffered per stream before the server stops reading (back-pressure).
    max_ingest_in_flight: int = 256
    #: Concurrent RPCs; more get RESOURCE_EXHAUSTED from gRPC.
    max_concurrent_rpcs: int = 256
    #: Open WatchUpdates streams.
    max_watchers: int = 16
    #: Open planner streams (StreamDistance and StreamOccupancy together); each holds a
    #: worker thread while open.
    max_planner_streams: int = 32
    #: Open Ingest streams; each holds a worker thread while open (an idle one too).
    max_ingest_streams: int = 8
    #: Worker threads that no stream can take: health checks and queries always find one.
    reserved_workers: int = 8
    #: Worker threads of the gRPC server (at least the open watcher, planner and ingest
    #: streams together plus the reserve).
    max_workers: int = 64

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not value > 0:
                raise ServiceError(f"ServiceLimits.{name}: must be > 0, got {value}")
        if self.default_max_distance_m > self.max_distance_m:
            raise ServiceError("ServiceLimits.default_max_distance_m: exceeds max_distance_m")
        streams = self.max_watchers + self.max_planner_streams + self.max_ingest_streams
        if streams + self.reserved_workers > self.max_workers:
            raise ServiceError(
                f"ServiceLimits.max_workers: {self.max_workers} is less than max_watchers + "
                f"max_planner_streams + max_ingest_streams + reserved_workers = "
                f"{streams + self.reserved_workers} (each open stream holds a worker thread)"
            )

    def grpc_options(self) -> list[tuple[str, int]]:
        """Channel/server options that enforce the message size on both sides."""
        return [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
        ]
