"""The service contract as a client that knows only ``mapper.proto`` sees it: reflection under
the contract's own file name and both reflection versions, documented ack statuses for
every payload, monotonic map versions, empty exports, no server paths in messages, the rig,
the raycast voxel, the replay state, and limits stated in the proto and ``--help``.

A real server on a loopback port, a real channel.
"""

from __future__ import annotations

import itertools
import subprocess
import sys

import grpc
import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from service_helpers import imu_at, pose, wall_cloud

from mapper.client import MapperClient, MapperRpcError
from mapper.measurements import DepthSample, ImuSample
from mapper.rig import default_rig
from mapper.service import codegen
from mapper.service.limits import ServiceLimits
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig

_clock = itertools.count(1)


def now() -> float:
    """Increasing stamps (s) across the tests of this module (frames must come in order)."""
    return 0.1 * next(_clock)


def status(name: str) -> int:
    return pb.IngestStatus.Value(f"INGEST_STATUS_{name}")


def sonar_image(stamp: float, n_ranges: int = 64, n_beams: int = 32) -> pb.SonarImage:
    a = np.zeros((n_ranges, n_beams), np.uint8)
    a[30:33, 10:20] = 200
    return pb.SonarImage(
        stamp=stamp,
        n_ranges=n_ranges,
        n_beams=n_beams,
        intensities=a.tobytes(),
        range_resolution=0.05,
        bearings=np.linspace(-1.0, 1.0, n_beams).tolist(),
    )


def pair_request(seq: int, stamp: float) -> pb.IngestRequest:
    return pb.IngestRequest(
        seq=seq, pair=pb.SonarPair(horizontal=sonar_image(stamp), vertical=sonar_image(stamp))
    )


def raw_acks(client: MapperClient, requests: list[pb.IngestRequest]) -> list[pb.IngestAck]:
    return list(client.stub.Ingest(iter(requests), timeout=60))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("contract-maps")
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=d,
        snapshot_interval=60.0,
        grace=1.0,
        ingest_process=True,  # as `mapper serve` runs by default
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    # What a brand-new client meets first, before this server saw any IMU sample.
    with MapperClient(srv.address, timeout=30.0) as c:
        c.wait_ready()
        srv.first_contact = raw_acks(c, [pair_request(0, now())])
    yield srv
    srv.stop(grace=1.0)


@pytest.fixture(scope="module")
def client(server):
    with MapperClient(server.address, timeout=30.0) as c:
        yield c


# --------------------------------------------------------------------------- reflection
def _reflect(channel: grpc.Channel, version: str, **request) -> object:
    """One request on ``grpc.reflection.<version>.ServerReflection`` (the v1 and v1alpha
    messages are the same on the wire)."""
    from grpc_reflection.v1alpha import reflection_pb2 as r

    call = channel.stream_stream(
        f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
        request_serializer=r.ServerReflectionRequest.SerializeToString,
        response_deserializer=r.ServerReflectionResponse.FromString,
    )
    return next(iter(call(iter([r.ServerReflectionRequest(**request)]), timeout=10)))


def _files(resp) -> list[descriptor_pb2.FileDescriptorProto]:
    assert resp.WhichOneof("message_response") == "file_descriptor_response", resp
    out = []
    for raw in resp.file_descriptor_response.file_descriptor_proto:
        f = descriptor_pb2.FileDescriptorProto()
        f.ParseFromString(raw)
        out.append(f)
    return out


@pytest.mark.parametrize("version", ["v1alpha", "v1"])
def test_reflection_serves_the_contract_file_by_its_name(client, version):
    resp = _reflect(client.channel, version, file_by_filename="mapper/v1/mapper.proto")
    (f,) = _files(resp)
    assert f.name == "mapper/v1/mapper.proto" and f.package == "mapper.v1"
    assert [s.name for s in f.service] == ["MapperService"]
    for symbol in ("mapper.v1.MapperService", "mapper.v1.DistanceRequest", "mapper.v1.Rig"):
        (g,) = _files(_reflect(client.channel, version, file_containing_symbol=symbol))
        assert g.name == "mapper/v1/mapper.proto", symbol
    services = _reflect(client.channel, version, list_services="")
    names = {s.name for s in services.list_services_response.service}
    assert {
        "mapper.v1.MapperService",
        "grpc.health.v1.Health",
        "grpc.reflection.v1alpha.ServerReflection",
        "grpc.reflection.v1.ServerReflection",
    } <= names
    # the implementation path is no name of the contract
    old = _reflect(
        client.channel, version, file_by_filename="mapper/service/proto_gen/mapper.proto"
    )
    assert old.WhichOneof("message_response") == "error_response"
    assert old.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]


def test_reflection_v1_describes_itself(client):
    (f,) = _files(
        _reflect(client.channel, "v1", file_containing_symbol="grpc.reflection.v1.ServerReflection")
    )
    assert f.package == "grpc.reflection.v1" and [s.name for s in f.service] == ["ServerReflection"]
    (method,) = f.service[0].method
    assert method.input_type == ".grpc.reflection.v1.ServerReflectionRequest"
    assert {"ServerReflectionRequest", "ServerReflectionResponse"} <= {
        m.name for m in f.message_type
    }


def test_generated_descriptor_has_the_contract_path():
    assert pb.DESCRIPTOR.name == "mapper/v1/mapper.proto"
    assert codegen.PROTO_DIR.relative_to(codegen.PROTO_ROOT).as_posix() == "mapper/v1"


# --------------------------------------------------------------------------- ingest acks
def test_pair_before_first_imu_is_skipped_with_the_cause(server, client):
    (ack,) = server.first_contact
    assert ack.status == status("SKIPPED"), ack
    assert "no attitude yet" in ack.error and "IMU" in ack.error
    assert "AttributeError" not in ack.error
    # once an IMU sample came, the next pair is integrated
    t = now()
    acks = raw_acks(
        client,
        [
            MapperClient.ingest_request(imu_at(t), 1),
            pair_request(2, t + 0.05),
        ],
    )
    assert [a.status for a in acks] == [status("ACCEPTED"), status("INTEGRATED")], acks
    assert acks[1].error == ""


def test_depth_with_unknown_pressure_uses_depth(client):
    t = now()
    imu = ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.0, 1.0]))
    depth = pb.IngestRequest(seq=1, depth=pb.DepthSample(stamp=t + 0.01, depth=5.0, pressure=0.0))
    cloud = pb.IngestRequest(
        seq=2, cloud=pb.FusedCloud(stamp=t + 0.02, points_body=pb.Points(xyz=[3.0, 0.0, 0.0]))
    )
    acks = raw_acks(client, [MapperClient.ingest_request(imu, 0), depth, cloud])
    assert [a.status for a in acks] == [
        status("ACCEPTED"),
        status("ACCEPTED"),
        status("INTEGRATED"),
    ], acks
    # the body origin sits 0.10 m above the pressure sensor of the default rig: z = -5.1 m
    states, _ = client.occupancy([[3.0, 0.0, -5.1], [3.0, 0.0, 0.0]])
    assert states.tolist()[0] == 1, states


def test_dropped_navigation_samples_are_not_acked_accepted(client):
    t = now()
    acks = raw_acks(
        client,
        [
            MapperClient.ingest_request(imu_at(t), 0),
            # the same IMU stamp again: not after the previous one
            MapperClient.ingest_request(imu_at(t), 1),
            pb.IngestRequest(seq=2, depth=pb.DepthSample(stamp=t, depth=-100.0)),
            MapperClient.ingest_request(DepthSample(t + 0.01, 2.0, float("nan")), 3),
            pb.IngestRequest(seq=4, depth=pb.DepthSample(stamp=t + 0.02, pressure=-5.0)),
        ],
    )
    assert acks[0].status == status("ACCEPTED")
    assert acks[1].status == status("DROPPED") and "not after the previous" in acks[1].error
    assert acks[2].status == status("DROPPED") and "implausible depth" in acks[2].error
    # NaN pressure means unknown to the Python client: sent as 0, the depth is used
    assert acks[3].status == status("ACCEPTED"), acks[3]
    assert acks[4].status == status("REJECTED") and "depth.pressure" in acks[4].error


# --------------------------------------------------------------------------- map versions
def test_map_version_increases_on_every_change_load_included(client):
    def call(name, request):
        return client._call(name, request).map_version

    ack = client.integrate_cloud(now(), wall_cloud(x=12.0), pose())
    v0 = ack.map_version
    v_save = call("Save", pb.SaveRequest(name="versions.map"))
    v_clear = call("ClearSphere", pb.ClearSphereRequest(center=[12.0, 0.0, 0.0], radius=0.3))
    v_load = call("Load", pb.LoadRequest(name="versions.map"))
    assert client.stats()["map_version"] == v_load
    v_box = call("ClearBox", pb.ClearBoxRequest(box_min=[11.5, -2, -2], box_max=[12.5, 2, 2]))
    v_reset = call("Reset", pb.ResetRequest())
    assert v0 <= v_save < v_clear < v_load < v_box < v_reset, (
        v0,
        v_save,
        v_clear,
        v_load,
        v_box,
        v_reset,
    )


# --------------------------------------------------------------------------- export, paths
@pytest.mark.parametrize("kind", ["points", "mesh"])
def test_export_of_an_empty_map_is_an_empty_valid_file(client, tmp_path, kind):
    from mapper._open3d import o3d

    client.reset()
    assert client.stats()["occupied_voxels"] == 0
    out = tmp_path / f"{kind}.ply"
    r = client.export(out, kind)
    data = out.read_bytes()
    assert data.startswith(b"ply\n") and b"element vertex 0\n" in data and r["bytes"] == len(data)
    if kind == "mesh":
        assert b"element face 0\n" in data
        assert len(o3d.io.read_triangle_mesh(str(out)).vertices) == 0
    else:
        assert len(o3d.io.read_point_cloud(str(out)).points) == 0


def test_no_error_message_reveals_a_server_path(server, client):
    import tempfile

    d = server.config.map_dir
    (d / "garbage.map").write_bytes(b"not a map file at all")
    (d / "a-folder").mkdir(exist_ok=True)
    messages = []
    for name, request in (
        ("Load", pb.LoadRequest(name="missing.map")),
        ("Load", pb.LoadRequest(name="garbage.map")),
        ("Load", pb.LoadRequest(name="a-folder")),
        ("Save", pb.SaveRequest(name="a-folder")),
    ):
        with pytest.raises(MapperRpcError) as e:
            client._call(name, request)
        assert e.value.code in (
            grpc.StatusCode.NOT_FOUND,
            grpc.StatusCode.INVALID_ARGUMENT,
            grpc.StatusCode.FAILED_PRECONDITION,
        ), e.value
        messages.append(e.value.details)
    assert "missing.map" in messages[0] and "garbage.map" in messages[1]
    for msg in messages:
        assert str(d) not in msg and str(d.resolve()) not in msg, msg
        assert tempfile.gettempdir() not in msg, msg


# --------------------------------------------------------------------------- the rig
def test_get_rig_returns_the_servers_geometry(client):
    rig = default_rig()
    r = client.stub.GetRig(pb.RigRequest(), timeout=10)
    assert r.name == rig.name
    np.testing.assert_allclose(r.horizontal.mount.position, rig.T_body_horizontal[:3, 3])
    np.testing.assert_allclose(r.vertical.mount.position, rig.T_body_vertical[:3, 3])
    from mapper.transforms import quat_to_matrix

    R = quat_to_matrix(np.asarray(r.vertical.mount.orientation_xyzw))
    np.testing.assert_allclose(R, rig.T_body_vertical[:3, :3], atol=1e-12)
    assert r.horizontal.n_beams == rig.horizontal.n_beams
    assert r.horizontal.vertical_aperture == pytest.approx(rig.horizontal.vertical_aperture_rad)
    np.testing.assert_allclose(r.pressure.mount.position, rig.pressure.mount.xyz_m)
    assert r.pressure.atmospheric_pressure == pytest.approx(rig.pressure.atmospheric_pressure_pa)
    assert r.pressure.water_density == pytest.approx(rig.pressure.water_density_kg_m3)
    assert r.imu.publishes_orientation == rig.imu.publishes_orientation
    assert r.dvl.max_speed == pytest.approx(rig.dvl.max_speed_mps)
    assert client.rig()["name"] == rig.name


# --------------------------------------------------------------------------- raycast
def test_raycast_gives_entry_point_and_hit_voxel(client):
    client.integrate_cloud(now(), wall_cloud(x=20.0), pose())
    r = client.stub.Raycast(
        pb.RaycastRequest(
            origins=pb.Points(xyz=[0, 0.01, 0.02, 0, 0, 0]),
            directions=pb.Points(xyz=[1, 0, 0, -1, 0, 0]),
            max_range=30.0,
        ),
        timeout=10,
    )
    res = client.stats()["resolution"]
    assert r.hit == b"\x01\x00"
    entry = np.asarray(r.points[:3])
    k = np.asarray(r.voxel_index[:3])
    lo, hi = k * res, (k + 1) * res
    assert np.all(entry >= lo - 1e-9) and np.all(entry <= hi + 1e-9)
    assert entry[0] == pytest.approx(lo[0])  # entered through the voxel's -x face
    assert client.occupancy([(k + 0.5) * res])[0][0] == 1
    assert list(r.voxel_index[3:]) == [0, 0, 0]
    hit, pts, dist, voxels = client.raycast_voxels([[0, 0.01, 0.02]], [[1, 0, 0]], 30.0)
    assert voxels.tolist() == [k.tolist()] and hit.tolist() == [True]


# --------------------------------------------------------------------------- replay state
def test_stats_say_when_no_replay_runs(client):
    r = client.stub.GetStats(pb.StatsRequest(), timeout=10)
    assert r.replay_state == pb.REPLAY_STATE_NONE


# --------------------------------------------------------------------------- limits
def test_proto_and_help_state_every_limit():
    lim = ServiceLimits()
    # the comments as running text (a phrase may wrap onto the next comment line)
    lines = (codegen.PROTO_DIR / "mapper.proto").read_text().splitlines()
    text = " ".join(line.strip().removeprefix("//").strip() for line in lines)
    assert f"{lim.max_distance_m:g} m" in text and "RESOURCE_EXHAUSTED" in text
    assert f"{lim.max_ray_range_m:g} m" in text
    assert f"{lim.max_points_per_query:,}" in text
    assert f"{lim.max_message_bytes // (1024 * 1024)} MiB" in text
    assert f"{lim.max_planner_streams} open planner streams" in text
    assert f"{lim.max_ingest_streams} open Ingest streams" in text
    assert f"keeps {lim.reserved_workers} threads that no stream can take" in text
    assert f"{lim.max_watchers} open WatchUpdates streams" in text
    assert f"at most {lim.max_ingest_in_flight} messages" in text
    assert f"{lim.max_cloud_points:,} points per FusedCloud" in text
    assert f"{lim.max_image_pixels:,} pixels per SonarImage" in text
    assert f"chunk_size: at most {lim.max_chunk_bytes // (1024 * 1024)} MiB" in text
    assert f"{lim.max_concurrent_rpcs} concurrent calls" in text
    assert f"default search radius of {lim.default_max_distance_m:g} m" in text
    assert "authorization: Bearer <token>" in text
    out = subprocess.run(
        [sys.executable, "-m", "mapper.cli", "serve", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    flat = " ".join(out.split()).split("options:", 1)[1]
    for flag, value in (
        ("--max-points", lim.max_points_per_query),
        ("--max-box-voxels", lim.max_box_voxels),
        ("--max-message-mb", lim.max_message_bytes // (1024 * 1024)),
        ("--max-distance", f"{lim.max_distance_m:g}"),
        ("--max-ray-range", f"{lim.max_ray_range_m:g}"),
        ("--max-planner-streams", lim.max_planner_streams),
    ):
        seg = flat.split(flag, 1)[1].split(" --", 1)[0]
        assert f"default {value}" in seg, (flag, seg)
    assert "default maps" in flat
    assert f"{lim.max_ingest_streams} open Ingest streams" in flat
    assert f"keeps {lim.reserved_workers} threads that no stream can take" in flat


def test_more_planner_streams_get_their_threads_and_keep_the_reserve():
    """The help once said the limit "must stay below 48" while ServiceLimits refused
    anything above 32: raising it left no room for the reserve of threads."""
    import argparse

    from mapper.commands import serve

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    lim = serve.limits_from_args(parser.parse_args(["serve", "--max-planner-streams", "40"]))
    assert lim.max_planner_streams == 40
    streams = lim.max_watchers + lim.max_planner_streams + lim.max_ingest_streams
    assert lim.max_workers - streams == ServiceLimits().reserved_workers
    default = serve.limits_from_args(parser.parse_args(["serve"]))
    assert default == ServiceLimits()


# --------------------------------------------------------------------------- in-process
@pytest.fixture(scope="module")
def inproc(tmp_path_factory):
    """A server running the pipeline in its own process (`--no-ingest-process`)."""
    d = tmp_path_factory.mktemp("contract-inproc")
    cfg = ServerConfig(address="127.0.0.1:0", map_dir=d, grace=0.5, ingest_process=False)
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    with MapperClient(srv.address, timeout=30.0) as c:
        yield srv, c
    srv.stop(grace=0.5)


def test_load_continues_versions_in_process(inproc):
    _, c = inproc
    c.integrate_cloud(now(), wall_cloud(x=4.0), pose())
    v_save = c._call("Save", pb.SaveRequest(name="v.map")).map_version
    c.integrate_cloud(now(), wall_cloud(x=6.0), pose())
    v_more = c.stats()["map_version"]
    v_load = c._call("Load", pb.LoadRequest(name="v.map")).map_version
    assert v_save < v_more < v_load == c.stats()["map_version"]
    assert c.occupancy([[6.0, 0.0, 0.0]])[0].tolist() == [-1]  # the saved map, not the later


def test_replay_of_an_unreadable_log_reports_failed(inproc, tmp_path):
    import threading
    import time

    from mapper.service.replay import HEALTH_NAME, Replay

    srv, c = inproc
    bad = tmp_path / "not-a-bag.bag"
    bad.write_bytes(b"\x00" * 64)
    replay = Replay(srv, bad, default_rig(), 0.0, threading.Event())
    replay.start()
    replay.join(30)
    t0 = time.monotonic()
    while c.stats()["replay_state"] == "running" and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    s = c.stats()
    assert s["replay_state"] == "failed" and s["replay_error"], s
    assert str(tmp_path) not in s["replay_error"] and "not-a-bag.bag" in s["replay_error"]
    assert c.health(HEALTH_NAME) == "NOT_SERVING"
    assert c.health() == "SERVING"  # the server itself goes on


def test_a_large_distance_answer_is_the_small_answers_with_the_map_version(client):
    # >= 64 points: the server answers with wire bytes built from numpy; below, a message
    client.integrate_cloud(now(), wall_cloud(x=6.0), pose())
    rng = np.random.default_rng(3)
    pts = rng.uniform([2.0, -3.0, -3.0], [9.0, 3.0, 3.0], size=(300, 3))
    big = client.distance_response(pts, max_distance=2.0)
    small = [client.distance_response(pts[i : i + 50], max_distance=2.0) for i in range(0, 300, 50)]
    assert big.map_version == client.stats()["map_version"] > 0
    np.testing.assert_array_equal(
        np.asarray(big.distance), np.concatenate([np.asarray(s.distance) for s in small])
    )
    np.testing.assert_array_equal(
        np.asarray(big.nearest), np.concatenate([np.asarray(s.nearest) for s in small])
    )
    assert (np.asarray(big.distance) < 2.0).any()  # the wall is within reach of some points
