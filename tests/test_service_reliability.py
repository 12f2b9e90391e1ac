"""Reliability of the gRPC service against what real clients and faults do: absurd stamps,
degenerate navigation, idle streams, malformed bytes, a dying pipeline worker, deadlines.
Every test runs a real server on a loopback port and talks to it over a real channel."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_helpers import RPC_KIND, imu_at, pose, wall_cloud

from mapper.client import MapperClient
from mapper.rig import default_rig
from mapper.service.guards import StampGuard
from mapper.service.limits import RequestError, ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig


def _server(tmp_path, pipeline_config=None, **kwargs) -> MapperServer:
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp_path,
        snapshot_interval=60.0,
        grace=1.0,
        publish_interval=0.0,
        **kwargs,
    )
    srv = MapperServer(default_rig(), cfg, pipeline_config=pipeline_config)
    srv.start()
    return srv


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    srv = _server(tmp_path_factory.mktemp("rel"), limits=ServiceLimits(max_points_per_query=50_000))
    with MapperClient(srv.address, timeout=30.0) as c:
        c.wait_ready()
        yield srv, c
    srv.stop(grace=0.5)


def test_absurd_stamp_is_refused_before_the_map_clock_moves(served):
    srv, c = served
    items = [
        imu_at(50.0),
        (60.0, wall_cloud(), pose()),
        (1e16, wall_cloud(), pose()),  # a corrupt stamp
        imu_at(1e6),  # plausible alone, but 11 days after the stream's newest stamp
        (61.0, wall_cloud(), pose(0, 0.2)),
        imu_at(61.5),
        (62.0, wall_cloud(), pose(0, 0.4)),
    ]
    acks = list(c.ingest(items))
    assert [a.status for a in acks] == [
        "accepted",
        "integrated",
        "rejected",
        "rejected",
        "integrated",
        "accepted",
        "integrated",
    ], [a.error for a in acks]
    assert acks[2].error.startswith("RequestError: cloud.stamp:"), acks[2].error
    assert "beyond the wall clock" in acks[2].error
    assert acks[3].error.startswith("RequestError: imu.stamp:"), acks[3].error
    assert "after the newest accepted stamp" in acks[3].error
    # a unary IntegrateCloud gets INVALID_ARGUMENT naming the field, and loses nothing
    from mapper.client import MapperRpcError

    with pytest.raises(MapperRpcError) as e:
        c.integrate_cloud(5e9, wall_cloud(), pose())
    assert e.value.code.name == "INVALID_ARGUMENT" and "stamp" in e.value.details
    assert acks[-1].frame_id == acks[4].frame_id + 1


def test_a_stamp_3000_s_ahead_is_refused_and_the_stream_goes_on(served):
    srv, c = served
    items = [  # after the stamps of the test above (one clock per server)
        imu_at(100.0),
        (110.0, wall_cloud(), pose()),
        (3110.0, wall_cloud(), pose()),  # corrupt, but under the wall clock
        (110.2, wall_cloud(), pose(0, 0.2)),
        imu_at(110.5),
        (110.4, wall_cloud(), pose(0, 0.4)),
    ]
    acks = list(c.ingest(items))
    assert [a.status for a in acks] == [
        "accepted",
        "integrated",
        "rejected",
        "integrated",
        "accepted",
        "integrated",
    ], [a.error for a in acks]
    assert acks[2].error.startswith("RequestError: cloud.stamp:"), acks[2].error
    assert "next message on the new clock is taken" in acks[2].error


def test_a_real_jump_of_the_clock_costs_one_message():
    now = [1e9]
    g = StampGuard(max_jump_s=60.0, clock=lambda: now[0])
    g.check(10.0, "imu.stamp")
    with pytest.raises(RequestError, match="imu.stamp: 5010.000000 s is 5000 s after"):
        g.check(5010.0, "imu.stamp")
    g.check(5010.01, "imu.stamp")  # the next message agrees: the clock moved
    g.check(5010.02, "cloud.stamp")
    assert g.newest == pytest.approx(5010.02)
    with pytest.raises(RequestError):  # a refused jump is remembered for one message only
        g.check(9000.0, "imu.stamp")
    g.check(5010.03, "imu.stamp")
    with pytest.raises(RequestError):
        g.check(9000.01, "imu.stamp")


@settings(max_examples=200, deadline=None)
@given(
    base=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=30),
    corrupt=st.lists(st.tuples(st.integers(0, 29), st.floats(61.0, 1e6)), max_size=5),
)
def test_single_corrupt_stamps_never_move_the_clock(base, corrupt):
    """A stream of small steps with isolated stamps far ahead: each corrupt one is refused
    and every normal one passes."""
    g = StampGuard(max_jump_s=60.0, clock=lambda: 1e9)
    stamps = list(np.cumsum(base))
    bad = {}
    for i, jump in corrupt:
        if 0 < i < len(stamps):  # the first stamp starts the clock
            bad[i] = jump
    for i, t in enumerate(stamps):
        if i in bad:
            with pytest.raises(RequestError):
                g.check(t + bad[i], "cloud.stamp")
        g.check(t, "imu.stamp")
    assert g.newest == pytest.approx(stamps[-1])


def test_degenerate_navigation_is_refused_by_the_graph_not_the_server(tmp_path):
    """IMU preintegration over absurd IMU samples (1e3 rad/s, 1e6 m/s^2) makes GTSAM's
    linear system indeterminate; before, every frame from then on came back REJECTED with
    a RuntimeError (the graph half-updated, then "key b1 does not exist")."""
    import dataclasses

    from mapper.measurements import DvlSample, ImuSample
    from mapper.pipeline import PipelineConfig

    cfg = PipelineConfig()
    cfg = dataclasses.replace(
        cfg, navigation=dataclasses.replace(cfg.navigation, between="imu_preintegration")
    )
    srv = _server(tmp_path, pipeline_config=cfg)
    g, q = np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.0, 1.0])
    items: list = [ImuSample(0.0, np.zeros(3), g, q)]
    for i in range(1, 7):
        t = 2.0 * i
        bad = i in (2, 3)
        w = np.array([1e3, 0.0, 0.0]) if bad else np.zeros(3)
        f = np.array([0.0, 0.0, 1e6]) if bad else g
        items += [ImuSample(t - 0.5, w, f, q), DvlSample(t - 0.4, np.array([0.5, 0, 0]), True)]
        items.append((t, wall_cloud()))
    try:
        with MapperClient(srv.address, timeout=60.0) as c:
            acks = [a for a in c.ingest(items) if a.seq % 3 == 0 and a.seq]
            assert [a.status for a in acks] == ["integrated"] * 6, [a.error for a in acks]
            refused = [a.error for a in acks if a.error]
            assert refused, "the ack must say what the graph refused"
            assert all(
                "pose graph refused" in e and "kept the last good estimate" in e for e in refused
            )
            assert "Indeterminate" in refused[0]
            assert not acks[0].error  # the first, normal keyframe passed
            # the map answers and the frames are placed at finite poses
            d = c.distance([[3.0, 0.0, 0.0]])[0]
            assert np.isfinite(d).all()
            assert c.stats()["frames_integrated"] == 6
    finally:
        srv.stop(grace=0.5)


BAD_BYTES = bytes.fromhex("0affffffff0f")  # field 1, length 2^32 - 1: truncated


def _raw(channel: grpc.Channel, method: str, kind: str):
    ident = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
    return getattr(channel, kind)(f"/mapper.v1.MapperService/{method}", **ident)


METHODS = [
    (m.name, RPC_KIND[m.client_streaming, m.server_streaming])
    for m in pb.DESCRIPTOR.services_by_name["MapperService"].methods
]


@pytest.mark.parametrize("method,kind", METHODS, ids=[m for m, _ in METHODS])
def test_malformed_request_bytes_get_invalid_argument(served, method, kind, caplog):
    """All 16 methods: INVALID_ARGUMENT naming the message type, never INTERNAL, and no
    traceback in the server's log per call (gRPC's own decoding logged one)."""
    import logging

    srv, c = served
    caplog.set_level(logging.WARNING)
    with grpc.insecure_channel(srv.address) as ch:
        call = _raw(ch, method, kind)
        with pytest.raises(grpc.RpcError) as e:
            if kind == "unary_unary":
                call(BAD_BYTES, timeout=10)
            elif kind == "unary_stream":
                list(call(BAD_BYTES, timeout=10))
            elif kind == "stream_unary":
                call(iter([BAD_BYTES]), timeout=10)
            else:
                list(call(iter([BAD_BYTES]), timeout=10))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
        assert "not a valid mapper.v1." in e.value.details()
    assert c.health() == "SERVING"
    logged = [r for r in caplog.records if r.exc_info or r.levelno >= logging.ERROR]
    assert not logged, [r.getMessage() for r in logged]


def test_idle_ingest_streams_are_limited_and_queries_still_answer(served):
    """70 silent Ingest streams used to hold all 64 server threads: health and queries
    timed out for as long as they stayed open."""
    import threading
    import time

    srv, c = served
    limit = srv.config.limits.max_ingest_streams
    hold = threading.Event()

    def silent():
        hold.wait(30)
        return
        yield

    ch = grpc.insecure_channel(srv.address)
    try:
        from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc

        stub = pb_grpc.MapperServiceStub(ch)
        calls = [stub.Ingest(silent(), timeout=30) for _ in range(70)]
        refused = []

        def first(call):
            try:
                next(call)
            except grpc.RpcError as e:
                refused.append((e.code(), e.details()))

        readers = [threading.Thread(target=first, args=(call,), daemon=True) for call in calls]
        for t in readers:
            t.start()
        deadline = time.monotonic() + 20
        while len(refused) < 70 - limit and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(refused) == 70 - limit
        assert all(code == grpc.StatusCode.RESOURCE_EXHAUSTED for code, _ in refused)
        assert f"already {limit} ingest streams open" in refused[0][1]
        # the limit's streams are still open, idle; the server answers at once
        for _ in range(5):
            t0 = time.monotonic()
            assert c.health() == "SERVING"
            c.distance([[1.0, 2.0, 3.0]])
            c.stats()
            assert time.monotonic() - t0 < 2.0
    finally:
        hold.set()
        ch.close()


def test_every_stream_kind_at_its_limit_leaves_the_reserve_for_health_and_queries(served):
    """8 Ingest, 32 planner and 16 WatchUpdates streams open and idle (each holds a server
    thread): the reserved threads still answer health checks and queries at once, and one
    more stream is refused, not queued behind them."""
    import threading
    import time

    srv, c = served
    lim, servicer = srv.config.limits, srv.servicer
    hold = threading.Event()

    def silent():
        hold.wait(30)
        return
        yield

    ch = grpc.insecure_channel(srv.address)
    try:
        from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc

        stub = pb_grpc.MapperServiceStub(ch)
        calls = [stub.Ingest(silent(), timeout=30) for _ in range(lim.max_ingest_streams)]
        calls += [stub.StreamDistance(silent(), timeout=30) for _ in range(lim.max_planner_streams)]
        calls += [
            stub.WatchUpdates(pb.WatchRequest(min_interval=1.0), timeout=30)
            for _ in range(lim.max_watchers)
        ]
        held = (servicer._ingest_streams, servicer._planner_streams, servicer._watchers)
        deadline = time.monotonic() + 20
        while any(sem._value for sem in held) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [sem._value for sem in held] == [0, 0, 0], "the streams did not all open"
        for _ in range(5):
            t0 = time.monotonic()
            assert c.health() == "SERVING"
            c.distance([[1.0, 2.0, 3.0]])
            c.occupancy([[1.0, 2.0, 3.0]])
            c.stats()
            assert time.monotonic() - t0 < 2.0
        with pytest.raises(grpc.RpcError) as e:
            list(stub.StreamDistance(iter([pb.DistanceRequest()]), timeout=10))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "StreamDistance" in e.value.details()
    finally:
        hold.set()
        ch.close()


def _threads_in(name: str) -> int:
    import sys

    n = 0
    for frame in sys._current_frames().values():
        while frame is not None:
            if frame.f_code.co_name == name:
                n += 1
                break
            frame = frame.f_back
    return n


def test_long_raycast_stops_when_its_deadline_passes(served):
    import time

    srv, c = served
    rng = np.random.default_rng(3)
    origins = rng.uniform(-5, 5, (20_000, 3))
    dirs = rng.normal(size=(20_000, 3))
    from mapper.client import MapperRpcError

    t0 = time.monotonic()
    with pytest.raises(MapperRpcError) as e:
        c._call(
            "Raycast",
            pb.RaycastRequest(
                origins=pb.Points(xyz=origins.ravel().tolist()),
                directions=pb.Points(xyz=dirs.ravel().tolist()),
                max_range=500.0,
            ),
            timeout=1.0,
        )
    assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    # the server stops computing soon after the deadline, not minutes later
    while _threads_in("Raycast") and time.monotonic() - t0 < 6.0:
        time.sleep(0.05)
    assert _threads_in("Raycast") == 0, "the raycast kept running after its deadline"
    assert c.health() == "SERVING"


def test_save_with_a_tiny_deadline_is_deadline_exceeded_never_internal(served, caplog):
    srv, c = served
    import logging

    caplog.set_level(logging.ERROR, logger="mapper.service")
    codes = set()
    for i in range(20):
        try:
            c._call("Save", pb.SaveRequest(name=f"tiny{i}.map"), timeout=0.001 + 0.0001 * i)
            codes.add("OK")
        except Exception as e:  # noqa: BLE001 - the code is what is checked
            codes.add(e.code.name)
    assert codes <= {"OK", "DEADLINE_EXCEEDED"}, codes
    assert not [r for r in caplog.records if "internal error" in r.getMessage()]
    assert c.save("after.map").endswith("after.map")  # the writer is fine afterwards


def test_health_says_not_serving_while_the_worker_is_dead_and_it_is_restarted(tmp_path):
    import os
    import signal
    import time

    from mapper.service.server import SERVICE_NAME

    srv = _server(tmp_path, ingest_process=True)
    try:
        with MapperClient(srv.address, timeout=30.0) as c:
            items = [imu_at(0.0), (1.0, wall_cloud(), pose()), (1.1, wall_cloud(), pose(0, 0.3))]
            assert [a.status for a in c.ingest(items)][1:] == ["integrated"] * 2
            assert c.health(SERVICE_NAME) == "SERVING"
            served = c.stats()["map_version"]
            os.kill(srv.store._pipeline._proc.pid, signal.SIGKILL)
            seen, t0 = [], time.monotonic()
            while time.monotonic() - t0 < 90:
                seen.append(c.health(SERVICE_NAME))
                assert c.health() in ("SERVING", "NOT_SERVING")
                c.distance([[3.0, 0.0, 0.0]])  # queries answer all along
                if "NOT_SERVING" in seen and seen[-1] == "SERVING":
                    break
                time.sleep(0.05)
            assert "NOT_SERVING" in seen, "health said SERVING with a dead pipeline worker"
            assert seen[-1] == "SERVING", "the worker was not restarted"
            # restarted on an empty map (no snapshot yet): its version goes on above the
            # last one served, so no version number names two maps
            restarted = c.stats()["map_version"]
            assert restarted > served, (served, restarted)
            acks = list(c.ingest([imu_at(2.0), (2.5, wall_cloud(), pose(0, 0.6))]))
            assert acks[-1].status == "integrated", acks[-1].error
            assert acks[-1].map_version > restarted
    finally:
        srv.stop(grace=0.5)
