"""ROS 2 messages of a map export, built with rosbags' typesys (ROS 2 Humble types plus
``octomap_msgs/msg/Octomap`` registered from its message definition).

All messages are in the map frame (REP 103, z up), ``header.frame_id = "map"``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

MAP_FRAME = "map"
NS_PER_S = 1_000_000_000

#: octomap_msgs/msg/Octomap as defined by the octomap_msgs package.
OCTOMAP_MSG = """\
# A 3D map in binary format, as Octree
std_msgs/Header header
# Flag to denote a binary (only free/occupied) or full occupancy octree (.bt/.ot file)
bool binary
# Class id of the contained octree
string id
# Resolution (in m) of the smallest octree nodes
float64 resolution
# binary serialization of octree, use conversions.h to read and write octrees
int8[] data
"""
OCTOMAP_TYPE = "octomap_msgs/msg/Octomap"

# sensor_msgs/PointField datatypes
_FLOAT32, _UINT32 = 7, 6


@lru_cache(maxsize=1)
def typestore() -> Any:
    """ROS 2 Humble types plus ``octomap_msgs/msg/Octomap`` (cached; not to be mutated)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(OCTOMAP_MSG, OCTOMAP_TYPE))
    return store


def _header(ns: int) -> Any:
    t = typestore().types
    stamp = t["builtin_interfaces/msg/Time"](sec=int(ns // NS_PER_S), nanosec=int(ns % NS_PER_S))
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id=MAP_FRAME)


def point_cloud2(ns: int, points: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> Any:
    """``sensor_msgs/msg/PointCloud2`` of map-frame points (N, 3) m as float32 x, y, z,
    followed by per-point ``extra`` fields (float32 or uint32 arrays (N,)); unorganised
    (height 1), little endian, dense."""
    t = typestore().types
    PointField = t["sensor_msgs/msg/PointField"]
    columns = [("x", np.float32), ("y", np.float32), ("z", np.float32)]
    values = [points[:, 0], points[:, 1], points[:, 2]]
    for name, v in (extra or {}).items():
        dtype = np.uint32 if np.issubdtype(np.asarray(v).dtype, np.integer) else np.float32
        columns.append((name, dtype))
        values.append(v)
    rec = np.zeros(
        len(points), dtype=np.dtype([(n, np.dtype(d).newbyteorder("<")) for n, d in columns])
    )
    for (name, _), v in zip(columns, values, strict=True):
        rec[name] = v
    fields = [
        PointField(
            name=name,
            offset=rec.dtype.fields[name][1],
            datatype=_UINT32 if dtype is np.uint32 else _FLOAT32,
            count=1,
        )
        for name, dtype in columns
    ]
    return t["sensor_msgs/msg/PointCloud2"](
        header=_header(ns),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=rec.dtype.itemsize,
        row_step=rec.dtype.itemsize * len(points),
        data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=True,
    )


def _pose(T: np.ndarray) -> Any:
    from scipy.spatial.transform import Rotation

    t = typestore().types
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=float(x), y=float(y), z=float(z), w=float(w)
        ),
    )


def path(ns: int, stamps_ns: np.ndarray, poses: np.ndarray) -> Any:
    """``nav_msgs/msg/Path`` of the poses ``T_map_body`` (N, 4, 4) at ``stamps_ns``."""
    t = typestore().types
    PoseStamped = t["geometry_msgs/msg/PoseStamped"]
    return t["nav_msgs/msg/Path"](
        header=_header(ns),
        poses=[
            PoseStamped(header=_header(int(s)), pose=_pose(T))
            for s, T in zip(stamps_ns, poses, strict=True)
        ],
    )


def octomap(ns: int, resolution: float, tree_data: bytes, binary: bool = True) -> Any:
    """``octomap_msgs/msg/Octomap`` of an ``OcTree`` whose serialised data (without the
    file header) is ``tree_data``."""
    return typestore().types[OCTOMAP_TYPE](
        header=_header(ns),
        binary=bool(binary),
        id="OcTree",
        resolution=float(resolution),
        data=np.frombuffer(tree_data, np.int8).copy(),
    )


def occupancy_grid(ns: int, grid: Any, states: np.ndarray) -> Any:
    """``nav_msgs/msg/OccupancyGrid`` of a slice: ``grid`` a
    :class:`mapper.export.slices.SliceGrid`, ``states`` int8 [iy, ix]; cells 100
    occupied, 0 free, -1 unknown, row-major from the origin (the grid's lower corner at the
    layer's centre height)."""
    t = typestore().types
    data = np.full(states.shape, -1, np.int8)
    data[states == 0] = 0
    data[states == 1] = 100
    origin = np.eye(4)
    origin[:3, 3] = (grid.origin_x, grid.origin_y, grid.z)
    info = t["nav_msgs/msg/MapMetaData"](
        map_load_time=_header(ns).stamp,
        resolution=float(grid.resolution),
        width=int(grid.nx),
        height=int(grid.ny),
        origin=_pose(origin),
    )
    return t["nav_msgs/msg/OccupancyGrid"](header=_header(ns), info=info, data=data.ravel())
