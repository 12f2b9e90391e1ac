"""The gRPC mapping server: ingest, planner queries, map management, export, updates.

Threading model: gRPC worker threads decode and validate requests, then either read the latest
published :class:`~mapper.service.snapshots.MapView` (queries, export, stats: many readers, no
lock) or submit a job to the :class:`~mapper.service.snapshots.MapStore` writer thread
(ingest, clear, reset, load: the single writer). A frame is acknowledged only after the view
that contains it is published, so a client that got the ack can query the frame.

Every handler runs under :func:`_guard`: a bad request gets INVALID_ARGUMENT or
RESOURCE_EXHAUSTED naming the field, an unexpected exception gets INTERNAL (logged) and the
server keeps serving.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import queue
import re
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from mapper.errors import MapperError
from mapper.export.formats import ExportOptions
from mapper.service import budget, convert, packed, startup
from mapper.service.acks import ingest_ack, ingest_job, preview_job
from mapper.service.auth import BearerTokenInterceptor
from mapper.service.export import export_file_name, write_export
from mapper.service.guards import StampGuard, payload_stamp
from mapper.service.handlers import add_servicer
from mapper.service.limits import (
    FAILED_PRECONDITION,
    INVALID_ARGUMENT,
    NOT_FOUND,
    RESOURCE_EXHAUSTED,
    RequestError,
    ServiceError,
    ServiceLimits,
)
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc
from mapper.service.redact import redact
from mapper.service.redact import register as register_private_dir
from mapper.service.reflection import enable_reflection
from mapper.service.snapshots import MapStore, MapView
from mapper.service.timing import StageTimer, client_send_time

log = logging.getLogger("mapper.service")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["MapperService"].full_name
_CODES = {
    INVALID_ARGUMENT: grpc.StatusCode.INVALID_ARGUMENT,
    RESOURCE_EXHAUSTED: grpc.StatusCode.RESOURCE_EXHAUSTED,
    NOT_FOUND: grpc.StatusCode.NOT_FOUND,
    FAILED_PRECONDITION: grpc.StatusCode.FAILED_PRECONDITION,
}
#: Request values (3 per point) from which the call's temporaries are given back to the OS.
_PACKED_MIN_VALUES = 30_000
#: ExportFormat -> the name of that format in mapper.export.formats
_EXPORT_FORMATS = {
    pb.EXPORT_FORMAT_MESH_PLY: "mesh-ply",
    pb.EXPORT_FORMAT_POINTS_PLY: "points",
    pb.EXPORT_FORMAT_OCTOMAP_BT: "bt",
    pb.EXPORT_FORMAT_OCTOMAP_OT: "ot",
    pb.EXPORT_FORMAT_MCAP: "mcap",
    pb.EXPORT_FORMAT_OCCUPANCY_PNG: "occupancy-png",
    pb.EXPORT_FORMAT_ESDF_PNG: "esdf-png",
    pb.EXPORT_FORMAT_ESDF_NPZ: "esdf-npz",
    pb.EXPORT_FORMAT_MESH_OBJ: "mesh-obj",
    pb.EXPORT_FORMAT_MESH_STL: "mesh-stl",
}
_MESH_COLOURS = {pb.MESH_COLOUR_HEIGHT: "height", pb.MESH_COLOUR_FRAMES: "frames"}
#: Seconds after the shutdown grace that stop() waits for gRPC before saving regardless.
STOP_SLACK_S = 5.0
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,127}$")


def _abort(context: grpc.ServicerContext, e: Exception) -> None:
    # messages go to clients: server paths are replaced by placeholders (see redact)
    if isinstance(e, budget.CallEnded):
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(e))
    if isinstance(e, TimeoutError):  # waited for the map writer past the deadline
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, f"deadline passed: {e}")
    if isinstance(e, RequestError):
        context.abort(_CODES.get(e.code, grpc.StatusCode.INVALID_ARGUMENT), redact(str(e)))
    elif isinstance(e, MapperError) and isinstance(e, ValueError):
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, redact(str(e)))
    elif isinstance(e, MapperError):
        context.abort(grpc.StatusCode.FAILED_PRECONDITION, redact(str(e)))
    log.exception("internal error")
    context.abort(grpc.StatusCode.INTERNAL, redact(f"internal error: {type(e).__name__}: {e}"))


def _is_abort(e: BaseException) -> bool:
    # context.abort() raises a bare ``Exception()`` after setting the status; re-raise it
    return type(e) is Exception


def _guard(method):
    """Map exceptions of a unary handler to documented status codes."""

    @functools.wraps(method)
    def wrapper(self, request, context):
        _check_deadline(context)
        try:
            return method(self, request, context)
        except Exception as e:
            if _is_abort(e):
                raise
            _abort(context, e)

    return wrapper


def _guard_stream(method):
    """As :func:`_guard`, for handlers that yield responses."""

    @functools.wraps(method)
    def wrapper(self, request, context):
        _check_deadline(context)
        try:
            yield from method(self, request, context)
        except Exception as e:
            if _is_abort(e):
                raise
            _abort(context, e)

    return wrapper


def _give_back_if_large(context: grpc.ServicerContext, n_values: int) -> None:
    """When a call of ``n_values`` request values (3 per point) ends, give the heap pages its
    temporaries freed back to the OS: glibc keeps them otherwise (+24 MB kept after two
    10^6-point occupancy queries, +28 MB after two 10^6-ray raycasts)."""
    if n_values >= _PACKED_MIN_VALUES:
        context.add_callback(packed.give_back_memory)


def _check_deadline(context: grpc.ServicerContext) -> None:
    remaining = context.time_remaining()
    if remaining is not None and remaining <= 0:
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline exceeded before start")


@dataclass(frozen=True)
class ServerConfig:
    """How ``mapper serve`` runs. Times in seconds."""

    address: str = "127.0.0.1:50051"
    #: Directory for Save/Load names and the periodic snapshot.
    map_dir: Path = field(default_factory=lambda: Path("maps"))
    #: File name (in map_dir) of the periodic crash-safety snapshot.
    snapshot_name: str = "snapshot.map"
    #: Seconds between crash-safety snapshots (a crash loses at most this much).
    snapshot_interval: float = 10.0
    #: Save the snapshot after every batch of writes, before acknowledging them (an ack
    #: then means durable; ``mapper serve --durable``).
    durable: bool = False
    #: Without a map file: start from the map folder's snapshot (False: an empty map that
    #: replaces it, ``mapper serve --fresh``).
    resume: bool = True
    limits: ServiceLimits = field(default_factory=ServiceLimits)
    token: str | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    #: Seconds that in-flight calls get to finish on shutdown.
    grace: float = 10.0
    #: Shortest time between two published map versions (s): frames integrated in between
    #: become visible (and are acknowledged) together.
    publish_interval: float = 0.2
    #: Run the pipeline in a child process (queries then never wait behind fusion).
    ingest_process: bool = False
    #: CPU niceness added to that process (planner queries first when CPU is short).
    pipeline_nice: int = 19
    #: Run that process under SCHED_IDLE too (Linux): it then yields the core at once to any
    #: woken query thread, where niceness alone lets it finish its time slice first.
    pipeline_idle: bool = True
    #: Python thread switch interval of the serving process (s; ``sys.setswitchinterval``).
    #: CPython's 5 ms. Measured under load (benchmarks/service_load.py, both APIs
    #: alternating): 0.5 ms gave a stream p99 of 22 ms and a map 10 s behind ingest, 5 ms
    #: 14 ms and 2 s; forced switches between the many server threads cost more than the
    #: shorter GIL waits save.
    switch_interval: float = 0.005
    #: Open3D CPU threads of the serving process when the pipeline runs in a worker (0:
    #: Open3D's default). One thread: a single-point query then never fans out to (and
    #: waits at a barrier for) a second thread that the pipeline or a planner has
    #: preempted. (``mapper serve --query-threads`` also sets ``OMP_NUM_THREADS`` of the
    #: serving process, read by the KD-tree module when it loads.)
    query_threads: int = 1
    #: Environment changes for the pipeline worker process (value None: unset), applied
    #: before it imports anything; e.g. to give it back the threads the serving process
    #: gave up.
    pipeline_env: dict | None = None
    #: Write per-call stage timings (JSON, at stop) here; None: record nothing.
    timing_log: Path | None = None
    #: Frame results keep their fused cloud (the live view shows it); off, the pipeline
    #: worker sends back the result without it.
    frame_clouds: bool = False


class MapperServicer(pb_grpc.MapperServiceServicer):
    """The ``mapper.v1.MapperService`` implementation over a :class:`MapStore`."""

    def __init__(self, store: MapStore, rig: Any, config: ServerConfig) -> None:
        self.store = store
        self.rig = rig
        self.config = config
        self.limits = config.limits
        self._rig_message = convert.rig_to_proto(rig)
        #: the ``mapper serve --replay`` in progress (a :class:`~mapper.service.replay.Replay`)
        self.replay = None
        #: sees every decoded sonar pair before it is queued (the live view; never blocks)
        self.pair_observer: Callable[[Any], None] | None = None
        #: the devices of a live session (``mapper live``): a callable giving their
        #: :class:`~mapper.devices.driver.DeviceHealth`, reported in ``Stats.devices``
        self.devices: Callable[[], list[Any]] | None = None
        self._apertures = (
            float(rig.horizontal.vertical_aperture_rad),
            float(rig.vertical.vertical_aperture_rad),
        )
        self._watchers = threading.BoundedSemaphore(self.limits.max_watchers)
        self._planner_streams = threading.BoundedSemaphore(self.limits.max_planner_streams)
        self._ingest_streams = threading.BoundedSemaphore(self.limits.max_ingest_streams)
        #: Set on graceful shutdown: open StreamDistance calls end (OK) after their next answer.
        self._closing = threading.Event()
        self.timer = store.timer
        #: Refuses absurd ingest stamps before they reach (and poison) the pipeline's clock.
        self.stamps = StampGuard()

    # -- ingest ----------------------------------------------------------------------------
    def _decode_ingest(self, req: pb.IngestRequest):
        """IngestRequest -> (kind, payload) or raise RequestError."""
        kind = req.WhichOneof("payload")
        if kind is None:
            raise RequestError("payload", "empty: set one of pair, imu, dvl, depth, cloud")
        if kind == "pair":
            return kind, convert.pair_from_proto(
                req.pair, "pair", self._apertures, self.limits.max_image_pixels
            )
        if kind == "imu":
            return kind, convert.imu_from_proto(req.imu, "imu")
        if kind == "dvl":
            return kind, convert.dvl_from_proto(req.dvl, "dvl")
        if kind == "depth":
            return kind, convert.depth_from_proto(req.depth, "depth")
        return kind, convert.cloud_from_proto(req.cloud, "cloud", self.limits.max_cloud_points)

    def submit_item(self, kind: str, payload: Any, fused: Any = None):
        """Queue one decoded ingest item on the writer (``fused``: a pair's fusion result
        computed ahead); returns a Future of the job's outcome (see
        :mod:`mapper.service.acks`)."""
        if kind == "pair" and self.pair_observer is not None:
            self.pair_observer(payload)
        job = ingest_job(kind, payload, self.store.note_frame, fused)
        return self.store.submit(job, mutates=kind in ("pair", "cloud"))

    def submit_preview(self, pair: Any, fused: Any, imu_ahead: Any = ()):
        """Queue a pair fused ahead to be carved at its predicted pose before its navigation
        has come (live sessions; see :meth:`DivePipeline.preview_pair`); the pair itself
        must still come through :meth:`submit_item`. Returns a Future."""
        job = preview_job(pair, fused, imu_ahead, self.store.note_preview)
        return self.store.submit(job, mutates=True)

    def _ack(self, seq: int, fut) -> pb.IngestAck:
        return ingest_ack(seq, fut, lambda: self.store.view.version)

    def Ingest(self, request_iterator, context):
        # Each open stream holds a gRPC worker thread, idle or not: bounded, so that the
        # reserve of threads for health and queries is never taken.
        if not self._ingest_streams.acquire(blocking=False):
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"Ingest: already {self.limits.max_ingest_streams} ingest streams open; "
                "close one (or send on it) and retry",
            )
        try:
            yield from self._ingest(request_iterator, context)
        finally:
            self._ingest_streams.release()

    def _ingest(self, request_iterator, context):
        # A reader thread decodes and submits, so the writer can batch messages of a
        # pipelining client; acks are yielded in request order.
        pending: queue.Queue = queue.Queue(self.limits.max_ingest_in_flight)
        done = object()
        closed_by_client = threading.Event()

        def reader():
            try:
                for req in request_iterator:
                    try:
                        kind, payload = self._decode_ingest(req)
                        self.stamps.check(payload_stamp(kind, payload), f"{kind}.stamp")
                        fut = self.submit_item(kind, payload)
                    except Exception as e:
                        fut = futures.Future()
                        fut.set_exception(
                            e if isinstance(e, MapperError) else RequestError("payload", str(e))
                        )
                    pending.put((req.seq, fut))
                closed_by_client.set()
            except Exception as e:  # the client went away or cancelled
                log.debug("ingest stream ended: %s", e)
            finally:
                pending.put(done)

        t = threading.Thread(target=reader, name="ingest-reader", daemon=True)
        t.start()
        while True:
            item = pending.get()
            if item is done:
                break
            seq, fut = item
            yield self._ack(seq, fut)
        if closed_by_client.is_set():
            # The end of a dive segment: the same final pass as the offline reconstruction.
            try:
                self.store.submit(lambda p: p.finish(), mutates=True).result()
            except MapperError as e:
                log.warning("final optimisation after ingest failed: %s", e)

    @_guard
    def IntegrateCloud(self, request, context):
        payload = convert.cloud_from_proto(request, "cloud", self.limits.max_cloud_points)
        self.stamps.check(payload_stamp("cloud", payload), "stamp")
        return self._ack(0, self.submit_item("cloud", payload))

    # -- queries ---------------------------------------------------------------------------
    def _pin(self, context: grpc.ServicerContext) -> MapView:
        """The latest view, pinned until the call ends (the writer then may reuse its
        replica buffer)."""
        cm = self.store.reading()
        view = cm.__enter__()
        if not context.add_callback(lambda: cm.__exit__(None, None, None)):
            cm.__exit__(None, None, None)  # the call already ended
        return view

    def _points(self, msg: pb.Points, field: str) -> np.ndarray:
        n_values = len(msg.xyz)
        if n_values < 3 * packed.PACKED_MIN_POINTS or n_values % 3:
            return convert.points_from_proto(msg, field, self.limits.max_points_per_query)
        # large: read the wire bytes (no Python float per value), the same checks
        if n_values // 3 > self.limits.max_points_per_query:
            return convert.points_from_proto(msg, field, self.limits.max_points_per_query)
        xyz = packed.doubles_field(msg, 1)
        return convert.array_from_repeated(
            xyz, f"{field}.xyz", bound=convert.MAX_COORDINATE_M
        ).reshape(-1, 3)

    def _occupancy_answer(self, request: pb.OccupancyRequest, pin) -> pb.OccupancyResponse:
        """The one implementation of an occupancy query (QueryOccupancy, StreamOccupancy):
        validate, read the view that ``pin()`` returns, build the response."""
        pts = self._points(request.points, "points")
        view = pin()
        if not len(pts):
            return pb.OccupancyResponse(map_version=view.version)
        states = view.map.occupancy(pts)
        prob = view.map.probability(pts)
        return pb.OccupancyResponse(
            states=np.asarray(states, np.int32).tolist(),
            probability=np.asarray(prob, np.float32).tolist(),
            map_version=view.version,
        )

    @_guard
    def QueryOccupancy(self, request, context):
        _give_back_if_large(context, len(request.points.xyz))
        return self._occupancy_answer(request, lambda: self._pin(context))

    def _distance_args(self, request: pb.DistanceRequest) -> tuple[np.ndarray, float, bool]:
        """Validate a DistanceRequest: (points (N,3) m, max_distance m, unknown_as_occupied),
        or raise RequestError naming the field. Shared by QueryDistance and StreamDistance."""
        pts = self._points(request.points, "points")
        md = convert.finite_scalar(request.max_distance, "max_distance")
        if md == 0:
            md = self.limits.default_max_distance_m
        if md < 0:
            raise RequestError("max_distance", f"must be > 0, got {md}")
        if md > self.limits.max_distance_m:
            raise RequestError(
                "max_distance",
                f"{md} m exceeds the server limit of {self.limits.max_distance_m} m",
                RESOURCE_EXHAUSTED,
            )
        return pts, md, bool(request.unknown_as_occupied)

    def _large_distance_answer(self, view, pts, md, unknown_as_occupied, context) -> bytes:
        """A large distance query in chunks (bounded temporaries; the call's end stops it),
        answered as the response's wire bytes (the handlers' serializer passes bytes
        through); the freed memory goes back to the OS."""
        n = len(pts)
        dist, grad, nearest = np.empty(n), np.empty((n, 3)), np.empty((n, 3))

        def work(sl: slice) -> None:
            dist[sl], grad[sl], nearest[sl] = view.map.distance(
                pts[sl], max_distance=md, unknown_as_occupied=unknown_as_occupied
            )

        budget.run_chunked(n, budget.POINTS_PER_CHUNK, context, work)
        data = b"".join(
            (
                packed.doubles_bytes(1, dist),
                packed.doubles_bytes(2, grad.ravel()),
                packed.doubles_bytes(3, nearest.ravel()),
                pb.DistanceResponse(map_version=view.version).SerializeToString(),
            )
        )
        if context is not None:
            _give_back_if_large(context, 3 * n)
        return data

    def _distance_answer(
        self,
        request: pb.DistanceRequest,
        pin,
        client_send: float = float("nan"),
        context: grpc.ServicerContext | None = None,
    ) -> pb.DistanceResponse | bytes:
        """The one implementation of a distance query: validate ``request``, read the view
        that ``pin()`` returns (one consistent map version), build the response (a large
        one as its wire bytes). Records the stages when timing is on."""
        timer = self.timer
        t0 = time.monotonic() if timer is not None else 0.0
        pts, md, unknown_as_occupied = self._distance_args(request)
        t1 = time.monotonic() if timer is not None else 0.0
        view = pin()
        if not len(pts):
            return pb.DistanceResponse(map_version=view.version)
        t2 = time.monotonic() if timer is not None else 0.0
        if len(pts) < packed.PACKED_MIN_POINTS:
            dist, grad, nearest = view.map.distance(
                pts, max_distance=md, unknown_as_occupied=unknown_as_occupied
            )
            t3 = time.monotonic() if timer is not None else 0.0
            response = pb.DistanceResponse(
                distance=np.asarray(dist, np.float64).tolist(),
                gradient=np.asarray(grad, np.float64).ravel().tolist(),
                nearest=np.asarray(nearest, np.float64).ravel().tolist(),
                map_version=view.version,
            )
        else:
            response = self._large_distance_answer(view, pts, md, unknown_as_occupied, context)
            t3 = time.monotonic() if timer is not None else 0.0
        if timer is not None:
            timer.call((client_send, t0, t1, t2, t3, time.monotonic()))
        return response

    @_guard
    def QueryDistance(self, request, context):
        client_send = client_send_time(context) if self.timer is not None else float("nan")
        return self._distance_answer(request, lambda: self._pin(context), client_send, context)

    def _answer_stream(self, method: str, request_iterator, answer):
        """A planner stream: ``answer(request, pin)`` for each request, in order, each on the
        latest view pinned only while it is answered. Ends (OK) when the client closes its
        side, after the answer in hand on shutdown, or quietly when the call is cancelled."""
        # One handler thread per open stream (the gRPC pool), so open streams are bounded.
        if not self._planner_streams.acquire(blocking=False):
            raise RequestError(
                method,
                f"already {self.limits.max_planner_streams} planner streams open; "
                "use the unary query or try later",
                RESOURCE_EXHAUSTED,
            )
        try:
            while not self._closing.is_set():
                try:
                    request = next(request_iterator)
                except StopIteration:  # the client closed its side: end with OK
                    return
                except grpc.RpcError:  # cancelled, deadline passed or the client went away
                    return
                with self.store.reading() as view:
                    response = answer(request, lambda v=view: v)
                yield response
            # graceful shutdown: the request in hand was answered; end the stream with OK
        finally:
            self._planner_streams.release()

    @_guard_stream
    def StreamDistance(self, request_iterator, context):
        yield from self._answer_stream("StreamDistance", request_iterator, self._distance_answer)

    @_guard_stream
    def StreamOccupancy(self, request_iterator, context):
        yield from self._answer_stream("StreamOccupancy", request_iterator, self._occupancy_answer)

    @_guard
    def QueryGrid(self, request, context):
        lo, hi = convert.box_from_proto(request.box_min, request.box_max, "")
        view = self._pin(context)
        res = float(view.map.config.resolution)
        n = np.floor(hi / res) - np.floor(lo / res) + 1  # voxels covering the box, per axis
        total = float(np.prod(n))
        limit = min(self.limits.max_box_voxels, int(view.map.config.max_box_voxels))
        if total > limit:
            raise RequestError(
                "box_max",
                f"box of {int(n[0])} x {int(n[1])} x {int(n[2])} voxels exceeds the limit of "
                f"{limit}; query smaller boxes",
                RESOURCE_EXHAUSTED,
            )
        grid, origin, resolution = view.map.occupancy_grid(lo, hi)
        grid = np.ascontiguousarray(grid, dtype=np.int8)
        return pb.GridResponse(
            nx=grid.shape[0],
            ny=grid.shape[1],
            nz=grid.shape[2],
            states=grid.tobytes(),
            origin=np.asarray(origin, float).tolist(),
            resolution=float(resolution),
            map_version=view.version,
        )

    @_guard
    def Raycast(self, request, context):
        _give_back_if_large(context, len(request.origins.xyz))
        origins = self._points(request.origins, "origins")
        dirs = self._points(request.directions, "directions")
        if len(origins) != len(dirs):
            raise RequestError(
                "directions.xyz", f"{len(dirs)} directions for {len(origins)} origins"
            )
        with np.errstate(over="ignore"):
            norms = np.linalg.norm(dirs, axis=1)
        bad = ~((norms > 1e-12) & np.isfinite(norms))
        if bad.any():
            raise RequestError(
                "directions.xyz",
                f"zero-length or overflowing direction at ray {int(np.flatnonzero(bad)[0])}",
            )
        max_range = convert.finite_scalar(request.max_range, "max_range", positive=True)
        if max_range > self.limits.max_ray_range_m:
            raise RequestError(
                "max_range",
                f"{max_range} m exceeds the server limit of {self.limits.max_ray_range_m} m",
                RESOURCE_EXHAUSTED,
            )
        view = self._pin(context)
        res = float(view.map.config.resolution)
        if not len(origins):
            return pb.RaycastResponse(map_version=view.version, resolution=res)
        unit = dirs / norms[:, None]
        n = len(origins)
        hit, points, distance = np.zeros(n, bool), np.empty((n, 3)), np.empty(n)

        def work(sl: slice) -> None:  # chunked: the call's end stops the work
            hit[sl], points[sl], distance[sl] = view.map.raycast(origins[sl], unit[sl], max_range)

        budget.run_chunked(n, budget.rays_per_chunk(max_range, res), context, work)
        distance = np.where(np.asarray(hit, bool), distance, max_range)  # contract: misses
        voxels = convert.hit_voxel_index(hit, np.asarray(points, np.float64), unit, res)
        return pb.RaycastResponse(
            hit=np.asarray(hit, bool).astype(np.uint8).tobytes(),
            points=np.asarray(points, np.float64).ravel().tolist(),
            distance=np.asarray(distance, np.float64).tolist(),
            map_version=view.version,
            voxel_index=voxels.ravel().tolist(),
            resolution=res,
        )

    # -- management ------------------------------------------------------------------------
    def _write(self, fn, context, mutates: bool = True) -> Any:
        """Run ``fn`` on the map writer; past the call's deadline, a job that has not started
        is withdrawn (nothing changes) and one that has runs to its end."""
        fut = self.store.submit(fn, mutates=mutates)
        try:
            return fut.result(timeout=context.time_remaining())
        except futures.TimeoutError:
            if fut.cancel():
                raise TimeoutError("the map writer was busy; nothing was changed") from None
            raise TimeoutError("the change is being applied and will complete") from None

    @_guard
    def ClearBox(self, request, context):
        lo, hi = convert.box_from_proto(request.box_min, request.box_max, "")
        self._write(lambda p: p.map.clear_box(lo, hi), context)
        return pb.MapUpdateResponse(map_version=self.store.view.version)

    @_guard
    def ClearSphere(self, request, context):
        c = convert.array_from_repeated(request.center, "center", 3, convert.MAX_COORDINATE_M)
        r = convert.finite_scalar(request.radius, "radius", positive=True)
        self._write(lambda p: p.map.clear_sphere(c, r), context)
        return pb.MapUpdateResponse(map_version=self.store.view.version)

    @_guard
    def Reset(self, request, context):
        self._write(lambda p: p.map.reset(), context)
        self.stamps.reset()
        return pb.MapUpdateResponse(map_version=self.store.view.version)

    def _map_path(self, name: str) -> Path:
        if not name:
            return self.config.map_dir / self.config.snapshot_name
        if not _NAME_RE.match(name) or ".." in name:
            raise RequestError(
                "name", f"{name!r} is not a plain file name (letters, digits, _ . -; no '..')"
            )
        return self.config.map_dir / name

    @_guard
    def Save(self, request, context):
        path = self._map_path(request.name)
        try:
            meta = self._write(self.store.save_job(path), context, mutates=False)
        except TimeoutError:  # the call's deadline (an OSError too), not a bad file
            raise
        except (MapperError, OSError) as e:
            raise ServiceError(f"name: cannot save the map as {path.name!r}: {e}") from e
        return pb.MapUpdateResponse(map_version=int(meta["version"]), path=path.name)

    @_guard
    def Load(self, request, context):
        path = self._map_path(request.name)
        if not path.is_file():
            raise RequestError(
                "name", f"no map file {path.name!r} in the server's map directory", NOT_FOUND
            )
        try:
            self._write(lambda p: self.store.replace_map(path), context)
        except MapperError as e:
            raise ServiceError(
                f"name: {path.name!r} cannot be loaded, the map in use is kept: {e}"
            ) from e
        self.stamps.reset()
        return pb.MapUpdateResponse(map_version=self.store.view.version, path=path.name)

    @_guard_stream
    def Export(self, request, context):
        fmt = int(request.format)
        name = _EXPORT_FORMATS.get(fmt)
        if name is None:
            raise RequestError("format", f"unknown or unspecified ExportFormat {fmt}")
        chunk = int(request.chunk_size) or 1024 * 1024
        if chunk > self.limits.max_chunk_bytes:
            raise RequestError(
                "chunk_size",
                f"{chunk} bytes exceeds the limit of {self.limits.max_chunk_bytes}",
                RESOURCE_EXHAUSTED,
            )
        options = self._export_options(request)
        view = self._pin(context)
        with tempfile.TemporaryDirectory(prefix="mapper-export-") as tmp:
            path = Path(tmp) / export_file_name(name)
            write_export(view.map, name, path, options)
            total = path.stat().st_size
            digest = hashlib.sha256()
            with open(path, "rb") as f:
                offset = 0
                while True:
                    data = f.read(chunk)
                    digest.update(data)
                    last = offset + len(data) >= total
                    if not context.is_active():
                        return
                    yield pb.ExportChunk(
                        data=data,
                        offset=offset,
                        total_size=total,
                        sha256=digest.hexdigest() if last else "",
                        map_version=view.version,
                    )
                    offset += len(data)
                    if last:
                        break

    def _export_options(self, request) -> ExportOptions:
        """The export settings of an ExportRequest, each checked against the limits."""
        md = float(request.max_distance) or 5.0
        if not (math.isfinite(md) and 0 < md <= self.limits.max_distance_m):
            raise RequestError(
                "max_distance",
                f"must be in (0, {self.limits.max_distance_m:g}] m, got {request.max_distance}",
            )
        colour = int(request.colour)
        if colour not in _MESH_COLOURS:
            raise RequestError("colour", f"unknown MeshColour {colour}")
        return ExportOptions(
            depth=float(request.depth) if request.HasField("depth") else None,
            max_distance=md,
            unknown_as_occupied=bool(request.unknown_as_occupied),
            colour=_MESH_COLOURS[colour],
        )

    @_guard
    def GetStats(self, request, context):
        return self.stats_message(self.store.view)

    @_guard
    def GetRig(self, request, context):
        return self._rig_message

    def stats_message(self, view: MapView) -> pb.Stats:
        s = view.stats
        msg = pb.Stats(
            voxels=int(s.get("voxels", 0)),
            occupied_voxels=int(s.get("occupied", 0)),
            frames_integrated=view.frames_integrated,
            keyframes=view.keyframes,
            last_update_stamp=view.last_update_stamp,
            map_version=view.version,
            resolution=float(view.map.config.resolution),
            ingest_queue=self.store.pending,
        )
        lo, hi = s.get("bounds_min"), s.get("bounds_max")
        if lo is not None and hi is not None and len(lo) == 3:
            msg.bounds_min.extend(np.asarray(lo, float).tolist())
            msg.bounds_max.extend(np.asarray(hi, float).tolist())
        if self.replay is not None:
            self.replay.fill(msg)
        if self.devices is not None:
            msg.devices.extend(convert.device_status(h) for h in self.devices())
        return msg

    @_guard_stream
    def WatchUpdates(self, request, context):
        interval = float(request.min_interval) or 0.2
        if not np.isfinite(interval) or not 0.01 <= interval <= 60:
            raise RequestError("min_interval", f"must be within [0.01, 60] s, got {interval}")
        if not self._watchers.acquire(blocking=False):
            raise RequestError(
                "WatchUpdates",
                f"already {self.limits.max_watchers} watchers; try later",
                RESOURCE_EXHAUSTED,
            )
        try:
            since = int(request.since_version)
            epoch = self.store.view.epoch
            first = True
            while context.is_active():
                if not first:
                    latest = self.store.wait_for_change(since, epoch, timeout=1.0)
                    if not context.is_active() or self.store.stopping:
                        return
                    if latest.version == since and latest.epoch == epoch:
                        continue
                with self.store.reading() as view:  # pinned only while the delta is built
                    full = view.epoch != epoch or view.version < since
                    update = self._delta(view, 0 if full else since, full)
                    epoch, since = view.epoch, view.version
                first = False
                if update is not None:
                    yield update
                time.sleep(interval)
        finally:
            self._watchers.release()

    def _delta(self, view: MapView, since: int, full: bool) -> pb.MapUpdate | None:
        from mapper.voxel import MapError

        try:
            centers, states = view.map.changed_since(since)
        except MapError:  # the version predates a reset: send the whole map
            full = True
        if full:
            # every stored block changed after the last reset of this map
            since = 0
            centers, states = view.map.changed_since(int(getattr(view.map, "_reset_version", 0)))
        centers = np.asarray(centers, np.float64).reshape(-1, 3)
        if not len(centers) and not full and since == view.version:
            return None
        return pb.MapUpdate(
            from_version=since,
            to_version=view.version,
            full=full,
            centers=convert.points_to_proto(centers),
            states=np.asarray(states, np.int8).tobytes(),
            resolution=float(view.map.config.resolution),
        )


class MapperServer:
    """A running server: gRPC + health + reflection over one :class:`MapStore`."""

    def __init__(
        self,
        rig: Any,
        config: ServerConfig | None = None,
        *,
        pipeline_config: Any = None,
        map_file: str | Path | None = None,
    ) -> None:
        self.config = config or ServerConfig()
        self.rig = rig
        self._fusion_config = getattr(pipeline_config, "fusion", None)
        packed.map_large_blocks_directly()
        self.config.map_dir.mkdir(parents=True, exist_ok=True)
        register_private_dir(self.config.map_dir, "<map-dir>")
        if map_file is not None and not Path(map_file).exists():
            raise ServiceError(f"--map: no such file {map_file}")
        if self.config.ingest_process:
            from mapper.service.worker import PipelineWorker

            def factory(path):
                return PipelineWorker(
                    rig,
                    pipeline_config,
                    path,
                    self.config.pipeline_nice,
                    env=self.config.pipeline_env,
                    frame_clouds=self.config.frame_clouds,
                    idle=self.config.pipeline_idle,
                )
        else:
            from mapper.pipeline import DivePipeline
            from mapper.voxel import OccupancyMap

            def factory(path):
                m = OccupancyMap.load(path) if path is not None else None
                return DivePipeline(rig, pipeline_config, occupancy_map=m)

        self.store = self._open_store(factory, map_file)
        self.store.durable = self.config.durable
        if self.config.timing_log is not None:
            self.store.timer = StageTimer(self.config.timing_log)
        self.servicer = MapperServicer(self.store, rig, self.config)
        lim = self.config.limits
        interceptors = [BearerTokenInterceptor(self.config.token)] if self.config.token else []
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=lim.max_workers, thread_name_prefix="grpc"),
            interceptors=interceptors,
            options=lim.grpc_options(),
            maximum_concurrent_rpcs=lim.max_concurrent_rpcs,
        )
        add_servicer(self.servicer, self._server)  # malformed bytes: INVALID_ARGUMENT
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._server)
        enable_reflection(self._server, (SERVICE_NAME, health.SERVICE_NAME))
        if self.config.tls_cert or self.config.tls_key:
            from mapper.service.auth import server_credentials

            if not (self.config.tls_cert and self.config.tls_key):
                raise ServiceError("--tls-cert and --tls-key must be given together")
            creds = server_credentials(self.config.tls_cert, self.config.tls_key)
            self.port = self._server.add_secure_port(self.config.address, creds)
        else:
            self.port = self._server.add_insecure_port(self.config.address)
        if not self.port:
            raise ServiceError(f"cannot bind {self.config.address}")
        self._stopped = threading.Event()

    def _open_store(self, factory, map_file: str | Path | None) -> MapStore:
        """The store on ``map_file``, else on the folder's snapshot (``resume``), else on
        the previous snapshot when that one does not load, else on an empty map."""
        cfg = self.config
        snapshot = cfg.map_dir / cfg.snapshot_name
        startup.remove_temporaries(cfg.map_dir)
        if map_file is not None:
            candidates = [Path(map_file)]
        elif cfg.resume:
            candidates = startup.snapshot_candidates(snapshot)
        else:
            candidates = []
            if snapshot.is_file():
                log.warning("--fresh: starting an empty map; %s will be replaced", snapshot)

        def store(path):
            return MapStore(
                factory,
                path,
                snapshot_path=snapshot,
                snapshot_interval=cfg.snapshot_interval,
                publish_interval=cfg.publish_interval,
            )

        for path in candidates:
            try:
                st = store(path)
            except MapperError as e:
                if map_file is not None:
                    raise
                bad = startup.set_aside(path)
                log.warning("snapshot %s does not load (%s); set aside as %s", path, e, bad.name)
                continue
            if map_file is None:
                log.info(
                    "resuming from %s (%d frames); pass --fresh to start an empty map",
                    path,
                    st.view.frames_integrated,
                )
            return st
        return store(None)

    @property
    def address(self) -> str:
        host = self.config.address.rsplit(":", 1)[0]
        return f"{host}:{self.port}"

    def start(self) -> None:
        sys.setswitchinterval(self.config.switch_interval)
        if self.config.ingest_process and self.config.query_threads:
            from mapper._open3d import o3d

            o3d.utility.set_max_threads(int(self.config.query_threads))
        if self.store.timer is not None:
            self.store.timer.start()
        from mapper.voxel import kdtree

        kdtree.warm_up()  # numba's import and code load would stall the first queries
        if not self.config.ingest_process:  # a pipeline worker warms its own fusion
            self._warm_fusion()
        self.store.start()
        self._server.start()
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        threading.Thread(target=self._watch_pipeline, name="pipeline-watch", daemon=True).start()
        log.info("mapper serving on %s (pid %d)", self.address, os.getpid())

    def _warm_fusion(self) -> None:
        """Fuse a synthetic pair before serving: the fusion's compiled kernels load (or, on
        the first run after an install, compile: about 20-60 s), and the first ingested
        pair does not wait for them past its client's deadline."""
        from mapper.fusion import FusionConfig, OrthogonalFusion
        from mapper.fusion_process import warm_up

        t0 = time.monotonic()
        warm_up(OrthogonalFusion(self.rig, self._fusion_config or FusionConfig()), self.rig)
        if time.monotonic() - t0 > 5.0:
            log.info("fusion kernels compiled in %.0f s (once per install)", time.monotonic() - t0)

    def _watch_pipeline(self, period: float = 0.5) -> None:
        """While the pipeline worker is dead the mapper service is NOT_SERVING (ingest would
        be refused; queries still answer from the last view); it is restarted on the newest
        snapshot, then SERVING again."""
        serving, not_serving = (
            health_pb2.HealthCheckResponse.SERVING,
            health_pb2.HealthCheckResponse.NOT_SERVING,
        )
        while not self._stopped.wait(period):
            if self.store.pipeline_alive:
                continue
            log.error("the pipeline worker died; restarting it on the newest snapshot")
            self.health.set(SERVICE_NAME, not_serving)
            try:
                path = self.store.submit(lambda p: self.store.restart_pipeline()).result(300)
            except Exception:
                log.exception("restarting the pipeline worker failed; retrying")
                continue
            if self._stopped.is_set():
                return
            log.warning("pipeline worker restarted on %s", path or "an empty map")
            self.health.set(SERVICE_NAME, serving)

    def stop(self, grace: float | None = None, save: bool = True) -> None:
        """Graceful stop: refuse new calls, let in-flight calls finish, drain the writer,
        save the final snapshot."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.health.enter_graceful_shutdown()
        self.servicer._closing.set()
        grace = self.config.grace if grace is None else grace
        ev = self._server.stop(grace)
        # gRPC cancels the calls still running after the grace; a handler that ignores the
        # cancellation must not keep the final snapshot from being written.
        if not ev.wait(grace + STOP_SLACK_S):
            log.warning(
                "calls still running %.0f s after the shutdown grace; saving anyway",
                STOP_SLACK_S,
            )
        self.store.stop(save=save)
        if self.store.timer is not None:
            self.store.timer.write()

    def wait(self) -> None:
        self._server.wait_for_termination()
