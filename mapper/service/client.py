"""Python client of the ``mapper.v1`` service: numpy in, numpy out.

>>> from mapper.client import MapperClient
>>> with MapperClient("127.0.0.1:50051") as c:
...     dist, grad, nearest = c.distance([[1.0, 2.0, -3.0]])

Points are ``(N, 3)`` arrays in the map frame (m). Server errors raise
:class:`MapperRpcError` carrying the gRPC status ``code`` and the server's message.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np

from mapper.errors import MapperError
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.service import convert
from mapper.service.limits import ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc
from mapper.sonar import SonarPair

#: ``MapperClient.export`` kinds -> ExportFormat
_EXPORT_KINDS = {
    "mesh": pb.EXPORT_FORMAT_MESH_PLY,
    "mesh-ply": pb.EXPORT_FORMAT_MESH_PLY,
    "points": pb.EXPORT_FORMAT_POINTS_PLY,
    "bt": pb.EXPORT_FORMAT_OCTOMAP_BT,
    "ot": pb.EXPORT_FORMAT_OCTOMAP_OT,
    "mcap": pb.EXPORT_FORMAT_MCAP,
    "occupancy-png": pb.EXPORT_FORMAT_OCCUPANCY_PNG,
    "esdf-png": pb.EXPORT_FORMAT_ESDF_PNG,
    "esdf-npz": pb.EXPORT_FORMAT_ESDF_NPZ,
    "mesh-obj": pb.EXPORT_FORMAT_MESH_OBJ,
    "mesh-stl": pb.EXPORT_FORMAT_MESH_STL,
}


class MapperRpcError(MapperError):
    """A call failed; ``code`` is the ``grpc.StatusCode``."""

    def __init__(self, code: grpc.StatusCode, details: str, method: str) -> None:
        hint = ""
        if code == grpc.StatusCode.UNAVAILABLE:
            hint = " (is `mapper serve` running at that address? check --server)"
        elif code == grpc.StatusCode.UNAUTHENTICATED:
            hint = " (pass the server's bearer token with --token)"
        super().__init__(f"{method}: {code.name}: {details}{hint}")
        self.code = code
        self.details = details


@dataclass(frozen=True)
class IngestResult:
    """One acknowledgement of the ingest stream."""

    seq: int
    #: "accepted" | "integrated" | "rejected" | "skipped" (a frame before the first IMU
    #: sample) | "dropped" (a navigation sample the filter did not use); see ``error``
    status: str
    frame_id: int
    n_points: int
    map_version: int
    moved_frames: int
    error: str


_STATUS = {
    pb.INGEST_STATUS_ACCEPTED: "accepted",
    pb.INGEST_STATUS_INTEGRATED: "integrated",
    pb.INGEST_STATUS_REJECTED: "rejected",
    pb.INGEST_STATUS_SKIPPED: "skipped",
    pb.INGEST_STATUS_DROPPED: "dropped",
}

_REPLAY = {
    pb.REPLAY_STATE_NONE: "none",
    pb.REPLAY_STATE_RUNNING: "running",
    pb.REPLAY_STATE_DONE: "done",
    pb.REPLAY_STATE_FAILED: "failed",
}
_DEVICE_STATE = {
    pb.DEVICE_STATE_CONNECTING: "connecting",
    pb.DEVICE_STATE_OK: "ok",
    pb.DEVICE_STATE_DEGRADED: "degraded",
}


def _ack(a: pb.IngestAck) -> IngestResult:
    return IngestResult(
        seq=a.seq,
        status=_STATUS.get(a.status, "unspecified"),
        frame_id=a.frame_id,
        n_points=a.n_points,
        map_version=a.map_version,
        moved_frames=a.moved_frames,
        error=a.error,
    )


def _pts(points, name: str) -> pb.Points:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {p.shape}")
    return convert.points_to_proto(p)


def _vec3(values, name: str) -> list[float]:
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.shape != (3,):
        raise ValueError(f"{name}: expected 3 values, got {v.shape}")
    return v.tolist()


def _n3(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(-1, 3)


class MapperClient:
    """A connection to a mapper server.

    ``token`` sends ``authorization: Bearer <token>``; ``root_certificates`` (PEM bytes or a
    path) switches to TLS. ``timeout`` (s) is the default deadline of every unary call.
    """

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        token: str | None = None,
        root_certificates: bytes | str | Path | None = None,
        server_name: str | None = None,
        timeout: float = 30.0,
        limits: ServiceLimits | None = None,
    ) -> None:
        options = list((limits or ServiceLimits()).grpc_options())
        if root_certificates is not None:
            if not isinstance(root_certificates, bytes):
                root_certificates = Path(root_certificates).read_bytes()
            if server_name:
                options.append(("grpc.ssl_target_name_override", server_name))
            creds = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self.channel = grpc.secure_channel(target, creds, options=options)
        else:
            self.channel = grpc.insecure_channel(target, options=options)
        self.stub = pb_grpc.MapperServiceStub(self.channel)
        self.timeout = timeout
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.target = target

    # -- plumbing --------------------------------------------------------------------------
    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> MapperClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, name: str, request, timeout: float | None = None):
        try:
            return getattr(self.stub, name)(
                request, timeout=timeout or self.timeout, metadata=self._metadata
            )
        except grpc.RpcError as e:
            raise MapperRpcError(e.code(), e.details() or "", name) from None

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the channel is connected (raises MapperRpcError on timeout)."""
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise MapperRpcError(
                grpc.StatusCode.UNAVAILABLE, f"no server at {self.target}", "connect"
            ) from None

    def health(self, service: str = "") -> str:
        """``grpc.health.v1`` status name, e.g. ``"SERVING"``."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self.channel)
        try:
            r = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout)
        except grpc.RpcError as e:
            raise MapperRpcError(e.code(), e.details() or "", "Health.Check") from None
        return health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)

    # -- queries ---------------------------------------------------------------------------
    def occupancy(self, points) -> tuple[np.ndarray, np.ndarray]:
        """States (int8: -1 unknown, 0 free, 1 occupied) and probabilities at ``points``."""
        r = self._call("QueryOccupancy", pb.OccupancyRequest(points=_pts(points, "points")))
        return np.asarray(r.states, np.int8), np.asarray(r.probability, np.float32)

    def distance(
        self, points, max_distance: float = 0.0, unknown_as_occupied: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,) m to the nearest obstacle, unit gradient (N, 3), nearest point (N, 3)."""
        r = self._call(
            "QueryDistance",
            pb.DistanceRequest(
                points=_pts(points, "points"),
                max_distance=float(max_distance),
                unknown_as_occupied=bool(unknown_as_occupied),
            ),
        )
        return np.asarray(r.distance, np.float64), _n3(r.gradient), _n3(r.nearest)

    def distance_response(self, points, **kwargs) -> pb.DistanceResponse:
        """The raw response (with ``map_version``)."""
        return self._call(
            "QueryDistance", pb.DistanceRequest(points=_pts(points, "points"), **kwargs)
        )

    def distance_stream(
        self,
        max_distance: float = 0.0,
        unknown_as_occupied: bool = False,
        timeout: float | None = None,
    ) -> DistanceStream:
        """A planner stream (``StreamDistance``): distance queries over one long-lived
        stream, about half the per-query CPU of :meth:`distance`. ``max_distance`` (m) and
        ``unknown_as_occupied`` are the defaults of its queries; ``timeout`` (s) bounds the
        whole stream (None: no deadline). Use as a context manager or call ``close()``."""
        return DistanceStream(self, max_distance, unknown_as_occupied, timeout)

    def occupancy_stream(self, timeout: float | None = None) -> OccupancyStream:
        """A planner stream of occupancy queries (``StreamOccupancy``), as
        :meth:`distance_stream`."""
        return OccupancyStream(self, timeout)

    def grid(self, box_min, box_max) -> tuple[np.ndarray, np.ndarray, float]:
        """Dense int8 grid ``[ix, iy, iz]``, origin (m, min corner of voxel 0), resolution (m)."""
        r = self._call(
            "QueryGrid",
            pb.GridRequest(box_min=_vec3(box_min, "box_min"), box_max=_vec3(box_max, "box_max")),
        )
        g = np.frombuffer(r.states, dtype=np.int8).reshape(r.nx, r.ny, r.nz)
        return g, np.asarray(r.origin, np.float64), float(r.resolution)

    def _raycast(self, origins, directions, max_range: float) -> pb.RaycastResponse:
        return self._call(
            "Raycast",
            pb.RaycastRequest(
                origins=_pts(origins, "origins"),
                directions=_pts(directions, "directions"),
                max_range=float(max_range),
            ),
        )

    def raycast(
        self, origins, directions, max_range: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hit flags (N,) bool, the points (N, 3) m where the rays enter the hit voxels (NaN
        on misses), distances (N,) m (``max_range`` on misses)."""
        r = self._raycast(origins, directions, max_range)
        hit = np.frombuffer(r.hit, dtype=np.uint8).astype(bool)
        return hit, _n3(r.points), np.asarray(r.distance, np.float64)

    def raycast_voxels(
        self, origins, directions, max_range: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`raycast`, plus the index (N, 3) int64 of each hit voxel (its centre is
        ``(index + 0.5) * resolution``; zeros on misses)."""
        r = self._raycast(origins, directions, max_range)
        hit = np.frombuffer(r.hit, dtype=np.uint8).astype(bool)
        voxels = np.asarray(r.voxel_index, np.int64).reshape(-1, 3)
        return hit, _n3(r.points), np.asarray(r.distance, np.float64), voxels

    def stats(self) -> dict:
        """Map statistics as a dict (see ``mapper.v1.Stats``)."""
        r = self._call("GetStats", pb.StatsRequest())
        return {
            "voxels": r.voxels,
            "occupied_voxels": r.occupied_voxels,
            "frames_integrated": r.frames_integrated,
            "keyframes": r.keyframes,
            "last_update_stamp": r.last_update_stamp,
            "map_version": r.map_version,
            "resolution": r.resolution,
            "bounds_min": list(r.bounds_min),
            "bounds_max": list(r.bounds_max),
            "ingest_queue": r.ingest_queue,
            "replay_state": _REPLAY.get(r.replay_state, "unspecified"),
            "replay_frames": r.replay_frames,
            "replay_error": r.replay_error,
            "devices": [
                {
                    "name": d.name,
                    "state": _DEVICE_STATE.get(d.state, "unspecified"),
                    "since": d.since,
                    "reason": d.reason,
                    "messages": d.messages,
                    "garbled": d.garbled,
                    "reconnects": d.reconnects,
                    "last_message_age": None if d.last_message_age < 0 else d.last_message_age,
                }
                for d in r.devices
            ],
        }

    def rig(self) -> dict:
        """The server's rig (``mapper.v1.Rig``) as a dict: sensor mounts ``T_body_sensor``
        as ``position`` (m) and ``orientation_xyzw``, sonar geometry (rad, m), rates (Hz)."""
        from google.protobuf.json_format import MessageToDict

        r = self._call("GetRig", pb.RigRequest())
        return MessageToDict(
            r, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
        )

    # -- management ------------------------------------------------------------------------
    def clear_box(self, box_min, box_max) -> int:
        r = self._call(
            "ClearBox",
            pb.ClearBoxRequest(
                box_min=_vec3(box_min, "box_min"), box_max=_vec3(box_max, "box_max")
            ),
        )
        return r.map_version

    def clear_sphere(self, center, radius: float) -> int:
        r = self._call(
            "ClearSphere", pb.ClearSphereRequest(center=_vec3(center, "center"), radius=radius)
        )
        return r.map_version

    def reset(self) -> int:
        return self._call("Reset", pb.ResetRequest()).map_version

    def save(self, name: str = "") -> str:
        """Save on the server as ``name`` in its map directory (empty: the snapshot); returns
        the file name."""
        return self._call("Save", pb.SaveRequest(name=name)).path

    def load(self, name: str = "") -> int:
        return self._call("Load", pb.LoadRequest(name=name)).map_version

    def export(
        self,
        path: str | Path,
        kind: str = "mesh",
        chunk_size: int = 0,
        depth: float | None = None,
        max_distance: float = 0.0,
        unknown_as_occupied: bool = False,
        colour: str = "height",
    ) -> dict:
        """Download an export of the served map to ``path``: ``kind`` is ``"mesh"`` (PLY)
        or a name of ``mapper export --help`` that the service offers (``points``, ``bt``,
        ``ot``, ``mcap``, ``occupancy-png``, ``esdf-png``, ``esdf-npz``, ``mesh-obj``,
        ``mesh-stl``). ``depth`` (m, positive down) picks the slice; ``max_distance`` (m,
        0: 5 m) caps distance slices; ``colour`` is ``"height"`` or ``"frames"``."""
        fmt = _EXPORT_KINDS.get(kind)
        if fmt is None:
            raise ValueError(f"kind: expected one of {sorted(_EXPORT_KINDS)}, got {kind!r}")
        col = {"height": pb.MESH_COLOUR_HEIGHT, "frames": pb.MESH_COLOUR_FRAMES}.get(colour)
        if col is None:
            raise ValueError(f"colour: expected 'height' or 'frames', got {colour!r}")
        request = pb.ExportRequest(
            format=fmt,
            chunk_size=chunk_size,
            max_distance=max_distance,
            unknown_as_occupied=unknown_as_occupied,
            colour=col,
        )
        if depth is not None:
            request.depth = float(depth)
        import hashlib

        path = Path(path)
        tmp = path.with_name(path.name + ".part")
        digest = hashlib.sha256()
        last = None
        try:
            with open(tmp, "wb") as f:
                for chunk in self.stub.Export(
                    request,
                    timeout=self.timeout,
                    metadata=self._metadata,
                ):
                    f.write(chunk.data)
                    digest.update(chunk.data)
                    last = chunk
        except grpc.RpcError as e:
            tmp.unlink(missing_ok=True)
            raise MapperRpcError(e.code(), e.details() or "", "Export") from None
        if last is None or digest.hexdigest() != last.sha256:
            tmp.unlink(missing_ok=True)
            raise MapperRpcError(grpc.StatusCode.DATA_LOSS, "checksum mismatch", "Export")
        tmp.replace(path)
        return {"path": str(path), "bytes": last.total_size, "map_version": last.map_version}

    # -- ingest ----------------------------------------------------------------------------
    def integrate_cloud(
        self, stamp: float, points_body, T_map_body: np.ndarray | None = None
    ) -> IngestResult:
        """Integrate one fused body-frame cloud (at ``T_map_body`` if given)."""
        msg = convert.cloud_to_proto(stamp, np.asarray(points_body, np.float64), T_map_body)
        return _ack(self._call("IntegrateCloud", msg))

    @staticmethod
    def ingest_request(item, seq: int = 0) -> pb.IngestRequest:
        """A SonarPair, nav sample or ``(stamp, points_body, T_map_body|None)`` -> request."""
        if isinstance(item, SonarPair):
            return pb.IngestRequest(seq=seq, pair=convert.pair_to_proto(item))
        if isinstance(item, ImuSample | DvlSample | DepthSample):
            return convert.nav_to_request(item, seq)
        if isinstance(item, pb.IngestRequest):
            return item
        if isinstance(item, tuple) and len(item) in (2, 3):
            return pb.IngestRequest(seq=seq, cloud=convert.cloud_to_proto(*item))
        raise TypeError(f"ingest item: unsupported type {type(item).__name__}")

    def ingest(self, items: Iterable, timeout: float | None = None) -> Iterator[IngestResult]:
        """Stream items (see :meth:`ingest_request`) and yield one result per item, in order.

        Items are numbered from 0 in ``seq``. The stream ends when ``items`` is exhausted and
        every ack arrived.
        """
        requests = (self.ingest_request(it, i) for i, it in enumerate(items))
        try:
            for a in self.stub.Ingest(requests, timeout=timeout, metadata=self._metadata):
                yield _ack(a)
        except grpc.RpcError as e:
            raise MapperRpcError(e.code(), e.details() or "", "Ingest") from None

    def watch(self, since_version: int = 0, min_interval: float = 0.0, timeout=None):
        """Yield ``(from_version, to_version, full, centers (N,3), states (N,) int8)``."""
        try:
            for u in self.stub.WatchUpdates(
                pb.WatchRequest(since_version=since_version, min_interval=min_interval),
                timeout=timeout,
                metadata=self._metadata,
            ):
                yield (
                    u.from_version,
                    u.to_version,
                    u.full,
                    _n3(u.centers.xyz),
                    np.frombuffer(u.states, np.int8),
                )
        except grpc.RpcError as e:
            raise MapperRpcError(e.code(), e.details() or "", "WatchUpdates") from None


class _QueryStream:
    """An open planner stream (one request in flight, reopened after an error)."""

    _method = ""

    def __init__(self, client: MapperClient, timeout: float | None = None) -> None:
        self._client = client
        self.timeout = timeout
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue | None = None
        self._call = None

    def _open(self) -> None:
        q: queue.SimpleQueue = queue.SimpleQueue()

        def requests():
            while (r := q.get()) is not None:
                yield r

        self._call = getattr(self._client.stub, self._method)(
            requests(), timeout=self.timeout, metadata=self._client._metadata
        )
        self._queue = q

    def _drop(self) -> None:
        if self._queue is not None:
            self._queue.put(None)
        if self._call is not None:
            self._call.cancel()
        self._queue = self._call = None

    def _roundtrip(self, request):
        with self._lock:
            for attempt in (0, 1):
                if self._call is None:
                    self._open()
                self._queue.put(request)
                try:
                    return next(self._call)
                except StopIteration:  # ended by the server with OK before answering
                    self._drop()
                    if attempt:
                        raise MapperRpcError(
                            grpc.StatusCode.UNAVAILABLE,
                            "the server ended the stream (shutting down?)",
                            self._method,
                        ) from None
                except grpc.RpcError as e:
                    self._drop()
                    raise MapperRpcError(e.code(), e.details() or "", self._method) from None
        raise AssertionError("unreachable")

    def close(self) -> None:
        """Half-close the stream and wait for the server to end it (OK)."""
        with self._lock:
            if self._call is None:
                return
            self._queue.put(None)
            try:
                for _ in self._call:
                    pass
            except grpc.RpcError:
                pass
            self._queue = self._call = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DistanceStream(_QueryStream):
    """An open ``StreamDistance`` call of a :class:`MapperClient`; numpy in, numpy out.

    >>> with client.distance_stream(max_distance=2.0) as s:
    ...     dist, grad, nearest = s.distance([[1.0, 2.0, -3.0]])

    Thread-safe: calls from several threads are serialised (one request in flight per
    stream; open one stream per thread for parallel queries). The stream opens on the first
    call. After an error (MapperRpcError, e.g. INVALID_ARGUMENT for a NaN point) the next call
    opens a new stream. When the server ended the stream cleanly (graceful shutdown) before
    answering, the request is sent once more on a new stream (queries do not change the map),
    so a restarted server at the same address is picked up; a server that is down gives
    UNAVAILABLE. (A stream left idle through a server's shutdown grace period is cancelled:
    that call raises, and the next one opens a new stream.) The ``timeout`` bounds the
    whole stream, not one query.
    """

    _method = "StreamDistance"

    def __init__(
        self,
        client: MapperClient,
        max_distance: float = 0.0,
        unknown_as_occupied: bool = False,
        timeout: float | None = None,
    ) -> None:
        super().__init__(client, timeout)
        self.max_distance = float(max_distance)
        self.unknown_as_occupied = bool(unknown_as_occupied)

    def response(
        self,
        points,
        max_distance: float | None = None,
        unknown_as_occupied: bool | None = None,
    ) -> pb.DistanceResponse:
        """The raw DistanceResponse (with ``map_version``) for ``points`` (N, 3) m."""
        request = pb.DistanceRequest(
            points=_pts(points, "points"),
            max_distance=self.max_distance if max_distance is None else float(max_distance),
            unknown_as_occupied=(
                self.unknown_as_occupied
                if unknown_as_occupied is None
                else bool(unknown_as_occupied)
            ),
        )
        return self._roundtrip(request)

    def distance(
        self,
        points,
        max_distance: float | None = None,
        unknown_as_occupied: bool | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`MapperClient.distance`: distance (N,) m, unit gradient (N, 3), nearest
        obstacle point (N, 3) m, all from one map version."""
        r = self.response(points, max_distance, unknown_as_occupied)
        return np.asarray(r.distance, np.float64), _n3(r.gradient), _n3(r.nearest)


class OccupancyStream(_QueryStream):
    """An open ``StreamOccupancy`` call; as :class:`DistanceStream` (thread-safe, reopened
    after an error), answering as :meth:`MapperClient.occupancy`."""

    _method = "StreamOccupancy"

    def response(self, points) -> pb.OccupancyResponse:
        """The raw OccupancyResponse (with ``map_version``) for ``points`` (N, 3) m."""
        return self._roundtrip(pb.OccupancyRequest(points=_pts(points, "points")))

    def occupancy(self, points) -> tuple[np.ndarray, np.ndarray]:
        """States (int8: -1 unknown, 0 free, 1 occupied) and probabilities at ``points``."""
        r = self.response(points)
        return np.asarray(r.states, np.int8), np.asarray(r.probability, np.float32)
