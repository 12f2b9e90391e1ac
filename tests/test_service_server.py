"""The gRPC service end to end: a real server on a free loopback port, a real channel.

ingest -> query -> save -> restart with ``--map`` -> the same answers; every method; bad
requests get documented codes naming the field; bearer-token auth.
"""

from __future__ import annotations

import subprocess

import grpc
import numpy as np
import pytest
from service_helpers import free_port, imu_at, pose, serve_subprocess, wait_serving, wall_cloud

from mapper.client import MapperClient, MapperRpcError
from mapper.rig import default_rig
from mapper.service.limits import ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("maps")
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=d,
        snapshot_interval=60.0,
        limits=ServiceLimits(max_points_per_query=20_000, max_box_voxels=200_000),
        grace=2.0,
        ingest_process=True,  # the pipeline in a worker process, queries on its replica
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    yield srv
    srv.stop(grace=1.0)


@pytest.fixture(scope="module")
def client(server):
    with MapperClient(server.address, timeout=30.0) as c:
        c.wait_ready()
        yield c


@pytest.fixture(scope="module")
def ingested(client):
    """Three wall clouds at known poses, a few nav samples, through the Ingest stream."""
    from mapper.measurements import DepthSample, ImuSample

    items = [
        ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.0, 1.0])),
        DepthSample(0.0, 0.0, 101325.0),
        (0.1, wall_cloud(), pose(0.0, 0.0, 0.0)),
        (0.2, wall_cloud(), pose(0.0, 0.5, 0.0)),
        (0.3, wall_cloud(), pose(0.0, -0.5, 0.0)),
    ]
    acks = list(client.ingest(items))
    return acks


def test_ingest_acks_every_message(ingested, client):
    assert [a.seq for a in ingested] == list(range(5))
    assert [a.status for a in ingested] == ["accepted"] * 2 + ["integrated"] * 3
    assert [a.frame_id for a in ingested[2:]] == [0, 1, 2]
    assert all(a.n_points == len(wall_cloud()) for a in ingested[2:])
    # the ack's version is visible: a query after the ack sees at least that version
    r = client.distance_response([[2.0, 0.0, 0.0]])
    assert r.map_version >= ingested[-1].map_version
    s = client.stats()
    assert s["frames_integrated"] == 3
    assert s["occupied_voxels"] > 0
    assert s["last_update_stamp"] == pytest.approx(0.3)


def test_ingest_rejects_bad_message_and_goes_on(client, ingested):
    bad = pb.IngestRequest(seq=7, cloud=pb.FusedCloud(stamp=1.0, points_body=pb.Points(xyz=[1, 2])))
    nan = pb.IngestRequest(
        seq=8, cloud=pb.FusedCloud(stamp=1.0, points_body=pb.Points(xyz=[1, float("nan"), 2]))
    )
    empty = pb.IngestRequest(seq=9)
    acks = list(client.ingest([bad, nan, empty]))
    assert [a.status for a in acks] == ["rejected"] * 3
    assert "points_body.xyz" in acks[0].error and "multiple of 3" in acks[0].error
    assert "NaN" in acks[1].error
    assert "payload" in acks[2].error


def test_planner_queries(client, ingested):
    states, prob = client.occupancy([[3.0, 0.0, 0.0], [10.0, 10.0, 10.0]])
    assert states.tolist() == [1, -1]
    assert prob[0] > 0.5 and prob[1] == pytest.approx(0.5)

    dist, grad, nearest = client.distance([[2.0, 0.0, 0.0]], max_distance=2.0)
    res = client.stats()["resolution"]
    assert dist[0] == pytest.approx(1.0, abs=1.5 * res)
    assert grad[0] @ np.array([-1.0, 0.0, 0.0]) > 0.9
    assert nearest[0][0] == pytest.approx(3.0, abs=res)
    far, _, far_nearest = client.distance([[-20.0, 0.0, 0.0]], max_distance=1.0)
    assert far[0] == pytest.approx(1.0) and np.isnan(far_nearest[0]).all()
    # unknown as occupied: the unobserved point is itself an obstacle
    d_unk, _, _ = client.distance([[-20.0, 0.0, 0.0]], max_distance=1.0, unknown_as_occupied=True)
    assert d_unk[0] < 1.0

    grid, origin, resolution = client.grid([2.5, -0.5, -0.5], [3.5, 0.5, 0.5])
    assert grid.dtype == np.int8 and grid.ndim == 3 and resolution == pytest.approx(res)
    assert (grid == 1).any() and set(np.unique(grid)) <= {-1, 0, 1}
    occ = np.argwhere(grid == 1)
    xs = origin[0] + (occ[:, 0] + 0.5) * resolution
    assert np.all(np.abs(xs - 3.0) < 2 * resolution)

    hit, pts, d = client.raycast([[0, 0, 0], [0, 0, 0]], [[1, 0, 0], [-1, 0, 0]], 10.0)
    assert hit.tolist() == [True, False]
    assert pts[0][0] == pytest.approx(3.0, abs=1.5 * res) and d[0] == pytest.approx(
        3.0, abs=1.5 * res
    )
    assert np.isnan(pts[1]).all() and d[1] == pytest.approx(10.0)


@pytest.mark.parametrize("n", [63, 64, 500])
def test_a_batch_answers_as_its_points_one_by_one(client, ingested, n):
    """Batches from 64 points travel as wire bytes (no Python float per value): the same
    answers as single-point queries, and a NaN among them still names the field."""
    rng = np.random.default_rng(n)
    pts = np.vstack([[[2.0, 0.0, 0.0], [-20.0, 0.0, 0.0]], rng.uniform(-1, 5, (n - 2, 3))])
    dist, grad, nearest = client.distance(pts, max_distance=2.0)
    assert dist.shape == (n,) and grad.shape == (n, 3) and nearest.shape == (n, 3)
    for i in (0, 1, n // 2, n - 1):
        d1, g1, p1 = client.distance(pts[i : i + 1], max_distance=2.0)
        np.testing.assert_array_equal(dist[i], d1[0])
        np.testing.assert_array_equal(grad[i], g1[0])
        np.testing.assert_array_equal(nearest[i], p1[0])
    assert dist[0] < 2.0 and np.isnan(nearest[1]).all()
    bad = pts.copy()
    bad[n // 2, 1] = np.nan
    with pytest.raises(MapperRpcError) as e:
        client.distance(bad, max_distance=2.0)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "points" in e.value.details


def test_bad_requests_get_documented_codes(client, ingested):
    def code(fn, *a, **k):
        with pytest.raises(MapperRpcError) as e:
            fn(*a, **k)
        return e.value.code, e.value.details

    c, msg = code(client.distance, [[float("nan"), 0, 0]])
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "points.xyz" in msg
    c, msg = code(client.distance, [[float("inf"), 0, 0]])
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "points.xyz" in msg
    r = pb.OccupancyRequest(points=pb.Points(xyz=[1.0, 2.0]))
    c, msg = code(client._call, "QueryOccupancy", r)
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "points.xyz" in msg
    c, msg = code(client.occupancy, np.zeros((20_001, 3)))
    assert c == grpc.StatusCode.RESOURCE_EXHAUSTED and "points.xyz" in msg
    c, msg = code(client.grid, [-100, -100, -100], [100, 100, 100])
    assert c == grpc.StatusCode.RESOURCE_EXHAUSTED and "box_max" in msg
    c, msg = code(client.grid, [0, 0, 0], [0, 1, 1])
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "box_max" in msg
    c, msg = code(client.distance, [[0, 0, 0]], max_distance=1e6)
    assert c == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_distance" in msg
    c, msg = code(client.raycast, [[0, 0, 0]], [[0, 0, 0]], 5.0)
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "directions" in msg
    c, msg = code(client.raycast, [[0, 0, 0]], [[1, 0, 0], [1, 0, 0]], 5.0)
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "directions" in msg
    c, msg = code(client.clear_sphere, [0, 0, 0], -1.0)
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "radius" in msg
    c, msg = code(client.save, "../escape")
    assert c == grpc.StatusCode.INVALID_ARGUMENT and "name" in msg
    c, msg = code(client.load, "does-not-exist.map")
    assert c == grpc.StatusCode.NOT_FOUND and "name" in msg
    # unknown enum value
    stub = client.stub
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Export(pb.ExportRequest(format=42), timeout=10))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "format" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        next(stub.WatchUpdates(pb.WatchRequest(min_interval=float("nan")), timeout=10))
    assert (
        e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "min_interval" in e.value.details()
    )
    # an expired deadline is honoured
    with pytest.raises(grpc.RpcError) as e:
        stub.QueryDistance(
            pb.DistanceRequest(points=pb.Points(xyz=[0.0, 0.0, 0.0] * 10_000)), timeout=1e-6
        )
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    # the server is still fine
    assert client.health() == "SERVING"


def test_export_streams_files_in_chunks(client, ingested, tmp_path):
    r = client.export(tmp_path / "cloud.ply", "points", chunk_size=4096)
    data = (tmp_path / "cloud.ply").read_bytes()
    assert data.startswith(b"ply") and len(data) == r["bytes"]
    chunks = list(
        client.stub.Export(pb.ExportRequest(format=pb.EXPORT_FORMAT_POINTS_PLY, chunk_size=4096))
    )
    assert len(chunks) == -(-len(data) // 4096)
    assert [c.offset for c in chunks] == [4096 * i for i in range(len(chunks))]
    assert b"".join(c.data for c in chunks) == data and chunks[-1].sha256
    r = client.export(tmp_path / "mesh.ply", "mesh")
    assert (tmp_path / "mesh.ply").read_bytes().startswith(b"ply")


def test_watch_updates_stream_changes(client, ingested):
    stream = client.watch(since_version=0, min_interval=0.01, timeout=20)
    first = next(stream)
    frm, to, full, centers, states = first
    assert to >= ingested[-1].map_version
    assert len(centers) == len(states) and (states == 1).any()
    client.integrate_cloud(0.4, wall_cloud(x=5.0), pose())
    frm2, to2, _, centers2, states2 = next(stream)
    assert frm2 == to and to2 > to
    assert (np.abs(centers2[states2 == 1][:, 0] - 5.0) < 0.2).all() and (states2 == 1).any()
    stream.close()


def test_health_and_reflection(server, client):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    assert client.health() == "SERVING"
    assert client.health("mapper.v1.MapperService") == "SERVING"
    stub = reflection_pb2_grpc.ServerReflectionStub(client.channel)
    resp = next(
        stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    )
    names = {s.name for s in resp.list_services_response.service}
    assert {"mapper.v1.MapperService", "grpc.health.v1.Health"} <= names


def test_clear_reset_save_load(server, client, ingested):
    client.integrate_cloud(0.5, wall_cloud(x=7.0), pose())
    assert client.occupancy([[7.0, 0.0, 0.0]])[0][0] == 1
    v = client.clear_sphere([7.0, 0.0, 0.0], 0.3)
    states, _ = client.occupancy([[7.0, 0.0, 0.0], [7.0, 0.8, 0.0]])
    assert states.tolist() == [-1, 1]
    v2 = client.clear_box([6.5, -2, -2], [7.5, 2, 2])
    assert v2 > v and client.occupancy([[7.0, 0.8, 0.0]])[0][0] == -1
    path = client.save("before-reset.map")
    assert path == "before-reset.map"  # a name in the map directory, never a server path
    assert (server.config.map_dir / path).exists()
    before = client.distance([[2.0, 0.0, 0.0]])
    client.reset()
    assert client.stats()["occupied_voxels"] == 0
    assert client.occupancy([[3.0, 0.0, 0.0]])[0][0] == -1
    client.load("before-reset.map")
    after = client.distance([[2.0, 0.0, 0.0]])
    for a, b in zip(before, after, strict=True):
        np.testing.assert_allclose(a, b)


def test_auth_token_required(tmp_path):
    cfg = ServerConfig(address="127.0.0.1:0", map_dir=tmp_path, token="s3cret", grace=0.5)
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    try:
        for token in (None, "wrong"):
            with MapperClient(srv.address, token=token, timeout=10) as c:
                with pytest.raises(MapperRpcError) as e:
                    c.stats()
                assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
                with pytest.raises(MapperRpcError) as e:
                    list(c.ingest([(0.1, wall_cloud(), pose())]))
                assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
                assert c.health() == "SERVING"  # health stays open for probes
        with MapperClient(srv.address, token="s3cret", timeout=10) as c:
            assert c.stats()["frames_integrated"] == 0
    finally:
        srv.stop(grace=0.5)


def test_restart_with_map_gives_same_answers(tmp_path):
    """mapper serve; ingest; SIGTERM saves; mapper serve --map; identical answers."""
    port = free_port()
    proc = serve_subprocess(["--map-dir", str(tmp_path)], port, tmp_path)
    try:
        c = wait_serving(port, proc)
        items = [imu_at(0.0)] + [(0.1 * i, wall_cloud(), pose(0, 0.3 * i, 0)) for i in range(4)]
        acks = list(c.ingest(items))
        assert all(a.status == "integrated" for a in acks[1:]), acks
        q = np.array([[2.0, 0.0, 0.0], [2.5, 1.0, 0.3], [3.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
        before = (c.occupancy(q), c.distance(q), c.raycast(q * 0, [[1, 0, 0]] * 4, 8.0))
        stats = c.stats()
        c.close()
    finally:
        proc.terminate()  # SIGTERM: finish calls, then save
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    snap = tmp_path / "snapshot.map"
    assert snap.exists(), out
    port = free_port()
    proc = serve_subprocess(
        ["--map-dir", str(tmp_path / "second"), "--map", str(snap)], port, tmp_path
    )
    try:
        c = wait_serving(port, proc)
        after = (c.occupancy(q), c.distance(q), c.raycast(q * 0, [[1, 0, 0]] * 4, 8.0))
        for group_b, group_a in zip(before, after, strict=True):
            for b, a in zip(group_b, group_a, strict=True):
                np.testing.assert_array_equal(b, a)
        s2 = c.stats()
        assert s2["frames_integrated"] == stats["frames_integrated"] == 4
        assert s2["occupied_voxels"] == stats["occupied_voxels"]
        c.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=60)


def test_tls_server_certificate(tmp_path):
    """Optional TLS: a client trusting the server's certificate gets answers; a plaintext
    client does not."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not available to make a test certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    r = subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        + ["-keyout", str(key), "-out", str(cert), "-subj", "/CN=localhost"]
        + ["-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    cfg = ServerConfig(
        address="127.0.0.1:0", map_dir=tmp_path, tls_cert=cert, tls_key=key, token="t", grace=0.5
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    try:
        with MapperClient(srv.address, root_certificates=cert, token="t", timeout=10) as c:
            assert c.stats()["frames_integrated"] == 0
        with MapperClient(srv.address, token="t", timeout=1) as c:
            with pytest.raises(MapperRpcError) as e:
                c.stats()
            assert e.value.code == grpc.StatusCode.UNAVAILABLE
    finally:
        srv.stop(grace=0.5)


def test_message_size_limit(tmp_path):
    """A request above the server's message limit gets RESOURCE_EXHAUSTED; the server lives."""
    lim = ServiceLimits(max_message_bytes=1024 * 1024)
    cfg = ServerConfig(address="127.0.0.1:0", map_dir=tmp_path, limits=lim, grace=0.5)
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    try:
        with MapperClient(srv.address, timeout=10) as c:  # the client allows 64 MiB
            with pytest.raises(MapperRpcError) as e:
                c.occupancy(np.zeros((100_000, 3)))  # 2.4 MB
            assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
            states, _ = c.occupancy(np.zeros((1000, 3)))
            assert (states == -1).all()
    finally:
        srv.stop(grace=0.5)
