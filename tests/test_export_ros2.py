"""ROS 2 bag and MCAP exports read back with rosbags and the mcap reader: each topic holds
the expected type and number of messages, and the messages hold the map."""

from __future__ import annotations

import numpy as np
import pytest
from export_helpers import wall_map

from mapper.export import ExportError
from mapper.export import ros2_export as rx
from mapper.export.octomap_export import binary_stream, build_octree, leaf_keys, split_header
from mapper.export.ros_messages import OCTOMAP_TYPE, typestore
from mapper.voxel import OCCUPIED

EXPECTED_TYPES = {
    rx.TOPIC_OCCUPIED: "sensor_msgs/msg/PointCloud2",
    rx.TOPIC_OCTOMAP: OCTOMAP_TYPE,
    rx.TOPIC_FRAMES: "sensor_msgs/msg/PointCloud2",
    rx.TOPIC_PATH: "nav_msgs/msg/Path",
    rx.TOPIC_SLICE: "nav_msgs/msg/OccupancyGrid",
}
DEPTH = 3.0


@pytest.fixture(scope="module")
def m():
    return wall_map()


@pytest.fixture(scope="module")
def trajectory(m, tmp_path_factory):
    from mapper.eval.trajectory import write_tum

    path = tmp_path_factory.mktemp("traj") / "trajectory.tum"
    poses = np.array([m.frame_pose(f) for f in m.frame_ids()])
    write_tum(path, np.array([100.25, 100.45]), poses)
    return path


def _expected_counts(m) -> dict[str, int]:
    n = len(m.frame_ids())
    assert n == 2
    return {
        rx.TOPIC_OCCUPIED: 1,
        rx.TOPIC_OCTOMAP: 1,
        rx.TOPIC_FRAMES: n,
        rx.TOPIC_PATH: 1,
        rx.TOPIC_SLICE: 1,
    }


def _check_messages(m, decoded: dict[str, list]) -> None:
    """``decoded`` topic -> [(stamp_ns, message)] as read back from a file."""
    ids = m.frame_ids()
    ((_, cloud),) = decoded[rx.TOPIC_OCCUPIED]
    assert cloud.width == len(m.occupied_points()) and cloud.height == 1
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "probability", "observations"]
    assert cloud.point_step == 20 and len(cloud.data) == cloud.width * 20
    rec = np.frombuffer(
        bytes(cloud.data),
        np.dtype(
            [
                ("x", "<f4"),
                ("y", "<f4"),
                ("z", "<f4"),
                ("probability", "<f4"),
                ("observations", "<u4"),
            ]
        ),
    )
    xyz = np.c_[rec["x"], rec["y"], rec["z"]].astype(np.float64)
    assert (m.occupancy(xyz) == OCCUPIED).all()
    np.testing.assert_allclose(rec["probability"], m.probability(xyz), atol=1e-6)
    ((_, octo),) = decoded[rx.TOPIC_OCTOMAP]
    assert octo.binary and octo.id == "OcTree" and octo.resolution == m.config.resolution
    header, data = split_header(binary_stream(build_octree(m)))
    assert bytes(octo.data.astype(np.int8).tobytes()) == data
    import octomap

    tree = octomap.OcTree(m.config.resolution)
    assert tree.readBinary(header + data)
    occ, _ = leaf_keys(tree)
    assert len(occ) == cloud.width
    frames = decoded[rx.TOPIC_FRAMES]
    for (_, msg), fid in zip(frames, ids, strict=True):
        assert msg.width == len(m.frame_points(fid))
    ((_, path),) = decoded[rx.TOPIC_PATH]
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path.poses])
    np.testing.assert_allclose(got, [m.frame_pose(f)[:3, 3] for f in ids])
    ((_, grid),) = decoded[rx.TOPIC_SLICE]
    assert grid.info.width * grid.info.height == len(grid.data)
    assert set(np.unique(grid.data)) <= {-1, 0, 100} and (grid.data == 100).any()
    assert grid.info.origin.position.z == pytest.approx(-DEPTH + 0.5 * m.config.resolution)


def test_ros2_bag_reads_back_with_rosbags(m, tmp_path, trajectory):
    from rosbags.rosbag2 import Reader

    out = tmp_path / "map_bag"
    rx.write_ros2_bag(m, out, trajectory=trajectory, depth=DEPTH)
    ts = typestore()
    decoded: dict[str, list] = {}
    with Reader(out) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == EXPECTED_TYPES
        for conn, stamp, raw in reader.messages():
            decoded.setdefault(conn.topic, []).append(
                (stamp, ts.deserialize_cdr(raw, conn.msgtype))
            )
    assert {t: len(v) for t, v in decoded.items()} == _expected_counts(m)
    _check_messages(m, decoded)
    # the frames carry the trajectory's times
    assert [s for s, _ in decoded[rx.TOPIC_FRAMES]] == [100_250_000_000, 100_450_000_000]
    # a second export replaces the bag
    rx.write_ros2_bag(m, out)
    with Reader(out) as reader:
        assert rx.TOPIC_SLICE not in {c.topic for c in reader.connections}


def test_mcap_reads_back_with_the_mcap_reader(m, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path / "map.mcap"
    rx.write_mcap(m, out, depth=DEPTH)
    decoded: dict[str, list] = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert {t: s.name for t, s in schemas.items()} == EXPECTED_TYPES
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        for _, channel, message, ros_msg in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((message.log_time, ros_msg))
    assert {t: len(v) for t, v in decoded.items()} == _expected_counts(m)
    # mcap_ros2 decodes arrays as lists; the checks want numpy
    for _, msg in decoded[rx.TOPIC_OCTOMAP] + decoded[rx.TOPIC_SLICE]:
        msg.data = np.asarray(msg.data, np.int8)
    _check_messages(m, decoded)
    assert [s for s, _ in decoded[rx.TOPIC_FRAMES]] == [0, 1_000_000_000]


def test_a_trajectory_of_another_map_is_refused(m, tmp_path):
    from mapper.eval.trajectory import write_tum

    bad = tmp_path / "other.tum"
    poses = np.array([m.frame_pose(f) for f in m.frame_ids()])
    poses[1, 0, 3] += 0.5
    write_tum(bad, np.array([1.0, 2.0]), poses)
    with pytest.raises(ExportError, match="trajectory: row 1 .* 0.500 m from frame 11"):
        rx.write_mcap(m, tmp_path / "x.mcap", trajectory=bad)
    write_tum(bad, np.array([1.0]), poses[:1])
    with pytest.raises(ExportError, match="trajectory: .* 1 poses for the map's 2 frames"):
        rx.write_ros2_bag(m, tmp_path / "bag", trajectory=bad)
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "bag").exists()


def test_a_folder_that_is_not_a_bag_is_never_replaced(m, tmp_path):
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "a.jpg").write_bytes(b"x")
    with pytest.raises(ExportError, match="out: .* not a ROS 2 bag"):
        rx.write_ros2_bag(m, mine)
    assert (mine / "a.jpg").exists()
