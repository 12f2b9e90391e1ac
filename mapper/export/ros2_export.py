"""The map as ROS 2 messages in a rosbag2 bag (rosbags, sqlite3 storage) or one MCAP file
(the ``mcap`` writer, ``ros2`` profile, CDR messages serialised by rosbags).

Topics (all in the map frame):

=========================  ==========================  =======================================
topic                      type                        messages
=========================  ==========================  =======================================
``/mapper/map/occupied``   sensor_msgs/PointCloud2     1: occupied voxel centres, with
                                                       ``probability`` and ``observations``
``/mapper/map/octomap``    octomap_msgs/Octomap        1: the ``.bt`` tree (binary, OcTree)
``/mapper/frames/cloud``   sensor_msgs/PointCloud2     one per frame: its points at its pose
``/mapper/path``           nav_msgs/Path               1: every frame's pose
``/mapper/map/slice``      nav_msgs/OccupancyGrid      1 when a slice depth is given
=========================  ==========================  =======================================

Times: the map file keeps no frame times, so frames are stamped from a trajectory (the
``trajectory.tum`` that ``mapper reconstruct`` writes beside the map, one row per frame in
frame-id order) when one is given, else 1 s apart from t = 0 in frame-id order. The map's
own messages carry the last frame's stamp.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapper.export import ExportError
from mapper.export import ros_messages as msgs
from mapper.export.atomic import atomic_dir, atomic_file

TOPIC_OCCUPIED = "/mapper/map/occupied"
TOPIC_OCTOMAP = "/mapper/map/octomap"
TOPIC_FRAMES = "/mapper/frames/cloud"
TOPIC_PATH = "/mapper/path"
TOPIC_SLICE = "/mapper/map/slice"
_POSITION_TOLERANCE = 1e-3  # m: a trajectory row and its frame's pose agree this well


@dataclass(frozen=True)
class Message:
    topic: str
    msgtype: str
    stamp_ns: int
    msg: Any


def frame_stamps(m: Any, trajectory: str | Path | None = None) -> np.ndarray:
    """Stamps (ns) of the map's frames in frame-id order: from ``trajectory`` (TUM) when
    given, whose rows must be the frames' poses, else 1 s apart from 0."""
    ids = m.frame_ids()
    if trajectory is None:
        return np.arange(len(ids), dtype=np.int64) * msgs.NS_PER_S
    from mapper.eval.trajectory import TrajectoryError, read_tum

    try:
        stamps, poses = read_tum(trajectory)
    except TrajectoryError as e:
        raise ExportError(f"trajectory: {e}") from None
    if len(stamps) != len(ids):
        raise ExportError(
            f"trajectory: {trajectory} has {len(stamps)} poses for the map's {len(ids)} "
            "frames; pass the trajectory.tum written with this map"
        )
    for k, fid in enumerate(ids):
        gap = float(np.linalg.norm(poses[k, :3, 3] - m.frame_pose(fid)[:3, 3]))
        if gap > _POSITION_TOLERANCE:
            raise ExportError(
                f"trajectory: row {k} of {trajectory} is {gap:.3f} m from frame {fid}'s pose; "
                "pass the trajectory.tum written with this map"
            )
    return np.round(stamps * msgs.NS_PER_S).astype(np.int64)


def map_messages(
    m: Any,
    trajectory: str | Path | None = None,
    depth: float | None = None,
) -> list[Message]:
    """Every message of the export (see the module docstring), in time order per topic."""
    from mapper.export.octomap_export import binary_stream, build_octree, split_header
    from mapper.export.points import occupied_with_uncertainty
    from mapper.export.slices import occupancy_slice

    ids = m.frame_ids()
    stamps = frame_stamps(m, trajectory)
    end = int(stamps[-1]) if len(stamps) else 0
    out: list[Message] = []
    if depth is not None:
        s = occupancy_slice(m, depth)
        out.append(
            Message(
                TOPIC_SLICE,
                "nav_msgs/msg/OccupancyGrid",
                end,
                msgs.occupancy_grid(end, s.grid, s.states),
            )
        )
    pts, prob, obs = occupied_with_uncertainty(m)
    out.append(
        Message(
            TOPIC_OCCUPIED,
            "sensor_msgs/msg/PointCloud2",
            end,
            msgs.point_cloud2(end, pts, {"probability": prob, "observations": obs}),
        )
    )
    _, data = split_header(binary_stream(build_octree(m)))
    out.append(
        Message(TOPIC_OCTOMAP, msgs.OCTOMAP_TYPE, end, msgs.octomap(end, m.config.resolution, data))
    )
    poses = np.array([m.frame_pose(f) for f in ids]).reshape(-1, 4, 4)
    for fid, T, ns in zip(ids, poses, stamps, strict=True):
        body = m.frame_points(fid)
        world = body @ T[:3, :3].T + T[:3, 3]
        out.append(
            Message(
                TOPIC_FRAMES,
                "sensor_msgs/msg/PointCloud2",
                int(ns),
                msgs.point_cloud2(int(ns), world),
            )
        )
    out.append(Message(TOPIC_PATH, "nav_msgs/msg/Path", end, msgs.path(end, stamps, poses)))
    return out


def write_ros2_bag(
    m: Any,
    path: str | Path,
    trajectory: str | Path | None = None,
    depth: float | None = None,
    what: str = "out",
) -> None:
    """A rosbag2 bag (a folder with ``metadata.yaml`` and a sqlite3 ``.db3``) of the map's
    messages, written with rosbags; an existing bag at ``path`` is replaced."""
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    messages = map_messages(m, trajectory, depth)
    ts = msgs.typestore()
    with atomic_dir(path, what) as tmp:
        try:
            with Writer(tmp, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
                conns: dict[str, Any] = {}
                for x in sorted(messages, key=lambda x: x.stamp_ns):
                    if x.topic not in conns:
                        conns[x.topic] = writer.add_connection(x.topic, x.msgtype, typestore=ts)
                    writer.write(conns[x.topic], x.stamp_ns, ts.serialize_cdr(x.msg, x.msgtype))
        except WriterError as e:
            raise ExportError(f"{what}: rosbags could not write the bag ({e})") from None


def write_mcap(
    m: Any,
    path: str | Path,
    trajectory: str | Path | None = None,
    depth: float | None = None,
    what: str = "out",
) -> None:
    """One MCAP file (``ros2`` profile, ``ros2msg`` schemas, CDR messages) of the map's
    messages, written with the ``mcap`` library."""
    from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
    from mcap.writer import Writer

    path = Path(path)
    if path.suffix.lower() != ".mcap":
        raise ExportError(f"{what}: an MCAP file ends in .mcap, got {path.name!r}")
    messages = map_messages(m, trajectory, depth)
    ts = msgs.typestore()
    with atomic_file(path, what) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        writer.start(profile=Profile.ROS2, library="mapper")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for x in sorted(messages, key=lambda x: x.stamp_ns):
            if x.msgtype not in schemas:
                text, _ = ts.generate_msgdef(x.msgtype, ros_version=2)
                schemas[x.msgtype] = writer.register_schema(
                    name=x.msgtype, encoding=SchemaEncoding.ROS2, data=text.encode()
                )
            if x.topic not in channels:
                channels[x.topic] = writer.register_channel(
                    topic=x.topic,
                    message_encoding=MessageEncoding.CDR,
                    schema_id=schemas[x.msgtype],
                )
            data = bytes(ts.serialize_cdr(x.msg, x.msgtype))
            writer.add_message(channels[x.topic], x.stamp_ns, data, x.stamp_ns)
        writer.finish()
