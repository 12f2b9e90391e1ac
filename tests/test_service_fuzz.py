"""Hypothesis fuzz of every request message through a real channel: no crash, no hang, only
documented status codes (the contract's header lists them)."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from google.protobuf.descriptor import FieldDescriptor as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapper.rig import default_rig
from mapper.service.limits import ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc
from mapper.service.server import MapperServer, ServerConfig

DOCUMENTED = {
    grpc.StatusCode.OK,
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.FAILED_PRECONDITION,
}

_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-20, 20),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 0.05]),
)


def _scalar(field) -> st.SearchStrategy:
    t = field.type
    if t in (F.TYPE_DOUBLE, F.TYPE_FLOAT):
        return _floats if t == F.TYPE_DOUBLE else st.floats(width=32, allow_nan=True)
    if t in (F.TYPE_UINT32, F.TYPE_FIXED32):
        return st.one_of(st.integers(0, 64), st.integers(0, 2**32 - 1))
    if t in (F.TYPE_UINT64, F.TYPE_FIXED64):
        return st.one_of(st.integers(0, 64), st.integers(0, 2**64 - 1))
    if t in (F.TYPE_INT32, F.TYPE_SINT32, F.TYPE_SFIXED32):
        return st.integers(-(2**31), 2**31 - 1)
    if t in (F.TYPE_INT64, F.TYPE_SINT64, F.TYPE_SFIXED64):
        return st.integers(-(2**63), 2**63 - 1)
    if t == F.TYPE_BOOL:
        return st.booleans()
    if t == F.TYPE_ENUM:  # known and unknown values
        return st.integers(-3, 40)
    if t == F.TYPE_STRING:
        return st.one_of(st.text(max_size=20), st.sampled_from(["", "a.map", "../x", "/etc/x"]))
    if t == F.TYPE_BYTES:
        return st.binary(max_size=64)
    raise NotImplementedError(field.full_name)


def message_strategy(descriptor, depth: int = 0) -> st.SearchStrategy:
    """Arbitrary instances of a message type, from its descriptor (every field, random
    presence, lists of any length including multiples of 3, NaN/inf, unknown enums)."""
    cls = pb.__dict__.get(descriptor.name) or _lookup(descriptor)
    parts = {}
    for field in descriptor.fields:
        if field.type == F.TYPE_MESSAGE:
            if depth > 3:
                continue
            inner = message_strategy(field.message_type, depth + 1)
            value = st.lists(inner, max_size=2) if _repeated(field) else inner
        else:
            value = (
                st.one_of(
                    st.lists(_scalar(field), max_size=10),
                    st.integers(0, 4).flatmap(
                        lambda n, f=field: st.lists(_scalar(f), min_size=3 * n, max_size=3 * n)
                    ),
                )
                if _repeated(field)
                else _scalar(field)
            )
        parts[field.name] = st.one_of(st.none(), value)

    def build(values):
        msg = cls()
        for name, v in values.items():
            if v is None:
                continue
            f = descriptor.fields_by_name[name]
            if f.containing_oneof is not None and msg.WhichOneof(f.containing_oneof.name):
                continue
            if f.type == F.TYPE_MESSAGE:
                if _repeated(f):
                    getattr(msg, name).extend(v)
                else:
                    getattr(msg, name).CopyFrom(v)
            elif _repeated(f):
                getattr(msg, name).extend(v)
            else:
                setattr(msg, name, v)
        return msg

    return st.fixed_dictionaries(parts).map(build)


def _repeated(field) -> bool:
    return bool(field.is_repeated)


def _lookup(descriptor):
    from google.protobuf import message_factory

    return message_factory.GetMessageClass(descriptor)


@pytest.fixture(scope="module")
def stub(tmp_path_factory):
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp_path_factory.mktemp("fuzzmaps"),
        snapshot_interval=60.0,
        limits=ServiceLimits(max_points_per_query=5_000, max_box_voxels=50_000),
        grace=1.0,
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    channel = grpc.insecure_channel(srv.address)
    stub = pb_grpc.MapperServiceStub(channel)
    # a small map so that queries hit real voxels
    ys, zs = np.meshgrid(np.arange(-1, 1, 0.05), np.arange(-1, 1, 0.05))
    wall = np.column_stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()])
    imu = pb.ImuSample(
        stamp=0.0,
        angular_velocity=[0, 0, 0],
        linear_acceleration=[0, 0, 9.81],
        orientation_xyzw=[0, 0, 0, 1],
    )
    list(stub.Ingest(iter([pb.IngestRequest(seq=0, imu=imu)]), timeout=30))
    stub.IntegrateCloud(
        pb.FusedCloud(
            stamp=0.0,
            points_body=pb.Points(xyz=wall.ravel().tolist()),
            pose=pb.Pose(position=[0, 0, 0], orientation_xyzw=[0, 0, 0, 1]),
        ),
        timeout=30,
    )
    yield stub
    channel.close()
    srv.stop(grace=1.0)


SERVICE = pb.DESCRIPTOR.services_by_name["MapperService"]
UNARY = [m for m in SERVICE.methods if not m.client_streaming and not m.server_streaming]
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)


def _check(e: grpc.RpcError, method: str, allowed=DOCUMENTED) -> None:
    assert e.code() in allowed, f"{method}: undocumented status {e.code()}: {e.details()}"


@pytest.mark.parametrize("method", UNARY, ids=lambda m: m.name)
def test_fuzz_unary(stub, method):
    @SETTINGS
    @given(message_strategy(method.input_type))
    def run(request):
        try:
            getattr(stub, method.name)(request, timeout=20)
        except grpc.RpcError as e:
            _check(e, method.name)

    run()


def test_fuzz_export(stub):
    @SETTINGS
    @given(message_strategy(pb.ExportRequest.DESCRIPTOR))
    def run(request):
        try:
            for _ in stub.Export(request, timeout=30):
                pass
        except grpc.RpcError as e:
            _check(e, "Export")

    run()


def test_fuzz_watch(stub):
    @SETTINGS
    @given(message_strategy(pb.WatchRequest.DESCRIPTOR))
    def run(request):
        try:
            stream = stub.WatchUpdates(request, timeout=0.2)
            for _ in stream:
                pass
        except grpc.RpcError as e:
            # a watch never ends by itself: the short deadline ends it
            _check(e, "WatchUpdates", DOCUMENTED | {grpc.StatusCode.DEADLINE_EXCEEDED})

    run()


def test_fuzz_ingest(stub):
    @SETTINGS
    @given(st.lists(message_strategy(pb.IngestRequest.DESCRIPTOR), min_size=1, max_size=4))
    def run(requests):
        try:
            acks = list(stub.Ingest(iter(requests), timeout=30))
        except grpc.RpcError as e:
            _check(e, "Ingest")
            return
        assert [a.seq for a in acks] == [r.seq for r in requests]
        for a in acks:
            assert a.status in (
                pb.INGEST_STATUS_ACCEPTED,
                pb.INGEST_STATUS_INTEGRATED,
                pb.INGEST_STATUS_REJECTED,
                pb.INGEST_STATUS_SKIPPED,
                pb.INGEST_STATUS_DROPPED,
            )
            # every status that leaves the message out says why
            assert a.status in (pb.INGEST_STATUS_ACCEPTED, pb.INGEST_STATUS_INTEGRATED) or a.error

    run()


@pytest.mark.parametrize(
    "method, request_type, outputs",
    [
        ("StreamDistance", pb.DistanceRequest, "distance"),
        ("StreamOccupancy", pb.OccupancyRequest, "states"),
    ],
)
def test_fuzz_planner_streams(stub, method, request_type, outputs):
    @SETTINGS
    @given(st.lists(message_strategy(request_type.DESCRIPTOR), min_size=1, max_size=4))
    def run(requests):
        answers = []
        try:
            for r in getattr(stub, method)(iter(requests), timeout=30):
                answers.append(r)
        except grpc.RpcError as e:
            _check(e, method)
            # the requests before the bad one were answered, one response each
            assert len(answers) < len(requests)
            return
        assert len(answers) == len(requests)
        for q, a in zip(requests, answers, strict=True):
            assert len(getattr(a, outputs)) * 3 == len(q.points.xyz)

    run()


def test_server_alive_after_fuzz(stub):
    r = stub.GetStats(pb.StatsRequest(), timeout=10)
    assert r.map_version >= 0
