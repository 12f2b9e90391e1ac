"""What held when a new user tried the service (issue 14), kept so: the bearer token on
every method against every kind of wrong or malformed token, health answering under a
long-raycast load, and a mixed load of every kind of call without an error.

Real servers on loopback ports, real channels; each test runs a few seconds at most.
"""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest
from service_helpers import RPC_KIND, imu_at, pose, wall_cloud

from mapper.client import MapperClient, MapperRpcError
from mapper.rig import default_rig
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig

TOKEN = "s3cret-token"
#: Every method that needs the token: the 16 of MapperService and both reflection versions.
GUARDED = [
    (f"/{pb.DESCRIPTOR.services_by_name['MapperService'].full_name}/{m.name}", RPC_KIND[k])
    for m in pb.DESCRIPTOR.services_by_name["MapperService"].methods
    for k in [(m.client_streaming, m.server_streaming)]
] + [
    (f"/grpc.reflection.{v}.ServerReflection/ServerReflectionInfo", "stream_stream")
    for v in ("v1", "v1alpha")
]
#: 11 kinds of wrong or malformed ``authorization`` metadata (None: no header at all).
BAD_TOKENS = {
    "missing": None,
    "empty": "",
    "scheme only": "Bearer",
    "scheme and space": "Bearer ",
    "no scheme": TOKEN,
    "lower-case scheme": f"bearer {TOKEN}",
    "two spaces": f"Bearer  {TOKEN}",
    "other scheme": f"Basic {TOKEN}",
    "prefix of the token": f"Bearer {TOKEN[:-1]}",
    "token and more": f"Bearer {TOKEN}x",
    "other case": f"Bearer {TOKEN.upper()}",
}


def _server(tmp_path, **kwargs) -> MapperServer:
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp_path,
        snapshot_interval=60.0,
        grace=0.5,
        publish_interval=0.0,
        **kwargs,
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    return srv


def _raw_call(channel: grpc.Channel, method: str, kind: str, metadata, timeout: float):
    """Call ``method`` with one empty (valid) request; returns the status code."""
    ident = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
    call = getattr(channel, kind)(method, **ident)
    try:
        if kind == "unary_unary":
            call(b"", metadata=metadata, timeout=timeout)
        elif kind == "unary_stream":
            for _ in call(b"", metadata=metadata, timeout=timeout):
                break  # WatchUpdates would go on: one message is an answer
        elif kind == "stream_unary":
            call(iter([b""]), metadata=metadata, timeout=timeout)
        else:
            for _ in call(iter([b""]), metadata=metadata, timeout=timeout):
                pass
    except grpc.RpcError as e:
        return e.code()
    return grpc.StatusCode.OK


def test_every_bad_token_is_refused_on_every_method_and_health_stays_open(tmp_path):
    srv = _server(tmp_path, token=TOKEN)
    try:
        with grpc.insecure_channel(srv.address) as ch:
            for kind_name, value in BAD_TOKENS.items():
                md = None if value is None else (("authorization", value),)
                for method, kind in GUARDED:
                    code = _raw_call(ch, method, kind, md, timeout=5)
                    assert code == grpc.StatusCode.UNAUTHENTICATED, (kind_name, method, code)
            # the right token passes the check on every method (whatever the empty request
            # then gets), and health never needs one
            md = (("authorization", f"Bearer {TOKEN}"),)
            for method, kind in GUARDED:
                code = _raw_call(ch, method, kind, md, timeout=2)
                assert code != grpc.StatusCode.UNAUTHENTICATED, method
        with MapperClient(srv.address, timeout=5) as c:
            assert c.health() == "SERVING" and c.health("mapper.v1.MapperService") == "SERVING"
    finally:
        srv.stop(grace=0.5)


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    """A server with a few walls in its map, and a client."""
    srv = _server(tmp_path_factory.mktemp("held"))
    with MapperClient(srv.address, timeout=30.0) as c:
        items = [imu_at(0.0)] + [(0.1 * (i + 1), wall_cloud(x=3.0 + i), pose()) for i in range(3)]
        assert [a.status for a in c.ingest(items)][1:] == ["integrated"] * 3
        yield srv, c
    srv.stop(grace=0.5)


def _loop(stop: threading.Event, fn, calls: list, errors: list) -> None:
    while not stop.is_set():
        try:
            fn()
            calls.append(1)
        except Exception as e:  # noqa: BLE001 - every error is the finding
            errors.append(f"{type(e).__name__}: {e}")


def test_health_answers_during_a_long_raycast_load(loaded):
    """Two clients keep 2000-ray, 500 m raycasts running (about 5 s each on this machine;
    each call's 1 s deadline stops it): health checks all answer SERVING, fast."""
    srv, _ = loaded
    rng = np.random.default_rng(5)
    origins = rng.uniform(-2, 2, (2000, 3))
    dirs = rng.normal(size=(2000, 3))
    request = pb.RaycastRequest(
        origins=pb.Points(xyz=origins.ravel().tolist()),
        directions=pb.Points(xyz=dirs.ravel().tolist()),
        max_range=500.0,
    )
    stop, calls, errors = threading.Event(), [], []

    def raycast(c: MapperClient) -> None:
        try:
            c.stub.Raycast(request, timeout=1.0)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.DEADLINE_EXCEEDED:
                raise

    clients = [MapperClient(srv.address, timeout=10.0) for _ in range(2)]
    threads = [
        threading.Thread(target=_loop, args=(stop, lambda c=c: raycast(c), calls, errors))
        for c in clients
    ]
    for t in threads:
        t.start()
    slowest = 0.0
    try:
        with MapperClient(srv.address, timeout=2.0) as probe:
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                t0 = time.monotonic()
                assert probe.health() == "SERVING"
                assert probe.health("mapper.v1.MapperService") == "SERVING"
                slowest = max(slowest, time.monotonic() - t0)
                time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        for c in clients:
            c.close()
    assert not errors, errors[:3]
    assert slowest < 1.0, f"a health check took {slowest:.2f} s under the raycast load"


def test_a_mixed_load_of_every_kind_of_call_has_no_errors(loaded):
    """A short version of the 300 s mixed soak (36,953 calls, 0 errors): ingest, every
    query, a planner stream, map updates, export, stats and map management at once."""
    srv, _ = loaded
    stop, errors = threading.Event(), []
    rng = np.random.default_rng(6)
    pts = rng.uniform(-1, 6, (200, 3))
    clock = iter(np.arange(10.0, 1e6, 0.05))
    c = MapperClient(srv.address, timeout=20.0)

    def ingest() -> None:
        t = next(clock)
        items = [imu_at(t), (t + 0.01, wall_cloud(x=3.5, half=0.5), pose())]
        acks = list(c.ingest(items))
        assert [a.status for a in acks] == ["accepted", "integrated"], [a.error for a in acks]

    def queries() -> None:
        c.occupancy(pts)
        c.distance(pts)
        c.grid([0, -1, -1], [4, 1, 1])
        c.raycast(pts[:20], np.tile([1.0, 0.0, 0.0], (20, 1)), 10.0)
        c.stats()
        c.rig()

    def planner() -> None:
        with c.distance_stream() as s:
            for _ in range(20):
                s.distance(pts[:5])

    def watch() -> None:
        # the first update, then one per change (ingest makes them while the load runs)
        try:
            for n, _ in enumerate(c.watch(min_interval=0.05, timeout=5.0)):
                if n == 1:
                    break
        except MapperRpcError as e:
            # the load ended while this watcher waited for the next change: not an error
            if not (stop.is_set() and e.code == grpc.StatusCode.DEADLINE_EXCEEDED):
                raise

    def manage(tmp=srv.config.map_dir) -> None:
        c.export(tmp / "soak.ply", "points")
        c.save("soak.map")
        c.clear_sphere([20.0, 0.0, 0.0], 0.5)
        time.sleep(0.2)

    jobs = [ingest, queries, queries, planner, watch, manage]
    rounds = [[] for _ in jobs]
    threads = [
        threading.Thread(target=_loop, args=(stop, f, n, errors))
        for f, n in zip(jobs, rounds, strict=True)
    ]
    for t in threads:
        t.start()
    # At least 3 s, and until every kind of job has run 5 rounds beside the others (about
    # 400 rounds in 3 s alone; a busy CI core can take ten times longer), or 60 s.
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60 and (time.monotonic() - t0 < 3.0 or min(map(len, rounds)) < 5):
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join(30)
    c.close()
    assert not errors, errors[:3]
    assert min(map(len, rounds)) >= 5, [len(n) for n in rounds]
    with MapperClient(srv.address, timeout=5.0) as after:
        assert after.health() == "SERVING" and after.stats()["frames_integrated"] > 3
