"""The gRPC Export method serves the new formats from the served map, refuses bad
fields by name and keeps serving."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from export_helpers import wall_map

from mapper.client import MapperClient
from mapper.export.octomap_export import leaf_keys
from mapper.rig import default_rig
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = tmp_path_factory.mktemp("export-maps")
    m = wall_map()
    m.save(d / "wall.map")
    srv = MapperServer(default_rig(), ServerConfig(address="127.0.0.1:0", map_dir=d, grace=1.0))
    srv.start()
    with MapperClient(srv.address, timeout=30.0) as c:
        c.wait_ready()
        c.load("wall.map")
        yield c, m
    srv.stop(grace=1.0)


def test_bt_over_grpc_holds_the_map(served, tmp_path):
    import octomap

    client, m = served
    r = client.export(tmp_path / "map.bt", "bt")
    assert r["bytes"] == (tmp_path / "map.bt").stat().st_size
    occ, free = leaf_keys(octomap.OcTree(str(tmp_path / "map.bt").encode()))
    assert len(occ) == len(m.occupied_points()) and len(free) == len(m.free_points())


def test_distance_slice_over_grpc(served, tmp_path):
    client, m = served
    client.export(tmp_path / "d.npz", "esdf-npz", depth=2.5, max_distance=0.5)
    z = np.load(tmp_path / "d.npz")
    assert float(z["depth"]) == 2.5 and float(z["max_distance"]) == 0.5
    assert z["distance"].min() == 0.0 and z["distance"].max() == 0.5


def test_mcap_over_grpc_has_the_map_topics(served, tmp_path):
    from mcap.reader import make_reader

    client, _ = served
    client.export(tmp_path / "m.mcap", "mcap", depth=2.5)
    with open(tmp_path / "m.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    names = {summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert {"octomap_msgs/msg/Octomap", "nav_msgs/msg/OccupancyGrid"} <= names


@pytest.mark.parametrize(
    "request_fields, code, field",
    [
        ({"format": pb.EXPORT_FORMAT_ESDF_PNG}, grpc.StatusCode.INVALID_ARGUMENT, "depth"),
        (
            {"format": pb.EXPORT_FORMAT_OCCUPANCY_PNG, "depth": 90.0},
            grpc.StatusCode.INVALID_ARGUMENT,
            "depth",
        ),
        (
            {"format": pb.EXPORT_FORMAT_ESDF_NPZ, "depth": 2.5, "max_distance": 1e3},
            grpc.StatusCode.INVALID_ARGUMENT,
            "max_distance",
        ),
        (
            {"format": pb.EXPORT_FORMAT_MESH_STL, "colour": pb.MESH_COLOUR_FRAMES},
            grpc.StatusCode.INVALID_ARGUMENT,
            "colour",
        ),
        (
            {"format": pb.EXPORT_FORMAT_MESH_PLY, "colour": 7},
            grpc.StatusCode.INVALID_ARGUMENT,
            "colour",
        ),
        ({"format": 99}, grpc.StatusCode.INVALID_ARGUMENT, "format"),
    ],
)
def test_bad_fields_are_refused_by_name(served, request_fields, code, field):
    client, _ = served
    with pytest.raises(grpc.RpcError) as e:
        list(client.stub.Export(pb.ExportRequest(**request_fields), timeout=30))
    assert e.value.code() == code and e.value.details().startswith(f"{field}: "), e.value.details()
    assert "/" not in e.value.details().split("(")[0] or "<" in e.value.details()
    assert client.health() == "SERVING"


def test_a_slice_above_the_box_limit_is_resource_exhausted(tmp_path):
    from mapper.export.formats import ExportOptions
    from mapper.service.export import write_export
    from mapper.service.limits import RESOURCE_EXHAUSTED, RequestError
    from mapper.voxel import MapConfig, OccupancyMap

    m = OccupancyMap(MapConfig(resolution=0.1, max_box_voxels=100))
    m.insert_pointcloud(np.array([[3.0, 3.0, -1.0]]), np.array([0.0, 0.0, -1.0]))
    with pytest.raises(
        RequestError, match="depth: the slice would have .* max_box_voxels=100"
    ) as e:
        write_export(m, "esdf-npz", tmp_path / "d.npz", ExportOptions(depth=1.0))
    assert e.value.code == RESOURCE_EXHAUSTED and not list(tmp_path.iterdir())
