"""The planner streams (``StreamDistance``, ``StreamOccupancy``) through a real server on a free loopback port:
the same answers as ``QueryDistance``, in request order; bad requests mid-stream end the
stream with a documented code naming the field and the server keeps serving; auth;
deadlines, cancellation and the stream limit; graceful shutdown ends open streams with OK."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
from service_helpers import pose, wall_cloud

from mapper.client import MapperClient, MapperRpcError
from mapper.rig import default_rig
from mapper.service.limits import ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig


def _config(tmp, **kw) -> ServerConfig:
    return ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp,
        snapshot_interval=60.0,
        limits=ServiceLimits(max_points_per_query=2_000, max_planner_streams=2),
        grace=5.0,
        **kw,
    )


def _ingest(c: MapperClient) -> None:
    items = [
        (0.1, wall_cloud(), pose(0.0, 0.0, 0.0)),
        (0.2, wall_cloud(x=2.5), pose(0.0, 0.5, 0.0)),
    ]
    acks = c.ingest(items)
    assert [a.status for a in acks] == ["integrated"] * 2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = MapperServer(default_rig(), _config(tmp_path_factory.mktemp("streammaps")))
    srv.start()
    with MapperClient(srv.address, timeout=30) as c:
        c.wait_ready()
        _ingest(c)
    yield srv
    srv.stop(grace=1.0)


@pytest.fixture(scope="module")
def client(server):
    with MapperClient(server.address, timeout=30.0) as c:
        yield c


def _req(pts, **kw) -> pb.DistanceRequest:
    return pb.DistanceRequest(points=pb.Points(xyz=np.asarray(pts, float).ravel().tolist()), **kw)


def _same(a: pb.DistanceResponse, b: pb.DistanceResponse) -> None:
    assert a.map_version == b.map_version
    for name in ("distance", "gradient", "nearest"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))


def test_stream_answers_equal_query_distance(client):
    rng = np.random.default_rng(3)
    sets = [rng.uniform([-1, -2, -2], [4, 2, 2], size=(n, 3)) for n in (1, 7, 1, 300, 1)]
    sets.append(np.array([[2.0, 0.0, 0.0], [-20.0, 0.0, 0.0]]))  # a hit and a miss (NaN)
    options = [{}, {"max_distance": 1.0}, {"unknown_as_occupied": True}]
    with client.distance_stream() as s:
        for i, pts in enumerate(sets):
            kw = options[i % len(options)]
            streamed = s.response(pts, **kw)
            unary = client.distance_response(pts, **kw)
            _same(streamed, unary)  # no ingest in between: the same version, equal values
            assert len(streamed.distance) == len(pts)
        # numpy out, as MapperClient.distance
        d, g, n = s.distance([[2.0, 0.0, 0.0]], max_distance=2.0)
        d2, g2, n2 = client.distance([[2.0, 0.0, 0.0]], max_distance=2.0)
        assert d.shape == (1,) and g.shape == (1, 3) and n.shape == (1, 3)
        np.testing.assert_array_equal(d, d2)
        np.testing.assert_array_equal(g, g2)
        assert d[0] == pytest.approx(0.5, abs=0.2)  # the wall at x = 2.5


def test_stream_responses_in_request_order(client):
    """Many requests written before any response is read: response i answers request i."""
    rng = np.random.default_rng(4)
    sets = [rng.uniform([-1, -2, -2], [4, 2, 2], size=(int(k), 3)) for k in rng.integers(1, 9, 40)]
    responses = list(client.stub.StreamDistance(iter([_req(p) for p in sets]), timeout=30))
    assert len(responses) == len(sets)
    for pts, r in zip(sets, responses, strict=True):
        _same(r, client.distance_response(pts))


@pytest.mark.parametrize(
    "bad, code, field",
    [
        (
            pb.DistanceRequest(points=pb.Points(xyz=[float("nan"), 0.0, 0.0])),
            "INVALID_ARGUMENT",
            "points.xyz",
        ),
        (pb.DistanceRequest(points=pb.Points(xyz=[1.0, 2.0])), "INVALID_ARGUMENT", "points.xyz"),
        (_req(np.zeros((2_001, 3))), "RESOURCE_EXHAUSTED", "points.xyz"),
        (_req([[0.0, 0.0, 0.0]], max_distance=1e6), "RESOURCE_EXHAUSTED", "max_distance"),
        (_req([[0.0, 0.0, 0.0]], max_distance=-1.0), "INVALID_ARGUMENT", "max_distance"),
    ],
    ids=["nan", "wrong-length", "oversized", "radius-limit", "negative-radius"],
)
def test_bad_request_mid_stream(client, bad, code, field):
    good = _req([[2.0, 0.0, 0.0]])
    got = []
    with pytest.raises(grpc.RpcError) as e:
        for r in client.stub.StreamDistance(iter([good, good, bad, good]), timeout=30):
            got.append(r)
    assert e.value.code() == getattr(grpc.StatusCode, code)
    assert field in e.value.details()
    assert len(got) == 2  # the requests before the bad one were answered
    # the server keeps serving: unary, and a new stream
    assert client.health() == "SERVING"
    assert len(list(client.stub.StreamDistance(iter([good]), timeout=30))) == 1


def test_client_stream_recovers_after_error(client):
    with client.distance_stream() as s:
        s.distance([[2.0, 0.0, 0.0]])
        with pytest.raises(MapperRpcError) as e:
            s.distance([[float("inf"), 0.0, 0.0]])
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "points.xyz" in e.value.details
        d, _, _ = s.distance([[2.0, 0.0, 0.0]])  # a new stream
        assert d.shape == (1,)
    with pytest.raises(ValueError, match="points"):
        client.distance_stream().distance(np.zeros((2, 2)))


def test_stream_thread_safe(client):
    pts = [np.array([[x, 0.0, 0.0]]) for x in np.linspace(-1.0, 2.4, 8)]
    expected = [client.distance(p)[0][0] for p in pts]
    out: dict = {}
    with client.distance_stream() as s:

        def work(i):
            out[i] = [s.distance(pts[i])[0][0] for _ in range(20)]

        threads = [threading.Thread(target=work, args=(i,)) for i in range(len(pts))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    for i, e in enumerate(expected):
        assert out[i] == [e] * 20


def test_deadline_cancel_and_stream_limit(server, client):
    good = _req([[2.0, 0.0, 0.0]])

    # a deadline that expires while the stream is open is honoured (a 1 us deadline was
    # sometimes met by a fast host: the three answers came first)
    def slow():
        yield good
        time.sleep(1.0)
        yield good

    with pytest.raises(grpc.RpcError) as e:
        list(client.stub.StreamDistance(slow(), timeout=0.3))
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    # the limit (2 open streams here): a third gets RESOURCE_EXHAUSTED naming the method
    streams = [client.distance_stream() for _ in range(2)]
    for s in streams:
        s.distance([[2.0, 0.0, 0.0]])
    with pytest.raises(MapperRpcError) as e3:
        client.distance_stream().distance([[2.0, 0.0, 0.0]])
    assert e3.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "StreamDistance" in e3.value.details
    with pytest.raises(MapperRpcError) as e4:  # the limit covers both planner streams
        client.occupancy_stream().occupancy([[2.0, 0.0, 0.0]])
    assert e4.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "StreamOccupancy" in e4.value.details
    # a cancelled stream frees its slot (the handler ends; wait for it)
    streams[0]._call.cancel()
    for _ in range(200):
        try:
            with client.distance_stream() as s:
                s.distance([[2.0, 0.0, 0.0]])
            break
        except MapperRpcError as e:
            assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED
            time.sleep(0.05)
    else:
        raise AssertionError("a cancelled stream kept its slot")
    streams[1].close()
    assert client.health() == "SERVING"


def test_auth_required(tmp_path):
    srv = MapperServer(default_rig(), _config(tmp_path, token="s3cret"))
    srv.start()
    try:
        for token in (None, "wrong"):
            with MapperClient(srv.address, token=token, timeout=10) as c:
                with pytest.raises(MapperRpcError) as e:
                    c.distance_stream().distance([[0.0, 0.0, 0.0]])
                assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        with MapperClient(srv.address, token="s3cret", timeout=10) as c:
            with c.distance_stream() as s:
                d, _, _ = s.distance([[0.0, 0.0, 0.0]], max_distance=1.0)
            assert d.tolist() == [1.0]  # empty map: nothing within the radius
    finally:
        srv.stop(grace=0.5)


def test_graceful_shutdown_ends_open_streams_with_ok(tmp_path):
    srv = MapperServer(default_rig(), _config(tmp_path))
    srv.start()
    with MapperClient(srv.address, timeout=30) as c:
        c.wait_ready()
        _ingest(c)
        requests: list = []
        cond = threading.Condition()

        def gen():
            i = 0
            while True:
                with cond:
                    cond.wait_for(lambda i=i: len(requests) > i)
                    r = requests[i]
                if r is None:
                    return
                yield r
                i += 1

        def send(r):
            with cond:
                requests.append(r)
                cond.notify_all()

        call = c.stub.StreamDistance(gen())
        send(_req([[2.0, 0.0, 0.0]]))
        first = next(call)
        stopper = threading.Thread(target=srv.stop, kwargs={"grace": 20.0})
        stopper.start()
        while not srv.servicer._closing.is_set():
            time.sleep(0.01)
        # the stream ends with OK (not cancelled): after answering the request in hand, or
        # before reading one that arrived after the shutdown began (the client resends that)
        send(_req([[2.0, 0.0, 0.0]]))
        rest = list(call)
        assert call.code() == grpc.StatusCode.OK
        assert len(rest) <= 1 and all(r.map_version == first.map_version for r in rest)
        send(None)
        stopper.join(60)
        assert not stopper.is_alive()
    assert (tmp_path / "snapshot.map").exists()  # the server still saved


def test_occupancy_stream_equals_query_occupancy(client):
    rng = np.random.default_rng(5)
    sets = [rng.uniform([-1, -2, -2], [4, 2, 2], size=(n, 3)) for n in (1, 50, 1)]
    sets.append(np.array([[2.5, 0.0, 0.0], [-20.0, 0.0, 0.0]]))  # occupied, unknown
    with client.occupancy_stream() as s:
        for pts in sets:
            a = s.response(pts)
            b = client._call("QueryOccupancy", pb.OccupancyRequest(points=_req(pts).points))
            assert a.map_version == b.map_version
            assert list(a.states) == list(b.states) and list(a.probability) == list(b.probability)
        states, prob = s.occupancy([[2.5, 0.0, 0.0], [-20.0, 0.0, 0.0]])
        assert states.tolist() == [1, -1] and prob[1] == pytest.approx(0.5)
        # a bad request ends the stream with the field named; the next call reopens it
        with pytest.raises(MapperRpcError) as e:
            s.occupancy(np.zeros((2_001, 3)))
        assert (
            e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "points.xyz" in e.value.details
        )
        assert s.occupancy([[2.5, 0.0, 0.0]])[0].tolist() == [1]
    bad = pb.OccupancyRequest(points=pb.Points(xyz=[0.0, float("nan"), 0.0]))
    good = pb.OccupancyRequest(points=pb.Points(xyz=[2.5, 0.0, 0.0]))
    got = []
    with pytest.raises(grpc.RpcError) as e2:
        for r in client.stub.StreamOccupancy(iter([good, bad, good]), timeout=30):
            got.append(r)
    assert (
        e2.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "points.xyz" in e2.value.details()
    )
    assert len(got) == 1
